//! `hexgait up`'s supervisor: the learner, the actors and the TFM workers as processes of this
//! binary on one machine ([`crate::role`]), one progress line, a role that dies started again.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use hexgait_proto::v1 as pb;

use crate::commands::actor::{ActorArgs, DEFAULT_MAX_UNACKED};
use crate::commands::args::RunFlags;
use crate::commands::learner::{LearnerArgs, DEFAULT_PUBLISH_EVERY};
use crate::process::{runtime, stop_signal};
use crate::role::{worker_roles, worker_stats_file, Role, RoleTokens};

/// What `hexgait up` runs, as its flags ([`crate::commands::up::UpArgs`]) or `hexgait run
/// --actors` resolved them.
#[derive(derive_more::Debug, Clone)]
pub struct UpOptions {
    /// The run as `hexgait train` takes it (method, field, seeds, folder, resume, agent config).
    pub run: crate::learn::TrainJob,
    /// The `--config` file, passed on to the roles.
    pub config: Option<PathBuf>,
    /// Actor processes.
    pub actors: usize,
    /// The learner's address.
    pub listen: SocketAddr,
    /// Games per actor.
    pub envs: usize,
    /// Transitions per batch.
    pub batch: usize,
    /// Solver threads per actor (with no TFM workers).
    pub tfm_threads: usize,
    /// TFM worker processes shared by the actors (0: threads in each actor).
    pub tfm_workers: u32,
    /// The write token of the roles (passed in the environment, not on command lines); `None`:
    /// [`up`] draws a fresh one ([`crate::token::fresh_token`]).
    #[debug("{}", hexgait_proto::client::redacted(token))]
    pub token: Option<String>,
    /// The read token (Status, Describe, Plan, the live view); `None`: [`up`] draws one.
    #[debug("{}", hexgait_proto::client::redacted(read_token))]
    pub read_token: Option<String>,
}

/// The file in the run folder where [`up`] leaves the read token of its cluster (mode 0600).
pub const READ_TOKEN_FILE: &str = "read-token";

/// Reads the learner's first line (`listening on ADDR`) and returns the address.
fn learner_address(role: &mut Role) -> Result<SocketAddr> {
    use std::io::BufRead;
    let out = role
        .child
        .as_mut()
        .and_then(|c| c.stdout.take())
        .context("the learner has no output")?;
    let mut reader = std::io::BufReader::new(out);
    let mut line = String::new();
    reader
        .read_line(&mut line)
        .context("reading the learner's address")?;
    // The rest of its output goes to our stderr (and its pipe stays open).
    std::thread::spawn(move || {
        for l in reader.lines().map_while(Result::ok) {
            crate::errln!("{l}");
        }
    });
    line.split_whitespace()
        .find_map(|w| w.parse::<SocketAddr>().ok())
        .with_context(|| format!("the learner did not start: {line:?}"))
}

/// `hexgait up`: the learner and `--actors` actors as processes of this binary on this machine,
/// one progress line, a role that dies started again (the learner with `--resume`), Ctrl-C or
/// SIGTERM (or the budget) stops the actors first (they deliver what they hold), then the learner
/// (it writes its checkpoint).
pub fn up(a: &UpOptions) -> Result<()> {
    let r = &a.run;
    // Never an open learner: each token drawn here when not given; then both checked (a weak
    // one, or the same twice, is refused before anything starts).
    let write = match &a.token {
        Some(t) => t.clone(),
        None => crate::token::fresh_token()?,
    };
    let read = match &a.read_token {
        Some(t) => t.clone(),
        None => crate::token::fresh_token()?,
    };
    crate::token::usable_tokens(Some(&write), Some(&read))?;
    // Bound before any role starts: an address in use stops nothing half-started. The address
    // it prints carries the read token (`?token=`), never the write token.
    let (live, _dashboard) = crate::dashboard::start_live(
        r.dashboard,
        &r.out,
        crate::dashboard::ViewAccess {
            link: Some(read.clone()),
            ..crate::dashboard::ViewAccess::learner(Some(&write), Some(&read))
        },
    )?;
    // The learner takes both; actors push, so they get the write token only.
    let learner_tokens = RoleTokens {
        write: Some(&write),
        read: Some(&read),
    };
    let actor_tokens = RoleTokens {
        write: Some(&write),
        read: None,
    };
    // What `up` itself asks (Status) needs only reading.
    let token = Some(read.as_str());
    let config = a.config.as_deref();
    let learner_flags = |listen: SocketAddr, flags: RunFlags| LearnerArgs {
        flags,
        listen,
        token: None, // in the environment
        read_token: None,
        max_updates: None,
        minutes: None,
        publish_every: DEFAULT_PUBLISH_EVERY,
        tls_cert: None,
        tls_key: None,
        log_segment_bytes: crate::commands::learner::DEFAULT_LOG_SEGMENT_BYTES,
        fault_diverge_at_update: None,
        fault_diverge_repeats: false,
    };
    let mut learner = Role::new(
        "learner".into(),
        &learner_flags(a.listen, RunFlags::of_run(r)),
        config,
    );
    learner.spawn(&learner_tokens)?;
    let addr = learner_address(&mut learner)?;
    // Where a client on this machine finds the read token (`hexgait status`, `plan`): written
    // once the learner holds the run folder, so a second `up` on the folder (refused) leaves it
    // alone. The write token is written nowhere: only the roles have it.
    let token_file = r.out.join(READ_TOKEN_FILE);
    crate::token::write_private(&token_file, &read)?;
    // A restarted learner resumes its run on the same address.
    learner.set_flags(&learner_flags(addr, RunFlags::of_run(r).resumed()), config);
    // This run's own worker group: two `up`s on one machine do not share workers.
    let group = format!("up-{}", std::process::id());
    // Each worker's counters, for the live view.
    let stats_dir = r.out.join("tfm-workers");
    if a.tfm_workers > 0 {
        std::fs::create_dir_all(&stats_dir)
            .with_context(|| format!("creating {}", stats_dir.display()))?;
    }
    let mut workers = worker_roles(&group, a.tfm_workers, None, Some(&stats_dir));
    for w in &mut workers {
        w.spawn(&RoleTokens::default())?;
    }
    let mut actors: Vec<Role> = (0..a.actors)
        .map(|i| {
            let id = format!("actor-{i}");
            let flags = ActorArgs {
                learner: addr.to_string(),
                id: id.clone(),
                envs: a.envs,
                batch: a.batch,
                max_unacked: DEFAULT_MAX_UNACKED,
                spool: r.out.join("spool"),
                tfm_threads: a.tfm_threads,
                tfm_workers: a.tfm_workers,
                tfm_group: group.clone(),
                ipc_root: None,
                spawn_tfm_workers: false,
                max_transitions: None,
                // Actor 0 plays the single-process trainer's streams, the others their own.
                stream_salt: Some(i as u64),
                token: None, // in the environment
                tls_ca: None,
                tls_domain: None,
            };
            Role::new(id, &flags, None)
        })
        .collect();
    for act in &mut actors {
        act.spawn(&actor_tokens)?;
    }
    crate::errln!(
        "hexgait up: learner on {addr}, {} actors, {} TFM workers (group {group}); Ctrl-C stops (actors first, then the learner's checkpoint)",
        a.actors, a.tfm_workers
    );
    crate::errln!(
        "hexgait up: the read token is in {f} (mode 0600): HEXGAIT_READ_TOKEN=$(cat {f}) hexgait status --server {addr}",
        f = token_file.display()
    );
    let rt = runtime()?;
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let s = stop.clone();
        rt.spawn(async move {
            stop_signal().await;
            s.store(true, std::sync::atomic::Ordering::SeqCst);
        });
    }
    let t0 = std::time::Instant::now();
    let bar = indicatif::ProgressBar::new_spinner();
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last_line = std::time::Instant::now();
    let mut result = Ok(());
    let mut worker_rates: Vec<crate::dashboard::Rate> = workers
        .iter()
        .map(|_| crate::dashboard::Rate::new())
        .collect();
    loop {
        if stop.load(std::sync::atomic::Ordering::SeqCst) {
            break;
        }
        let s = rt.block_on(fetch_status(addr, token));
        let alive = actors
            .iter_mut()
            .map(|x| usize::from(x.alive()))
            .sum::<usize>();
        let workers_alive = workers
            .iter_mut()
            .map(|x| usize::from(x.alive()))
            .sum::<usize>();
        if let Some(s) = &s {
            let mut v = crate::dashboard::status_view(s, Some((workers_alive, workers.len())));
            let per_worker: Vec<serde_json::Value> = workers
                .iter_mut()
                .zip(&mut worker_rates)
                .enumerate()
                .map(|(i, (w, rate))| {
                    let c: serde_json::Value =
                        std::fs::read_to_string(worker_stats_file(&stats_dir, i as u32))
                            .ok()
                            .and_then(|t| serde_json::from_str(&t).ok())
                            .unwrap_or_default();
                    let n = c["transitions"].as_u64().unwrap_or(0);
                    serde_json::json!({
                        "id": i,
                        "alive": w.alive(),
                        "restarts": w.restarts,
                        "transitions": n,
                        "transitions_per_sec": rate.of(n),
                        "refused": c["refused"].as_u64().unwrap_or(0),
                    })
                })
                .collect();
            v["tfm_workers"]["workers"] = serde_json::Value::Array(per_worker);
            crate::dashboard::set_status(&live, v);
            let done_time = r
                .budget
                .seconds
                .is_some_and(|b| t0.elapsed().as_secs_f64() >= b);
            let done_eps = r.budget.episodes.is_some_and(|e| s.episodes >= e);
            let msg = format!(
                "ep {} | ASR(200) {:.0}% | {:.1} upd/s | {:.0} transitions/s | replay {} | policy v{} (lag {} updates) | actors {}/{} alive, {} connected | TFM workers {}/{} alive | restarts {}",
                s.episodes,
                100.0 * s.train_asr,
                s.updates_per_sec,
                s.transitions_per_sec,
                s.replay_size,
                s.policy_version,
                (s.updates + 1).saturating_sub(s.policy_version),
                alive,
                a.actors,
                s.actors_connected,
                workers_alive,
                a.tfm_workers,
                learner.restarts
                    + actors.iter().map(|x| x.restarts).sum::<u32>()
                    + workers.iter().map(|x| x.restarts).sum::<u32>(),
            );
            if tty {
                bar.set_message(msg);
                bar.tick();
            } else if last_line.elapsed().as_secs_f64() >= 10.0 {
                last_line = std::time::Instant::now();
                crate::errln!("[{:>6.0} s] {msg}", t0.elapsed().as_secs_f64());
            }
            if done_time || done_eps {
                break;
            }
        }
        // Restart what died.
        if !learner.alive() {
            if learner.restarts >= 5 {
                result = Err(anyhow::anyhow!("the learner died 5 times; giving up"));
                break;
            }
            learner.restarts += 1;
            crate::errln!("hexgait up: the learner died; restarting it with --resume");
            learner.spawn(&learner_tokens)?;
            if let Err(e) = learner_address(&mut learner) {
                result = Err(e);
                break;
            }
        }
        for act in &mut actors {
            if !act.alive() {
                act.revive_after_backoff("hexgait up", &actor_tokens)?;
            }
        }
        for w in &mut workers {
            w.revive_worker("hexgait up")?;
        }
        std::thread::sleep(std::time::Duration::from_millis(500));
    }
    bar.finish_and_clear();
    crate::errln!("hexgait up: stopping the actors");
    for act in &mut actors {
        act.signal_term();
    }
    for act in &mut actors {
        act.stop(std::time::Duration::from_secs(40));
    }
    for w in &mut workers {
        w.stop(std::time::Duration::from_secs(5));
    }
    crate::errln!("hexgait up: stopping the learner");
    learner.stop(std::time::Duration::from_secs(60));
    if let Some(s) = rt.block_on(fetch_status(addr, token)) {
        crate::errln!("hexgait up: learner still answers after stop: {s:?}");
    }
    crate::errln!("hexgait up: done; checkpoint in {}", r.out.display());
    result
}

async fn fetch_status(addr: SocketAddr, token: Option<&str>) -> Option<pb::StatusReply> {
    let never = std::sync::atomic::AtomicBool::new(true);
    let fut = async {
        let mut c = hexgait_actor::connect(&addr.to_string(), token, None, &never)
            .await
            .ok()?;
        c.status(pb::StatusRequest {})
            .await
            .ok()
            .map(|r| r.into_inner())
    };
    tokio::time::timeout(std::time::Duration::from_secs(2), fut)
        .await
        .ok()
        .flatten()
}
