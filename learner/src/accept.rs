//! The connections every gRPC server of the roles (the learner, `hexgait serve`) is handed: the
//! accept loop under tonic's `serve_with_incoming_shutdown`.
//!
//! tonic ignores its own socket settings (`tcp_nodelay`, `tcp_keepalive`) when it is given an
//! incoming stream, so they are set here, on every accepted socket:
//! - **TCP_NODELAY**: without it each reply waits on Nagle's algorithm for the client's delayed
//!   ACK, about 40 ms a reply;
//! - **TCP keepalive** after [`TCP_KEEPALIVE`] idle.
//!
//! And the loop bounds what a client that never speaks can hold:
//! - **At most [`AcceptOptions::max_connections`] connections** at once (by default from the
//!   process's file limit, [`default_max_connections`]), so the listener never meets `EMFILE`
//!   and the process keeps descriptors for its own files.
//! - **A handshake deadline**: a connection that has made no request within
//!   [`AcceptOptions::handshake_timeout`] (the TLS and HTTP/2 handshakes and the first call) is
//!   closed. A connection that has made a request is then kept alive or dropped by the HTTP/2
//!   keepalives ([`hexgait_proto::client::keepalive`]).
//! - **Room for new clients**: when every slot is taken, the oldest connection that has not made
//!   a request yet is closed to make room for the next; only when every open connection has made
//!   a request do new ones wait (in the kernel's backlog) for one to close. So a flood of silent
//!   connections delays a real client by one accept, not by the deadline.
//! - **Accept errors** (`EMFILE` from another part of the process, `ENOBUFS`) are logged and
//!   retried after [`ACCEPT_BACKOFF`], not in a loop that takes a core.
//!
//! A request marks its connection ([`MarkServed`], a layer over the whole server, health and
//! reflection included).

use std::collections::VecDeque;
use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock, Weak};
use std::task::{Context, Poll, Waker};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::Sleep;
use tonic::codegen::{http, Service};
use tonic::transport::server::{Connected, TlsConnectInfo};

use hexgait_proto::client::TCP_KEEPALIVE;

/// How long the loop waits after a failed `accept` before it tries again.
pub const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);
/// Default [`AcceptOptions::handshake_timeout`].
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// File descriptors [`default_max_connections`] leaves to the process's own files (replay
/// segments, checkpoints, libtorch, iceoryx2).
pub const RESERVED_FDS: u64 = 256;
/// Most connections [`default_max_connections`] allows, whatever the file limit.
pub const MAX_CONNECTIONS_CEILING: usize = 4096;
/// Fewest connections [`default_max_connections`] allows.
pub const MIN_CONNECTIONS: usize = 16;
/// Sets [`AcceptOptions::max_connections`] (a whole number from 1 to 1 000 000).
pub const MAX_CONNECTIONS_ENV: &str = "HEXGAIT_MAX_CONNECTIONS";
/// Sets [`AcceptOptions::handshake_timeout`] in seconds (a whole number from 1 to 3600).
pub const HANDSHAKE_TIMEOUT_ENV: &str = "HEXGAIT_HANDSHAKE_TIMEOUT_SECS";

/// What the accept loop allows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AcceptOptions {
    /// Connections open at once.
    pub max_connections: usize,
    /// Time a connection has to make its first request.
    pub handshake_timeout: Duration,
}

impl Default for AcceptOptions {
    fn default() -> Self {
        Self {
            max_connections: default_max_connections(),
            handshake_timeout: HANDSHAKE_TIMEOUT,
        }
    }
}

impl AcceptOptions {
    /// The defaults, with [`MAX_CONNECTIONS_ENV`] and [`HANDSHAKE_TIMEOUT_ENV`] where they are
    /// set; a value out of range is an error naming the variable.
    pub fn from_env() -> Result<Self, String> {
        let mut o = Self::default();
        if let Some(n) = env_number(MAX_CONNECTIONS_ENV, 1..=1_000_000)? {
            o.max_connections = n as usize;
        }
        if let Some(s) = env_number(HANDSHAKE_TIMEOUT_ENV, 1..=3600)? {
            o.handshake_timeout = Duration::from_secs(s);
        }
        Ok(o)
    }
}

pub(crate) fn env_number(
    name: &str,
    range: std::ops::RangeInclusive<u64>,
) -> Result<Option<u64>, String> {
    match std::env::var(name) {
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(e) => Err(format!("{name}: {e}")),
        Ok(v) => match v.trim().parse::<u64>() {
            Ok(n) if range.contains(&n) => Ok(Some(n)),
            _ => Err(format!(
                "{name}={v:?}: must be a whole number from {} to {}",
                range.start(),
                range.end()
            )),
        },
    }
}

/// Connections the file limit leaves room for: the soft `RLIMIT_NOFILE` less [`RESERVED_FDS`],
/// within [`MIN_CONNECTIONS`]..=[`MAX_CONNECTIONS_CEILING`] (1024 files, the compose files'
/// limit: 768 connections).
pub fn default_max_connections() -> usize {
    let soft = rustix::process::getrlimit(rustix::process::Resource::Nofile)
        .current
        .unwrap_or(u64::MAX);
    let room = soft.saturating_sub(RESERVED_FDS);
    usize::try_from(room)
        .unwrap_or(usize::MAX)
        .clamp(MIN_CONNECTIONS, MAX_CONNECTIONS_CEILING)
}

/// What the loop has done, shared with whoever keeps the handle.
#[derive(Debug, Default)]
pub struct AcceptStats {
    /// Connections accepted.
    pub accepted: AtomicU64,
    /// Connections closed to make room for a new one (they had made no request).
    pub evicted: AtomicU64,
    /// Connections closed at the handshake deadline.
    pub timed_out: AtomicU64,
    /// `accept` calls that failed.
    pub accept_errors: AtomicU64,
}

/// One connection's state, shared by its socket, its connect info (so a request can mark it)
/// and the loop (so the loop can close it to make room).
#[derive(Debug, Default)]
pub struct ConnState {
    served: AtomicBool,
    evicted: AtomicBool,
    /// The task reading the socket, while it has made no request.
    waker: Mutex<Option<Waker>>,
    /// The connection's lane of the ingest budget ([`crate::ingest`]), made at its first push.
    lane: OnceLock<Arc<Semaphore>>,
}

impl ConnState {
    /// Marks the connection as having made a request: the handshake deadline no longer applies
    /// and the loop never closes it to make room.
    pub fn mark_served(&self) {
        self.served.store(true, Ordering::Release);
    }

    /// Whether it has made a request.
    pub fn served(&self) -> bool {
        self.served.load(Ordering::Acquire)
    }

    fn evict(&self) {
        self.evicted.store(true, Ordering::Release);
        if let Some(w) = self.waker.lock().unwrap_or_else(|p| p.into_inner()).take() {
            w.wake();
        }
    }
}

/// What tonic puts in every request's extensions for a connection of this loop
/// (`TlsConnectInfo<ConnInfo>` under TLS).
#[derive(Debug, Clone)]
pub struct ConnInfo {
    /// The client's address.
    pub peer: SocketAddr,
    state: Arc<ConnState>,
}

impl ConnInfo {
    /// The connection's lane of the ingest budget: one for all its push streams, of `bytes`
    /// permits when it is first asked for (the ingest layer's `LANE_BYTES`; the accept loop
    /// below it knows no budget).
    pub fn ingest_lane(&self, bytes: usize) -> Arc<Semaphore> {
        self.state
            .lane
            .get_or_init(|| Arc::new(Semaphore::new(bytes)))
            .clone()
    }
}

/// An accepted connection: the socket, its slot among [`AcceptOptions::max_connections`] (given
/// back when it is dropped) and its handshake deadline.
#[derive(Debug)]
pub struct Conn {
    tcp: TcpStream,
    peer: SocketAddr,
    state: Arc<ConnState>,
    deadline: Option<Pin<Box<Sleep>>>,
    stats: Arc<AcceptStats>,
    _slot: OwnedSemaphorePermit,
}

impl Conn {
    /// The socket (its options, its addresses).
    pub fn tcp(&self) -> &TcpStream {
        &self.tcp
    }

    /// Why the connection must close now, if it must: closed to make room, or past its
    /// handshake deadline without a request. Registers the reading task to be woken for either.
    fn refusal(&mut self, cx: &mut Context<'_>) -> Option<io::Error> {
        if self.state.evicted.load(Ordering::Acquire) {
            return Some(io::Error::new(
                io::ErrorKind::ConnectionAborted,
                "closed to make room: it made no request while the server was full",
            ));
        }
        if self.state.served() {
            self.deadline = None;
            return None;
        }
        *self.state.waker.lock().unwrap_or_else(|p| p.into_inner()) = Some(cx.waker().clone());
        if let Some(d) = self.deadline.as_mut() {
            if d.as_mut().poll(cx).is_ready() {
                self.deadline = None;
                self.stats.timed_out.fetch_add(1, Ordering::Relaxed);
                return Some(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "no request within the handshake deadline",
                ));
            }
        }
        None
    }
}

impl Connected for Conn {
    type ConnectInfo = ConnInfo;

    fn connect_info(&self) -> ConnInfo {
        ConnInfo {
            peer: self.peer,
            state: self.state.clone(),
        }
    }
}

impl AsyncRead for Conn {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if let Some(e) = this.refusal(cx) {
            return Poll::Ready(Err(e));
        }
        Pin::new(&mut this.tcp).poll_read(cx, buf)
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().tcp).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().tcp).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.tcp.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_shutdown(cx)
    }
}

/// The loop's state between accepts.
struct Acceptor {
    listener: TcpListener,
    opts: AcceptOptions,
    slots: Arc<Semaphore>,
    /// Connections in the order they came, that may not have made a request yet.
    unserved: VecDeque<Weak<ConnState>>,
    stats: Arc<AcceptStats>,
}

impl Acceptor {
    /// Closes the oldest open connection that has made no request; false if there is none.
    fn evict_oldest_unserved(&mut self) -> bool {
        while let Some(w) = self.unserved.pop_front() {
            if let Some(s) = w.upgrade() {
                if !s.served() {
                    s.evict();
                    self.stats.evicted.fetch_add(1, Ordering::Relaxed);
                    return true;
                }
            }
        }
        false
    }

    async fn next(&mut self) -> Conn {
        loop {
            let slot = match self.slots.clone().try_acquire_owned() {
                Ok(s) => s,
                Err(_) => {
                    self.evict_oldest_unserved();
                    self.slots
                        .clone()
                        .acquire_owned()
                        .await
                        .expect("the semaphore is never closed")
                }
            };
            match self.listener.accept().await {
                Ok((tcp, peer)) => {
                    self.stats.accepted.fetch_add(1, Ordering::Relaxed);
                    if let Err(e) = tcp.set_nodelay(true) {
                        tracing::debug!(%peer, "TCP_NODELAY: {e}");
                    }
                    let keepalive = socket2::TcpKeepalive::new().with_time(TCP_KEEPALIVE);
                    if let Err(e) = socket2::SockRef::from(&tcp).set_tcp_keepalive(&keepalive) {
                        tracing::debug!(%peer, "TCP keepalive: {e}");
                    }
                    let state = Arc::new(ConnState::default());
                    self.unserved.push_back(Arc::downgrade(&state));
                    if self.unserved.len() > 2 * self.opts.max_connections {
                        self.unserved
                            .retain(|w| w.upgrade().is_some_and(|s| !s.served()));
                    }
                    return Conn {
                        tcp,
                        peer,
                        state,
                        deadline: Some(Box::pin(tokio::time::sleep(self.opts.handshake_timeout))),
                        stats: self.stats.clone(),
                        _slot: slot,
                    };
                }
                Err(e) => {
                    drop(slot);
                    let n = self.stats.accept_errors.fetch_add(1, Ordering::Relaxed);
                    if n.is_power_of_two() || n == 0 {
                        tracing::warn!(errors = n + 1, "accepting a connection failed: {e}");
                    }
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                }
            }
        }
    }
}

/// The connections of `listener` under `opts`, for `serve_with_incoming_shutdown`, and the
/// loop's counters. Dropping the stream closes the listening socket.
pub fn incoming(
    listener: TcpListener,
    opts: AcceptOptions,
) -> (
    impl futures_util::Stream<Item = io::Result<Conn>> + Send + 'static,
    Arc<AcceptStats>,
) {
    let stats = Arc::new(AcceptStats::default());
    let acceptor = Acceptor {
        listener,
        opts,
        slots: Arc::new(Semaphore::new(opts.max_connections.max(1))),
        unserved: VecDeque::new(),
        stats: stats.clone(),
    };
    let stream = futures_util::stream::unfold(acceptor, |mut a| async move {
        let c = a.next().await;
        Some((Ok(c), a))
    });
    (stream, stats)
}

/// The layer that marks a connection served at its first request ([`ConnState::mark_served`]).
#[derive(Debug, Clone, Copy, Default)]
pub struct MarkServedLayer;

impl<S> tower_layer::Layer<S> for MarkServedLayer {
    type Service = MarkServed<S>;

    fn layer(&self, inner: S) -> MarkServed<S> {
        MarkServed { inner }
    }
}

/// A service that marks each request's connection served, then calls `inner`.
#[derive(Debug, Clone)]
pub struct MarkServed<S> {
    inner: S,
}

impl<S, B> Service<http::Request<B>> for MarkServed<S>
where
    S: Service<http::Request<B>>,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = S::Future;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> S::Future {
        let x = req.extensions();
        if let Some(i) = x
            .get::<ConnInfo>()
            .or_else(|| x.get::<TlsConnectInfo<ConnInfo>>().map(|t| t.get_ref()))
        {
            i.state.mark_served();
        }
        self.inner.call(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use futures_util::StreamExt;

    async fn listener() -> (TcpListener, SocketAddr) {
        let l = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let a = l.local_addr().unwrap();
        (l, a)
    }

    #[tokio::test]
    async fn every_accepted_socket_has_tcp_nodelay_and_keepalive_set() {
        let (l, addr) = listener().await;
        let (s, _) = incoming(l, AcceptOptions::default());
        let mut s = Box::pin(s);
        let _client = TcpStream::connect(addr).await.unwrap();
        let conn = s.next().await.unwrap().unwrap();
        assert!(conn.tcp().nodelay().unwrap(), "TCP_NODELAY is not set");
        assert!(
            socket2::SockRef::from(conn.tcp()).keepalive().unwrap(),
            "SO_KEEPALIVE is not set"
        );
    }

    #[tokio::test]
    async fn a_silent_connection_is_closed_at_the_handshake_deadline_and_a_served_one_is_not() {
        use tokio::io::AsyncReadExt;
        let (l, addr) = listener().await;
        let opts = AcceptOptions {
            max_connections: 8,
            handshake_timeout: Duration::from_millis(200),
        };
        let (s, stats) = incoming(l, opts);
        let mut s = Box::pin(s);
        let _silent = TcpStream::connect(addr).await.unwrap();
        let mut silent = s.next().await.unwrap().unwrap();
        let _talking = TcpStream::connect(addr).await.unwrap();
        let mut talking = s.next().await.unwrap().unwrap();
        talking.connect_info().state.mark_served();
        let mut buf = [0u8; 8];
        let e = tokio::time::timeout(Duration::from_secs(5), silent.read(&mut buf))
            .await
            .expect("the deadline did not close the silent connection")
            .unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::TimedOut, "{e}");
        assert_eq!(stats.timed_out.load(Ordering::Relaxed), 1);
        // The served one is still read from past the deadline (it waits for bytes).
        assert!(
            tokio::time::timeout(Duration::from_millis(400), talking.read(&mut buf))
                .await
                .is_err(),
            "the served connection was closed"
        );
    }

    #[tokio::test]
    async fn when_full_the_oldest_silent_connection_makes_room_and_served_ones_are_kept() {
        use tokio::io::AsyncReadExt;
        let (l, addr) = listener().await;
        let opts = AcceptOptions {
            max_connections: 2,
            handshake_timeout: Duration::from_secs(3600),
        };
        let (s, stats) = incoming(l, opts);
        let mut s = Box::pin(s);
        let mut clients = Vec::new();
        clients.push(TcpStream::connect(addr).await.unwrap());
        let served = s.next().await.unwrap().unwrap();
        served.connect_info().state.mark_served();
        clients.push(TcpStream::connect(addr).await.unwrap());
        let mut silent = s.next().await.unwrap().unwrap();
        // Full: the third is accepted once the silent one is closed to make room.
        clients.push(TcpStream::connect(addr).await.unwrap());
        let mut buf = [0u8; 8];
        let next = tokio::spawn(async move { s.next().await.map(|c| c.map(|c| c.peer)) });
        let e = tokio::time::timeout(Duration::from_secs(5), silent.read(&mut buf))
            .await
            .expect("the silent connection was not closed")
            .unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::ConnectionAborted, "{e}");
        drop(silent);
        let third = tokio::time::timeout(Duration::from_secs(5), next)
            .await
            .expect("the third connection was not accepted")
            .unwrap();
        assert_eq!(
            third.unwrap().unwrap(),
            clients[2].local_addr().unwrap(),
            "the third client was accepted"
        );
        assert_eq!(stats.evicted.load(Ordering::Relaxed), 1);
        assert!(served.connect_info().state.served());
    }
}
