//! `hexgait-proto`: the `hexgait.v1` messages and the `Learner` and `Planner` services, generated
//! by tonic/prost from `proto/hexgait/v1/hexgait.proto` (every field documented there, with its
//! unit). Shared by the learner, the actors, `hexgait serve`, `hexgait plan` and any Rust client;
//! other languages generate their stubs from the same file (see `examples/python/`).
//!
//! Beside the generated code, what both ends of the wire share, so that the roles meet here and
//! nowhere else:
//! - [`wire`]: a transition batch encoded from plain slices, checked against a run's shape and
//!   decoded; the limits of the wire (message size, batch size, actor id);
//! - [`weights`]: policy weights cut into chunks and reassembled;
//! - [`client`]: a client's endpoint and TLS, its bearer token, one reconnection backoff and one
//!   error.

pub mod client;
pub mod plan;
pub mod weights;
pub mod wire;

/// The generated code of package `hexgait.v1`.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod v1 {
    tonic::include_proto!("hexgait.v1");

    /// The encoded descriptor set of `hexgait.v1`, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("hexgait_descriptor");
}
