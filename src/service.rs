//! The roles' shells: `hexgait learner`, `actor` and `serve`, and their clients `status`,
//! `health` and `plan`. `hexgait up`, which runs the roles as processes, is [`crate::supervisor`].

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context, Result};

use hexgait_core::ModelConfig;
use hexgait_learner::server::{self, ServerOptions, TlsIdentity};
use hexgait_learner::PlannerCore;

use crate::field;
use crate::token::usable_tokens;

pub use crate::process::{runtime, stop_signal, watch_parent, PARENT_ENV};
pub use hexgait_cli::client::{
    client_tls, domain_plan, health, parse_xy, plan, request_plan, status, PlanQuery,
};

/// `hexgait serve`: the checkpoint's policy behind the `Planner` service until Ctrl-C or SIGTERM.
/// Prints `listening on ADDR` (the real port when `listen` has port 0) once it accepts calls.
pub fn serve(
    checkpoint: &Path,
    listen: SocketAddr,
    token: Option<String>,
    read_token: Option<String>,
    tls: Option<TlsIdentity>,
    plan_limits: Option<(usize, usize)>,
) -> Result<()> {
    usable_tokens(token.as_deref(), read_token.as_deref())?;
    // One copy of the policy for each plan that may run at once.
    let running = plan_limits.map_or_else(hexgait_learner::planner::default_running_plans, |l| l.0);
    let core = PlannerCore::from_checkpoint(checkpoint)
        .and_then(|c| c.with_copies(running))
        .with_context(|| format!("loading checkpoint {}", checkpoint.display()))?;
    let version = core.policy_version();
    let core = Arc::new(core);
    let rt = runtime()?;
    rt.block_on(async move {
        let (listener, addr) = server::bind(listen).await?;
        if let Some(w) = crate::token::open_to_network_warning(addr, token.as_deref()) {
            crate::errln!("hexgait serve: {w}");
        }
        crate::outln!(
            "hexgait serve: listening on {addr} (checkpoint {}, policy version {version}{}{})",
            checkpoint.display(),
            if token.is_some() {
                ", token required"
            } else {
                ""
            },
            if tls.is_some() { ", TLS" } else { "" }
        );
        use std::io::Write;
        std::io::stdout().flush().ok();
        let opts = ServerOptions {
            token,
            read_token,
            tls,
            plan_limits,
            accept: None,
            ingest: None,
        };
        server::serve_planner(listener, core, opts, stop_signal()).await?;
        crate::errln!("hexgait serve: stopped");
        anyhow::Ok(())
    })
}

/// Reads `--tls-cert` and `--tls-key` (both or neither) and checks that a server can use them
/// ([`TlsIdentity::check`]), before anything starts.
pub fn tls_identity(cert: Option<&Path>, key: Option<&Path>) -> Result<Option<TlsIdentity>> {
    match (cert, key) {
        (None, None) => Ok(None),
        (Some(c), Some(k)) => {
            let id = TlsIdentity {
                cert_pem: std::fs::read(c)
                    .with_context(|| format!("reading --tls-cert {}", c.display()))?,
                key_pem: std::fs::read(k)
                    .with_context(|| format!("reading --tls-key {}", k.display()))?,
            };
            id.check().with_context(|| {
                format!(
                    "--tls-cert {} with --tls-key {} is unusable",
                    c.display(),
                    k.display()
                )
            })?;
            Ok(Some(id))
        }
        _ => bail!("give both --tls-cert and --tls-key, or neither"),
    }
}

/// The learner role as `hexgait learner` resolved its flags ([`crate::commands::learner::LearnerArgs`]).
#[derive(derive_more::Debug, Clone)]
pub struct LearnerRole {
    /// The run (method, field, seed, folder, resume, agent config) as `hexgait train` takes it.
    pub run: crate::learn::TrainJob,
    /// Address to listen on.
    pub listen: SocketAddr,
    /// Bearer token required from actors and clients: the write token.
    #[debug("{}", hexgait_proto::client::redacted(token))]
    pub token: Option<String>,
    /// The read token (Status, Describe, Plan, the live view).
    #[debug("{}", hexgait_proto::client::redacted(read_token))]
    pub read_token: Option<String>,
    /// Stop after this many updates in total.
    pub max_updates: Option<u64>,
    /// Stop after this many minutes.
    pub minutes: Option<f64>,
    /// Updates between published policy versions.
    pub publish_every: u64,
    /// TLS identity (`None`: plain text).
    pub tls: Option<TlsIdentity>,
    /// Size at which a replay-log segment is closed [bytes] (retention removes whole segments).
    pub log_segment_bytes: u64,
    /// Fault injection for tests: the weights become NaN after this update.
    pub fault_diverge_at: Option<u64>,
    /// With `fault_diverge_at`: every time the run reaches it.
    pub fault_diverge_repeats: bool,
}

/// `hexgait learner`: the learner role until Ctrl-C, SIGTERM, or its budget; a checkpoint at the
/// end. Prints `listening on ADDR` once it accepts calls, and a status line every 10 s on stderr.
pub fn learner(model: &ModelConfig, a: &LearnerRole) -> Result<()> {
    use hexgait_learner::learner::{LearnerOptions, LearnerProcess, RunOpening};
    usable_tokens(a.token.as_deref(), a.read_token.as_deref())?;
    let r = &a.run;
    let start = if r.resume {
        let meta = hexgait_agents::train::read_checkpoint_meta(&r.out)
            .with_context(|| format!("resuming from {}", r.out.display()))?;
        crate::learn::check_resume_flags(&meta, model, r)?;
        RunOpening::Resume
    } else {
        let terrain = Arc::new(field(model, &r.field)?);
        let family = r.field.family();
        if let Some(f) = &family {
            crate::learn::check_family_observes(model, f)?;
        }
        RunOpening::New {
            method: r.method,
            model: model.clone(),
            agent: crate::learn::load_agent_config(r.agent.as_deref())?,
            terrain,
            family,
            seed: r.seed,
        }
    };
    let mut opts = LearnerOptions::new(&r.out);
    opts.max_updates = a.max_updates;
    opts.publish_every = a.publish_every.max(1);
    opts.log.segment_bytes = a.log_segment_bytes.max(1);
    opts.fault_diverge_at = a.fault_diverge_at;
    opts.fault_diverge_repeats = a.fault_diverge_repeats;
    // Bind first: a port in use must not leave a new run folder behind.
    let rt = runtime()?;
    let (listener, addr) = rt.block_on(server::bind(a.listen))?;
    let (live, _dashboard) = crate::dashboard::start_live(
        r.dashboard,
        &r.out,
        crate::dashboard::ViewAccess::learner(a.token.as_deref(), a.read_token.as_deref()),
    )?;
    let process = LearnerProcess::start(start, opts)
        .with_context(|| format!("starting the learner in {}", r.out.display()))?;
    let served = rt.block_on(async {
        let s = process.status();
        if let Some(w) = crate::token::open_to_network_warning(addr, a.token.as_deref()) {
            crate::errln!("hexgait learner: {w}");
        }
        crate::outln!(
            "hexgait learner: listening on {addr} ({}, {} transitions in the replay, policy version {}{})",
            s.method,
            s.replay_size,
            s.policy_version,
            if a.token.is_some() { ", token required" } else { "" }
        );
        use std::io::Write;
        std::io::stdout().flush().ok();
        let minutes = a.minutes;
        let stop = async {
            let budget = async {
                match minutes {
                    Some(m) => tokio::time::sleep(std::time::Duration::from_secs_f64(m * 60.0)).await,
                    None => std::future::pending::<()>().await,
                }
            };
            tokio::select! {
                _ = stop_signal() => {},
                _ = budget => {},
                _ = process.stopped() => {},
            }
        };
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let report = async {
            let mut tick = tokio::time::interval(std::time::Duration::from_secs(1));
            let mut n = 0u64;
            loop {
                tick.tick().await;
                let s = process.status();
                crate::dashboard::set_status(&live, crate::dashboard::status_view(&s, None));
                n += 1;
                if !n.is_multiple_of(10) {
                    continue;
                }
                crate::errln!(
                    "learner: replay {} | updates {} ({:.1}/s, owed {:.0}) | transitions {} ({:.0}/s) | episodes {} | ASR(200) {:.0}% | policy v{} | actors {}",
                    s.replay_size, s.updates, s.updates_per_sec, s.owed_updates,
                    s.transitions_received, s.transitions_per_sec, s.episodes,
                    100.0 * s.train_asr, s.policy_version, s.actors_connected
                );
                if !s.storage_error.is_empty() {
                    crate::errln!("learner: {}", s.storage_error);
                }
            }
        };
        let opts = ServerOptions {
            token: a.token.clone(),
            read_token: a.read_token.clone(),
            tls: a.tls.clone(),
            plan_limits: None,
            accept: None,
            ingest: None,
        };
        let serve = server::serve_learner(listener, &process, opts, async {
            let _ = stop_rx.await;
        });
        tokio::pin!(serve);
        tokio::select! {
            r = &mut serve => return r.map_err(anyhow::Error::from),
            _ = stop => {},
            _ = report => {},
        }
        // Stop taking batches and end the open streams, then let the server close.
        process.close();
        let _ = stop_tx.send(());
        match tokio::time::timeout(std::time::Duration::from_secs(15), serve).await {
            Ok(r) => r.map_err(anyhow::Error::from),
            Err(_) => {
                crate::errln!("hexgait learner: connections still open after 15 s; closing anyway");
                Ok(())
            }
        }
    });
    let stopped = process.shutdown();
    served?;
    if let Err(why) = stopped {
        bail!("the learner stopped on a failure: {why}");
    }
    crate::errln!(
        "hexgait learner: stopped; checkpoint in {}",
        r.out.display()
    );
    Ok(())
}

/// `hexgait actor`: plays the learner's run and streams transitions to it until Ctrl-C, SIGTERM
/// or `--max-transitions`; then delivers what is spooled (up to 30 s). With `spawn_workers`, the
/// actor first starts its TFM workers
/// (`--tfm-workers`, of its `--tfm-group` and `--ipc-root`) as child processes, starts again one
/// that dies, and stops them once it is done: one container or machine then holds an actor and
/// only its own workers (`deploy/compose.yaml`).
pub fn actor(opts: hexgait_actor::ActorOptions, spawn_workers: bool) -> Result<()> {
    use std::sync::atomic::AtomicBool;
    let mut workers = match (&opts.tfm_workers, spawn_workers) {
        (Some(p), true) => {
            crate::role::worker_roles(&p.group, p.workers, p.ipc_root.as_deref(), None)
        }
        (None, true) => bail!("--spawn-tfm-workers needs --tfm-workers N (N > 0)"),
        (_, false) => Vec::new(),
    };
    for w in &mut workers {
        w.spawn(&crate::role::RoleTokens::default())?;
    }
    let done = Arc::new(AtomicBool::new(false));
    let supervisor = (!workers.is_empty()).then(|| {
        let done = done.clone();
        std::thread::spawn(move || {
            use std::sync::atomic::Ordering;
            while !done.load(Ordering::SeqCst) {
                for w in &mut workers {
                    if let Err(e) = w.revive_worker("actor") {
                        crate::errln!("actor: {}: {e:#}", w.name);
                    }
                }
                std::thread::sleep(std::time::Duration::from_millis(500));
            }
            for w in &mut workers {
                w.stop(std::time::Duration::from_secs(5));
            }
        })
    });
    let r = run_actor_process(opts);
    done.store(true, std::sync::atomic::Ordering::SeqCst);
    if let Some(t) = supervisor {
        let _ = t.join();
    }
    r
}

fn run_actor_process(opts: hexgait_actor::ActorOptions) -> Result<()> {
    use hexgait_actor::{run_actor, ActorCounters};
    use std::sync::atomic::{AtomicBool, Ordering};
    let stop = Arc::new(AtomicBool::new(false));
    let counters = Arc::new(ActorCounters::default());
    let rt = runtime()?;
    let id = opts.id.clone();
    rt.block_on(async {
        let s = stop.clone();
        tokio::spawn(async move {
            stop_signal().await;
            s.store(true, Ordering::SeqCst);
        });
        let c = counters.clone();
        let report = tokio::spawn(async move {
            let mut tick = tokio::time::interval(std::time::Duration::from_secs(10));
            tick.tick().await;
            loop {
                tick.tick().await;
                crate::errln!(
                    "actor {}: transitions {} | acknowledged {} | duplicates {} | policy v{} | reconnects {}",
                    id,
                    c.transitions.load(Ordering::Relaxed),
                    c.acknowledged.load(Ordering::Relaxed),
                    c.duplicates.load(Ordering::Relaxed),
                    c.policy_version.load(Ordering::Relaxed),
                    c.reconnects.load(Ordering::Relaxed),
                );
            }
        });
        let r = run_actor(opts, stop, counters.clone(), std::time::Duration::from_secs(30)).await;
        report.abort();
        r
    })?;
    use std::sync::atomic::Ordering as O;
    crate::outln!(
        "actor done: {} transitions made, {} acknowledged, {} duplicate batches, policy version {}, {} reconnects",
        counters.transitions.load(O::Relaxed),
        counters.acknowledged.load(O::Relaxed),
        counters.duplicates.load(O::Relaxed),
        counters.policy_version.load(O::Relaxed),
        counters.reconnects.load(O::Relaxed)
    );
    Ok(())
}
