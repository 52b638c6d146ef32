//! `hexgait-proto`: the `hexgait.v1` messages and the `Learner` and `Planner` services, generated
//! by tonic/prost from `proto/hexgait/v1/hexgait.proto` (every field documented there, with its
//! unit). Shared by the learner, the actors, `hexgait serve`, `hexgait plan` and any Rust client;
//! other languages generate their stubs from the same file (see `examples/python/`).

/// The generated code of package `hexgait.v1`.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod v1 {
    tonic::include_proto!("hexgait.v1");

    /// The encoded descriptor set of `hexgait.v1`, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("hexgait_descriptor");
}
