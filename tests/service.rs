//! `hexgait serve` as a real process on 127.0.0.1 (port 0), asked over real gRPC: plans the TFM
//! accepts when checked again here, a status code for each kind of bad request, the token, 32
//! concurrent clients, health checking and reflection.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;

use hexgait_core::tfm::{GaitMode, Transition};
use hexgait_core::ModelConfig;
use hexgait_proto::v1 as pb;
use nalgebra::Vector3;
use tonic::Code;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_hexgait")
}

/// A tiny Hybrid-MASAC checkpoint, trained once for every test of this file.
fn checkpoint() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        // Under cargo's own scratch folder of this target, not /tmp: the static is never
        // dropped, so the folder stays for the next run, which starts it afresh.
        let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("hexgait-service");
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let agent = root.join("agent.json");
        std::fs::write(
            &agent,
            r#"{"sac": {"hidden": 16, "features": 8, "attention": 4, "batch_size": 32},
                "train": {"envs": 2, "warmup": 64, "update_ratio": 0.5, "buffer_size": 10000,
                          "torch_threads": 1, "tfm_threads": 1}}"#,
        )
        .unwrap();
        let run = root.join("run");
        let o = Command::new(bin())
            .args(["train", "--env", "e1", "--piles", "300", "--episodes", "2"])
            .args(["--no-eval", "--out", run.to_str().unwrap()])
            .args(["--agent-config", agent.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        run
    })
}

/// A running `hexgait serve`, killed on drop.
struct Server {
    child: Child,
    addr: String,
}

impl Server {
    fn start(token: Option<&str>) -> Self {
        Self::start_with(token, &[])
    }

    fn start_with(token: Option<&str>, extra: &[&str]) -> Self {
        Self::serving(Some(checkpoint()), token, extra)
    }

    /// `hexgait serve` with no `--checkpoint`: the committed general policy,
    /// `policies/default/`, which unlike the tiny test policy walks somewhere.
    fn start_default_policy() -> Self {
        Self::serving(None, None, &[])
    }

    fn serving(policy: Option<&Path>, token: Option<&str>, extra: &[&str]) -> Self {
        let mut cmd = Command::new(bin());
        cmd.arg("serve");
        if let Some(p) = policy {
            cmd.args(["--checkpoint", p.to_str().unwrap()]);
        }
        cmd.args(["--listen", "127.0.0.1:0"])
            .env_remove("HEXGAIT_POLICY")
            .env_remove("HEXGAIT_TOKEN")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        if let Some(t) = token {
            cmd.args(["--token", t]);
        }
        cmd.args(extra);
        let mut child = cmd.spawn().unwrap();
        let addr = common::listening_address(&mut child);
        Self { child, addr }
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

use common::rt;

async fn client(addr: &str) -> pb::planner_client::PlannerClient<tonic::transport::Channel> {
    pb::planner_client::PlannerClient::connect(format!("http://{addr}"))
        .await
        .unwrap()
}

fn good_request() -> pb::PlanRequest {
    pb::PlanRequest {
        env: "e1".into(),
        piles: 300,
        seed: 1,
        start: Some(pb::Point2 { x: 0.3, y: 0.3 }),
        target: Some(pb::Point2 { x: 0.8, y: 0.8 }),
        max_steps: Some(40),
        policy_seed: 3,
        ..Default::default()
    }
}

/// One plan from the server at `addr`; panics on an error status. Its `plan_ms` (a measured
/// time, not part of the plan) is checked to be positive and then set to 0, so that plans
/// compare whole.
fn plan(addr: &str, req: pb::PlanRequest) -> pb::PlanReply {
    let r = rt().block_on(async { client(addr).await.plan(req).await.unwrap().into_inner() });
    assert!(r.plan_ms > 0.0, "{r:?}");
    pb::PlanReply { plan_ms: 0.0, ..r }
}

#[test]
fn a_plan_on_a_generated_field_is_accepted_step_by_step_by_the_tfm_checked_from_outside() {
    let server = Server::start(None);
    let reply = plan(&server.addr, good_request());
    assert_eq!(reply.method, "hybrid-masac");
    assert!(reply.policy_version > 0);
    assert!(reply.steps_tried >= 1 && reply.steps_tried <= 40);
    assert!(!reply.steps.is_empty(), "the policy took no feasible step");
    let (start, _) = hexgait_proto::plan::decode(&reply, (0.8, 0.8)).unwrap();
    let s = start.stance.pose.position;
    assert!(
        (s.x - 0.3).abs() < 0.05 && (s.y - 0.3).abs() < 0.05,
        "{s:?}"
    );
    every_step_passes_the_tfm_from_outside(&reply);
    // The same request with the same seed gives the same plan.
    assert_eq!(plan(&server.addr, good_request()), reply);
}

/// Checks every step of `reply`'s plan with a TFM of this process.
fn every_step_passes_the_tfm_from_outside(reply: &pb::PlanReply) {
    let (_, plan) = hexgait_proto::plan::decode(reply, (0.8, 0.8)).unwrap();
    let tfm = ModelConfig::default().build_tfm(GaitMode::Free).unwrap();
    for (k, support) in plan.phases.iter().enumerate() {
        let t = Transition {
            from: plan.stances[k],
            to: plan.stances[k + 1],
            support: *support,
            normals: [Vector3::z(); 6],
        };
        let v = tfm.check(&t).unwrap();
        assert!(v.feasible, "step {k} is not feasible: {v:?}");
        assert!(reply.steps[k].feasible);
    }
}

#[test]
fn a_plan_with_candidate_steps_passes_the_tfm_from_outside_and_accepts_a_larger_share_of_its_steps()
{
    let server = Server::start(None);
    let ask = |candidates: Option<u32>| {
        plan(
            &server.addr,
            pb::PlanRequest {
                candidates,
                ..good_request()
            },
        )
    };
    let one = ask(None);
    let eight = ask(Some(8));
    every_step_passes_the_tfm_from_outside(&eight);
    assert_eq!(eight, ask(Some(8)), "the same seed must give the same plan");
    // Eight tries a step refuse fewer steps than one: a larger share of the steps tried moves.
    let share = |r: &pb::PlanReply| r.steps.len() as f64 / f64::from(r.steps_tried.max(1));
    assert!(
        share(&one) < 1.0,
        "the plan with one try a step must have a refused step to compare: {one:?}"
    );
    assert!(
        share(&eight) > share(&one),
        "accepted {}/{} with 8 candidates, {}/{} with 1",
        eight.steps.len(),
        eight.steps_tried,
        one.steps.len(),
        one.steps_tried
    );
}

#[test]
fn a_star_plans_pass_the_tfm_from_outside_and_name_their_planner() {
    let server = Server::start(None);
    let ask = |method: &str| {
        plan(
            &server.addr,
            pb::PlanRequest {
                method: method.into(),
                ..good_request()
            },
        )
    };
    let free = ask("astar-free");
    assert_eq!(free.method, "astar-free");
    assert!(
        free.success,
        "A*-Free crosses E1/300 from (0.3, 0.3) to (0.8, 0.8)"
    );
    assert_eq!(free.steps.len() as u32, free.steps_tried);
    every_step_passes_the_tfm_from_outside(&free);
    let tripod = ask("astar-tripod");
    assert_eq!(tripod.method, "astar-tripod");
    // A tripod plan alternates the two tripods: three legs swing in every step.
    for s in &tripod.steps {
        let swing = s
            .phases
            .iter()
            .filter(|p| **p == pb::Phase::Swing as i32)
            .count();
        assert_eq!(swing, 3, "{s:?}");
    }
    assert_eq!(ask("astar-free"), free, "A* is deterministic");
}

#[test]
fn a_search_plan_passes_the_tfm_from_outside_keeps_its_budget_and_repeats_with_its_seed() {
    let server = Server::start_default_policy();
    let ask = |seed: u64, expansions: Option<u32>| {
        plan(
            &server.addr,
            pb::PlanRequest {
                method: "search".into(),
                policy_seed: seed,
                search_expansions: expansions,
                ..good_request()
            },
        )
    };
    let mut reached = 0;
    for seed in 0..3 {
        let r = ask(seed, None);
        assert_eq!(r.method, "search");
        assert!(
            r.search_expansions >= 1 && r.search_expansions <= 300,
            "{r:?}"
        );
        assert!(
            ["reached", "exhausted", "budget"].contains(&r.search_stop.as_str()),
            "{r:?}"
        );
        assert_eq!(r.success, r.search_stop == "reached");
        assert!(r.steps.len() <= 40, "within max_steps");
        assert!(r.tfm_solves > 0);
        every_step_passes_the_tfm_from_outside(&r);
        assert_eq!(
            ask(seed, None),
            r,
            "seed {seed}: the same seed, the same plan"
        );
        reached += usize::from(r.success);
    }
    // The general policy's proposals, searched, reach the target on this flat field.
    assert!(reached > 0, "no search reached the target");
    // A budget of 2 nodes is kept.
    let small = ask(0, Some(2));
    assert!(small.search_expansions <= 2, "{small:?}");
    every_step_passes_the_tfm_from_outside(&small);
}

#[test]
fn an_auto_plan_is_the_searchs_when_it_arrives_and_a_star_frees_when_it_does_not() {
    let server = Server::start_default_policy();
    // With a budget of one node the search cannot arrive; with the default it mostly does.
    let mut fell_back = 0;
    let mut arrived = 0;
    for (seed, budget) in [(0, Some(1)), (1, Some(1)), (0, None), (1, None)] {
        let req = pb::PlanRequest {
            policy_seed: seed,
            search_expansions: budget,
            ..good_request()
        };
        let searched = plan(
            &server.addr,
            pb::PlanRequest {
                method: "search".into(),
                ..req.clone()
            },
        );
        let auto = plan(
            &server.addr,
            pb::PlanRequest {
                method: "auto".into(),
                ..req.clone()
            },
        );
        if searched.success {
            assert_eq!(auto, searched, "seed {seed}: the search arrived");
            arrived += 1;
        } else {
            let free = plan(
                &server.addr,
                pb::PlanRequest {
                    method: "astar-free".into(),
                    search_expansions: None,
                    ..req
                },
            );
            assert!(free.success);
            // Its cost is both planners': the search's, then A*-Free's.
            assert_eq!(
                auto.tfm_solves,
                searched.tfm_solves + free.tfm_solves,
                "seed {seed}"
            );
            assert_eq!(auto.search_stop, searched.search_stop);
            assert_eq!(
                pb::PlanReply {
                    tfm_solves: 0,
                    search_stop: String::new(),
                    search_expansions: 0,
                    ..auto
                },
                pb::PlanReply {
                    tfm_solves: 0,
                    ..free
                },
                "seed {seed}: A*-Free's plan, from the same start"
            );
            fell_back += 1;
        }
    }
    assert!(fell_back > 0, "a one-node search must fall back");
    assert!(arrived > 0, "a default search must arrive once");
}

#[test]
fn a_policy_export_is_served_as_its_checkpoint_is_and_is_far_smaller() {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("hexgait-export");
    let _ = std::fs::remove_dir_all(&dir);
    let o = Command::new(bin())
        .args(["export", "--checkpoint", checkpoint().to_str().unwrap()])
        .args(["--weights", "current", "--out", dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("policy.json")).unwrap()).unwrap();
    assert_eq!(meta["method"], "hybrid-masac");
    assert_eq!(meta["weights"], "current");
    let exported = std::fs::metadata(dir.join("policy.ot")).unwrap().len();
    let ckpt: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(checkpoint().join("checkpoint.json")).unwrap(),
    )
    .unwrap();
    let full = std::fs::metadata(checkpoint().join(ckpt["weights"].as_str().unwrap()))
        .unwrap()
        .len();
    assert!(
        exported * 4 < full,
        "the export ({exported} B) holds the policy alone, the checkpoint {full} B"
    );
    // The current weights of the checkpoint, served from either folder: the same plans.
    let from_checkpoint = plan(&Server::start(None).addr, good_request());
    let mut cmd = Command::new(bin());
    cmd.args(["serve", "--checkpoint", dir.to_str().unwrap()])
        .args(["--listen", "127.0.0.1:0"])
        .env_remove("HEXGAIT_TOKEN")
        .stdout(Stdio::piped());
    let mut child = cmd.spawn().unwrap();
    let addr = common::listening_address(&mut child);
    let from_export = plan(&addr, good_request());
    let _ = child.kill();
    let _ = child.wait();
    assert_eq!(from_export, from_checkpoint);
    // `hexgait eval --fields` plays an export as it plays the checkpoint's same weights, and
    // refuses weights the export does not hold.
    let eval_fields = |from: &Path, weights: &str| {
        Command::new(bin())
            .args(["eval", "--checkpoint", from.to_str().unwrap()])
            .args([
                "--weights",
                weights,
                "--fields",
                "1",
                "--field-seed",
                "30001",
            ])
            .args(["--pairs", "2", "--no-astar", "--json"])
            .output()
            .unwrap()
    };
    let of = |o: &std::process::Output| -> serde_json::Value {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let mut v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        // What was measured (times) and how it was asked (the command) differ; the rest must not.
        let o = v.as_object_mut().unwrap();
        for k in ["seconds", "checkpoint", "costs", "provenance"] {
            o.remove(k);
        }
        for f in o["fields"].as_array_mut().unwrap() {
            f.as_object_mut().unwrap().remove("costs");
        }
        v
    };
    assert_eq!(
        of(&eval_fields(&dir, "current")),
        of(&eval_fields(checkpoint(), "current"))
    );
    let refused = eval_fields(&dir, "slow-averaged");
    assert!(!refused.status.success());
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("an export of the current weights alone"),
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );
    // A damaged export is an error at start, not a server that plans with other weights.
    std::fs::write(dir.join("policy.ot"), b"not tensors").unwrap();
    let o = Command::new(bin())
        .args(["serve", "--checkpoint", dir.to_str().unwrap()])
        .args(["--listen", "127.0.0.1:0"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("policy.ot"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn each_kind_of_bad_plan_request_gets_its_status_and_the_server_stays_up() {
    let mut server = Server::start(None);
    let pile = |x, y| pb::Pile { x, y, z: 0.0 };
    let cases: Vec<(&str, pb::PlanRequest, &str)> = vec![
        (
            "unknown env",
            pb::PlanRequest {
                env: "e9".into(),
                ..good_request()
            },
            "env",
        ),
        (
            "no piles",
            pb::PlanRequest {
                piles: 0,
                ..good_request()
            },
            "piles",
        ),
        (
            "too many piles",
            pb::PlanRequest {
                piles: 6000,
                ..good_request()
            },
            "piles",
        ),
        (
            "a pile that is not finite",
            pb::PlanRequest {
                field: vec![pile(0.5, 0.5), pile(f64::NAN, 0.2)],
                ..good_request()
            },
            "not finite",
        ),
        (
            "a pile off the field",
            pb::PlanRequest {
                field: vec![pile(0.5, 0.5), pile(3.0, 0.2)],
                ..good_request()
            },
            "off the field",
        ),
        (
            "piles closer than the spacing",
            pb::PlanRequest {
                field: vec![pile(0.5, 0.5), pile(0.501, 0.5)],
                ..good_request()
            },
            "minimum spacing",
        ),
        (
            "too large a field",
            pb::PlanRequest {
                field: (0..5001).map(|i| pile(i as f64 * 1e-4, 0.0)).collect(),
                ..good_request()
            },
            "at most",
        ),
        (
            "no start",
            pb::PlanRequest {
                start: None,
                ..good_request()
            },
            "start is missing",
        ),
        (
            "a start that is not finite",
            pb::PlanRequest {
                start: Some(pb::Point2 {
                    x: f64::INFINITY,
                    y: 0.3,
                }),
                ..good_request()
            },
            "not finite",
        ),
        (
            "a target off the field",
            pb::PlanRequest {
                target: Some(pb::Point2 { x: 0.8, y: -0.1 }),
                ..good_request()
            },
            "off the field",
        ),
        (
            "zero steps",
            pb::PlanRequest {
                max_steps: Some(0),
                ..good_request()
            },
            "max_steps",
        ),
        (
            "too many steps",
            pb::PlanRequest {
                max_steps: Some(100_000),
                ..good_request()
            },
            "max_steps",
        ),
        (
            "unknown policy",
            pb::PlanRequest {
                policy: "greedy".into(),
                ..good_request()
            },
            "policy",
        ),
        (
            "zero candidates",
            pb::PlanRequest {
                candidates: Some(0),
                ..good_request()
            },
            "candidates",
        ),
        (
            "too many candidates",
            pb::PlanRequest {
                candidates: Some(65),
                ..good_request()
            },
            "candidates",
        ),
        (
            "more solves than a plan may ask for",
            pb::PlanRequest {
                max_steps: Some(1000),
                candidates: Some(17),
                ..good_request()
            },
            "TFM solves",
        ),
        (
            "candidates with the deterministic policy",
            pb::PlanRequest {
                candidates: Some(4),
                policy: "deterministic".into(),
                ..good_request()
            },
            "stochastic",
        ),
        (
            "a search budget of zero",
            pb::PlanRequest {
                method: "search".into(),
                search_expansions: Some(0),
                ..good_request()
            },
            "search.max_expansions",
        ),
        (
            "no samples a node",
            pb::PlanRequest {
                method: "search".into(),
                search_samples: Some(0),
                ..good_request()
            },
            "search.samples",
        ),
        (
            "more search proposals than a plan may ask for",
            pb::PlanRequest {
                method: "auto".into(),
                search_expansions: Some(100_000),
                search_samples: Some(64),
                ..good_request()
            },
            "proposals",
        ),
        (
            "a deadline of zero",
            pb::PlanRequest {
                method: "search".into(),
                deadline_ms: Some(0),
                ..good_request()
            },
            "deadline_ms",
        ),
        (
            "a search setting for the learned planner",
            pb::PlanRequest {
                search_samples: Some(8),
                ..good_request()
            },
            "for the methods search and auto",
        ),
        (
            "candidates for a search",
            pb::PlanRequest {
                method: "search".into(),
                candidates: Some(4),
                ..good_request()
            },
            "candidates is for the method learned",
        ),
        (
            "an unknown planner",
            pb::PlanRequest {
                method: "dijkstra".into(),
                ..good_request()
            },
            "unknown method",
        ),
        (
            "a start where no stance stands",
            pb::PlanRequest {
                field: vec![pile(0.3, 0.3)],
                ..good_request()
            },
            "no stance",
        ),
    ];
    rt().block_on(async {
        let mut c = client(&server.addr).await;
        for (what, req, says) in cases {
            let err = c.plan(req).await.expect_err(what);
            assert_eq!(err.code(), Code::InvalidArgument, "{what}: {err:?}");
            assert!(err.message().contains(says), "{what}: {:?}", err.message());
        }
        // Still serving, and a good request still plans.
        c.plan(good_request()).await.unwrap();
    });
    assert!(server.alive());
}

#[test]
fn a_plan_request_over_the_decode_limit_is_refused_unread_and_the_server_goes_on() {
    let mut server = Server::start(None);
    // 60 000 piles, about 1.7 MB: twelve times the largest valid field, over the 1 MiB limit.
    let huge = pb::PlanRequest {
        field: (0..60_000)
            .map(|i| pb::Pile {
                x: i as f64 * 1e-5,
                y: 0.5,
                z: 0.0,
            })
            .collect(),
        ..good_request()
    };
    rt().block_on(async {
        let mut c = client(&server.addr).await;
        let err = c.plan(huge).await.expect_err("a 1.7 MB request");
        assert_eq!(err.code(), Code::OutOfRange, "{err:?}");
        assert!(err.message().contains("too large"), "{:?}", err.message());
        // The same connection still plans.
        c.plan(good_request()).await.unwrap();
    });
    assert!(server.alive());
}

#[test]
fn without_the_token_a_plan_is_unauthenticated_while_health_stays_open() {
    let server = Server::start(Some("s3cret-s3cret-s3cret"));
    rt().block_on(async {
        let err = client(&server.addr)
            .await
            .plan(good_request())
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::Unauthenticated, "{err:?}");
        for (token, ok) in [("wrong", false), ("s3cret-s3cret-s3cret", true)] {
            let r =
                hexgait_cli::client::request_plan(&server.addr, Some(token), None, good_request())
                    .await;
            assert_eq!(r.is_ok(), ok, "token {token}: {r:?}");
            if let Err(e) = r {
                assert!(e.to_string().contains("Unauthenticated"), "{e}");
            }
        }
        let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.addr))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
        let st = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: "hexgait.v1.Planner".into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            st.status(),
            tonic_health::pb::health_check_response::ServingStatus::Serving
        );
    });
}

#[test]
fn thirty_two_concurrent_plan_clients_are_all_served() {
    let server = Server::start(None);
    let addr = server.addr.clone();
    let replies = rt().block_on(async move {
        let tasks: Vec<_> = (0..32u64)
            .map(|i| {
                let addr = addr.clone();
                tokio::spawn(async move {
                    let req = pb::PlanRequest {
                        policy_seed: i,
                        max_steps: Some(20),
                        ..good_request()
                    };
                    client(&addr).await.plan(req).await.map(|r| r.into_inner())
                })
            })
            .collect();
        let mut out = Vec::new();
        for t in tasks {
            out.push(t.await.unwrap());
        }
        out
    });
    assert_eq!(replies.len(), 32);
    for r in &replies {
        let r = r.as_ref().expect("every client is served");
        assert!(r.steps_tried >= 1 && r.steps_tried <= 20);
    }
}

#[test]
fn plans_beyond_the_running_and_waiting_bounds_get_resource_exhausted_and_the_server_goes_on() {
    let mut server = Server::start_with(
        None,
        &["--max-running-plans", "1", "--max-waiting-plans", "1"],
    );
    let addr = server.addr.clone();
    let codes = rt().block_on(async move {
        let tasks: Vec<_> = (0..8u64)
            .map(|i| {
                let addr = addr.clone();
                tokio::spawn(async move {
                    let req = pb::PlanRequest {
                        policy_seed: i,
                        max_steps: Some(40),
                        ..good_request()
                    };
                    client(&addr).await.plan(req).await.map(|_| ())
                })
            })
            .collect();
        let mut out = Vec::new();
        for t in tasks {
            out.push(
                t.await
                    .unwrap()
                    .map_err(|s| (s.code(), s.message().to_string())),
            );
        }
        out
    });
    let served = codes.iter().filter(|c| c.is_ok()).count();
    let refused: Vec<_> = codes.iter().filter_map(|c| c.as_ref().err()).collect();
    assert!(
        served >= 2,
        "the running and the waiting plan are served: {codes:?}"
    );
    assert!(!refused.is_empty(), "8 at once exceed 1 + 1: {codes:?}");
    for (code, msg) in &refused {
        assert_eq!(*code, tonic::Code::ResourceExhausted, "{msg}");
        assert!(msg.contains("try again"), "{msg}");
    }
    assert!(server.alive());
    let after = rt().block_on(async { client(&server.addr).await.plan(good_request()).await });
    assert!(
        after.is_ok(),
        "served again once the queue is empty: {after:?}"
    );
}

/// The services a reflection client of protocol version `$v` (`v1`, `v1alpha`) lists.
macro_rules! reflected_services {
    ($v:ident, $addr:expr) => {{
        use tonic_reflection::pb::$v::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::$v::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::$v::server_reflection_response::MessageResponse;
        use tonic_reflection::pb::$v::ServerReflectionRequest;
        rt().block_on(async {
            let channel = tonic::transport::Channel::from_shared(format!("http://{}", $addr))
                .unwrap()
                .connect()
                .await
                .unwrap();
            let mut c = ServerReflectionClient::new(channel);
            let req = ServerReflectionRequest {
                host: String::new(),
                message_request: Some(MessageRequest::ListServices(String::new())),
            };
            let mut stream = c
                .server_reflection_info(tokio_stream::iter(vec![req]))
                .await
                .unwrap()
                .into_inner();
            let resp = stream.message().await.unwrap().unwrap();
            match resp.message_response.unwrap() {
                MessageResponse::ListServicesResponse(l) => {
                    l.service.into_iter().map(|s| s.name).collect::<Vec<_>>()
                }
                other => panic!("{other:?}"),
            }
        })
    }};
}

#[test]
fn reflection_v1_and_v1alpha_list_the_planner_and_health_services() {
    let server = Server::start(None);
    // v1alpha is what Python's grpcio-reflection client speaks.
    for names in [
        reflected_services!(v1, server.addr),
        reflected_services!(v1alpha, server.addr),
    ] {
        assert!(
            names.contains(&"hexgait.v1.Planner".to_string()),
            "{names:?}"
        );
        assert!(
            names.contains(&"grpc.health.v1.Health".to_string()),
            "{names:?}"
        );
    }
}

#[test]
fn over_tls_a_client_with_the_ca_is_served_and_a_plain_text_client_is_not() {
    let dir = std::env::temp_dir().join(format!("hexgait-tls-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cert = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let (cert_pem, key_pem) = (cert.cert.pem(), cert.key_pair.serialize_pem());
    let (cert_path, key_path) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert_path, &cert_pem).unwrap();
    std::fs::write(&key_path, &key_pem).unwrap();
    let server = Server::start_with(
        Some("t0k-t0k-t0k-t0k-t0k"),
        &[
            "--tls-cert",
            cert_path.to_str().unwrap(),
            "--tls-key",
            key_path.to_str().unwrap(),
        ],
    );
    let tls = hexgait_proto::client::ClientTls {
        ca_pem: cert_pem.into_bytes(),
        domain: Some("localhost".into()),
    };
    rt().block_on(async {
        let ok = hexgait_cli::client::request_plan(
            &server.addr,
            Some("t0k-t0k-t0k-t0k-t0k"),
            Some(&tls),
            good_request(),
        )
        .await
        .unwrap();
        assert!(ok.steps_tried >= 1);
        // TLS does not replace the token.
        let no_token =
            hexgait_cli::client::request_plan(&server.addr, None, Some(&tls), good_request()).await;
        assert!(no_token
            .unwrap_err()
            .to_string()
            .contains("Unauthenticated"));
        // A plain-text client gets no answer from a TLS server.
        let plain = hexgait_cli::client::request_plan(
            &server.addr,
            Some("t0k-t0k-t0k-t0k-t0k"),
            None,
            good_request(),
        )
        .await;
        assert!(plain.is_err());
        // Nor does a client that expects another name.
        let other = hexgait_proto::client::ClientTls {
            domain: Some("example.invalid".into()),
            ..tls.clone()
        };
        let wrong = hexgait_cli::client::request_plan(
            &server.addr,
            Some("t0k-t0k-t0k-t0k-t0k"),
            Some(&other),
            good_request(),
        )
        .await;
        assert!(wrong.is_err());
    });
    std::fs::remove_dir_all(&dir).ok();
}
