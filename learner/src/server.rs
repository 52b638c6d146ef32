//! One gRPC server for the roles: the services it is given, gRPC health checking
//! (`grpc.health.v1`: `""` and each service report `SERVING`), server reflection (`grpc.reflection.v1` and `v1alpha`)
//! and, when a token is set, a bearer-token check on the hexgait services.
//!
//! - **Where it listens**: the address it is given; the CLI's default is `127.0.0.1`, so nothing is
//!   reachable from another machine unless a user asks for it (`--listen 0.0.0.0:PORT`).
//! - **Token**: with [`ServerOptions::token`] set, a hexgait call without `authorization: Bearer
//!   <token>` gets `UNAUTHENTICATED`. Health and reflection stay open, so probes (Kubernetes,
//!   compose) need no secret and reveal nothing but names.
//! - **TLS**: with [`ServerOptions::tls`] the server speaks TLS (rustls); clients check it
//!   against a CA certificate (`hexgait_proto::client`).
//! - **Limits**: messages up to [`MAX_MESSAGE_BYTES`] each way (transition batches are large),
//!   a `Plan` request up to [`crate::planner::MAX_PLAN_REQUEST_BYTES`]; at most
//!   [`MAX_STREAMS_PER_CONNECTION`] streams open on one connection; HTTP/2 and TCP keepalives
//!   (`hexgait_proto::client::KEEPALIVE_INTERVAL`), so a silent client is dropped.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

use subtle::ConstantTimeEq;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::metadata::MetadataValue;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Server;
use tonic::{Request, Status};

use hexgait_proto::client::{KEEPALIVE_INTERVAL, KEEPALIVE_TIMEOUT, TCP_KEEPALIVE};
use hexgait_proto::v1 as pb;
use hexgait_proto::wire::MAX_MESSAGE_BYTES;

use crate::planner::{PlannerCore, PlannerService};

/// How a server runs.
#[derive(Debug, Clone, Default)]
pub struct ServerOptions {
    /// A bearer token the hexgait services require (`None`: open).
    pub token: Option<String>,
    /// TLS: the server's certificate chain and private key, PEM (`None`: plain text).
    pub tls: Option<TlsIdentity>,
    /// `Plan` calls running at once and waiting (`None`: one per core, and
    /// [`crate::planner::MAX_WAITING_PLANS`]).
    pub plan_limits: Option<(usize, usize)>,
}

fn planner_service(core: Arc<PlannerCore>, opts: &ServerOptions) -> PlannerService {
    match opts.plan_limits {
        Some((running, waiting)) => PlannerService::with_limits(core, running, waiting),
        None => PlannerService::new(core),
    }
}

/// A server's TLS identity, PEM.
#[derive(Debug, Clone)]
pub struct TlsIdentity {
    /// Certificate chain.
    pub cert_pem: Vec<u8>,
    /// Private key.
    pub key_pem: Vec<u8>,
}

/// Most streams one client connection may have open at once (a connection asking for more
/// waits); an actor uses two, a planner client one a plan in flight.
pub const MAX_STREAMS_PER_CONNECTION: u32 = 64;

fn builder(opts: &ServerOptions) -> Result<Server, ServerError> {
    // Keepalives as every client of the project sends them (`hexgait_proto::client`): a silent
    // client's connection, and the streams on it, are dropped rather than held for ever.
    let mut b = Server::builder()
        .http2_keepalive_interval(Some(KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT))
        .tcp_keepalive(Some(TCP_KEEPALIVE))
        .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION));
    if let Some(id) = &opts.tls {
        let identity = tonic::transport::Identity::from_pem(&id.cert_pem, &id.key_pem);
        b = b
            .tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))
            .map_err(|e| ServerError::Tls(e.to_string()))?;
    }
    Ok(b)
}

/// The interceptor that checks the bearer token.
#[derive(Clone)]
pub struct TokenCheck {
    expected: Option<Arc<MetadataValue<tonic::metadata::Ascii>>>,
}

impl std::fmt::Debug for TokenCheck {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TokenCheck")
            .field("required", &self.expected.is_some())
            .finish()
    }
}

/// The fewest characters of a server's token.
pub const MIN_TOKEN_CHARS: usize = 16;

/// Why `token` is too weak to guard a server, if it is: shorter than [`MIN_TOKEN_CHARS`], or a
/// placeholder left from a template (`change-me`, `changeme`, `placeholder`, `replace-me`, ... in
/// it, any case).
pub fn weak_token(token: &str) -> Option<String> {
    let lower = token.to_ascii_lowercase();
    const PLACEHOLDERS: [&str; 6] = [
        "change-me",
        "changeme",
        "change_me",
        "placeholder",
        "replace-me",
        "replaceme",
    ];
    if let Some(p) = PLACEHOLDERS.iter().find(|p| lower.contains(*p)) {
        return Some(format!("it is a placeholder ({p:?})"));
    }
    (token.chars().count() < MIN_TOKEN_CHARS).then(|| {
        format!(
            "it has {} characters, fewer than {MIN_TOKEN_CHARS}",
            token.chars().count()
        )
    })
}

/// `a == b` in constant time for equal lengths (`subtle`): how much of a guess is right does not
/// show in the time of the answer. A length that differs is told at once (a token's length is
/// not its secret: [`crate::server`]'s tokens and those `hexgait up` draws have known lengths).
pub fn same_secret(a: &[u8], b: &[u8]) -> bool {
    bool::from(a.ct_eq(b))
}

impl TokenCheck {
    /// A check for `token` (`None`: everything passes); a weak token ([`weak_token`]) is refused.
    pub fn new(token: Option<&str>) -> Result<Self, ServerError> {
        if let Some(why) = token.and_then(weak_token) {
            return Err(ServerError::WeakToken(why));
        }
        let expected = token
            .map(|t| {
                format!("Bearer {t}")
                    .parse::<MetadataValue<_>>()
                    .map_err(|_| ServerError::Token)
            })
            .transpose()?
            .map(Arc::new);
        Ok(Self { expected })
    }
}

impl tonic::service::Interceptor for TokenCheck {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(want) = &self.expected else {
            return Ok(req);
        };
        match req.metadata().get("authorization") {
            // In constant time: how much of a guess is right does not show in the answer's time.
            Some(got) if same_secret(got.as_bytes(), want.as_bytes()) => Ok(req),
            Some(_) => Err(Status::unauthenticated("the bearer token is wrong")),
            None => Err(Status::unauthenticated(
                "this server requires a bearer token (authorization: Bearer <token>)",
            )),
        }
    }
}

/// What can stop a server from starting.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServerError {
    /// The token has characters a header cannot carry.
    #[error("the token must be printable ASCII without spaces")]
    Token,
    /// The token is too weak to guard a server.
    #[error("the token is refused: {0}; make one with `openssl rand -hex 32`")]
    WeakToken(String),
    /// Binding the address failed.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// Why.
        source: std::io::Error,
    },
    /// The TLS certificate or key is unusable.
    #[error("TLS: {0}")]
    Tls(String),
    /// Reflection could not be built.
    #[error("reflection: {0}")]
    Reflection(String),
    /// The transport failed while serving.
    #[error("serving: {0}")]
    Transport(#[from] tonic::transport::Error),
}

/// Binds `addr` (port 0 picks a free one) and returns the listener with its real address.
pub async fn bind(addr: SocketAddr) -> Result<(tokio::net::TcpListener, SocketAddr), ServerError> {
    let l = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| ServerError::Bind { addr, source })?;
    let local = l
        .local_addr()
        .map_err(|source| ServerError::Bind { addr, source })?;
    Ok((l, local))
}

/// Server reflection of `hexgait.v1` and `grpc.health.v1`, in both versions of the protocol:
/// `grpc.reflection.v1` and `grpc.reflection.v1alpha` (what Python's `grpcio-reflection`
/// client and older tools speak).
#[allow(clippy::type_complexity)]
fn reflection() -> Result<
    (
        tonic_reflection::server::v1::ServerReflectionServer<
            impl tonic_reflection::server::v1::ServerReflection,
        >,
        tonic_reflection::server::v1alpha::ServerReflectionServer<
            impl tonic_reflection::server::v1alpha::ServerReflection,
        >,
    ),
    ServerError,
> {
    let configure = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let err = |e: tonic_reflection::server::Error| ServerError::Reflection(e.to_string());
    Ok((
        configure().build_v1().map_err(err)?,
        configure().build_v1alpha().map_err(err)?,
    ))
}

/// Serves the `Planner` (and health, reflection) on `listener` until `shutdown` completes.
pub async fn serve_planner(
    listener: tokio::net::TcpListener,
    core: Arc<PlannerCore>,
    opts: ServerOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServerError> {
    let check = TokenCheck::new(opts.token.as_deref())?;
    let (health, health_service) = tonic_health::server::health_reporter();
    let planner = pb::planner_server::PlannerServer::new(planner_service(core, &opts))
        .max_decoding_message_size(crate::planner::MAX_PLAN_REQUEST_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    health
        .set_serving::<pb::planner_server::PlannerServer<PlannerService>>()
        .await;
    let (reflection, reflection_v1alpha) = reflection()?;
    builder(&opts)?
        .add_service(health_service)
        .add_service(reflection)
        .add_service(reflection_v1alpha)
        .add_service(InterceptedService::new(planner, check))
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), shutdown)
        .await?;
    Ok(())
}

/// Serves the `Learner` and the `Planner` over its newest weights (and health, reflection) on
/// `listener` until `shutdown` completes.
pub async fn serve_learner(
    listener: tokio::net::TcpListener,
    process: &crate::learner::LearnerProcess,
    opts: ServerOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServerError> {
    let check = TokenCheck::new(opts.token.as_deref())?;
    // One copy of the policy for each plan that may run at once.
    let running = opts
        .plan_limits
        .map_or_else(crate::planner::default_running_plans, |l| l.0);
    let core = Arc::new(
        process
            .planner()
            .and_then(|c| c.with_copies(running))
            .map_err(|e| ServerError::Reflection(format!("planner: {e}")))?,
    );
    let (health, health_service) = tonic_health::server::health_reporter();
    let planner = pb::planner_server::PlannerServer::new(planner_service(core, &opts))
        .max_decoding_message_size(crate::planner::MAX_PLAN_REQUEST_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let learner = pb::learner_server::LearnerServer::new(process.service())
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    health
        .set_serving::<pb::planner_server::PlannerServer<PlannerService>>()
        .await;
    health
        .set_serving::<pb::learner_server::LearnerServer<crate::learner::LearnerService>>()
        .await;
    let (reflection, reflection_v1alpha) = reflection()?;
    builder(&opts)?
        .add_service(health_service)
        .add_service(reflection)
        .add_service(reflection_v1alpha)
        .add_service(InterceptedService::new(planner, check.clone()))
        .add_service(InterceptedService::new(learner, check))
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), shutdown)
        .await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_of_16_characters_passes_and_a_shorter_one_or_a_placeholder_is_weak() {
        assert_eq!(weak_token("0123456789abcdef"), None);
        assert!(weak_token("0123456789abcde").is_some_and(|w| w.contains("15 characters")));
        assert!(weak_token("CHANGE-ME-0123456789").is_some_and(|w| w.contains("placeholder")));
        assert!(TokenCheck::new(Some("s3cret")).is_err());
        assert!(TokenCheck::new(None).is_ok());
    }
}
