//! One gRPC server for the roles: the services it is given, gRPC health checking
//! (`grpc.health.v1`: `""` and each service report `SERVING`), server reflection (`grpc.reflection.v1` and `v1alpha`)
//! and, when a token is set, a bearer-token check on the hexgait services, by method.
//!
//! - **Where it listens**: the address it is given; the CLI's default is `127.0.0.1`, so nothing is
//!   reachable from another machine unless a user asks for it (`--listen 0.0.0.0:PORT`).
//! - **Tokens**: with [`ServerOptions::token`] (the write token) set, a hexgait call without
//!   `authorization: Bearer <token>` gets `UNAUTHENTICATED`. With [`ServerOptions::read_token`]
//!   too, that token opens the methods that only read ([`READ_METHODS`]: `Status`, `Describe`,
//!   `Plan`); any other method called with it (`PushTransitions`, `SubscribeWeights`, and any
//!   method added later) gets `PERMISSION_DENIED`. The write token opens every method.
//!   Health and reflection stay open, so probes (Kubernetes, compose) need no secret and reveal
//!   nothing but names. The check is [`Guarded`], around each hexgait service.
//! - **TLS**: with [`ServerOptions::tls`] the server speaks TLS (rustls); clients check it
//!   against a CA certificate (`hexgait_proto::client`).
//! - **Limits**: messages up to [`MAX_MESSAGE_BYTES`] each way (transition batches are large),
//!   a `Plan` request up to [`crate::planner::MAX_PLAN_REQUEST_BYTES`]; at most
//!   [`MAX_STREAMS_PER_CONNECTION`] streams open on one connection; HTTP/2 and TCP keepalives
//!   (`hexgait_proto::client::KEEPALIVE_INTERVAL`), so a silent client is dropped; on the
//!   learner, what push streams have read and not yet handed to the writer within one ingest
//!   budget for all connections, and at most so many weight subscriptions ([`crate::ingest`]).
//! - **Connections** come through [`crate::accept`]: TCP_NODELAY and TCP keepalive on every
//!   socket (tonic sets neither on an incoming stream), a cap on open connections and a deadline
//!   for a connection's first request ([`ServerOptions::accept`]).

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

use std::convert::Infallible;
use std::task::{Context, Poll};

use subtle::ConstantTimeEq;
use tonic::codegen::{http, BoxFuture, Service};
use tonic::server::NamedService;
use tonic::transport::Server;
use tonic::Status;

use hexgait_proto::client::keepalive;
use hexgait_proto::v1 as pb;
use hexgait_proto::wire::{self, MAX_MESSAGE_BYTES};

use crate::accept::{incoming, AcceptOptions, MarkServedLayer};
use crate::ingest::{Admit, Ingest, IngestOptions};
use crate::planner::{PlannerCore, PlannerService};

/// How a server runs. Its `Debug` shows whether a token and a TLS key are set, never them.
#[derive(Clone, Default)]
pub struct ServerOptions {
    /// The write token: a bearer token every hexgait method accepts (`None`: open).
    pub token: Option<String>,
    /// The read token: a bearer token [`READ_METHODS`] accept as well (needs [`Self::token`]).
    pub read_token: Option<String>,
    /// TLS: the server's certificate chain and private key, PEM (`None`: plain text).
    pub tls: Option<TlsIdentity>,
    /// `Plan` calls running at once and waiting (`None`: one per core, and
    /// [`crate::planner::MAX_WAITING_PLANS`]).
    pub plan_limits: Option<(usize, usize)>,
    /// Connections open at once and the deadline of a connection's first request (`None`:
    /// [`AcceptOptions::from_env`]).
    pub accept: Option<AcceptOptions>,
    /// The learner's ingest budget and weight subscriptions (`None`:
    /// [`IngestOptions::from_env`]).
    pub ingest: Option<IngestOptions>,
}

impl std::fmt::Debug for ServerOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerOptions")
            .field("token", &self.token.as_ref().map(|_| "<set>"))
            .field("read_token", &self.read_token.as_ref().map(|_| "<set>"))
            .field("tls", &self.tls)
            .field("plan_limits", &self.plan_limits)
            .field("accept", &self.accept)
            .field("ingest", &self.ingest)
            .finish()
    }
}

impl ServerOptions {
    fn accept(&self) -> Result<AcceptOptions, ServerError> {
        self.accept
            .map_or_else(AcceptOptions::from_env, Ok)
            .map_err(ServerError::Setting)
    }

    fn ingest(&self) -> Result<IngestOptions, ServerError> {
        self.ingest
            .map_or_else(IngestOptions::from_env, Ok)
            .map_err(ServerError::Setting)
    }
}

fn planner_service(core: Arc<PlannerCore>, opts: &ServerOptions) -> PlannerService {
    match opts.plan_limits {
        Some((running, waiting)) => PlannerService::with_limits(core, running, waiting),
        None => PlannerService::new(core),
    }
}

/// A server's TLS identity, PEM. Its `Debug` shows the certificate's size, never the key.
#[derive(Clone)]
pub struct TlsIdentity {
    /// Certificate chain.
    pub cert_pem: Vec<u8>,
    /// Private key.
    pub key_pem: Vec<u8>,
}

impl std::fmt::Debug for TlsIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TlsIdentity")
            .field("cert_pem_bytes", &self.cert_pem.len())
            .field("key_pem", &"<set>")
            .finish()
    }
}

impl TlsIdentity {
    /// Whether a server can use it: the PEM is read and the TLS configuration made as a server
    /// makes it (a missing certificate or key, a key that is not of the certificate: an error
    /// saying so), so a bad file is an error before anything starts.
    pub fn check(&self) -> Result<(), ServerError> {
        self.configure(Server::builder()).map(drop)
    }

    /// `b` speaking TLS with this identity.
    fn configure(&self, b: Server) -> Result<Server, ServerError> {
        let identity = tonic::transport::Identity::from_pem(&self.cert_pem, &self.key_pem);
        b.tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))
            .map_err(|e| ServerError::Tls(tls_message(&e)))
    }
}

/// A transport error with its causes (tonic's own message is only "transport error").
fn tls_message(e: &tonic::transport::Error) -> String {
    let mut m = e.to_string();
    let mut source = std::error::Error::source(e);
    while let Some(s) = source {
        m.push_str(": ");
        m.push_str(&s.to_string());
        source = s.source();
    }
    m
}

/// Most streams one client connection may have open at once (a connection asking for more
/// waits); an actor uses two, a planner client one a plan in flight.
pub const MAX_STREAMS_PER_CONNECTION: u32 = 64;

fn builder(opts: &ServerOptions) -> Result<Server, ServerError> {
    // Keepalives as every client of the project sends them (`hexgait_proto::client`): a silent
    // client's connection, and the streams on it, are dropped rather than held for ever.
    let (interval, timeout) = keepalive().map_err(ServerError::Setting)?;
    let b = Server::builder()
        .http2_keepalive_interval(Some(interval))
        .http2_keepalive_timeout(Some(timeout))
        .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION))
        .max_frame_size(Some(wire::HTTP2_MAX_FRAME_BYTES))
        .initial_stream_window_size(Some(wire::HTTP2_STREAM_WINDOW_BYTES))
        .initial_connection_window_size(Some(wire::HTTP2_CONNECTION_WINDOW_BYTES));
    match &opts.tls {
        Some(id) => id.configure(b),
        None => Ok(b),
    }
}

/// The methods a read token opens (gRPC paths): they change nothing and hand out no weights.
/// Every other method of a guarded service needs the write token.
pub const READ_METHODS: [&str; 3] = [
    "/hexgait.v1.Learner/Status",
    "/hexgait.v1.Learner/Describe",
    "/hexgait.v1.Planner/Plan",
];

/// What a method needs of a token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// The read token or the write token.
    Read,
    /// The write token.
    Write,
}

impl Access {
    /// What the method at gRPC `path` (`/package.Service/Method`) needs: [`Access::Read`] for
    /// [`READ_METHODS`], [`Access::Write`] for anything else.
    pub fn of(path: &str) -> Self {
        if READ_METHODS.contains(&path) {
            Self::Read
        } else {
            Self::Write
        }
    }
}

/// The check of the bearer tokens: which token a call carries, and whether its method takes it.
#[derive(Clone)]
pub struct TokenCheck {
    /// `Bearer <write token>`, the header's whole value.
    write: Option<Arc<Vec<u8>>>,
    /// `Bearer <read token>`.
    read: Option<Arc<Vec<u8>>>,
}

impl std::fmt::Debug for TokenCheck {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TokenCheck")
            .field("required", &self.write.is_some())
            .field("read_token", &self.read.is_some())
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
    /// A check for the write token `token` and the read token `read` (`None` for both:
    /// everything passes). Refused: a weak token ([`weak_token`]), a read token without a write
    /// token or equal to it, a token a header cannot carry. The messages never show a token.
    pub fn new(token: Option<&str>, read: Option<&str>) -> Result<Self, ServerError> {
        let header = |which: &'static str, t: &str| {
            if let Some(why) = weak_token(t) {
                return Err(ServerError::WeakToken { which, why });
            }
            let h = format!("Bearer {t}");
            // What a gRPC header can carry: printable ASCII; no spaces inside the token.
            if t.contains(' ') || h.parse::<tonic::metadata::AsciiMetadataValue>().is_err() {
                return Err(ServerError::Token { which });
            }
            Ok(Arc::new(h.into_bytes()))
        };
        match (token, read) {
            (None, Some(_)) => Err(ServerError::ReadTokenAlone),
            (Some(w), Some(r)) if same_secret(w.as_bytes(), r.as_bytes()) => {
                Err(ServerError::SameTokens)
            }
            _ => Ok(Self {
                write: token.map(|t| header("token", t)).transpose()?,
                read: read.map(|t| header("read token", t)).transpose()?,
            }),
        }
    }

    /// Whether a call of the method at gRPC `path` with the `authorization` header `auth` may
    /// go on: `UNAUTHENTICATED` without a token or with one that is neither, `PERMISSION_DENIED`
    /// for the read token on a method that needs the write token ([`Access::of`]). Both tokens
    /// are compared, each in constant time.
    pub fn admit(&self, path: &str, auth: Option<&[u8]>) -> Result<(), Status> {
        let Some(write) = &self.write else {
            return Ok(());
        };
        let Some(got) = auth else {
            return Err(Status::unauthenticated(
                "this server requires a bearer token (authorization: Bearer <token>)",
            ));
        };
        let is_write = same_secret(got, write);
        let is_read = self.read.as_ref().is_some_and(|r| same_secret(got, r));
        match (is_write, is_read, Access::of(path)) {
            (true, _, _) | (false, true, Access::Read) => Ok(()),
            (false, true, Access::Write) => Err(Status::permission_denied(format!(
                "the read token opens Status, Describe and Plan only; {} needs the write token",
                path.rsplit('/').next().unwrap_or(path)
            ))),
            (false, false, _) => Err(Status::unauthenticated("the bearer token is wrong")),
        }
    }
}

/// A hexgait service behind the [`TokenCheck`]: a call its check refuses is answered with the
/// refusal's status and never reaches the service.
#[derive(Debug, Clone)]
pub struct Guarded<S> {
    inner: S,
    check: TokenCheck,
}

impl<S> Guarded<S> {
    /// `inner` behind `check`.
    pub fn new(inner: S, check: TokenCheck) -> Self {
        Self { inner, check }
    }
}

impl<S: NamedService> NamedService for Guarded<S> {
    const NAME: &'static str = S::NAME;
}

impl<S, B> Service<http::Request<B>> for Guarded<S>
where
    S: Service<http::Request<B>, Response = http::Response<tonic::body::Body>, Error = Infallible>,
    S::Future: Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = Infallible;
    type Future = BoxFuture<Self::Response, Infallible>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let auth = req.headers().get("authorization").map(|v| v.as_bytes());
        match self.check.admit(req.uri().path(), auth) {
            Ok(()) => Box::pin(self.inner.call(req)),
            Err(status) => Box::pin(std::future::ready(Ok(status.into_http()))),
        }
    }
}

/// What can stop a server from starting.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServerError {
    /// A token has characters a header cannot carry.
    #[error("the {which} must be printable ASCII without spaces")]
    Token {
        /// `token` (the write token) or `read token`.
        which: &'static str,
    },
    /// A token is too weak to guard a server.
    #[error("the {which} is refused: {why}; make one with `openssl rand -hex 32`")]
    WeakToken {
        /// `token` (the write token) or `read token`.
        which: &'static str,
        /// Why.
        why: String,
    },
    /// A read token with no write token: the methods that write would be open.
    #[error("a read token needs a token (the write token) as well: give --token or HEXGAIT_TOKEN")]
    ReadTokenAlone,
    /// The read token is the write token.
    #[error("the read token must differ from the token (the write token)")]
    SameTokens,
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
    /// A setting of the environment is unusable.
    #[error("{0}")]
    Setting(String),
    /// Reflection could not be built.
    #[error("reflection: {0}")]
    Reflection(String),
    /// The learner's planner (its copies of the policy) could not be made.
    #[error("planner: {0}")]
    Planner(String),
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
    let check = TokenCheck::new(opts.token.as_deref(), opts.read_token.as_deref())?;
    let (health, health_service) = tonic_health::server::health_reporter();
    let planner = pb::planner_server::PlannerServer::new(planner_service(core, &opts))
        .max_decoding_message_size(crate::planner::MAX_PLAN_REQUEST_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    health
        .set_serving::<pb::planner_server::PlannerServer<PlannerService>>()
        .await;
    let (reflection, reflection_v1alpha) = reflection()?;
    let (connections, _) = incoming(listener, opts.accept()?);
    builder(&opts)?
        .layer(MarkServedLayer)
        .add_service(health_service)
        .add_service(reflection)
        .add_service(reflection_v1alpha)
        .add_service(Guarded::new(planner, check))
        .serve_with_incoming_shutdown(connections, shutdown)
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
    let check = TokenCheck::new(opts.token.as_deref(), opts.read_token.as_deref())?;
    // One copy of the policy for each plan that may run at once: by default the cores the
    // trainer leaves.
    let (running, waiting) = opts.plan_limits.unwrap_or_else(|| {
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        (
            crate::planner::learner_running_plans(cores, process.trainer_threads()),
            crate::planner::MAX_WAITING_PLANS,
        )
    });
    let core = Arc::new(
        process
            .planner()
            .and_then(|c| c.with_copies(running))
            .map_err(|e| ServerError::Planner(e.to_string()))?,
    );
    let (health, health_service) = tonic_health::server::health_reporter();
    let planner =
        pb::planner_server::PlannerServer::new(PlannerService::with_limits(core, running, waiting))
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
    let ingest = Ingest::new(opts.ingest()?);
    let (reflection, reflection_v1alpha) = reflection()?;
    let (connections, _) = incoming(listener, opts.accept()?);
    builder(&opts)?
        .layer(MarkServedLayer)
        .add_service(health_service)
        .add_service(reflection)
        .add_service(reflection_v1alpha)
        .add_service(Guarded::new(planner, check.clone()))
        .add_service(Guarded::new(Admit::new(learner, ingest), check))
        .serve_with_incoming_shutdown(connections, shutdown)
        .await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn server_options_debug_shows_neither_token_nor_key() {
        let o = ServerOptions {
            token: Some(W.into()),
            read_token: Some(R.into()),
            tls: Some(TlsIdentity {
                cert_pem: b"CERT".to_vec(),
                key_pem: b"-----BEGIN PRIVATE KEY----- s3cr3t-k3y".to_vec(),
            }),
            ..Default::default()
        };
        let shown = format!("{o:?}");
        for secret in [W, R, "s3cr3t-k3y", "PRIVATE KEY"] {
            assert!(!shown.contains(secret), "{shown}");
        }
        assert!(shown.contains("<set>"), "{shown}");
    }

    #[test]
    fn a_token_of_16_characters_passes_and_a_shorter_one_or_a_placeholder_is_weak() {
        assert_eq!(weak_token("0123456789abcdef"), None);
        assert!(weak_token("0123456789abcde").is_some_and(|w| w.contains("15 characters")));
        assert!(weak_token("CHANGE-ME-0123456789").is_some_and(|w| w.contains("placeholder")));
        assert!(TokenCheck::new(Some("s3cret"), None).is_err());
        assert!(TokenCheck::new(None, None).is_ok());
    }

    const W: &str = "wr1te-t0ken-wr1te-t0ken";
    const R: &str = "r3ad-t0ken-r3ad-t0ken";

    #[test]
    fn a_read_token_alone_equal_to_the_write_token_weak_or_unsendable_is_refused_without_showing_it(
    ) {
        let e = TokenCheck::new(None, Some(R)).unwrap_err();
        assert!(matches!(e, ServerError::ReadTokenAlone), "{e}");
        let e = TokenCheck::new(Some(W), Some(W)).unwrap_err();
        assert!(matches!(e, ServerError::SameTokens), "{e}");
        let e = TokenCheck::new(Some(W), Some("short")).unwrap_err();
        assert!(
            e.to_string().starts_with("the read token is refused"),
            "{e}"
        );
        let e = TokenCheck::new(Some("a token with spaces in it"), None).unwrap_err();
        assert!(matches!(e, ServerError::Token { which: "token" }), "{e}");
        let e = TokenCheck::new(Some(W), Some("r\u{e9}ad-t0ken-r\u{e9}ad-t0ken")).unwrap_err();
        assert!(
            matches!(
                e,
                ServerError::Token {
                    which: "read token"
                }
            ),
            "{e}"
        );
        for e in [
            TokenCheck::new(Some(W), Some(W)).unwrap_err(),
            TokenCheck::new(None, Some(R)).unwrap_err(),
        ] {
            assert!(
                !e.to_string().contains(W) && !e.to_string().contains(R),
                "{e}"
            );
        }
    }

    #[test]
    fn the_read_token_opens_only_the_read_methods_and_the_write_token_opens_every_method() {
        use tonic::Code;
        let c = TokenCheck::new(Some(W), Some(R)).unwrap();
        let (w, r) = (format!("Bearer {W}"), format!("Bearer {R}"));
        let code = |path: &str, auth: Option<&str>| {
            c.admit(path, auth.map(str::as_bytes))
                .err()
                .map(|s| s.code())
        };
        for m in READ_METHODS {
            assert_eq!(code(m, Some(&r)), None, "{m}");
            assert_eq!(code(m, Some(&w)), None, "{m}");
            assert_eq!(code(m, None), Some(Code::Unauthenticated), "{m}");
        }
        for m in [
            "/hexgait.v1.Learner/PushTransitions",
            "/hexgait.v1.Learner/SubscribeWeights",
            "/hexgait.v1.Learner/SomethingNew",
        ] {
            assert_eq!(code(m, Some(&r)), Some(Code::PermissionDenied), "{m}");
            assert_eq!(code(m, Some(&w)), None, "{m}");
        }
        assert_eq!(
            code(READ_METHODS[0], Some("Bearer n0t-the-t0ken-n0t-the-t0ken")),
            Some(Code::Unauthenticated)
        );
        // Without a read token only the write token opens anything; with no token all is open.
        let only_w = TokenCheck::new(Some(W), None).unwrap();
        assert!(only_w.admit(READ_METHODS[0], Some(r.as_bytes())).is_err());
        let open = TokenCheck::new(None, None).unwrap();
        assert!(open
            .admit("/hexgait.v1.Learner/PushTransitions", None)
            .is_ok());
    }
}
