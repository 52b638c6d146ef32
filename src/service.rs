//! `hexgait serve` and `hexgait plan`: the `Planner` service on its own, and its client.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use serde_json::json;
use tonic::metadata::MetadataValue;
use tonic::transport::Channel;

use hexgait_core::astar::Plan;
use hexgait_core::game::EpisodeStart;
use hexgait_core::robot::{BodyPose, LEGS};
use hexgait_core::tfm::Stance;
use hexgait_core::ModelConfig;
use hexgait_learner::server::{self, ServerOptions, MAX_MESSAGE_BYTES};
use hexgait_learner::PlannerCore;
use hexgait_proto::v1 as pb;

use crate::{field, FieldSpec};

/// A multi-threaded tokio runtime for a command.
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

/// Resolves when the process gets Ctrl-C or SIGTERM.
pub async fn stop_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

/// `hexgait serve`: the checkpoint's policy behind the `Planner` service until Ctrl-C or SIGTERM.
/// Prints `listening on ADDR` (the real port when `listen` has port 0) once it accepts calls.
pub fn serve(checkpoint: &Path, listen: SocketAddr, token: Option<String>) -> Result<()> {
    let core = PlannerCore::from_checkpoint(checkpoint)
        .with_context(|| format!("loading checkpoint {}", checkpoint.display()))?;
    let version = core.policy_version();
    let core = Arc::new(core);
    let rt = runtime()?;
    rt.block_on(async move {
        let (listener, addr) = server::bind(listen).await?;
        println!(
            "hexgait serve: listening on {addr} (checkpoint {}, policy version {version}{})",
            checkpoint.display(),
            if token.is_some() {
                ", token required"
            } else {
                ""
            }
        );
        use std::io::Write;
        std::io::stdout().flush().ok();
        server::serve_planner(listener, core, ServerOptions { token }, stop_signal()).await?;
        eprintln!("hexgait serve: stopped");
        anyhow::Ok(())
    })
}

pub use hexgait_learner::server::endpoint;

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
    /// Bearer token.
    pub token: Option<String>,
    /// Print JSON.
    pub json: bool,
    /// Draw the plan.
    pub svg: Option<PathBuf>,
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
    let reply = runtime()?.block_on(request_plan(&a.server, a.token.as_deref(), req))?;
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

/// One `Plan` call.
pub async fn request_plan(
    server: &str,
    token: Option<&str>,
    req: pb::PlanRequest,
) -> Result<pb::PlanReply> {
    let channel = Channel::from_shared(endpoint(server))
        .with_context(|| format!("bad server address {server:?}"))?
        .connect()
        .await
        .with_context(|| format!("connecting to {server}"))?;
    let auth: Option<MetadataValue<_>> = token
        .map(|t| format!("Bearer {t}").parse())
        .transpose()
        .context("the token must be printable ASCII")?;
    let mut client = pb::planner_client::PlannerClient::with_interceptor(
        channel,
        move |mut r: tonic::Request<()>| {
            if let Some(a) = &auth {
                r.metadata_mut().insert("authorization", a.clone());
            }
            Ok(r)
        },
    )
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
        Start::New {
            method: r.method,
            model: model.clone(),
            agent: crate::learn::load_agent_config(r.agent.as_deref())?,
            terrain,
            seed: r.seed,
        }
    };
    let mut opts = LearnerOptions::new(&r.out);
    opts.max_updates = a.max_updates;
    opts.publish_every = a.publish_every.max(1);
    let process = LearnerProcess::start(start, opts)
        .with_context(|| format!("starting the learner in {}", r.out.display()))?;
    let rt = runtime()?;
    let served = rt.block_on(async {
        let (listener, addr) = server::bind(a.listen).await?;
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
            let mut tick = tokio::time::interval(std::time::Duration::from_secs(10));
            tick.tick().await;
            loop {
                tick.tick().await;
                let s = process.status();
                eprintln!(
                    "learner: replay {} | updates {} ({:.1}/s, owed {:.0}) | transitions {} ({:.0}/s) | episodes {} | ASR(200) {:.0}% | policy v{} | actors {}",
                    s.replay_size, s.updates, s.updates_per_sec, s.owed_updates,
                    s.transitions_received, s.transitions_per_sec, s.episodes,
                    100.0 * s.train_asr, s.policy_version, s.actors_connected
                );
            }
        };
        let serve = server::serve_learner(listener, &process, ServerOptions { token: a.token.clone() }, async {
            let _ = stop_rx.await;
        });
        tokio::pin!(serve);
        tokio::select! {
            r = &mut serve => return r.map_err(anyhow::Error::from),
            _ = stop => {},
            _ = report => {},
        }
        let _ = stop_tx.send(());
        serve.await.map_err(anyhow::Error::from)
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
/// or `--max-transitions`; then delivers what is spooled (up to 30 s).
pub fn actor(opts: hexgait_learner::actor::ActorOptions) -> Result<()> {
    use hexgait_learner::actor::{run_actor, ActorCounters};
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
