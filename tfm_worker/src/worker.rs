//! The worker process: one solver thread serving [`hexgait_core::tfm::Tfm::check_batch`] on its
//! own iceoryx2 service, for any number of clients.
//!
//! A worker needs no model flags: each client sends its robot and TFM parameters once
//! (`Configure`), and the worker keeps up to `max_models` models keyed by their fingerprint. A
//! request it cannot read, a configuration it cannot build or a solve that panics is answered
//! with `Error` and the worker goes on. It sleeps on its wake-up event when idle.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use hexgait_core::config::ModelConfig;
use hexgait_core::tfm::{GaitMode, Tfm};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::ipc::Service as Ipc;

use crate::ipc::{self, ipc_err, IpcError};
use crate::wire::{fingerprint, Reply, Request, TfmSpec};

/// How a worker runs.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// The pool's name (part of the service names; actors name the same group).
    pub group: String,
    /// The iceoryx2 folder ([`crate::ipc::config`]; `None`: iceoryx2's default). Actors name the
    /// same one.
    pub ipc_root: Option<std::path::PathBuf>,
    /// This worker's index in the pool (`0..M`).
    pub id: u32,
    /// Models kept at once (one per distinct robot/TFM configuration its clients use).
    pub max_models: usize,
    /// Longest sleep between two looks at the stop flag.
    pub idle_check: Duration,
    /// Stop on SIGINT or SIGTERM (the `hexgait tfm-worker` process); off for workers in threads.
    pub handle_signals: bool,
    /// After a request, look for the next one this long before sleeping on the wake-up event
    /// (back-to-back requests skip the wake-up latency; costs CPU only right after work).
    pub spin: Duration,
}

impl WorkerOptions {
    /// Worker `id` of `group` with the defaults.
    pub fn new(group: impl Into<String>, id: u32) -> Self {
        Self {
            group: group.into(),
            ipc_root: None,
            id,
            max_models: 8,
            idle_check: Duration::from_millis(100),
            handle_signals: false,
            spin: Duration::from_micros(50),
        }
    }
}

/// Why a worker stopped.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The options are not usable.
    #[error("{0}")]
    Options(String),
    /// iceoryx2 failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
}

/// What a worker has done (read from another thread for logs and tests).
#[derive(Debug, Default)]
pub struct WorkerCounters {
    /// Requests answered (any reply).
    pub requests: AtomicU64,
    /// Transitions checked.
    pub transitions: AtomicU64,
    /// Requests refused (malformed, unknown model, failed build, panicked solve).
    pub refused: AtomicU64,
}

struct Model {
    fingerprint: u64,
    free: Tfm,
    tripod: Tfm,
}

/// The models a worker holds and how it answers one request.
struct Solver {
    models: VecDeque<Model>,
    max_models: usize,
}

impl Solver {
    /// The reply, and the client's wake-up service when the request configured one.
    fn answer(&mut self, bytes: &[u8], counters: &WorkerCounters) -> (Reply, Option<String>) {
        let mut wake_name = None;
        let reply = match Request::decode(bytes) {
            Err(e) => Reply::Error(e.to_string()),
            Ok(Request::Configure {
                fingerprint: fp,
                spec,
                wake,
            }) => {
                let r = self.configure(fp, &spec);
                if matches!(r, Reply::Configured(_)) && !wake.is_empty() {
                    wake_name = Some(wake);
                }
                r
            }
            Ok(Request::Check {
                fingerprint: fp,
                mode,
                transitions,
            }) => match self.models.iter().position(|m| m.fingerprint == fp) {
                None => Reply::UnknownConfig(fp),
                Some(i) => {
                    // Least recently used goes first when the cache is full.
                    let m = self.models.remove(i).expect("found");
                    self.models.push_back(m);
                    let m = self.models.back().expect("just pushed");
                    let tfm = match mode {
                        GaitMode::Free => &m.free,
                        GaitMode::Tripod => &m.tripod,
                    };
                    let solved = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        tfm.check_batch(&transitions)
                    }));
                    match solved {
                        Ok(a) => {
                            counters
                                .transitions
                                .fetch_add(a.len() as u64, Ordering::Relaxed);
                            Reply::Answers(a)
                        }
                        Err(p) => Reply::Error(format!("the solve panicked: {}", panic_text(&p))),
                    }
                }
            },
        };
        if matches!(reply, Reply::Error(_) | Reply::UnknownConfig(_)) {
            counters.refused.fetch_add(1, Ordering::Relaxed);
        }
        counters.requests.fetch_add(1, Ordering::Relaxed);
        (reply, wake_name)
    }

    fn configure(&mut self, fp: u64, spec: &str) -> Reply {
        if fingerprint(spec.as_bytes()) != fp {
            return Reply::Error(format!(
                "configuration fingerprint {fp:#018x} does not match its document"
            ));
        }
        if self.models.iter().any(|m| m.fingerprint == fp) {
            return Reply::Configured(fp);
        }
        let spec: TfmSpec = match serde_json::from_str(spec) {
            Ok(s) => s,
            Err(e) => return Reply::Error(format!("configuration: {e}")),
        };
        // The parameters must survive the trip exactly (another version of this program could
        // write or read them differently): written again, they must give the same fingerprint.
        if spec.encoded().1 != fp {
            return Reply::Error(
                "configuration: the parameters do not read back exactly as sent (a client of another hexgait version?)"
                    .into(),
            );
        }
        let config = ModelConfig {
            robot: spec.robot,
            tfm: spec.tfm,
            ..ModelConfig::default()
        };
        match config.build_tfm(GaitMode::Free) {
            Err(e) => Reply::Error(format!("configuration: {e}")),
            Ok(free) => {
                let tripod = free.with_mode(GaitMode::Tripod);
                if self.models.len() >= self.max_models.max(1) {
                    self.models.pop_front();
                }
                self.models.push_back(Model {
                    fingerprint: fp,
                    free,
                    tripod,
                });
                Reply::Configured(fp)
            }
        }
    }
}

fn panic_text(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "no message".into())
}

/// Opens client wake-up service `name`, which must be one of `group`'s client services.
fn open_client_wake(
    node: &Node<Ipc>,
    group: &str,
    name: &str,
) -> Result<(Notifier<Ipc>, ipc::WakeService), String> {
    let prefix = ipc::client_wake_prefix(group);
    if !name.starts_with(&prefix) || name.len() > 200 {
        return Err(format!(
            "a client wake-up service must be named {prefix}..."
        ));
    }
    let w = ipc::client_wake(node, name, false).map_err(|e| e.to_string())?;
    let n = w
        .notifier_builder()
        .create()
        .map_err(|e| format!("creating a notifier: {e:?}"))?;
    Ok((n, w))
}

/// Serves until `stop` is set. Fails at once when another live worker serves the same id.
pub fn serve(
    opts: &WorkerOptions,
    stop: &AtomicBool,
    counters: &WorkerCounters,
) -> Result<(), WorkerError> {
    ipc::check_group(&opts.group).map_err(WorkerError::Options)?;
    let node = ipc::node(
        &format!("hexgait-tfm-worker-{}-{}", opts.group, opts.id),
        opts.handle_signals,
        opts.ipc_root.as_deref(),
    )?;
    // A worker killed before this one (same id) left its ports behind: remove them first.
    node.try_cleanup_dead_nodes();
    let rr = ipc::request_response(&node, &opts.group, opts.id, true)?;
    let server = rr
        .server_builder()
        .initial_max_slice_len(ipc::INITIAL_SLICE_BYTES)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(|e| {
            WorkerError::Options(format!(
                "cannot serve {} (is another live worker serving id {}?): {e:?}",
                ipc::service_name(&opts.group, opts.id),
                opts.id
            ))
        })?;
    let wake = ipc::wake(&node, &opts.group, opts.id, true)?;
    let listener = wake
        .listener_builder()
        .create()
        .map_err(|e| ipc_err("creating the wake-up listener")(&e))?;
    tracing::info!(
        service = %ipc::service_name(&opts.group, opts.id),
        "TFM worker serving"
    );
    let mut solver = Solver {
        models: VecDeque::new(),
        max_models: opts.max_models,
    };
    // Each configured client's wake-up notifier by service name, and which name each client
    // port gave; swept every 10 s (dead nodes cleaned up, names nobody listens on dropped).
    let mut wakes: HashMap<String, (Notifier<Ipc>, ipc::WakeService)> = HashMap::new();
    let mut wake_of: HashMap<u128, String> = HashMap::new();
    let mut last_sweep = Instant::now();
    let mut last_served: Option<Instant> = None;
    while !stop.load(Ordering::SeqCst) {
        let mut served = false;
        loop {
            let active = match server.receive() {
                Ok(Some(a)) => a,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("receiving a request failed: {e:?}");
                    break;
                }
            };
            served = true;
            let client = active.origin().value();
            let (reply, wake_name) = solver.answer(active.payload(), counters);
            if let Some(name) = wake_name {
                if !wakes.contains_key(&name) {
                    match open_client_wake(&node, &opts.group, &name) {
                        Ok(w) => {
                            wakes.insert(name.clone(), w);
                        }
                        Err(e) => tracing::warn!("cannot notify client {name}: {e}"),
                    }
                }
                wake_of.insert(client, name);
            }
            let reply = reply.encode();
            let sent = active
                .loan_slice_uninit(reply.len())
                .map_err(|e| format!("{e:?}"))
                .and_then(|r| {
                    r.write_from_slice(&reply)
                        .send()
                        .map_err(|e| format!("{e:?}"))
                });
            match sent {
                Ok(()) => {
                    if let Some((n, _)) = wake_of.get(&client).and_then(|w| wakes.get(w)) {
                        let _ = n.notify();
                    }
                }
                // The client went away, or cannot take the reply: its pool sees the request
                // dropped unanswered and sends the part to another worker.
                Err(e) => tracing::debug!("a reply could not be sent: {e}"),
            }
        }
        if last_sweep.elapsed() >= Duration::from_secs(10) {
            last_sweep = Instant::now();
            node.try_cleanup_dead_nodes();
            wakes.retain(|_, (n, _)| matches!(n.notify(), Ok(k) if k > 0));
            wake_of.retain(|_, name| wakes.contains_key(name));
        }
        if served {
            last_served = Some(Instant::now());
            continue;
        }
        if last_served.is_some_and(|t| t.elapsed() < opts.spin) {
            std::hint::spin_loop();
            continue;
        }
        if let Err(e) = listener.timed_wait(|_| {}, opts.idle_check) {
            tracing::debug!("waiting for requests: {e:?}");
            std::thread::sleep(Duration::from_millis(1));
        }
        if opts.handle_signals && node.wait(Duration::ZERO).is_err() {
            break;
        }
    }
    tracing::info!("TFM worker stopping");
    Ok(())
}
