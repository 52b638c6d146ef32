//! The `Plan` service over real gRPC on 127.0.0.1 (`serve_planner`, the server of `hexgait
//! serve` and of the learner): what a client that cancels, or asks for the impossible, can make
//! it do.

use std::sync::Arc;
use std::time::{Duration, Instant};

use hexgait_agents::policy::ActingPolicy;
use hexgait_agents::Method;
use hexgait_core::ModelConfig;
use hexgait_learner::server::{self, ServerOptions};
use hexgait_learner::{PlannerCore, PolicySource};
use hexgait_proto::v1 as pb;

/// A planner over a small fresh (untrained) Hybrid-MASAC policy: its plans walk to the step limit.
fn core() -> Arc<PlannerCore> {
    let model = ModelConfig::default();
    let m = Method::HybridMasac;
    let policy = ActingPolicy::new(
        m.net_shape(&model.game),
        &hexgait_agents::sac::SacConfig {
            hidden: 16,
            features: 8,
            attention: 4,
            ..Default::default()
        },
        tch::Device::Cpu,
    )
    .unwrap();
    Arc::new(
        PlannerCore::new(policy, m, model, PolicySource::Fixed)
            .unwrap()
            .with_copies(2)
            .unwrap(),
    )
}

fn long_plan(seed: u64) -> pb::PlanRequest {
    pb::PlanRequest {
        env: "e3".into(),
        piles: 150,
        seed: 1,
        start: Some(pb::Point2 { x: 0.3, y: 0.6 }),
        target: Some(pb::Point2 { x: 0.9, y: 0.6 }),
        max_steps: Some(1000),
        policy_seed: seed,
        method: "learned".into(),
        ..Default::default()
    }
}

/// Serves `core` with `slots` plans at once; returns the address and the stop.
async fn serve(core: Arc<PlannerCore>, slots: usize) -> (String, tokio::sync::oneshot::Sender<()>) {
    let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(server::serve_planner(
        listener,
        core,
        ServerOptions {
            plan_limits: Some((slots, 64)),
            ..Default::default()
        },
        async {
            let _ = stop_rx.await;
        },
    ));
    (format!("http://{addr}"), stop_tx)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelled_plans_never_run_more_at_once_than_the_slots() {
    let core = core();
    let (addr, _stop) = serve(core.clone(), 1).await;
    let mut c = pb::planner_client::PlannerClient::connect(addr)
        .await
        .unwrap();
    // Twelve long plans, each given up by its client after 20 ms (the call is cancelled: the
    // server drops its handler).
    for i in 0..12 {
        let mut req = tonic::Request::new(long_plan(i));
        req.set_timeout(Duration::from_millis(20));
        let e = c.plan(req).await.expect_err("a 1000-step plan in 20 ms");
        assert!(
            matches!(
                e.code(),
                tonic::Code::DeadlineExceeded | tonic::Code::Cancelled
            ),
            "{e}"
        );
        let (_, peak) = core.plans_running();
        assert!(peak <= 1, "{peak} plans ran at once on 1 slot");
    }
    // The jobs that did start run to their end, one at a time; then the server plans again.
    let t0 = Instant::now();
    while core.plans_running().0 > 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "a plan never ended"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let (_, peak) = core.plans_running();
    assert_eq!(peak, 1, "at most the one slot, and at least one plan ran");
    let mut short = long_plan(99);
    short.max_steps = Some(2);
    let r = c.plan(short).await.unwrap().into_inner();
    assert!(r.steps_tried <= 2, "{r:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_field_of_more_piles_than_can_fit_is_refused_before_it_takes_a_slot() {
    let core = core();
    let (addr, _stop) = serve(core.clone(), 1).await;
    let mut c = pb::planner_client::PlannerClient::connect(addr)
        .await
        .unwrap();
    let mut req = long_plan(1);
    req.piles = 5000;
    let e = c.plan(req).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e}");
    assert!(e.message().contains("at most 1109 could"), "{e}");
    assert_eq!(core.plans_running(), (0, 0), "the refused plan ran");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plan_reply_carries_its_tfm_solves_and_its_time() {
    let core = core();
    let (addr, _stop) = serve(core.clone(), 1).await;
    let mut c = pb::planner_client::PlannerClient::connect(addr)
        .await
        .unwrap();
    // The policy, one candidate a step: one solve a step tried.
    let mut learned = long_plan(3);
    learned.max_steps = Some(20);
    let r = c.plan(learned.clone()).await.unwrap().into_inner();
    assert!(r.steps_tried >= 1 && r.tfm_solves >= 1, "{r:?}");
    assert!(r.tfm_solves <= u64::from(r.steps_tried), "{r:?}");
    assert!(r.plan_ms > 0.0, "{r:?}");
    // Four candidates a step: up to four solves a step.
    learned.candidates = Some(4);
    let r4 = c.plan(learned).await.unwrap().into_inner();
    assert!(r4.tfm_solves <= 4 * u64::from(r4.steps_tried), "{r4:?}");
    assert!(r4.tfm_solves >= u64::from(r4.steps_tried), "{r4:?}");
    // A*-Free: the edges it checked.
    let mut astar = long_plan(0);
    astar.method = "astar-free".into();
    astar.max_steps = None;
    let a = c.plan(astar).await.unwrap().into_inner();
    assert_eq!(a.method, "astar-free");
    assert!(a.tfm_solves > 0 && a.plan_ms > 0.0, "{a:?}");
}
