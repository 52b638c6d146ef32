//! The commands that ask a running learner or `hexgait serve` something over gRPC: `hexgait plan`,
//! `hexgait status` and `hexgait health`, and what they share (the channel, the token, TLS).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde_json::json;

use hexgait_core::ModelConfig;
use hexgait_proto::client::{endpoint_for, ClientTls, TokenHeader};
use hexgait_proto::v1 as pb;
use hexgait_proto::wire::MAX_MESSAGE_BYTES;

use crate::process::runtime;
use crate::{field, FieldSpec};

/// Options of `hexgait plan`.
#[derive(derive_more::Debug, Clone)]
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
    /// Candidate steps per step (`None`: the server's default, 1).
    pub candidates: Option<u32>,
    /// `learned`, `search`, `astar-free`, `astar-tripod` or `auto`.
    pub method: String,
    /// `search`'s node budget (`None`: the server's default).
    pub search_expansions: Option<u32>,
    /// `search`'s steps asked of the policy a node (`None`: the server's default).
    pub search_samples: Option<u32>,
    /// `search`'s deadline [ms].
    pub deadline_ms: Option<u32>,
    /// Bearer token.
    #[debug("{}", hexgait_proto::client::redacted(token))]
    pub token: Option<String>,
    /// Print JSON.
    pub json: bool,
    /// Draw the plan.
    pub svg: Option<PathBuf>,
    /// TLS to the server.
    pub tls: Option<ClientTls>,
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
        search_expansions: a.search_expansions,
        search_samples: a.search_samples,
        deadline_ms: a.deadline_ms,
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
        let (start, plan) =
            hexgait_proto::plan::decode(&reply, a.target).map_err(anyhow::Error::msg)?;
        let robot = hexgait_core::robot::Robot::new(cfg.robot.clone())?;
        crate::draw::plan_svg(&terrain, &robot, &plan, &start, cfg.game.target_radius, p)?;
    }
    if a.json {
        crate::outln!("{}", serde_json::to_string(&reply_json(&reply))?);
    } else {
        crate::outln!(
            "{} plan: {} steps ({} tried), {}, AES {:.3}, policy version {}, {} TFM solves, {:.1} ms",
            reply.method,
            reply.steps.len(),
            reply.steps_tried,
            if reply.success {
                "reached the target"
            } else {
                "did not reach the target"
            },
            reply.aes,
            reply.policy_version,
            reply.tfm_solves,
            reply.plan_ms
        );
        if !reply.search_stop.is_empty() {
            crate::outln!(
                "search: {} nodes expanded, stopped: {}",
                reply.search_expansions,
                reply.search_stop
            );
        }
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
        "tfm_solves": r.tfm_solves,
        "plan_ms": r.plan_ms,
        "search_stop": (!r.search_stop.is_empty()).then_some(&r.search_stop),
        "search_expansions": (!r.search_stop.is_empty()).then_some(r.search_expansions),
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
                printable(&a.actor_id),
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

/// `s` safe to print on a terminal: control characters (an escape sequence in an actor id a
/// client chose) escaped as Rust does (`\u{1b}`), the rest as it is.
pub fn printable(s: &str) -> String {
    s.escape_debug().to_string()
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_actor_id_with_terminal_escapes_prints_escaped() {
        assert_eq!(printable("actor-1"), "actor-1");
        let shown = printable("a\u{1b}[2J\u{7}b\n");
        assert!(!shown.chars().any(char::is_control), "{shown:?}");
        assert_eq!(shown, "a\\u{1b}[2J\\u{7}b\\n");
    }
}
