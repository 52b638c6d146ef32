//! `hexgait serve` and `hexgait plan`: the `Planner` service on its own, and its client.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use serde_json::json;

use hexgait_core::astar::Plan;
use hexgait_core::game::EpisodeStart;
use hexgait_core::robot::{BodyPose, LEGS};
use hexgait_core::tfm::Stance;
use hexgait_core::ModelConfig;
use hexgait_learner::server::{self, ServerOptions, TlsIdentity};
use hexgait_learner::PlannerCore;
use hexgait_proto::client::{endpoint_for, ClientTls, TokenHeader};
use hexgait_proto::v1 as pb;
use hexgait_proto::wire::MAX_MESSAGE_BYTES;

use crate::{field, FieldSpec};

pub use crate::process::{runtime, stop_signal, watch_parent, PARENT_ENV};

/// `hexgait serve`: the checkpoint's policy behind the `Planner` service until Ctrl-C or SIGTERM.
/// Prints `listening on ADDR` (the real port when `listen` has port 0) once it accepts calls.
pub fn serve(
    checkpoint: &Path,
    listen: SocketAddr,
    token: Option<String>,
    tls: Option<TlsIdentity>,
    plan_limits: Option<(usize, usize)>,
) -> Result<()> {
    let core = PlannerCore::from_checkpoint(checkpoint)
        .with_context(|| format!("loading checkpoint {}", checkpoint.display()))?;
    let version = core.policy_version();
    let core = Arc::new(core);
    let rt = runtime()?;
    rt.block_on(async move {
        let (listener, addr) = server::bind(listen).await?;
        println!(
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
            tls,
            plan_limits,
        };
        server::serve_planner(listener, core, opts, stop_signal()).await?;
        eprintln!("hexgait serve: stopped");
        anyhow::Ok(())
    })
}

/// Options of `hexgait plan`.
#[derive(Debug, Clone)]
pub struct PlanArgs {
    /// Server address.
    pub server: String,
    /// The field.
    pub field: FieldSpec,
    /// Start (x, y) [m].
    pub start: (f64, f64),
    /// Target (x, y) [m].
    pub target: (f64, f64),
    /// Step limit.
    pub max_steps: Option<u32>,
    /// `stochastic` or `deterministic`.
    pub policy: String,
    /// Seed of the draws.
    pub policy_seed: u64,
    /// Candidate steps per step (`None`: the server's default, 1; 4 for `auto`).
    pub candidates: Option<u32>,
    /// `learned`, `astar-free`, `astar-tripod` or `auto`.
    pub method: String,
    /// Bearer token.
    pub token: Option<String>,
    /// Print JSON.
    pub json: bool,
    /// Draw the plan.
    pub svg: Option<PathBuf>,
    /// TLS to the server.
    pub tls: Option<ClientTls>,
}

/// Reads `--tls-cert` and `--tls-key` (both or neither).
pub fn tls_identity(cert: Option<&Path>, key: Option<&Path>) -> Result<Option<TlsIdentity>> {
    match (cert, key) {
        (None, None) => Ok(None),
        (Some(c), Some(k)) => Ok(Some(TlsIdentity {
            cert_pem: std::fs::read(c).with_context(|| format!("reading {}", c.display()))?,
            key_pem: std::fs::read(k).with_context(|| format!("reading {}", k.display()))?,
        })),
        _ => bail!("give both --tls-cert and --tls-key, or neither"),
    }
}

/// Reads `--tls-ca` (and `--tls-domain`).
pub fn client_tls(ca: Option<&Path>, domain: Option<String>) -> Result<Option<ClientTls>> {
    match ca {
        None if domain.is_some() => bail!("--tls-domain needs --tls-ca"),
        None => Ok(None),
        Some(p) => Ok(Some(ClientTls {
            ca_pem: std::fs::read(p).with_context(|| format!("reading {}", p.display()))?,
            domain,
        })),
    }
}

/// Parses `X,Y` in metres.
pub fn parse_xy(s: &str) -> std::result::Result<(f64, f64), String> {
    let parts: Vec<&str> = s.split(',').collect();
    let [x, y] = parts[..] else {
        return Err(format!("{s:?}: write X,Y in metres, e.g. 0.3,0.6"));
    };
    let f = |v: &str| {
        v.trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("{v:?} is not a finite number"))
    };
    Ok((f(x)?, f(y)?))
}

/// `hexgait plan`: asks a server for a plan, prints it (a line or JSON) and draws it.
pub fn plan(cfg: &ModelConfig, a: &PlanArgs) -> Result<()> {
    let mut req = pb::PlanRequest {
        start: Some(pb::Point2 {
            x: a.start.0,
            y: a.start.1,
        }),
        target: Some(pb::Point2 {
            x: a.target.0,
            y: a.target.1,
        }),
        max_steps: a.max_steps,
        policy: a.policy.clone(),
        policy_seed: a.policy_seed,
        candidates: a.candidates,
        method: a.method.clone(),
        ..Default::default()
    };
    let terrain = field(cfg, &a.field)?;
    if a.field.file.is_some() {
        req.field = terrain
            .piles()
            .iter()
            .map(|p| pb::Pile {
                x: p.top.x,
                y: p.top.y,
                z: p.top.z,
            })
            .collect();
    } else {
        req.env = a.field.env.to_string();
        req.piles = a.field.piles as u32;
        req.seed = a.field.seed;
    }
    let reply = runtime()?.block_on(request_plan(
        &a.server,
        a.token.as_deref(),
        a.tls.as_ref(),
        req,
    ))?;
    if let Some(p) = &a.svg {
        let (start, plan) = domain_plan(&reply, a.target)?;
        let robot = hexgait_core::robot::Robot::new(cfg.robot.clone())?;
        crate::draw::plan_svg(&terrain, &robot, &plan, &start, cfg.game.target_radius, p)?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&reply_json(&reply))?);
    } else {
        println!(
            "{} plan: {} steps ({} tried), {}, AES {:.3}, policy version {}",
            reply.method,
            reply.steps.len(),
            reply.steps_tried,
            if reply.success {
                "reached the target"
            } else {
                "did not reach the target"
            },
            reply.aes,
            reply.policy_version
        );
    }
    Ok(())
}

/// A channel to `server` (TLS with `tls`; 10 s to connect) and the interceptor that adds
/// `Authorization: Bearer TOKEN` to every call when a token is given.
async fn authorized(
    server: &str,
    token: Option<&str>,
    tls: Option<&ClientTls>,
) -> Result<(tonic::transport::Channel, TokenHeader)> {
    let channel = endpoint_for(server, tls)?
        .connect_timeout(std::time::Duration::from_secs(10))
        .connect()
        .await
        .with_context(|| format!("connecting to {server}"))?;
    Ok((channel, TokenHeader::new(token)?))
}

/// One `Plan` call (over TLS when `tls` is given).
pub async fn request_plan(
    server: &str,
    token: Option<&str>,
    tls: Option<&ClientTls>,
    req: pb::PlanRequest,
) -> Result<pb::PlanReply> {
    let (channel, auth) = authorized(server, token, tls).await?;
    let mut client = pb::planner_client::PlannerClient::with_interceptor(channel, auth)
        .max_decoding_message_size(MAX_MESSAGE_BYTES);
    match client.plan(req).await {
        Ok(r) => Ok(r.into_inner()),
        Err(s) => bail!(
            "the server refused the plan: {:?}: {}",
            s.code(),
            s.message()
        ),
    }
}

fn point(v: &Option<pb::Vec3>) -> nalgebra::Point3<f64> {
    v.as_ref().map_or(nalgebra::Point3::origin(), |v| {
        nalgebra::Point3::new(v.x, v.y, v.z)
    })
}

fn to_stance(
    com: &Option<pb::Vec3>,
    euler: &Option<pb::Euler>,
    feet: &[pb::Vec3],
) -> Result<Stance> {
    if feet.len() != LEGS {
        bail!("a stance has {} feet, expected {LEGS}", feet.len());
    }
    let e = euler.unwrap_or_default();
    let mut pose = BodyPose::level(point(com), e.yaw);
    pose.roll = e.roll;
    pose.pitch = e.pitch;
    Ok(Stance {
        pose,
        feet: std::array::from_fn(|i| point(&Some(feet[i]))),
    })
}

/// The reply as the domain's start and plan (for drawing and checking).
pub fn domain_plan(reply: &pb::PlanReply, target: (f64, f64)) -> Result<(EpisodeStart, Plan)> {
    let s = reply
        .start
        .as_ref()
        .context("the reply has no start stance")?;
    let first = to_stance(&s.com, &s.euler, &s.feet)?;
    let mut plan = Plan {
        stances: vec![first],
        phases: Vec::new(),
    };
    for st in &reply.steps {
        if st.phases.len() != LEGS {
            bail!("a step has {} phases, expected {LEGS}", st.phases.len());
        }
        plan.phases.push(std::array::from_fn(|i| {
            st.phases[i] == pb::Phase::Support as i32
        }));
        plan.stances.push(to_stance(&st.com, &st.euler, &st.feet)?);
    }
    Ok((
        EpisodeStart {
            stance: first,
            target: nalgebra::Point2::new(target.0, target.1),
        },
        plan,
    ))
}

fn reply_json(r: &pb::PlanReply) -> serde_json::Value {
    let v3 = |v: &Option<pb::Vec3>| v.as_ref().map(|v| [v.x, v.y, v.z]);
    let eu = |e: &Option<pb::Euler>| e.as_ref().map(|e| [e.roll, e.pitch, e.yaw]);
    let feet = |f: &[pb::Vec3]| f.iter().map(|v| [v.x, v.y, v.z]).collect::<Vec<_>>();
    json!({
        "method": r.method,
        "policy_version": r.policy_version,
        "success": r.success,
        "aes": r.aes,
        "steps_tried": r.steps_tried,
        "start": r.start.as_ref().map(|s| json!({
            "com": v3(&s.com), "euler": eu(&s.euler), "feet": feet(&s.feet),
        })),
        "steps": r.steps.iter().map(|s| json!({
            "phases": s.phases.iter().map(|p| if *p == pb::Phase::Support as i32 { "support" } else { "swing" }).collect::<Vec<_>>(),
            "com": v3(&s.com),
            "euler": eu(&s.euler),
            "feet": feet(&s.feet),
            "feasible": s.feasible,
        })).collect::<Vec<_>>(),
    })
}

/// Options of `hexgait learner`.
#[derive(Debug, Clone)]
pub struct LearnerArgs {
    /// The run (method, field, seed, folder, resume, agent config) as `hexgait train` takes it.
    pub run: crate::learn::TrainArgs,
    /// Address to listen on.
    pub listen: SocketAddr,
    /// Bearer token required from actors and clients.
    pub token: Option<String>,
    /// Stop after this many updates in total.
    pub max_updates: Option<u64>,
    /// Stop after this many minutes.
    pub minutes: Option<f64>,
    /// Updates between published policy versions.
    pub publish_every: u64,
    /// TLS identity (`None`: plain text).
    pub tls: Option<TlsIdentity>,
}

/// `hexgait learner`: the learner role until Ctrl-C, SIGTERM, or its budget; a checkpoint at the
/// end. Prints `listening on ADDR` once it accepts calls, and a status line every 10 s on stderr.
pub fn learner(model: &ModelConfig, a: &LearnerArgs) -> Result<()> {
    use hexgait_learner::learner::{LearnerOptions, LearnerProcess, Start};
    let r = &a.run;
    let start = if r.resume {
        let meta = hexgait_agents::train::read_checkpoint_meta(&r.out)
            .with_context(|| format!("resuming from {}", r.out.display()))?;
        crate::learn::check_resume_flags(&meta, model, r)?;
        Start::Resume
    } else {
        let terrain = Arc::new(field(model, &r.field)?);
        let family = r.field.family();
        if let Some(f) = &family {
            crate::learn::check_family_observes(model, f)?;
        }
        Start::New {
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
    // Bind first: a port in use must not leave a new run folder behind.
    let rt = runtime()?;
    let (listener, addr) = rt.block_on(server::bind(a.listen))?;
    let (live, _dashboard) = crate::dashboard::start_live(r.dashboard, &r.out, a.token.clone())?;
    let process = LearnerProcess::start(start, opts)
        .with_context(|| format!("starting the learner in {}", r.out.display()))?;
    let served = rt.block_on(async {
        let s = process.status();
        println!(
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
                crate::dashboard::set_status(&live, crate::dashboard::learner_status(&s, None));
                n += 1;
                if !n.is_multiple_of(10) {
                    continue;
                }
                eprintln!(
                    "learner: replay {} | updates {} ({:.1}/s, owed {:.0}) | transitions {} ({:.0}/s) | episodes {} | ASR(200) {:.0}% | policy v{} | actors {}",
                    s.replay_size, s.updates, s.updates_per_sec, s.owed_updates,
                    s.transitions_received, s.transitions_per_sec, s.episodes,
                    100.0 * s.train_asr, s.policy_version, s.actors_connected
                );
            }
        };
        let opts = ServerOptions {
            token: a.token.clone(),
            tls: a.tls.clone(),
            plan_limits: None,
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
                eprintln!("hexgait learner: connections still open after 15 s; closing anyway");
                Ok(())
            }
        }
    });
    let stopped = process.shutdown();
    served?;
    if let Err(why) = stopped {
        bail!("the learner stopped on a failure: {why}");
    }
    eprintln!(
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
        (Some(p), true) => worker_roles(&p.group, p.workers, p.ipc_root.as_deref(), None),
        (None, true) => bail!("--spawn-tfm-workers needs --tfm-workers N (N > 0)"),
        (_, false) => Vec::new(),
    };
    for w in &mut workers {
        w.spawn(None)?;
    }
    let done = Arc::new(AtomicBool::new(false));
    let supervisor = (!workers.is_empty()).then(|| {
        let done = done.clone();
        std::thread::spawn(move || {
            use std::sync::atomic::Ordering;
            while !done.load(Ordering::SeqCst) {
                for w in &mut workers {
                    if let Err(e) = w.revive_worker("actor") {
                        eprintln!("actor: {}: {e:#}", w.name);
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
                eprintln!(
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
    println!(
        "actor done: {} transitions made, {} acknowledged, {} duplicate batches, policy version {}",
        counters.transitions.load(O::Relaxed),
        counters.acknowledged.load(O::Relaxed),
        counters.duplicates.load(O::Relaxed),
        counters.policy_version.load(O::Relaxed)
    );
    Ok(())
}

/// Options of `hexgait up`.
#[derive(Debug, Clone)]
pub struct UpArgs {
    /// The run as `hexgait train` takes it (method, field, seeds, folder, resume, agent config).
    pub run: crate::learn::TrainArgs,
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
    /// Bearer token for the roles (passed in the environment, not on command lines).
    pub token: Option<String>,
}

/// One role process of `hexgait up`.
struct Role {
    name: String,
    args: Vec<String>,
    child: Option<std::process::Child>,
    restarts: u32,
}

impl Role {
    fn spawn(&mut self, token: Option<&str>) -> Result<()> {
        use std::os::unix::process::CommandExt;
        let exe = std::env::current_exe().context("finding the hexgait binary")?;
        let mut cmd = std::process::Command::new(exe);
        cmd.args(&self.args)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::inherit())
            // Its own process group: Ctrl-C reaches `up`, which stops the roles in order.
            .process_group(0);
        // If `up` dies without stopping its roles (SIGKILL), each stops as on SIGTERM
        // ([`watch_parent`]).
        cmd.env(PARENT_ENV, std::process::id().to_string());
        match token {
            Some(t) => cmd.env("HEXGAIT_TOKEN", t),
            None => cmd.env_remove("HEXGAIT_TOKEN"),
        };
        self.child = Some(
            cmd.spawn()
                .with_context(|| format!("starting the {}", self.name))?,
        );
        Ok(())
    }

    fn alive(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    /// Starts a TFM worker role again when it died, up to [`WORKER_RESTARTS`] times; after
    /// that it stays down (its actors go on with the other workers, or fail as unavailable).
    /// `who` starts the log lines.
    fn revive_worker(&mut self, who: &str) -> Result<()> {
        if self.child.is_none() || self.alive() {
            return Ok(());
        }
        if self.restarts >= WORKER_RESTARTS {
            eprintln!(
                "{who}: {} died {WORKER_RESTARTS} times; not starting it again",
                self.name
            );
            self.child = None;
            return Ok(());
        }
        self.restarts += 1;
        eprintln!("{who}: {} died; restarting it", self.name);
        self.spawn(None)
    }

    /// Sends SIGTERM.
    fn signal_term(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = std::process::Command::new("kill")
                .args(["-TERM", &c.id().to_string()])
                .status();
        }
    }

    /// SIGTERM, then wait up to `grace` (SIGKILL after).
    fn stop(&mut self, grace: std::time::Duration) {
        let Some(c) = self.child.as_mut() else {
            return;
        };
        let _ = std::process::Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status();
        let t0 = std::time::Instant::now();
        while matches!(c.try_wait(), Ok(None)) && t0.elapsed() < grace {
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = c.kill();
        let _ = c.wait();
    }
}

/// Restarts of one TFM worker before `up` or an actor leaves it down.
const WORKER_RESTARTS: u32 = 10;

/// Where TFM worker `i` writes its counters (`--stats`) under `dir`.
fn worker_stats_file(dir: &Path, i: u32) -> PathBuf {
    dir.join(format!("worker-{i}.json"))
}

/// TFM workers `0..n` of `group` as roles (`hexgait tfm-worker`), in the iceoryx2 folder
/// `ipc_root`, each writing its counters to `stats_dir/worker-K.json` when given.
fn worker_roles(
    group: &str,
    n: u32,
    ipc_root: Option<&Path>,
    stats_dir: Option<&Path>,
) -> Vec<Role> {
    (0..n)
        .map(|i| {
            let mut args: Vec<String> = vec![
                "tfm-worker".into(),
                "--group".into(),
                group.into(),
                "--id".into(),
                i.to_string(),
            ];
            if let Some(d) = stats_dir {
                args.extend([
                    "--stats".into(),
                    worker_stats_file(d, i).display().to_string(),
                ]);
            }
            if let Some(r) = ipc_root {
                args.extend(["--ipc-root".into(), r.display().to_string()]);
            }
            Role {
                name: format!("tfm-worker-{i}"),
                args,
                child: None,
                restarts: 0,
            }
        })
        .collect()
}

/// Reads the learner's first line (`listening on ADDR`) and returns the address.
fn learner_address(role: &mut Role) -> Result<String> {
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
            eprintln!("{l}");
        }
    });
    line.split_whitespace()
        .find(|w| w.parse::<SocketAddr>().is_ok())
        .map(str::to_string)
        .with_context(|| format!("the learner did not start: {line:?}"))
}

/// `hexgait up`: the learner and `--actors` actors as processes of this binary on this machine,
/// one progress line, a role that dies started again (the learner with `--resume`), Ctrl-C or
/// SIGTERM (or the budget) stops the actors first (they deliver what they hold), then the learner
/// (it writes its checkpoint).
pub fn up(a: &UpArgs) -> Result<()> {
    let r = &a.run;
    // Bound before any role starts: an address in use stops nothing half-started.
    let (live, _dashboard) = crate::dashboard::start_live(r.dashboard, &r.out, a.token.clone())?;
    let f = &r.field;
    let mut base = vec![
        "learner".to_string(),
        "--method".into(),
        r.method.name().into(),
        "--env".into(),
        if f.mixed {
            "mixed".to_string()
        } else {
            f.env.to_string()
        },
        "--piles".into(),
        f.piles.to_string(),
        "--seed".into(),
        r.seed.to_string(),
        "--field-seed".into(),
        f.seed.to_string(),
        "--out".into(),
        r.out.display().to_string(),
    ];
    if let Some(t) = &f.file {
        base.extend(["--terrain".into(), t.display().to_string()]);
    }
    if f.family().is_some() {
        base.extend(["--fields".into(), f.fields.to_string()]);
    }
    if let Some(c) = &a.config {
        base.extend(["--config".into(), c.display().to_string()]);
    }
    if let Some(o) = r.given.obs {
        base.extend(["--obs".into(), o.name().into()]);
    }
    if let Some(f) = r.given.foothold {
        base.extend(["--foothold".into(), f.name().into()]);
    }
    let mut first = base.clone();
    first.extend(["--listen".into(), a.listen.to_string()]);
    if r.resume {
        first.push("--resume".into());
    } else if let Some(p) = &r.agent {
        first.extend(["--agent-config".into(), p.display().to_string()]);
    }
    let mut learner = Role {
        name: "learner".into(),
        args: first,
        child: None,
        restarts: 0,
    };
    learner.spawn(a.token.as_deref())?;
    let addr = learner_address(&mut learner)?;
    // A restarted learner resumes its run on the same address.
    learner.args = base;
    learner
        .args
        .extend(["--listen".into(), addr.clone(), "--resume".into()]);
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
        w.spawn(None)?;
    }
    let mut actors: Vec<Role> = (0..a.actors)
        .map(|i| Role {
            name: format!("actor-{i}"),
            args: vec![
                "actor".into(),
                "--learner".into(),
                addr.clone(),
                "--id".into(),
                format!("actor-{i}"),
                "--spool".into(),
                r.out.join("spool").display().to_string(),
                "--envs".into(),
                a.envs.to_string(),
                "--batch".into(),
                a.batch.to_string(),
                "--tfm-threads".into(),
                a.tfm_threads.to_string(),
                "--tfm-workers".into(),
                a.tfm_workers.to_string(),
                "--tfm-group".into(),
                group.clone(),
                // Actor 0 plays the single-process trainer's streams, the others their own.
                "--stream-salt".into(),
                i.to_string(),
            ],
            child: None,
            restarts: 0,
        })
        .collect();
    for act in &mut actors {
        act.spawn(a.token.as_deref())?;
    }
    eprintln!(
        "hexgait up: learner on {addr}, {} actors, {} TFM workers (group {group}); Ctrl-C stops (actors first, then the learner's checkpoint)",
        a.actors, a.tfm_workers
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
        let s = rt.block_on(learner_status(&addr, a.token.as_deref()));
        let alive = actors
            .iter_mut()
            .map(|x| usize::from(x.alive()))
            .sum::<usize>();
        let workers_alive = workers
            .iter_mut()
            .map(|x| usize::from(x.alive()))
            .sum::<usize>();
        if let Some(s) = &s {
            let mut v = crate::dashboard::learner_status(s, Some((workers_alive, workers.len())));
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
                eprintln!("[{:>6.0} s] {msg}", t0.elapsed().as_secs_f64());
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
            eprintln!("hexgait up: the learner died; restarting it with --resume");
            learner.spawn(a.token.as_deref())?;
            if let Err(e) = learner_address(&mut learner) {
                result = Err(e);
                break;
            }
        }
        for act in &mut actors {
            if !act.alive() {
                act.restarts += 1;
                eprintln!("hexgait up: {} died; restarting it", act.name);
                act.spawn(a.token.as_deref())?;
            }
        }
        for w in &mut workers {
            w.revive_worker("hexgait up")?;
        }
        std::thread::sleep(std::time::Duration::from_millis(500));
    }
    bar.finish_and_clear();
    eprintln!("hexgait up: stopping the actors");
    for act in &mut actors {
        act.signal_term();
    }
    for act in &mut actors {
        act.stop(std::time::Duration::from_secs(40));
    }
    for w in &mut workers {
        w.stop(std::time::Duration::from_secs(5));
    }
    eprintln!("hexgait up: stopping the learner");
    learner.stop(std::time::Duration::from_secs(60));
    if let Some(s) = rt.block_on(learner_status(&addr, a.token.as_deref())) {
        eprintln!("hexgait up: learner still answers after stop: {s:?}");
    }
    eprintln!("hexgait up: done; checkpoint in {}", r.out.display());
    result
}

async fn learner_status(addr: &str, token: Option<&str>) -> Option<pb::StatusReply> {
    let never = std::sync::atomic::AtomicBool::new(true);
    let fut = async {
        let mut c = hexgait_actor::connect(addr, token, None, &never)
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

/// The learner's `Status` as JSON (`hexgait status --json`) or a few lines of text.
pub fn status(
    server: &str,
    token: Option<&str>,
    tls: Option<&ClientTls>,
    as_json: bool,
) -> Result<()> {
    let s = runtime()?.block_on(async {
        let (channel, auth) = authorized(server, token, tls).await?;
        let mut client = pb::learner_client::LearnerClient::with_interceptor(channel, auth);
        match client.status(pb::StatusRequest {}).await {
            Ok(r) => Ok(r.into_inner()),
            Err(s) => bail!("Status refused: {:?}: {}", s.code(), s.message()),
        }
    })?;
    let actors: Vec<serde_json::Value> = s
        .actors
        .iter()
        .map(|a| {
            json!({
                "actor_id": a.actor_id,
                "transitions": a.transitions,
                "policy_version": a.policy_version,
                "seconds_since_batch": a.seconds_since_batch,
                "connected": a.connected,
            })
        })
        .collect();
    let v = json!({
        "method": s.method,
        "updates": s.updates,
        "policy_version": s.policy_version,
        "transitions_received": s.transitions_received,
        "episodes": s.episodes,
        "replay_size": s.replay_size,
        "replay_capacity": s.replay_capacity,
        "actors_connected": s.actors_connected,
        "updates_per_sec": s.updates_per_sec,
        "transitions_per_sec": s.transitions_per_sec,
        "train_asr": s.train_asr,
        "train_aer": s.train_aer,
        "train_aes": s.train_aes,
        "actors": actors,
    });
    if as_json {
        println!("{v}");
    } else {
        println!(
            "{}: {} updates, policy {}, {} transitions received, replay {}/{}, {} actors connected",
            s.method,
            s.updates,
            s.policy_version,
            s.transitions_received,
            s.replay_size,
            s.replay_capacity,
            s.actors_connected
        );
        for a in &s.actors {
            println!(
                "  {}: {} transitions, policy {}, {}",
                a.actor_id,
                a.transitions,
                a.policy_version,
                if a.connected {
                    "connected"
                } else {
                    "not connected"
                }
            );
        }
    }
    Ok(())
}

/// Asks a server's `grpc.health.v1` service whether `service` ("" for the whole server) is
/// serving; Ok when it is (for container health checks: `hexgait health`).
pub fn health(server: &str, service: &str, tls: Option<&ClientTls>) -> Result<()> {
    use tonic_health::pb::health_check_response::ServingStatus;
    let status = runtime()?.block_on(async {
        let channel = endpoint_for(server, tls)?
            .connect_timeout(std::time::Duration::from_secs(5))
            .timeout(std::time::Duration::from_secs(5))
            .connect()
            .await
            .with_context(|| format!("connecting to {server}"))?;
        let mut client = tonic_health::pb::health_client::HealthClient::new(channel);
        let r = client
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.to_string(),
            })
            .await
            .map_err(|s| anyhow::anyhow!("health check: {:?}: {}", s.code(), s.message()))?;
        Ok::<_, anyhow::Error>(r.into_inner().status())
    })?;
    if status == ServingStatus::Serving {
        println!("{server}: SERVING");
        Ok(())
    } else {
        bail!("{server}: {}", status.as_str_name())
    }
}
