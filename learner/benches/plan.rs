//! `Plan` latency over gRPC on loopback: one client, then 32 concurrent clients (p50, p99), the
//! server (`hexgait serve`'s planner) in the same process on 127.0.0.1. The policy is a fresh
//! (untrained) Hybrid-MASAC network, so most plans run to the step limit (`max_steps`, default
//! `HEXGAIT_BENCH_STEPS` = 100): the figure is the cost of a full episode.
//! `HEXGAIT_BENCH_CANDIDATES` (default 1, the paper's game) sets `PlanRequest.candidates`: draws
//! tried a step, the first feasible played.
//!
//! `cargo bench -p hexgait-learner --bench plan`
#![allow(missing_docs)]

use std::sync::Arc;
use std::time::{Duration, Instant};

use hexgait_agents::checkpoint::{new_run, save_checkpoint};
use hexgait_agents::config::AgentConfig;
use hexgait_agents::Method;
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::ModelConfig;
use hexgait_learner::server::{self, ServerOptions};
use hexgait_learner::PlannerCore;
use hexgait_proto::v1 as pb;

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 - 1.0) * p).round() as usize]
}

fn main() {
    let steps: u32 = std::env::var("HEXGAIT_BENCH_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100);
    let candidates: u32 = std::env::var("HEXGAIT_BENCH_CANDIDATES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    println!("plan: max_steps {steps}, candidates {candidates}");
    tch::set_num_threads(1);
    let dir = std::env::temp_dir().join(format!("hexgait-plan-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let model = ModelConfig::default();
    let terrain = Terrain::generate(EnvKind::E3, 150, 1, &model.terrain).unwrap();
    let (mut meta, learner) = new_run(
        Method::HybridMasac,
        model,
        AgentConfig::default(),
        &terrain,
        1,
    )
    .unwrap();
    save_checkpoint(&dir, &mut meta, &learner, &[]).unwrap();
    let core = Arc::new(
        PlannerCore::from_checkpoint(&dir)
            .and_then(|c| c.with_copies(hexgait_learner::planner::default_running_plans()))
            .unwrap(),
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let srv = tokio::spawn(server::serve_planner(
            listener,
            core,
            ServerOptions::default(),
            async {
                let _ = stop_rx.await;
            },
        ));
        let req = move |i: u64| pb::PlanRequest {
            env: "e3".into(),
            piles: 150,
            seed: 1,
            start: Some(pb::Point2 { x: 0.3, y: 0.6 }),
            target: Some(pb::Point2 { x: 0.9, y: 0.6 }),
            max_steps: Some(steps),
            policy_seed: i,
            candidates: Some(candidates),
            ..Default::default()
        };
        let connect = || async {
            pb::planner_client::PlannerClient::connect(format!("http://{addr}"))
                .await
                .unwrap()
        };
        // One client, 30 plans in turn (the first two warm up).
        let mut c = connect().await;
        let mut one = Vec::new();
        let mut tried = 0;
        for i in 0..32 {
            let t0 = Instant::now();
            let r = c.plan(req(i)).await.unwrap().into_inner();
            if i >= 2 {
                one.push(t0.elapsed().as_secs_f64() * 1000.0);
                tried += r.steps_tried;
            }
        }
        let one_rate = one.len() as f64 / (one.iter().sum::<f64>() / 1000.0);
        println!(
            "plan/one_client: p50 {:.1} ms, p99 {:.1} ms over {} plans ({:.0} steps tried on average), {one_rate:.1} plans/s",
            pct(&mut one, 0.5),
            pct(&mut one, 0.99),
            one.len(),
            tried as f64 / one.len() as f64
        );
        // The same client, A*-Free (no policy): 30 plans in turn.
        let mut astar = Vec::new();
        for i in 0..32 {
            let mut r = req(i);
            r.method = "astar-free".into();
            let t0 = Instant::now();
            c.plan(r).await.unwrap();
            if i >= 2 {
                astar.push(t0.elapsed().as_secs_f64() * 1000.0);
            }
        }
        println!(
            "plan/astar_free_one_client: p50 {:.1} ms, p99 {:.1} ms over {} plans",
            pct(&mut astar, 0.5),
            pct(&mut astar, 0.99),
            astar.len()
        );
        // A round trip with no work behind it: the health check, 200 in turn on one connection
        // (what a server's reply costs on its own; Nagle's algorithm would add about 40 ms).
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
        let mut rtt = Vec::new();
        for i in 0..202 {
            let t0 = Instant::now();
            health
                .check(tonic_health::pb::HealthCheckRequest {
                    service: String::new(),
                })
                .await
                .unwrap();
            if i >= 2 {
                rtt.push(t0.elapsed().as_secs_f64() * 1000.0);
            }
        }
        println!(
            "health/one_client: p50 {:.2} ms, p99 {:.2} ms over {} checks",
            pct(&mut rtt, 0.5),
            pct(&mut rtt, 0.99),
            rtt.len()
        );
        // 32 clients at once, 4 plans each.
        let t0 = Instant::now();
        let tasks: Vec<_> = (0..32u64)
            .map(|k| {
                tokio::spawn(async move {
                    let mut c = pb::planner_client::PlannerClient::connect(format!("http://{addr}"))
                        .await
                        .unwrap();
                    let mut lat = Vec::new();
                    for i in 0..4 {
                        let t = Instant::now();
                        c.plan(req(100 + 4 * k + i)).await.unwrap();
                        lat.push(t.elapsed().as_secs_f64() * 1000.0);
                    }
                    lat
                })
            })
            .collect();
        let mut all = Vec::new();
        for t in tasks {
            all.extend(t.await.unwrap());
        }
        let wall = t0.elapsed().as_secs_f64();
        let rate = all.len() as f64 / wall;
        println!(
            "plan/32_clients: p50 {:.1} ms, p99 {:.1} ms over {} plans, {rate:.1} plans/s ({:.2}x one client's, {} copies of the policy, {} cores)",
            pct(&mut all, 0.5),
            pct(&mut all, 0.99),
            all.len(),
            rate / one_rate,
            hexgait_learner::planner::default_running_plans(),
            std::thread::available_parallelism().map_or(1, |n| n.get())
        );
        let _ = stop_tx.send(());
        let _ = tokio::time::timeout(Duration::from_secs(5), srv).await;
    });
    let _ = std::fs::remove_dir_all(&dir);
}
