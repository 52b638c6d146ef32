//! The `tfm-worker` command line, shared by `hexgait tfm-worker` and the light
//! `hexgait-tfm-worker` binary (no libtorch).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::worker::{serve, WorkerCounters, WorkerError, WorkerOptions};

/// One TFM worker: serves the free-gait and fixed-gait TFM over iceoryx2 shared memory to the
/// actors on this machine that name the same `--group`.
#[derive(Debug, Clone, clap::Args)]
pub struct WorkerArgs {
    /// The pool's name; actors name the same one (`--tfm-group`). Letters, digits, '-', '_'.
    #[arg(long, default_value = "default")]
    pub group: String,
    /// This worker's index in the pool, `0..M`; actors use workers `0..--tfm-workers`.
    #[arg(long)]
    pub id: u32,
    /// Models (distinct robot/TFM configurations) kept at once.
    #[arg(long, default_value_t = 8)]
    pub max_models: usize,
    /// After a request, look for the next one this long before sleeping [microseconds].
    #[arg(long, default_value_t = 50)]
    pub spin_us: u64,
    /// iceoryx2's folder (default: iceoryx2's own, `/tmp/iceoryx2/`). Workers and actors that
    /// name another root share nothing with these, as if on another machine; the actors of this
    /// pool name the same one (`hexgait actor --ipc-root`).
    #[arg(long, value_name = "DIR", env = "HEXGAIT_IPC_ROOT")]
    pub ipc_root: Option<std::path::PathBuf>,
    /// Write the counters to this file every second, as JSON `{"requests", "transitions",
    /// "refused"}` (through a rename, so a reader never sees half a file); `hexgait up` reads
    /// them for its live view.
    #[arg(long, value_name = "FILE")]
    pub stats: Option<std::path::PathBuf>,
}

fn write_stats(path: &std::path::Path, c: &WorkerCounters) {
    let v = serde_json::json!({
        "requests": c.requests.load(Ordering::Relaxed),
        "transitions": c.transitions.load(Ordering::Relaxed),
        "refused": c.refused.load(Ordering::Relaxed),
    });
    // A rename without `fsync` (not `hexgait_agents::durable`, which this libtorch-free crate
    // does not link): counters rewritten every second need a whole file, not one that survives
    // a power cut.
    let tmp = path.with_extension("json.tmp");
    let written = std::fs::write(&tmp, v.to_string()).and_then(|()| std::fs::rename(&tmp, path));
    if let Err(e) = written {
        tracing::warn!("--stats {}: {e}", path.display());
    }
}

/// Serves until SIGINT or SIGTERM; logs what it did every minute.
pub fn run(args: &WorkerArgs) -> Result<(), WorkerError> {
    let opts = WorkerOptions {
        max_models: args.max_models,
        handle_signals: true,
        spin: Duration::from_micros(args.spin_us),
        ipc_root: args.ipc_root.clone(),
        ..WorkerOptions::new(args.group.clone(), args.id)
    };
    let stop = AtomicBool::new(false);
    let counters = WorkerCounters::default();
    let done = AtomicBool::new(false);
    std::thread::scope(|s| {
        s.spawn(|| {
            let mut last = Instant::now();
            let mut last_stats = Instant::now();
            while !done.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(200));
                if let Some(p) = &args.stats {
                    if last_stats.elapsed() >= Duration::from_secs(1) {
                        last_stats = Instant::now();
                        write_stats(p, &counters);
                    }
                }
                if last.elapsed() >= Duration::from_secs(60) {
                    last = Instant::now();
                    tracing::info!(
                        requests = counters.requests.load(Ordering::Relaxed),
                        transitions = counters.transitions.load(Ordering::Relaxed),
                        refused = counters.refused.load(Ordering::Relaxed),
                        "TFM worker"
                    );
                }
            }
        });
        let r = serve(&opts, &stop, &counters);
        done.store(true, Ordering::SeqCst);
        r
    })
}
