//! The actor's side: a [`FeasibilityOracle`] over a pool of TFM workers in other processes.
//!
//! - **Spreading**: a submitted batch is cut into parts (one per live worker by default); parts
//!   wait in one queue and each goes to whichever worker is idle first (first ready, first
//!   served, as EnvPool does). One request is in flight per worker, so a slow or dead worker
//!   holds back one part, never a queue.
//! - **Failover**: a worker that dies mid-request (its node is found dead and cleaned up, or it
//!   does not answer within `request_timeout`) loses its connection; its part goes back to the
//!   front of the queue and is sent to another worker. A part's answers are taken once, from
//!   the first reply that carries them; a late reply from a dropped connection is never read.
//!   A part that has failed on `max_attempts` workers fails its batch ([`OracleError::Worker`]).
//! - **Rejoin**: workers that are not connected are looked for again every `reconnect_every`;
//!   a restarted worker (same group and id) is configured and used again.
//! - **No worker**: parts wait; when no worker has answered anything (a part or a configuration)
//!   for `unavailable_after` while work waits, the batch fails with [`OracleError::Unavailable`]:
//!   no worker up, or every worker frozen (a frozen worker is reconnected to and sent its
//!   configuration again and again, and never answers). Time with nothing waiting does not count,
//!   so a later batch is tried afresh and goes through once a worker answers again.
//! - **A frozen worker** (alive and silent: SIGSTOP, a hung machine) is a worker that does not
//!   answer within `request_timeout` (5 s by default): it is lost, its part goes to another
//!   worker, and it gets no part again until it has answered a configuration request on a new
//!   connection (each such request times out the same way while it stays frozen).
//! - **Stopping**: with [`TfmPool::with_stop`], a wait for answers ends (with
//!   [`OracleError::Unavailable`]) as soon as the flag is set, so the thread that steps the
//!   games sees its stop even while every worker is frozen.
//!
//! The ports are iceoryx2 `ipc` ports, which are not `Send`: make the pool on the thread that
//! steps the games.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use hexgait_core::error::OracleError;
use hexgait_core::game::{Answers, FeasibilityOracle, Ticket};
use hexgait_core::tfm::{GaitMode, Tfm, Transition};
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::PortFactory;
use iceoryx2::prelude::{AllocationStrategy, Node};
use iceoryx2::service::ipc::Service as Ipc;

use crate::ipc::{self, IpcError};
use crate::wire::{encode_check, Reply, Request, TfmSpec, MAX_REQUEST_TRANSITIONS};

/// How the pool reaches its workers.
#[derive(Debug, Clone)]
pub struct PoolOptions {
    /// The workers' group.
    pub group: String,
    /// The iceoryx2 folder the workers use (`hexgait tfm-worker --ipc-root`; `None`: the default).
    pub ipc_root: Option<std::path::PathBuf>,
    /// Workers `0..workers` of the group.
    pub workers: u32,
    /// Parts per live worker a batch is cut into.
    pub parts_per_worker: usize,
    /// A request not answered in this long counts its worker as dead.
    pub request_timeout: Duration,
    /// How often missing workers are looked for (and dead nodes cleaned up).
    pub reconnect_every: Duration,
    /// With work waiting and no answer from any worker for this long, waiting batches fail.
    pub unavailable_after: Duration,
    /// Workers a part may fail on before its batch fails.
    pub max_attempts: u32,
    /// While waiting, spin (yielding) this long before blocking on the wake-up event.
    pub spin: Duration,
    /// Longest block on the wake-up event before looking again (workers notify this pool after
    /// every reply; the bound covers a worker that cannot, and dead workers).
    pub max_block: Duration,
}

impl PoolOptions {
    /// Workers `0..workers` of `group`, with the defaults.
    pub fn new(group: impl Into<String>, workers: u32) -> Self {
        Self {
            group: group.into(),
            ipc_root: None,
            workers,
            parts_per_worker: 1,
            request_timeout: Duration::from_secs(5),
            reconnect_every: Duration::from_millis(100),
            unavailable_after: Duration::from_secs(60),
            max_attempts: 3,
            spin: Duration::from_micros(50),
            max_block: Duration::from_millis(1),
        }
    }
}

type RrClient = Client<Ipc, [u8], (), [u8], ()>;
type Pending = PendingResponse<Ipc, [u8], (), [u8], ()>;

struct Part {
    ticket: u64,
    offset: usize,
    mode: GaitMode,
    transitions: Vec<Transition>,
    attempts: u32,
}

enum Busy {
    Configuring(Pending, Instant),
    Checking(Part, Pending, Instant),
}

impl Busy {
    /// The request in flight and when it was sent.
    fn pending(&self) -> (&Pending, Instant) {
        match self {
            Self::Configuring(p, t) | Self::Checking(_, p, t) => (p, *t),
        }
    }
}

struct Conn {
    client: RrClient,
    notifier: Notifier<Ipc>,
    configured: bool,
    /// Why this worker refused the configuration (then it gets no parts until it reconnects).
    refused: Option<String>,
    busy: Option<Busy>,
    // Kept open for as long as the ports.
    _rr: ipc::RrService,
    _wake: ipc::WakeService,
}

struct Slot {
    id: u32,
    conn: Option<Conn>,
}

struct InFlight {
    answers: Vec<Option<Result<hexgait_core::tfm::Verdict, hexgait_core::error::TfmError>>>,
    missing: usize,
    failed: Option<OracleError>,
}

/// What the pool has seen (for logs, tests and the progress view).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PoolStats {
    /// Workers connected now.
    pub connected: usize,
    /// Parts sent.
    pub parts_sent: u64,
    /// Parts sent again after their worker was lost.
    pub parts_resent: u64,
    /// Connections dropped (worker dead or silent).
    pub workers_lost: u64,
    /// Times a waiting poll blocked on the wake-up event.
    pub blocks: u64,
    /// Answers that arrived for a transition already answered (never expected; not taken).
    pub duplicate_answers: u64,
}

/// A [`FeasibilityOracle`] over TFM worker processes.
pub struct TfmPool {
    opts: PoolOptions,
    node: Node<Ipc>,
    /// This pool's own wake-up service (workers notify it after each reply) and its listener.
    wake_name: String,
    wake: Listener<Ipc>,
    _wake_service: ipc::WakeService,
    spec: String,
    fingerprint: u64,
    slots: Vec<Slot>,
    queue: VecDeque<Part>,
    in_flight: HashMap<u64, InFlight>,
    next_ticket: u64,
    last_look: Option<Instant>,
    /// The last reply of any worker, or the last moment nothing waited for one.
    last_answered: Instant,
    stats: PoolStats,
    /// Set: waits for answers end ([`TfmPool::with_stop`]).
    stop: Option<Arc<AtomicBool>>,
}

impl std::fmt::Debug for TfmPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TfmPool")
            .field("group", &self.opts.group)
            .field("workers", &self.opts.workers)
            .field("stats", &self.stats)
            .finish()
    }
}

impl TfmPool {
    /// A pool for the model `tfm` (its robot and parameters are sent to each worker; the gait
    /// comes with each batch). Connects to the workers that are up now; the others are looked for
    /// as it runs.
    pub fn new(tfm: &Tfm, opts: PoolOptions) -> Result<Self, IpcError> {
        ipc::check_group(&opts.group).map_err(|e| IpcError {
            what: "pool options".into(),
            detail: e,
        })?;
        let (spec, fingerprint) = TfmSpec {
            robot: tfm.robot().params().clone(),
            tfm: tfm.params().clone(),
        }
        .encoded();
        if opts.workers as usize > ipc::MAX_WORKERS_NOTIFYING {
            return Err(IpcError {
                what: "pool options".into(),
                detail: format!(
                    "{} TFM workers: at most {} per pool",
                    opts.workers,
                    ipc::MAX_WORKERS_NOTIFYING
                ),
            });
        }
        let node = ipc::node(
            &format!("hexgait-tfm-client-{}", std::process::id()),
            false,
            opts.ipc_root.as_deref(),
        )?;
        // A crashed process with this pid may have left a listener on this pool's wake name.
        node.try_cleanup_dead_nodes();
        static POOLS: AtomicU64 = AtomicU64::new(0);
        let wake_name = format!(
            "{}{}-{}",
            ipc::client_wake_prefix(&opts.group),
            std::process::id(),
            POOLS.fetch_add(1, Ordering::Relaxed)
        );
        let wake_service = ipc::client_wake(&node, &wake_name, true)?;
        let wake = wake_service
            .listener_builder()
            .create()
            .map_err(|e| ipc::ipc_err("creating the pool's wake-up listener")(&e))?;
        let slots = (0..opts.workers)
            .map(|id| Slot { id, conn: None })
            .collect();
        let mut pool = Self {
            opts,
            node,
            wake_name,
            wake,
            _wake_service: wake_service,
            spec,
            fingerprint,
            slots,
            queue: VecDeque::new(),
            in_flight: HashMap::new(),
            next_ticket: 0,
            last_look: None,
            last_answered: Instant::now(),
            stats: PoolStats::default(),
            stop: None,
        };
        pool.look_for_workers();
        Ok(pool)
    }

    /// Ends every wait for answers once `stop` is set: the ticket waited for fails with
    /// [`OracleError::Unavailable`] (the caller is stopping; its answers are not needed).
    pub fn with_stop(mut self, stop: Arc<AtomicBool>) -> Self {
        self.stop = Some(stop);
        self
    }

    /// What the pool has seen so far.
    pub fn stats(&self) -> PoolStats {
        PoolStats {
            connected: self.slots.iter().filter(|s| s.conn.is_some()).count(),
            ..self.stats
        }
    }

    /// Workers connected and configured now.
    pub fn ready_workers(&self) -> usize {
        self.slots
            .iter()
            .filter(|s| {
                s.conn
                    .as_ref()
                    .is_some_and(|c| c.configured && c.refused.is_none())
            })
            .count()
    }

    /// Cleans up dead nodes and opens the services of workers not connected.
    fn look_for_workers(&mut self) {
        self.last_look = Some(Instant::now());
        self.node.try_cleanup_dead_nodes();
        for k in 0..self.slots.len() {
            if self.slots[k].conn.is_none() {
                let id = self.slots[k].id;
                match self.connect(id) {
                    Ok(Some(c)) => {
                        tracing::info!(worker = id, "TFM worker connected");
                        self.slots[k].conn = Some(c);
                    }
                    Ok(None) => {}
                    Err(e) => tracing::debug!(worker = id, "TFM worker not reachable: {e}"),
                }
            }
        }
    }

    fn connect(&self, id: u32) -> Result<Option<Conn>, IpcError> {
        let group = &self.opts.group;
        let Ok(rr) = ipc::request_response(&self.node, group, id, false) else {
            return Ok(None);
        };
        if rr.dynamic_config().number_of_servers() == 0 {
            return Ok(None);
        }
        let wake = ipc::wake(&self.node, group, id, false)?;
        let client = rr
            .client_builder()
            .initial_max_slice_len(ipc::INITIAL_SLICE_BYTES)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| ipc::ipc_err("creating a client")(&e))?;
        let notifier = wake
            .notifier_builder()
            .create()
            .map_err(|e| ipc::ipc_err("creating a notifier")(&e))?;
        Ok(Some(Conn {
            client,
            notifier,
            configured: false,
            refused: None,
            busy: None,
            _rr: rr,
            _wake: wake,
        }))
    }

    fn send(conn: &Conn, bytes: &[u8]) -> Result<Pending, String> {
        let req = conn
            .client
            .loan_slice_uninit(bytes.len())
            .map_err(|e| format!("{e:?}"))?;
        let pending = req
            .write_from_slice(bytes)
            .send()
            .map_err(|e| format!("{e:?}"))?;
        if pending.number_of_server_connections() == 0 {
            return Err("no server received the request".into());
        }
        conn.notifier.notify().map_err(|e| format!("{e:?}"))?;
        Ok(pending)
    }

    /// Drops slot `k`'s connection; its part (if any) goes back to the front of the queue.
    fn lose(&mut self, k: usize, why: &str) {
        let Some(conn) = self.slots[k].conn.take() else {
            return;
        };
        tracing::warn!(worker = self.slots[k].id, "TFM worker lost: {why}");
        self.stats.workers_lost += 1;
        if let Some(Busy::Checking(part, _, _)) = conn.busy {
            self.retry(k, part, why);
        }
    }

    /// Whether `ticket` still waits for answers (not collected, not failed).
    fn live(&self, ticket: u64) -> bool {
        self.in_flight
            .get(&ticket)
            .is_some_and(|f| f.failed.is_none())
    }

    /// Puts `part` back at the front of the queue, counting an attempt; after `max_attempts`
    /// its batch fails. A part of a batch that is over (collected or failed) is dropped.
    fn retry(&mut self, k: usize, mut part: Part, why: &str) {
        if !self.live(part.ticket) {
            return;
        }
        part.attempts += 1;
        if part.attempts >= self.opts.max_attempts {
            self.fail(
                part.ticket,
                OracleError::Worker {
                    worker: format!("{}/{}", self.opts.group, self.slots[k].id),
                    reason: format!("a part failed {} times; last: {why}", part.attempts),
                },
            );
        } else {
            self.stats.parts_resent += 1;
            self.queue.push_front(part);
        }
    }

    fn fail(&mut self, ticket: u64, e: OracleError) {
        if let Some(f) = self.in_flight.get_mut(&ticket) {
            f.failed.get_or_insert(e);
        }
        self.queue.retain(|p| p.ticket != ticket);
    }

    /// Reads replies, notices lost workers, sends queued parts to idle workers.
    fn pump(&mut self) {
        let now = Instant::now();
        for k in 0..self.slots.len() {
            let event = {
                let Some(Some(busy)) = self.slots[k].conn.as_ref().map(|c| c.busy.as_ref()) else {
                    continue;
                };
                let (pending, since) = busy.pending();
                // The worker drops a request only after sending its reply, so a request that was
                // already disconnected before a look that finds no reply will never get one: the
                // worker died (its dead node was cleaned up), restarted, or could not send. The
                // other order would race with a reply on its way.
                let connected = pending.is_connected();
                match pending.receive() {
                    Ok(Some(r)) => Ok(Reply::decode(r.payload())),
                    Ok(None) if !connected => Err(
                        "its request was dropped unanswered (the worker died or restarted)"
                            .to_string(),
                    ),
                    Ok(None) if now.duration_since(since) > self.opts.request_timeout => {
                        Err(format!("no reply in {:?}", self.opts.request_timeout))
                    }
                    Ok(None) => continue,
                    Err(e) => Err(format!("receiving failed: {e:?}")),
                }
            };
            match event {
                Err(why) => self.lose(k, &why),
                Ok(Err(e)) => self.lose(k, &format!("unreadable reply: {e}")),
                Ok(Ok(reply)) => {
                    self.last_answered = now;
                    let conn = self.slots[k].conn.as_mut().expect("connected");
                    let busy = conn.busy.take().expect("busy");
                    self.absorb(k, busy, reply);
                }
            }
        }
        let look_due = self
            .last_look
            .is_none_or(|t| now.duration_since(t) >= self.opts.reconnect_every);
        // Dead nodes are found by cleaning them up (then their requests read as disconnected):
        // worth it when a worker is missing or a request is taking a while.
        let missing = self.slots.iter().any(|s| s.conn.is_none());
        let slow = self.slots.iter().any(|s| {
            s.conn
                .as_ref()
                .and_then(|c| c.busy.as_ref())
                .is_some_and(|b| now.duration_since(b.pending().1) >= self.opts.reconnect_every)
        });
        if look_due && (missing || slow) {
            self.look_for_workers();
        }
        if self.in_flight.is_empty() {
            self.last_answered = now;
        }
        self.dispatch();
    }

    /// Takes worker `k`'s reply to `busy`.
    fn absorb(&mut self, k: usize, busy: Busy, reply: Reply) {
        let worker = format!("{}/{}", self.opts.group, self.slots[k].id);
        match (busy, reply) {
            (Busy::Configuring(..), Reply::Configured(fp)) if fp == self.fingerprint => {
                if let Some(c) = self.slots[k].conn.as_mut() {
                    c.configured = true;
                }
            }
            (Busy::Configuring(..), other) => {
                // This worker cannot build the model (another version?): it is left out until it
                // reconnects. Only when no connected worker accepts it do the batches fail.
                let reason = format!("refused the configuration: {other:?}");
                tracing::warn!(worker = %worker, "{reason}");
                if let Some(c) = self.slots[k].conn.as_mut() {
                    c.refused = Some(reason.clone());
                }
                let all_refuse = self
                    .slots
                    .iter()
                    .filter_map(|s| s.conn.as_ref())
                    .all(|c| c.refused.is_some());
                if all_refuse {
                    for f in self.in_flight.values_mut() {
                        f.failed.get_or_insert(OracleError::Worker {
                            worker: worker.clone(),
                            reason: reason.clone(),
                        });
                    }
                    self.queue.clear();
                }
            }
            (Busy::Checking(part, _, _), Reply::UnknownConfig(_)) => {
                if let Some(c) = self.slots[k].conn.as_mut() {
                    c.configured = false;
                }
                self.retry(k, part, "the worker no longer held the model");
            }
            (Busy::Checking(part, _, _), Reply::Answers(a)) => {
                if a.len() != part.transitions.len() {
                    let e = OracleError::Count {
                        want: part.transitions.len(),
                        got: a.len(),
                    };
                    self.fail(part.ticket, e);
                } else if let Some(f) = self.in_flight.get_mut(&part.ticket) {
                    for (j, v) in a.into_iter().enumerate() {
                        let slot = &mut f.answers[part.offset + j];
                        if slot.is_some() {
                            // Never expected: each part is answered once. Counted, not taken.
                            self.stats.duplicate_answers += 1;
                            continue;
                        }
                        f.missing -= 1;
                        *slot = Some(v);
                    }
                }
            }
            (Busy::Checking(part, _, _), other) => {
                let reason = match other {
                    Reply::Error(m) => m,
                    o => format!("unexpected reply {o:?}"),
                };
                self.fail(part.ticket, OracleError::Worker { worker, reason });
            }
        }
    }

    fn dispatch(&mut self) {
        for k in 0..self.slots.len() {
            let Some(conn) = self.slots[k].conn.as_mut() else {
                continue;
            };
            // The queue holds parts of live batches only: `fail`, `retry` and `take_if_done`
            // keep it so.
            if self.queue.is_empty() {
                return;
            }
            if conn.busy.is_some() || conn.refused.is_some() {
                continue;
            }
            let lost = if !conn.configured {
                let bytes = Request::Configure {
                    fingerprint: self.fingerprint,
                    spec: self.spec.clone(),
                    wake: self.wake_name.clone(),
                }
                .encode();
                match Self::send(conn, &bytes) {
                    Ok(p) => {
                        conn.busy = Some(Busy::Configuring(p, Instant::now()));
                        None
                    }
                    Err(e) => Some((e, None)),
                }
            } else {
                let part = self.queue.pop_front().expect("not empty");
                let bytes = encode_check(self.fingerprint, part.mode, &part.transitions);
                match Self::send(conn, &bytes) {
                    Ok(p) => {
                        self.stats.parts_sent += 1;
                        conn.busy = Some(Busy::Checking(part, p, Instant::now()));
                        None
                    }
                    Err(e) => Some((e, Some(part))),
                }
            };
            if let Some((e, part)) = lost {
                let why = format!("sending failed: {e}");
                self.lose(k, &why);
                if let Some(part) = part {
                    self.retry(k, part, &why);
                }
            }
        }
    }

    fn take_if_done(&mut self, t: u64) -> Option<Result<Answers, OracleError>> {
        let f = self.in_flight.get(&t)?;
        if f.failed.is_none() && f.missing > 0 {
            return None;
        }
        let f = self.in_flight.remove(&t).expect("present");
        if let Some(e) = f.failed {
            self.queue.retain(|p| p.ticket != t);
            return Some(Err(e));
        }
        Some(Ok(f
            .answers
            .into_iter()
            .map(|a| a.expect("all in"))
            .collect()))
    }
}

impl FeasibilityOracle for TfmPool {
    fn submit(
        &mut self,
        mode: GaitMode,
        transitions: Vec<Transition>,
    ) -> Result<Ticket, OracleError> {
        let ticket = self.next_ticket;
        self.next_ticket += 1;
        if self.in_flight.is_empty() {
            // Nothing was waiting: the time since the last answer was idle, not unanswered.
            self.last_answered = Instant::now();
        }
        let len = transitions.len();
        let live = self
            .slots
            .iter()
            .filter(|s| s.conn.is_some())
            .count()
            .max(1);
        let parts = (live * self.opts.parts_per_worker.max(1)).max(1);
        let chunk = len.div_ceil(parts).clamp(1, MAX_REQUEST_TRANSITIONS);
        for (k, c) in transitions.chunks(chunk).enumerate() {
            self.queue.push_back(Part {
                ticket,
                offset: k * chunk,
                mode,
                transitions: c.to_vec(),
                attempts: 0,
            });
        }
        self.in_flight.insert(
            ticket,
            InFlight {
                answers: vec![None; len],
                missing: len,
                failed: None,
            },
        );
        self.pump();
        Ok(Ticket(ticket))
    }

    fn poll(&mut self, ticket: Ticket, wait: bool) -> Result<Option<Answers>, OracleError> {
        let t = ticket.0;
        if !self.in_flight.contains_key(&t) {
            return Err(OracleError::UnknownTicket(t));
        }
        let start = Instant::now();
        loop {
            self.pump();
            if let Some(done) = self.take_if_done(t) {
                return done.map(Some);
            }
            if self.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst)) {
                self.in_flight.remove(&t);
                self.queue.retain(|p| p.ticket != t);
                return Err(OracleError::Unavailable(
                    "stopping: the answers are no longer waited for".into(),
                ));
            }
            if self.last_answered.elapsed() > self.opts.unavailable_after {
                self.in_flight.remove(&t);
                self.queue.retain(|p| p.ticket != t);
                return Err(OracleError::Unavailable(format!(
                    "no TFM worker of group {:?} (ids 0..{}) has answered for {:?} (none is up, or every one is frozen); start them with `hexgait tfm-worker --group {} --id N`",
                    self.opts.group, self.opts.workers, self.opts.unavailable_after, self.opts.group
                )));
            }
            if !wait {
                return Ok(None);
            }
            if start.elapsed() < self.opts.spin {
                std::thread::yield_now();
            } else if let Err(e) = {
                self.stats.blocks += 1;
                self.wake.timed_wait(|_| {}, self.opts.max_block)
            } {
                tracing::debug!("waiting for a reply: {e:?}");
                std::thread::sleep(Duration::from_micros(50));
            }
        }
    }
}
