//! What the learner holds of what its clients send, bounded for the whole process rather than per
//! connection: room for the push streams' messages before the learner admits them (the ingest
//! budget), and a cap on weight subscriptions. [`Admit`] puts both around the `Learner` service.
//!
//! **Push streams.** tonic reads a message of a stream into a buffer of the length its gRPC frame
//! header declares (up to [`MAX_MESSAGE_BYTES`]), and the handler then validates the decoded
//! batch and waits for its actor's share and the writer's budget
//! ([`crate::learner::WRITER_QUEUE_BYTES`]). Every `PushTransitions` body passes through
//! [`Metered`], which reads each message's header and lets none of the message's bytes reach the
//! decoder before the stream has room for the declared length:
//! - in its **connection's lane** ([`LANE_BYTES`], one largest message: the streams of one
//!   connection take their turns there, so a connection of many streams queues once, not once a
//!   stream, for the budget), and then
//! - in the **ingest budget** ([`IngestOptions::ingest_bytes`], [`INGEST_BYTES`] by default),
//!   one for all connections, taken in the order asked (tokio's fair semaphore).
//!
//! A stream keeps its last message's room until its next header, or its end: tonic keeps that
//! message's allocation as its buffer until then (the decoded batch's arrays are views of it,
//! without a copy), and the batch waits in it for the writer. While a stream waits for room it
//! reads nothing more, so HTTP/2 flow control holds the sender, and what a connection has in
//! flight stays within its window ([`hexgait_proto::wire::HTTP2_CONNECTION_WINDOW_BYTES`]). So
//! what clients' messages take of the learner's memory is at most the ingest budget, the writer's
//! budget and one window a connection open, whatever they send and under however many actor ids.
//!
//! A stream waits holding nothing (it gives its last room back before it asks for more), so no
//! two streams wait on each other. A stream that holds room and reads nothing for
//! [`CONTENDED_IDLE`] while another waits for room in the budget is closed with
//! `RESOURCE_EXHAUSTED` (an actor
//! reconnects and sends again what was not acknowledged; the log keeps a batch once): room is
//! never kept by a client that stopped sending half-way, or went quiet, while others need it.
//!
//! **Weight subscriptions.** At most [`IngestOptions::max_subscriptions`]
//! ([`MAX_SUBSCRIPTIONS`] by default) `SubscribeWeights` streams are open at once, each holding
//! a copy of a version on its way and the HTTP/2 send buffer of its stream; one more is refused
//! with `RESOURCE_EXHAUSTED` (an actor tries again with backoff).

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use bytes::Bytes;
use http_body::{Body, Frame, SizeHint};
use tokio::sync::{AcquireError, OwnedSemaphorePermit, Semaphore};
use tokio::time::{Instant, Sleep};
use tonic::codegen::{http, BoxFuture, Service};
use tonic::server::NamedService;
use tonic::transport::server::TlsConnectInfo;
use tonic::Status;

use hexgait_proto::wire::MAX_MESSAGE_BYTES;

use crate::accept::ConnInfo;

/// The method whose request bodies are metered.
pub const PUSH_PATH: &str = "/hexgait.v1.Learner/PushTransitions";
/// The method whose streams are counted against [`IngestOptions::max_subscriptions`].
pub const SUBSCRIBE_PATH: &str = "/hexgait.v1.Learner/SubscribeWeights";
/// Bytes of a gRPC frame header: a compression flag and the message's length.
const HEADER: usize = 5;
/// Default [`IngestOptions::ingest_bytes`]: four of the largest messages.
pub const INGEST_BYTES: usize = 4 * (MAX_MESSAGE_BYTES + HEADER);
/// Room one connection's streams may hold together: one largest message.
pub const LANE_BYTES: usize = MAX_MESSAGE_BYTES + HEADER;
/// Default [`IngestOptions::max_subscriptions`].
pub const MAX_SUBSCRIPTIONS: usize = 256;
/// How long a stream may hold room without reading while another waits for room.
pub const CONTENDED_IDLE: Duration = Duration::from_secs(2);
/// Sets [`IngestOptions::ingest_bytes`] in MiB (a whole number from 1 to 65 536).
pub const INGEST_MIB_ENV: &str = "HEXGAIT_INGEST_MIB";
/// Sets [`IngestOptions::max_subscriptions`] (a whole number from 1 to 100 000).
pub const MAX_SUBSCRIPTIONS_ENV: &str = "HEXGAIT_MAX_SUBSCRIPTIONS";

/// How much of clients' traffic a learner holds at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IngestOptions {
    /// Bytes of push messages being read or waiting for admission, all streams together.
    pub ingest_bytes: usize,
    /// `SubscribeWeights` streams open at once.
    pub max_subscriptions: usize,
}

impl Default for IngestOptions {
    fn default() -> Self {
        Self {
            ingest_bytes: INGEST_BYTES,
            max_subscriptions: MAX_SUBSCRIPTIONS,
        }
    }
}

impl IngestOptions {
    /// The defaults, with [`INGEST_MIB_ENV`] and [`MAX_SUBSCRIPTIONS_ENV`] where they are set; a
    /// value out of range is an error naming the variable.
    pub fn from_env() -> Result<Self, String> {
        let mut o = Self::default();
        if let Some(mib) = crate::accept::env_number(INGEST_MIB_ENV, 1..=65_536)? {
            o.ingest_bytes = (mib as usize) << 20;
        }
        if let Some(n) = crate::accept::env_number(MAX_SUBSCRIPTIONS_ENV, 1..=100_000)? {
            o.max_subscriptions = n as usize;
        }
        Ok(o)
    }
}

/// What the budget has done.
#[derive(Debug, Default)]
pub struct IngestStats {
    /// Streams closed for holding room idle while another waited.
    pub idle_closed: AtomicU64,
}

/// The budget and the subscription slots of one server.
#[derive(Debug, Clone)]
pub struct Ingest {
    room: Arc<Semaphore>,
    /// The most one message takes: the budget's size, or a lane if that is less.
    most: usize,
    subscriptions: Arc<Semaphore>,
    max_subscriptions: usize,
    /// Streams waiting for room in the budget now (their lane's room taken).
    waiting: Arc<AtomicUsize>,
    stats: Arc<IngestStats>,
}

impl Ingest {
    /// A budget of `opts`.
    pub fn new(opts: IngestOptions) -> Self {
        let bytes = opts.ingest_bytes.clamp(1, Semaphore::MAX_PERMITS);
        Self {
            room: Arc::new(Semaphore::new(bytes)),
            most: bytes.min(LANE_BYTES),
            subscriptions: Arc::new(Semaphore::new(opts.max_subscriptions)),
            max_subscriptions: opts.max_subscriptions,
            waiting: Arc::new(AtomicUsize::new(0)),
            stats: Arc::default(),
        }
    }

    /// What it has done.
    pub fn stats(&self) -> Arc<IngestStats> {
        self.stats.clone()
    }

    /// Subscriptions it allows at once.
    pub fn subscriptions_cap(&self) -> usize {
        self.max_subscriptions
    }

    /// Bytes of room free now.
    pub fn free_bytes(&self) -> usize {
        self.room.available_permits()
    }
}

/// Counts a stream as waiting for room while it lives.
struct Waiting(Arc<AtomicUsize>);

impl Waiting {
    fn new(n: &Arc<AtomicUsize>) -> Self {
        n.fetch_add(1, Ordering::SeqCst);
        Self(n.clone())
    }
}

impl Drop for Waiting {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Room in the lane and in the budget, held together.
type Room = (OwnedSemaphorePermit, OwnedSemaphorePermit);
type Taking = Pin<Box<dyn Future<Output = Result<Room, AcquireError>> + Send>>;

/// A push stream's request body that passes a message's bytes on only once the stream has room
/// for it (the module's doc says how).
pub struct Metered<B> {
    inner: B,
    ingest: Ingest,
    lane: Arc<Semaphore>,
    /// The room of the current (or the last) message.
    held: Option<Room>,
    /// The room being asked for.
    taking: Option<Taking>,
    /// The current message's header, as far as it has come.
    header: [u8; HEADER],
    got: usize,
    /// Bytes of the current message's body still to pass on.
    remaining: usize,
    /// Bytes read from `inner` and not passed on yet.
    pending: Bytes,
    /// When the stream last had bytes from its client, and the timer that looks at it.
    last_read: Instant,
    idle: Option<Pin<Box<Sleep>>>,
}

impl<B> Metered<B> {
    /// `inner`, metered against `ingest` and its connection's `lane` (one lane of
    /// [`LANE_BYTES`] for every stream of a connection).
    pub fn new(inner: B, ingest: Ingest, lane: Arc<Semaphore>) -> Self {
        Self {
            inner,
            ingest,
            lane,
            held: None,
            taking: None,
            header: [0; HEADER],
            got: 0,
            remaining: 0,
            pending: Bytes::new(),
            last_read: Instant::now(),
            idle: None,
        }
    }

    /// Room for a message of `len` bytes: kept from the last message if it is enough (the rest
    /// given back when it is more than four times enough), or asked for anew.
    fn poll_room(&mut self, cx: &mut Context<'_>, len: usize) -> Poll<()> {
        if len > MAX_MESSAGE_BYTES {
            // tonic refuses it at its header, before reading it: no room needed.
            return Poll::Ready(());
        }
        let need = (len + HEADER).min(self.ingest.most);
        if self.taking.is_none() {
            if let Some((lane, all)) = self.held.as_mut() {
                let have = all.num_permits();
                if have >= need {
                    if have > 4 * need {
                        drop(lane.split(have - need));
                        drop(all.split(have - need));
                    }
                    return Poll::Ready(());
                }
            }
            // Give back the last room first: a stream never waits holding any.
            self.held = None;
            // A little more than asked, so a stream whose batches grow a little keeps its room.
            let want = (need + need / 8).min(self.ingest.most) as u32;
            let (lane, room) = (self.lane.clone(), self.ingest.room.clone());
            let waiting = self.ingest.waiting.clone();
            self.taking = Some(Box::pin(async move {
                let l = lane.acquire_many_owned(want).await?;
                // Counted as waiting only for the budget: a stream queued behind its own
                // connection's lane (an actor's new stream while its old one closes) does not
                // make other connections' quiet streams give up their room.
                let _waiting = Waiting::new(&waiting);
                let r = room.acquire_many_owned(want).await?;
                Ok((l, r))
            }));
        }
        let taking = self.taking.as_mut().expect("set above");
        match taking.as_mut().poll(cx) {
            Poll::Pending => Poll::Pending,
            Poll::Ready(r) => {
                self.taking = None;
                // The semaphores are never closed; were one, the message would go unmetered.
                self.held = r.ok();
                self.last_read = Instant::now();
                self.idle = None;
                Poll::Ready(())
            }
        }
    }

    /// While the client sends nothing: the error that closes the stream if it has held room
    /// for [`CONTENDED_IDLE`] while another stream waits for room.
    fn poll_idle(&mut self, cx: &mut Context<'_>) -> Option<Status> {
        self.held.as_ref()?;
        let due = self.last_read + CONTENDED_IDLE;
        let sleep = self
            .idle
            .get_or_insert_with(|| Box::pin(tokio::time::sleep_until(due)));
        while sleep.as_mut().poll(cx).is_ready() {
            if self.ingest.waiting.load(Ordering::SeqCst) > 0 {
                self.held = None;
                self.idle = None;
                self.ingest
                    .stats
                    .idle_closed
                    .fetch_add(1, Ordering::Relaxed);
                return Some(Status::resource_exhausted(format!(
                    "this push stream held room in the learner's ingest budget and sent nothing \
                     for {CONTENDED_IDLE:?} while another stream waited for room: closed (open \
                     a stream again to send more)"
                )));
            }
            // Nobody waits: look again later.
            sleep.as_mut().reset(Instant::now() + CONTENDED_IDLE);
        }
        None
    }
}

impl<B> Body for Metered<B>
where
    B: Body<Data = Bytes> + Unpin,
    B::Error: Into<tonic::codegen::StdError>,
{
    type Data = Bytes;
    type Error = tonic::codegen::StdError;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = self.get_mut();
        loop {
            if this.pending.is_empty() {
                match Pin::new(&mut this.inner).poll_frame(cx) {
                    Poll::Pending => {
                        return match this.poll_idle(cx) {
                            Some(status) => Poll::Ready(Some(Err(status.into()))),
                            None => Poll::Pending,
                        };
                    }
                    Poll::Ready(None) => return Poll::Ready(None),
                    Poll::Ready(Some(Err(e))) => return Poll::Ready(Some(Err(e.into()))),
                    Poll::Ready(Some(Ok(frame))) => {
                        this.last_read = Instant::now();
                        this.idle = None;
                        match frame.into_data() {
                            Ok(data) if data.is_empty() => continue,
                            Ok(data) => this.pending = data,
                            // Trailers pass as they are.
                            Err(frame) => return Poll::Ready(Some(Ok(frame))),
                        }
                    }
                }
            }
            // Pass on what may go now: bodies of messages with room, and headers.
            let mut at = 0;
            let mut blocked = false;
            while at < this.pending.len() {
                let left = this.pending.len() - at;
                if this.remaining > 0 {
                    let take = this.remaining.min(left);
                    at += take;
                    this.remaining -= take;
                } else if this.got < HEADER {
                    let take = (HEADER - this.got).min(left);
                    this.header[this.got..this.got + take]
                        .copy_from_slice(&this.pending[at..at + take]);
                    this.got += take;
                    at += take;
                } else {
                    let len = u32::from_be_bytes([
                        this.header[1],
                        this.header[2],
                        this.header[3],
                        this.header[4],
                    ]) as usize;
                    if this.poll_room(cx, len).is_pending() {
                        blocked = true;
                        break;
                    }
                    this.got = 0;
                    this.remaining = len;
                }
            }
            if at > 0 {
                return Poll::Ready(Some(Ok(Frame::data(this.pending.split_to(at)))));
            }
            if blocked {
                return Poll::Pending;
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.pending.is_empty() && self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        let mut h = self.inner.size_hint();
        let p = self.pending.len() as u64;
        h.set_lower(h.lower().saturating_add(p));
        if let Some(u) = h.upper() {
            h.set_upper(u.saturating_add(p));
        }
        h
    }
}

/// A response body that holds a subscription slot until it ends.
struct Holding<B> {
    body: B,
    _slot: OwnedSemaphorePermit,
}

impl<B: Body + Unpin> Body for Holding<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<B::Data>, B::Error>>> {
        Pin::new(&mut self.get_mut().body).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}

/// The `Learner` service with its push bodies [`Metered`] and its subscriptions counted.
#[derive(Debug, Clone)]
pub struct Admit<S> {
    inner: S,
    ingest: Ingest,
}

impl<S> Admit<S> {
    /// `inner` under `ingest`.
    pub fn new(inner: S, ingest: Ingest) -> Self {
        Self { inner, ingest }
    }
}

impl<S: NamedService> NamedService for Admit<S> {
    const NAME: &'static str = S::NAME;
}

/// The lane of a request's connection (a lane of its own where the connection is not one of
/// [`crate::accept`]'s).
fn lane_of<B>(req: &http::Request<B>) -> Arc<Semaphore> {
    let x = req.extensions();
    x.get::<ConnInfo>()
        .or_else(|| x.get::<TlsConnectInfo<ConnInfo>>().map(|t| t.get_ref()))
        .map_or_else(
            || Arc::new(Semaphore::new(LANE_BYTES)),
            |c| c.ingest_lane(LANE_BYTES),
        )
}

impl<S, B> Service<http::Request<B>> for Admit<S>
where
    S: Service<
        http::Request<tonic::body::Body>,
        Response = http::Response<tonic::body::Body>,
        Error = std::convert::Infallible,
    >,
    S::Future: Send + 'static,
    B: Body<Data = Bytes> + Send + Unpin + 'static,
    B::Error: Into<tonic::codegen::StdError>,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = std::convert::Infallible;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        match req.uri().path() {
            PUSH_PATH => {
                let lane = lane_of(&req);
                let ingest = self.ingest.clone();
                let req = req.map(|b| tonic::body::Body::new(Metered::new(b, ingest, lane)));
                Box::pin(self.inner.call(req))
            }
            SUBSCRIBE_PATH => match self.ingest.subscriptions.clone().try_acquire_owned() {
                Ok(slot) => {
                    let call = self.inner.call(req.map(tonic::body::Body::new));
                    Box::pin(async move {
                        let resp = call.await?;
                        Ok(resp.map(|body| tonic::body::Body::new(Holding { body, _slot: slot })))
                    })
                }
                Err(_) => {
                    let status = Status::resource_exhausted(format!(
                        "the learner has its most weight subscriptions open ({}, \
                         {MAX_SUBSCRIPTIONS_ENV}): try again later",
                        self.ingest.subscriptions_cap()
                    ));
                    Box::pin(std::future::ready(Ok(status.into_http())))
                }
            },
            _ => Box::pin(self.inner.call(req.map(tonic::body::Body::new))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use http_body_util::{BodyExt, StreamBody};
    use tokio_stream::wrappers::ReceiverStream;

    type Frames = tokio::sync::mpsc::Sender<Result<Frame<Bytes>, Status>>;
    type Sut = Metered<StreamBody<ReceiverStream<Result<Frame<Bytes>, Status>>>>;

    /// A metered body fed by the returned sender, on a lane of its own.
    fn body(ingest: &Ingest) -> (Frames, Sut) {
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        let lane = Arc::new(Semaphore::new(LANE_BYTES));
        let b = Metered::new(
            StreamBody::new(ReceiverStream::new(rx)),
            ingest.clone(),
            lane,
        );
        (tx, b)
    }

    /// A gRPC message of `len` bytes, framed.
    fn message(len: usize) -> Bytes {
        let mut v = vec![0u8];
        v.extend((len as u32).to_be_bytes());
        v.resize(HEADER + len, 7);
        v.into()
    }

    async fn send(tx: &Frames, data: Bytes) {
        tx.send(Ok(Frame::data(data))).await.unwrap();
    }

    /// Bytes the body passes on within 100 ms (0 if it passes none).
    async fn passed(b: &mut Sut) -> usize {
        let mut n = 0;
        while let Ok(Some(f)) = tokio::time::timeout(Duration::from_millis(100), b.frame()).await {
            n += f.unwrap().into_data().unwrap().len();
        }
        n
    }

    fn budget(bytes: usize) -> Ingest {
        Ingest::new(IngestOptions {
            ingest_bytes: bytes,
            max_subscriptions: 1,
        })
    }

    #[tokio::test]
    async fn a_message_passes_only_once_its_stream_has_room_and_the_room_goes_back_at_the_next_header(
    ) {
        let ingest = budget(1000);
        let (ta, mut a) = body(&ingest);
        let (tb, mut b) = body(&ingest);
        // A's message of 600 B takes 605 B and an eighth more.
        send(&ta, message(600)).await;
        assert_eq!(passed(&mut a).await, 605);
        assert_eq!(ingest.free_bytes(), 1000 - 680);
        // B's message of 600 B does not fit: only its header passes.
        send(&tb, message(600)).await;
        assert_eq!(passed(&mut b).await, HEADER);
        // A's next message is small: A keeps room for it and gives the rest back, and B goes.
        send(&ta, message(10)).await;
        assert_eq!(passed(&mut a).await, HEADER + 10);
        assert_eq!(passed(&mut b).await, 600);
        // A message larger than the whole budget takes all of it, once the others give it back.
        drop((ta, a));
        let (tc, mut c) = body(&ingest);
        send(&tc, message(5000)).await;
        assert_eq!(passed(&mut c).await, HEADER);
        drop((tb, b));
        assert_eq!(passed(&mut c).await, 5000);
        assert_eq!(ingest.free_bytes(), 0);
        drop((tc, c));
        assert_eq!(ingest.free_bytes(), 1000);
    }

    #[tokio::test]
    async fn messages_split_across_frames_and_frames_holding_several_messages_pass_whole() {
        let ingest = budget(1 << 20);
        let (t, mut b) = body(&ingest);
        let mut all = Vec::new();
        for len in [0, 3, 70_000, 1] {
            all.extend_from_slice(&message(len));
        }
        let all = Bytes::from(all);
        // Cut at odd places, one cut inside a header.
        for (from, to) in [(0, 2), (2, 9), (9, 40_000), (40_000, all.len())] {
            send(&t, all.slice(from..to)).await;
        }
        drop(t);
        let mut got = Vec::new();
        while let Some(f) = b.frame().await {
            got.extend_from_slice(&f.unwrap().into_data().unwrap());
        }
        assert_eq!(got, all);
    }

    #[tokio::test]
    async fn a_stream_holding_room_idle_while_another_waits_is_closed_with_resource_exhausted() {
        let ingest = budget(1000);
        let (ta, mut a) = body(&ingest);
        send(&ta, message(900)).await;
        assert_eq!(passed(&mut a).await, 905);
        // Nobody waits: idle past the deadline, A stays open.
        let quiet = tokio::time::timeout(CONTENDED_IDLE + Duration::from_millis(500), a.frame());
        assert!(quiet.await.is_err(), "A was closed with nobody waiting");
        // B waits for room; A, idle, is closed and B goes.
        let (tb, mut b) = body(&ingest);
        send(&tb, message(900)).await;
        assert_eq!(passed(&mut b).await, HEADER);
        let closed = tokio::time::timeout(2 * CONTENDED_IDLE, a.frame()).await;
        let err = closed.expect("A was not closed").unwrap().unwrap_err();
        let status = Status::from_error(err);
        assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status}");
        assert_eq!(ingest.stats().idle_closed.load(Ordering::Relaxed), 1);
        assert_eq!(passed(&mut b).await, 900);
        drop(tb);
    }

    #[tokio::test]
    async fn a_stream_waiting_only_for_its_own_connections_lane_closes_no_quiet_stream() {
        let ingest = budget(4 * LANE_BYTES);
        let lane = Arc::new(Semaphore::new(LANE_BYTES));
        let on_lane = |lane: &Arc<Semaphore>| {
            let (tx, rx) = tokio::sync::mpsc::channel(16);
            let b = Metered::new(
                StreamBody::new(ReceiverStream::new(rx)),
                ingest.clone(),
                lane.clone(),
            );
            (tx, b)
        };
        // A takes its whole lane with one largest message, then goes quiet.
        let (ta, mut a) = on_lane(&lane);
        send(&ta, message(MAX_MESSAGE_BYTES)).await;
        assert_eq!(passed(&mut a).await, HEADER + MAX_MESSAGE_BYTES);
        // C, on the same connection, waits for the lane, not for the budget.
        let (tc, mut c) = on_lane(&lane);
        send(&tc, message(10)).await;
        assert_eq!(passed(&mut c).await, HEADER);
        let quiet = tokio::time::timeout(CONTENDED_IDLE + Duration::from_millis(500), a.frame());
        assert!(
            quiet.await.is_err(),
            "A was closed for its own connection's stream"
        );
        assert_eq!(ingest.stats().idle_closed.load(Ordering::Relaxed), 0);
        // Once A ends, C goes.
        drop((ta, a));
        assert_eq!(passed(&mut c).await, 10);
        drop(tc);
    }

    #[test]
    fn the_metered_paths_are_the_learners_methods() {
        use hexgait_proto::v1::learner_server::SERVICE_NAME;
        assert_eq!(PUSH_PATH, format!("/{SERVICE_NAME}/PushTransitions"));
        assert_eq!(SUBSCRIBE_PATH, format!("/{SERVICE_NAME}/SubscribeWeights"));
    }
}
