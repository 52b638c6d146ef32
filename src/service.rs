//! The roles' shells: `hexgait learner`, `actor` and `serve`, and their clients `status`,
//! `health` and `plan`. `hexgait up`, which runs the roles as processes, is [`crate::supervisor`].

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

use crate::token::usable_tokens;
use crate::{field, FieldSpec};

pub use crate::process::{runtime, stop_signal, watch_parent, PARENT_ENV};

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
        };
        server::serve_planner(listener, core, opts, stop_signal()).await?;
        crate::errln!("hexgait serve: stopped");
        anyhow::Ok(())
    })
}

/// Options of `hexgait plan`.
#[derive(Debug, Clone)]
pub struct PlanQuery {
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

/// Reads `--tls-ca` (and `--tls-domain`); a file with no PEM certificate in it is refused.
pub fn client_tls(ca: Option<&Path>, domain: Option<String>) -> Result<Option<ClientTls>> {
    match ca {
        None if domain.is_some() => bail!("--tls-domain needs --tls-ca"),
        None => Ok(None),
        Some(p) => {
            let ca_pem =
                std::fs::read(p).with_context(|| format!("reading --tls-ca {}", p.display()))?;
            if !ca_pem
                .windows(CERT_PEM.len())
                .any(|w| w == CERT_PEM.as_bytes())
            {
                bail!(
                    "--tls-ca {}: no PEM certificate in it ({CERT_PEM}...)",
                    p.display()
                );
            }
            Ok(Some(ClientTls { ca_pem, domain }))
        }
    }
}

/// How a PEM certificate begins.
const CERT_PEM: &str = "-----BEGIN CERTIFICATE-----";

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
pub fn plan(cfg: &ModelConfig, a: &PlanQuery) -> Result<()> {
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
        crate::outln!("{}", serde_json::to_string(&reply_json(&reply))?);
    } else {
        crate::outln!(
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

/// The learner role as `hexgait learner` resolved its flags ([`crate::commands::learner::LearnerArgs`]).
#[derive(Debug, Clone)]
pub struct LearnerRole {
    /// The run (method, field, seed, folder, resume, agent config) as `hexgait train` takes it.
    pub run: crate::learn::TrainJob,
    /// Address to listen on.
    pub listen: SocketAddr,
    /// Bearer token required from actors and clients: the write token.
    pub token: Option<String>,
    /// The read token (Status, Describe, Plan, the live view).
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
    // Bind first: a port in use must not leave a new run folder behind.
    let rt = runtime()?;
    let (listener, addr) = rt.block_on(server::bind(a.listen))?;
    let (live, _dashboard) = crate::dashboard::start_live(
        r.dashboard,
        &r.out,
        crate::dashboard::ViewAccess {
            tokens: a.token.iter().chain(&a.read_token).cloned().collect(),
            link: None,
        },
    )?;
    let process = LearnerProcess::start(start, opts)
        .with_context(|| format!("starting the learner in {}", r.out.display()))?;
    let served = rt.block_on(async {
        let s = process.status();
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
                crate::dashboard::set_status(&live, crate::dashboard::learner_status(&s, None));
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
        crate::outln!("{v}");
    } else {
        crate::outln!(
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
            crate::outln!(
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
        crate::outln!("{server}: SERVING");
        Ok(())
    } else {
        bail!("{server}: {}", status.as_str_name())
    }
}
