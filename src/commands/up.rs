//! `hexgait up`: the learner, the actors and the TFM workers as processes of this binary on one
//! machine ([`crate::role`]), its flags and its body ([`Cluster`]: start, watch, stop): one
//! progress line, a role that dies started again.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Args;
use hexgait_cli::process::{runtime, stop_signal};
use hexgait_cli::{errln, positive};
use hexgait_proto::v1 as pb;

use super::actor::{ActorArgs, DEFAULT_MAX_UNACKED};
use super::args::{tfm_worker_count, BudgetFlags, RunFlags};
use super::learner::LearnerArgs;
use crate::dashboard::{self, Dashboard, LiveStatus, Rate, ViewAccess};
use crate::learn::TrainJob;
use crate::role::{worker_roles, worker_stats_file, Role, RoleTokens};

/// Games per actor unless `--envs` says.
pub const DEFAULT_ENVS: usize = 16;
/// Transitions per batch unless `--batch` says.
pub const DEFAULT_BATCH: usize = 256;
/// Times the learner may die before `up` gives up.
const LEARNER_LIVES: u32 = 5;
/// Between two looks at the roles.
const WATCH_EVERY: Duration = Duration::from_millis(500);

/// One machine, one command: the learner and N actors as processes, one progress view,
/// restarts of a role that dies, Ctrl-C stops everything cleanly leaving a checkpoint.
#[derive(Args)]
pub struct UpArgs {
    /// Actor processes.
    #[arg(long, default_value_t = 1)]
    actors: usize,
    /// The learner's address (port 0: a free one).
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: std::net::SocketAddr,
    /// The run.
    #[command(flatten)]
    pub flags: RunFlags,
    /// `--minutes`, `--episodes` (at least one).
    #[command(flatten)]
    budget: BudgetFlags,
    /// Games per actor.
    #[arg(long, default_value_t = DEFAULT_ENVS)]
    envs: usize,
    /// Transitions per batch.
    #[arg(long, default_value_t = DEFAULT_BATCH)]
    batch: usize,
    /// Feasibility solver threads per actor (with --tfm-workers 0).
    #[arg(long, default_value_t = 1)]
    tfm_threads: usize,
    /// TFM worker processes (`hexgait tfm-worker`) the actors share over iceoryx2 shared
    /// memory; 0: each actor solves in its own threads (--tfm-threads).
    #[arg(long, default_value_t = 2)]
    tfm_workers: u32,
    /// The write token between the roles (or set HEXGAIT_TOKEN); default: a fresh one, which
    /// only the roles get.
    #[arg(long, env = "HEXGAIT_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// The read token: Status, Describe, Plan and the live view (or set HEXGAIT_READ_TOKEN);
    /// default: a fresh one, written to RUN/read-token (mode 0600).
    #[arg(long, env = "HEXGAIT_READ_TOKEN", hide_env_values = true)]
    read_token: Option<String>,
}

impl UpArgs {
    /// Supervises the roles until the budget is spent or Ctrl-C (`config`: the `--config` file,
    /// passed on to the roles).
    pub fn run(self, config: Option<&Path>) -> Result<()> {
        positive("actors", self.actors)?;
        tfm_worker_count(self.tfm_workers)?;
        positive("envs", self.envs)?;
        positive("batch", self.batch)?;
        if !self.budget.given() {
            anyhow::bail!("give a budget: --minutes and/or --episodes");
        }
        let budget = self.budget.budget()?;
        let run = self.flags.train_args(config.is_some(), budget)?;
        Cluster::run(&ClusterPlan {
            run,
            config: config.map(Path::to_path_buf),
            actors: self.actors,
            listen: self.listen,
            envs: self.envs,
            batch: self.batch,
            tfm_threads: self.tfm_threads,
            tfm_workers: self.tfm_workers,
            token: self.token,
            read_token: hexgait_cli::read_token(self.read_token),
        })
    }
}
/// What a [`Cluster`] runs, as `hexgait up`'s flags or `hexgait run --actors` resolved them.
#[derive(derive_more::Debug, Clone)]
pub struct ClusterPlan {
    /// The run as `hexgait train` takes it (method, field, seeds, folder, resume, agent config).
    pub run: TrainJob,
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
    /// a fresh one ([`crate::token::fresh_token`]).
    #[debug("{}", hexgait_proto::client::redacted(token))]
    pub token: Option<String>,
    /// The read token (Status, Describe, Plan, the live view); `None`: a fresh one.
    #[debug("{}", hexgait_proto::client::redacted(read_token))]
    pub read_token: Option<String>,
}

/// The file in the run folder where a [`Cluster`] leaves its read token (mode 0600).
pub const READ_TOKEN_FILE: &str = "read-token";

/// The learner and the actors (and the TFM workers they share) of one run as processes of this
/// binary on this machine: [`Cluster::start`] starts them, [`Cluster::watch`] shows one progress
/// line and starts again a role that dies (the learner with `--resume`) until the budget or
/// Ctrl-C or SIGTERM, [`Cluster::stop`] stops the actors first (they deliver what they hold),
/// then the learner (it writes its checkpoint).
pub struct Cluster {
    run: TrainJob,
    learner: Role,
    actors: Vec<Role>,
    workers: Vec<Role>,
    /// Where the learner listens.
    addr: SocketAddr,
    /// The roles' write token (never written to disk).
    write: String,
    /// The read token (what `up` itself asks, Status, needs only reading).
    read: String,
    /// The live view's status, and its server.
    live: LiveStatus,
    _dashboard: Option<Dashboard>,
    /// Each worker's counters, for the live view.
    stats_dir: PathBuf,
}

impl Cluster {
    /// Starts, watches and stops the cluster of `plan`.
    pub fn run(plan: &ClusterPlan) -> Result<()> {
        let mut cluster = Self::start(plan)?;
        let rt = runtime()?;
        let watched = cluster.watch(&rt);
        cluster.stop(&rt);
        watched
    }

    /// Draws the tokens not given, binds the live view, starts the learner, learns its address,
    /// writes the read token to `RUN/read-token`, then starts the TFM workers and the actors.
    pub fn start(plan: &ClusterPlan) -> Result<Self> {
        let r = &plan.run;
        // Never an open learner: each token drawn here when not given; then both checked (a weak
        // one, or the same twice, is refused before anything starts).
        let write = match &plan.token {
            Some(t) => t.clone(),
            None => crate::token::fresh_token()?,
        };
        let read = match &plan.read_token {
            Some(t) => t.clone(),
            None => crate::token::fresh_token()?,
        };
        crate::token::usable_tokens(Some(&write), Some(&read))?;
        // Bound before any role starts: an address in use stops nothing half-started. The address
        // it prints carries the read token (`?token=`), never the write token.
        let (live, dashboard) = dashboard::start_live(
            r.dashboard,
            &r.out,
            ViewAccess {
                link: Some(read.clone()),
                ..ViewAccess::learner(Some(&write), Some(&read))
            },
        )?;
        let config = plan.config.as_deref();
        let mut learner = Role::new(
            "learner".into(),
            &LearnerArgs::for_cluster(RunFlags::of_run(r), plan.listen),
            config,
        );
        // The learner takes both tokens; actors push, so they get the write token only.
        learner.spawn(&RoleTokens {
            write: Some(&write),
            read: Some(&read),
        })?;
        let addr = learner_address(&mut learner)?;
        // Where a client on this machine finds the read token (`hexgait status`, `plan`): written
        // once the learner holds the run folder, so a second `up` on the folder (refused) leaves
        // it alone. The write token is written nowhere: only the roles have it.
        let token_file = r.out.join(READ_TOKEN_FILE);
        crate::token::write_private(&token_file, &read)?;
        // A restarted learner resumes its run on the same address.
        learner.set_flags(
            &LearnerArgs::for_cluster(RunFlags::of_run(r).resumed(), addr),
            config,
        );
        // This run's own worker group: two `up`s on one machine do not share workers.
        let group = format!("up-{}", std::process::id());
        let stats_dir = r.out.join("tfm-workers");
        if plan.tfm_workers > 0 {
            std::fs::create_dir_all(&stats_dir)
                .with_context(|| format!("creating {}", stats_dir.display()))?;
        }
        let mut workers = worker_roles(&group, plan.tfm_workers, None, Some(&stats_dir));
        for w in &mut workers {
            w.spawn(&RoleTokens::default())?;
        }
        let mut cluster = Self {
            run: r.clone(),
            learner,
            actors: Vec::new(),
            workers,
            addr,
            write,
            read,
            live,
            _dashboard: dashboard,
            stats_dir,
        };
        cluster.actors = (0..plan.actors)
            .map(|i| {
                let flags = actor_flags(plan, addr, &group, i);
                Role::new(flags.id.clone(), &flags, None)
            })
            .collect();
        let tokens = RoleTokens {
            write: Some(&cluster.write),
            read: None,
        };
        for act in &mut cluster.actors {
            act.spawn(&tokens)?;
        }
        errln!(
            "hexgait up: learner on {addr}, {} actors, {} TFM workers (group {group}); Ctrl-C stops (actors first, then the learner's checkpoint)",
            plan.actors, plan.tfm_workers
        );
        errln!(
            "hexgait up: the read token is in {f} (mode 0600): HEXGAIT_READ_TOKEN=$(cat {f}) hexgait status --server {addr}",
            f = token_file.display()
        );
        Ok(cluster)
    }

    /// Until the budget is spent, Ctrl-C or SIGTERM, or the learner has died too often: the
    /// progress line (and the live view) every look, a role that died started again.
    pub fn watch(&mut self, rt: &tokio::runtime::Runtime) -> Result<()> {
        let stop = Arc::new(AtomicBool::new(false));
        {
            let s = stop.clone();
            rt.spawn(async move {
                stop_signal().await;
                s.store(true, Ordering::SeqCst);
            });
        }
        let t0 = Instant::now();
        let bar = indicatif::ProgressBar::new_spinner();
        let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
        let mut last_line = Instant::now();
        let mut worker_rates: Vec<Rate> = self.workers.iter().map(|_| Rate::new()).collect();
        let result = loop {
            if stop.load(Ordering::SeqCst) {
                break Ok(());
            }
            if let Some(s) = rt.block_on(fetch_status(self.addr, Some(&self.read))) {
                let msg = self.progress(&s, &mut worker_rates);
                if tty {
                    bar.set_message(msg);
                    bar.tick();
                } else if last_line.elapsed().as_secs_f64() >= 10.0 {
                    last_line = Instant::now();
                    errln!("[{:>6.0} s] {msg}", t0.elapsed().as_secs_f64());
                }
                let b = &self.run.budget;
                let done_time = b.seconds.is_some_and(|b| t0.elapsed().as_secs_f64() >= b);
                let done_eps = b.episodes.is_some_and(|e| s.episodes >= e);
                if done_time || done_eps {
                    break Ok(());
                }
            }
            if let Err(e) = self.revive() {
                break Err(e);
            }
            std::thread::sleep(WATCH_EVERY);
        };
        bar.finish_and_clear();
        result
    }

    /// Sets the live view from the learner's status `s` and the workers' counters, and returns
    /// the progress line.
    fn progress(&mut self, s: &pb::StatusReply, rates: &mut [Rate]) -> String {
        let alive = self
            .actors
            .iter_mut()
            .map(|x| usize::from(x.alive()))
            .sum::<usize>();
        let workers_alive = self
            .workers
            .iter_mut()
            .map(|x| usize::from(x.alive()))
            .sum::<usize>();
        let mut v = dashboard::status_view(s, Some((workers_alive, self.workers.len())));
        let stats_dir = &self.stats_dir;
        let per_worker: Vec<serde_json::Value> = self
            .workers
            .iter_mut()
            .zip(rates)
            .enumerate()
            .map(|(i, (w, rate))| {
                let c: serde_json::Value =
                    std::fs::read_to_string(worker_stats_file(stats_dir, i as u32))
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
        dashboard::set_status(&self.live, v);
        format!(
            "ep {} | ASR(200) {:.0}% | {:.1} upd/s | {:.0} transitions/s | replay {} | policy v{} (lag {} updates) | actors {}/{} alive, {} connected | TFM workers {}/{} alive | restarts {}",
            s.episodes,
            100.0 * s.train_asr,
            s.updates_per_sec,
            s.transitions_per_sec,
            s.replay_size,
            s.policy_version,
            (s.updates + 1).saturating_sub(s.policy_version),
            alive,
            self.actors.len(),
            s.actors_connected,
            workers_alive,
            self.workers.len(),
            self.learner.restarts
                + self.actors.iter().map(|x| x.restarts).sum::<u32>()
                + self.workers.iter().map(|x| x.restarts).sum::<u32>(),
        )
    }

    /// Starts again what died: the learner at once (with `--resume`, at most
    /// [`LEARNER_LIVES`] times), an actor after its backoff, a worker at once.
    fn revive(&mut self) -> Result<()> {
        if !self.learner.alive() {
            if self.learner.restarts >= LEARNER_LIVES {
                anyhow::bail!("the learner died {LEARNER_LIVES} times; giving up");
            }
            self.learner.restarts += 1;
            errln!("hexgait up: the learner died; restarting it with --resume");
            let tokens = RoleTokens {
                write: Some(&self.write),
                read: Some(&self.read),
            };
            self.learner.spawn(&tokens)?;
            learner_address(&mut self.learner)?;
        }
        let tokens = RoleTokens {
            write: Some(&self.write),
            read: None,
        };
        for act in &mut self.actors {
            if !act.alive() {
                act.revive_after_backoff("hexgait up", &tokens)?;
            }
        }
        for w in &mut self.workers {
            w.revive_worker("hexgait up")?;
        }
        Ok(())
    }

    /// Stops the actors (SIGTERM to all, then up to 40 s each to deliver), the workers, then
    /// the learner (up to 60 s for its checkpoint).
    pub fn stop(&mut self, rt: &tokio::runtime::Runtime) {
        errln!("hexgait up: stopping the actors");
        for act in &mut self.actors {
            act.signal_term();
        }
        for act in &mut self.actors {
            act.stop(Duration::from_secs(40));
        }
        for w in &mut self.workers {
            w.stop(Duration::from_secs(5));
        }
        errln!("hexgait up: stopping the learner");
        self.learner.stop(Duration::from_secs(60));
        if let Some(s) = rt.block_on(fetch_status(self.addr, Some(&self.read))) {
            errln!("hexgait up: learner still answers after stop: {s:?}");
        }
        errln!("hexgait up: done; checkpoint in {}", self.run.out.display());
    }
}

/// The flags of actor `i` of the cluster of `plan` (its learner on `learner`, its TFM workers of
/// `group`): its spool in the run folder, the tokens in the environment.
fn actor_flags(plan: &ClusterPlan, learner: SocketAddr, group: &str, i: usize) -> ActorArgs {
    ActorArgs {
        learner: learner.to_string(),
        id: format!("actor-{i}"),
        envs: plan.envs,
        batch: plan.batch,
        max_unacked: DEFAULT_MAX_UNACKED,
        spool: plan.run.out.join("spool"),
        tfm_threads: plan.tfm_threads,
        tfm_workers: plan.tfm_workers,
        tfm_group: group.to_string(),
        ipc_root: None,
        spawn_tfm_workers: false,
        max_transitions: None,
        // Actor 0 plays the single-process trainer's streams, the others their own.
        stream_salt: Some(i as u64),
        token: None, // in the environment
        tls_ca: None,
        tls_domain: None,
    }
}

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
            errln!("{l}");
        }
    });
    line.split_whitespace()
        .find_map(|w| w.parse::<SocketAddr>().ok())
        .with_context(|| format!("the learner did not start: {line:?}"))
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
