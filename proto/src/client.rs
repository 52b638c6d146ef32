//! What every client of the hexgait servers shares (actors, `hexgait status`, `plan`, `health`):
//! the address and TLS of a channel ([`endpoint_for`], [`ClientTls`]), the bearer token on every
//! call ([`TokenHeader`]), one reconnection backoff ([`Backoff`]) and one error ([`ClientError`]).
//!
//! **Keepalives and timeouts** (issue 33): a connection whose other end has gone silent (a
//! partition, a stopped process) must be noticed, by both ends, without waiting for the kernel.
//! Every channel [`endpoint_for`] makes, and every server of the project, sends HTTP/2 pings every
//! [`KEEPALIVE_INTERVAL`] (idle or not) and drops the connection when one is not answered within
//! [`KEEPALIVE_TIMEOUT`] (both set by [`KEEPALIVE_ENV`], [`keepalive`]); TCP keepalive ([`TCP_KEEPALIVE`]) is on beneath; a connection attempt
//! gives up after [`CONNECT_TIMEOUT`]. A dead stream is then an error its owner sees (an actor
//! reconnects and resends its spool) rather than a hang.

use std::time::Duration;

use tonic::metadata::{Ascii, MetadataValue};

/// Between two HTTP/2 pings on a connection, idle or not (clients and servers alike).
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(20);
/// How long a ping may go unanswered before the connection is dropped.
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(20);
/// The environment variable that sets the keepalive interval and timeout of every client and
/// server of a process, in whole seconds (1 to 3600; default 20): shorter notices a silent peer
/// sooner, longer suits a slow, lossy link.
pub const KEEPALIVE_ENV: &str = "HEXGAIT_KEEPALIVE_SECS";

/// The keepalive interval and timeout: [`KEEPALIVE_ENV`] if set, else [`KEEPALIVE_INTERVAL`] and
/// [`KEEPALIVE_TIMEOUT`]. A value that is not a whole number of seconds from 1 to 3600 is an
/// error naming the variable.
pub fn keepalive() -> Result<(Duration, Duration), String> {
    match std::env::var(KEEPALIVE_ENV) {
        Err(std::env::VarError::NotPresent) => Ok((KEEPALIVE_INTERVAL, KEEPALIVE_TIMEOUT)),
        Err(e) => Err(format!("{KEEPALIVE_ENV}: {e}")),
        Ok(v) => match v.trim().parse::<u64>() {
            Ok(s @ 1..=3600) => Ok((Duration::from_secs(s), Duration::from_secs(s))),
            _ => Err(format!(
                "{KEEPALIVE_ENV}={v:?}: must be a whole number of seconds from 1 to 3600"
            )),
        },
    }
}

/// TCP keepalive on every connection.
pub const TCP_KEEPALIVE: Duration = Duration::from_secs(60);
/// How long a client waits for a connection to open.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// Why a client could not be set up or reach its server.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ClientError {
    /// The address is not a server address.
    #[error("bad server address {addr:?}: {message}")]
    Address {
        /// As given.
        addr: String,
        /// Why.
        message: String,
    },
    /// The TLS settings are unusable.
    #[error("TLS: {0}")]
    Tls(String),
    /// A setting of the environment is unusable.
    #[error("{0}")]
    Setting(String),
    /// The token cannot be sent in a header.
    #[error("the token must be printable ASCII")]
    Token,
    /// The server did not answer.
    #[error("{addr} is not reachable: {message}")]
    Unreachable {
        /// The server.
        addr: String,
        /// The transport's error.
        message: String,
    },
}

/// How a client checks a TLS server: the CA certificate (PEM) and the name to expect.
#[derive(Debug, Clone)]
pub struct ClientTls {
    /// The CA (or the server's self-signed certificate), PEM.
    pub ca_pem: Vec<u8>,
    /// The server name its certificate must carry (default: the address's host).
    pub domain: Option<String>,
}

/// `HOST:PORT` as `http://HOST:PORT`; a URI as given.
pub fn uri(addr: &str) -> String {
    if addr.contains("://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    }
}

/// A channel to `addr` (`HOST:PORT` or a URI), over TLS when `tls` is given. Refused, as
/// [`ClientError::Tls`]: an `https://` address without `tls` (there is no CA to check the
/// server with) and an `http://` address with it (the channel would not use TLS).
pub fn endpoint_for(
    addr: &str,
    tls: Option<&ClientTls>,
) -> Result<tonic::transport::Endpoint, ClientError> {
    let scheme = addr.split_once("://").map(|(s, _)| s.to_ascii_lowercase());
    match (scheme.as_deref(), tls) {
        (Some("https"), None) => {
            return Err(ClientError::Tls(format!(
                "{addr}: an https:// address needs the CA certificate to check the server with (--tls-ca FILE)"
            )))
        }
        (Some("http"), Some(_)) => {
            return Err(ClientError::Tls(format!(
                "{addr}: TLS to an http:// address; write https://{} or HOST:PORT",
                addr.split_once("://").map_or(addr, |(_, rest)| rest)
            )))
        }
        _ => {}
    }
    let uri = match tls {
        Some(_) if !addr.contains("://") => format!("https://{addr}"),
        _ => uri(addr),
    };
    let (interval, timeout) = keepalive().map_err(ClientError::Setting)?;
    let ep = tonic::transport::Endpoint::from_shared(uri)
        .map_err(|e| ClientError::Address {
            addr: addr.into(),
            message: e.to_string(),
        })?
        .http2_keep_alive_interval(interval)
        .keep_alive_timeout(timeout)
        .keep_alive_while_idle(true)
        .tcp_keepalive(Some(TCP_KEEPALIVE))
        .initial_stream_window_size(crate::wire::HTTP2_STREAM_WINDOW_BYTES)
        .initial_connection_window_size(crate::wire::HTTP2_CONNECTION_WINDOW_BYTES)
        .connect_timeout(CONNECT_TIMEOUT);
    match tls {
        None => Ok(ep),
        Some(t) => {
            let host = addr
                .rsplit_once("://")
                .map_or(addr, |(_, rest)| rest)
                .rsplit_once(':')
                .map_or(addr, |(h, _)| h)
                .to_string();
            let cfg = tonic::transport::ClientTlsConfig::new()
                .ca_certificate(tonic::transport::Certificate::from_pem(&t.ca_pem))
                .domain_name(t.domain.clone().unwrap_or(host));
            ep.tls_config(cfg)
                .map_err(|e| ClientError::Tls(e.to_string()))
        }
    }
}

/// Adds the bearer token to every call.
#[derive(Clone, Debug, Default)]
pub struct TokenHeader(Option<MetadataValue<Ascii>>);

impl TokenHeader {
    /// `authorization: Bearer TOKEN` on every call (`None`: no header).
    pub fn new(token: Option<&str>) -> Result<Self, ClientError> {
        token
            .map(|t| {
                format!("Bearer {t}")
                    .parse()
                    .map_err(|_| ClientError::Token)
            })
            .transpose()
            .map(Self)
    }
}

impl tonic::service::Interceptor for TokenHeader {
    fn call(&mut self, mut r: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(t) = &self.0 {
            r.metadata_mut().insert("authorization", t.clone());
        }
        Ok(r)
    }
}

/// The wait between reconnections: 100 ms, doubling to at most 5 s, back to 100 ms once a
/// connection holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    next: Duration,
}

impl Backoff {
    /// The first wait.
    pub const FIRST: Duration = Duration::from_millis(100);
    /// The longest wait.
    pub const MAX: Duration = Duration::from_secs(5);

    /// Waits at [`Self::FIRST`].
    pub fn new() -> Self {
        Self { next: Self::FIRST }
    }

    /// The wait now, doubling the next one.
    pub fn next_wait(&mut self) -> Duration {
        let w = self.next;
        self.next = (self.next * 2).min(Self::MAX);
        w
    }

    /// Sleeps for the wait now.
    pub async fn wait(&mut self) {
        tokio::time::sleep(self.next_wait()).await;
    }

    /// After a success: the next wait is [`Self::FIRST`] again.
    pub fn reset(&mut self) {
        self.next = Self::FIRST;
    }
}

impl Default for Backoff {
    fn default() -> Self {
        Self::new()
    }
}

/// How a `Debug` of options shows a token: whether it is set, never what it is.
pub fn redacted(token: &Option<String>) -> &'static str {
    if token.is_some() {
        "<set>"
    } else {
        "<none>"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_backoff_doubles_to_its_cap_and_a_reset_starts_it_again() {
        let mut b = Backoff::new();
        let waits: Vec<u64> = (0..8).map(|_| b.next_wait().as_millis() as u64).collect();
        assert_eq!(waits, [100, 200, 400, 800, 1600, 3200, 5000, 5000]);
        b.reset();
        assert_eq!(b.next_wait(), Backoff::FIRST);
    }

    #[test]
    fn an_address_gets_its_scheme_and_a_bad_one_or_a_bad_token_is_a_clear_error() {
        assert_eq!(uri("127.0.0.1:50051"), "http://127.0.0.1:50051");
        assert_eq!(uri("https://h:1"), "https://h:1");
        let e = endpoint_for("not a uri", None).unwrap_err();
        assert!(matches!(e, ClientError::Address { .. }), "{e}");
        assert_eq!(TokenHeader::new(Some("é")).unwrap_err(), ClientError::Token);
        let tls = ClientTls {
            ca_pem: Vec::new(),
            domain: None,
        };
        let e = endpoint_for("https://127.0.0.1:1", None).unwrap_err();
        assert!(
            matches!(&e, ClientError::Tls(m) if m.contains("--tls-ca")),
            "{e}"
        );
        let e = endpoint_for("http://127.0.0.1:1", Some(&tls)).unwrap_err();
        assert!(
            matches!(&e, ClientError::Tls(m) if m.contains("https://127.0.0.1:1")),
            "{e}"
        );
        assert!(TokenHeader::new(Some("abc")).is_ok());
    }
}
