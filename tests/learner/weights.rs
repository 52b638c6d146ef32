//! The weight broadcast and rollbacks: increasing versions that load into a policy, NaN
//! weights rolled back to the checkpoint, versions that only grow, and a run that keeps
//! diverging stopped.

use super::*;

#[test]
fn weights_reach_a_subscriber_with_increasing_versions_that_load_into_a_policy() {
    let dir = root("weights");
    let learner = Learner::start(&dir, false, &[]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let mut sub = c
            .subscribe_weights(pb::SubscribeWeightsRequest {
                actor_id: "watcher".into(),
                have_version: 0,
            })
            .await
            .unwrap()
            .into_inner();
        let mut re = hexgait_proto::weights::Reassembler::default();
        let mut versions = Vec::new();
        let mut pusher = client(&learner.addr).await;
        let mut seq = 0;
        let run = std::fs::read_to_string(dir.join("run").join("checkpoint.json")).unwrap();
        let meta: hexgait_agents::checkpoint::CheckpointMeta = serde_json::from_str(&run).unwrap();
        let mut policy = hexgait_agents::policy::ActingPolicy::new(
            Method::HybridMasac.net_shape(&hexgait_core::game::GameParams::default()),
            &meta.agent.sac,
            tch::Device::Cpu,
        )
        .unwrap();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
        while versions.len() < 3 {
            assert!(
                std::time::Instant::now() < deadline,
                "versions {versions:?}"
            );
            // Feed the learner so that it updates and publishes.
            push(&mut pusher, vec![batch("feeder", seq, 200)]).await;
            seq += 1;
            let chunk =
                tokio::time::timeout(std::time::Duration::from_millis(500), sub.message()).await;
            if let Ok(Ok(Some(chunk))) = chunk {
                if let Some(w) = re.push(chunk).unwrap() {
                    policy.load_weights(w.version, &w.bytes).unwrap();
                    versions.push(w.version);
                }
            }
        }
        assert!(versions.windows(2).all(|v| v[0] < v[1]), "{versions:?}");
        assert_eq!(policy.version(), *versions.last().unwrap());
        let s = status(&mut c).await;
        assert!(
            s.updates > 0 && s.policy_version >= *versions.last().unwrap(),
            "{s:?} {versions:?}"
        );
        assert!(s.actors_connected >= 1);
        // The learner plans with its newest policy.
        let mut planner =
            pb::planner_client::PlannerClient::connect(format!("http://{}", learner.addr))
                .await
                .unwrap();
        let plan = planner
            .plan(pb::PlanRequest {
                env: "e1".into(),
                piles: 300,
                seed: 1,
                start: Some(pb::Point2 { x: 0.3, y: 0.3 }),
                target: Some(pb::Point2 { x: 0.8, y: 0.8 }),
                max_steps: Some(10),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert!(plan.policy_version >= versions[0]);
    });
}

#[test]
fn weights_made_nan_by_an_update_go_back_to_the_last_checkpoint_and_training_goes_on() {
    let dir = root("diverge");
    let run = dir.join("run");
    let mut learner = Learner::start(&dir, false, &["--fault-diverge-at-update", "5"]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let (_, err) = push(&mut c, (0..6).map(|s| batch("a", s, 50)).collect()).await;
        assert!(err.is_none(), "{err:?}");
        let t0 = std::time::Instant::now();
        let s = loop {
            let s = status(&mut c).await;
            if s.rollbacks == 1 && s.updates > 10 {
                break s;
            }
            assert!(
                t0.elapsed().as_secs() < 60,
                "rollbacks {}, updates {}",
                s.rollbacks,
                s.updates
            );
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        };
        assert!(learner.alive(), "the learner goes on");
        // The broadcast holds finite weights of after the rollback.
        let mut w = c
            .subscribe_weights(pb::SubscribeWeightsRequest {
                actor_id: String::new(),
                have_version: 0,
            })
            .await
            .unwrap()
            .into_inner();
        let first = w.message().await.unwrap().unwrap();
        assert!(first.version > 0 && s.policy_version > 0);
        // Batches are still taken.
        let (acks, err) = push(&mut c, vec![batch("a", 6, 50)]).await;
        assert!(err.is_none() && !acks[0].duplicate, "{err:?}");
    });
    // The checkpoint on disk is good: it loads, and a resumed learner goes on from it.
    let loaded = hexgait_agents::checkpoint::load_checkpoint(&run, tch::Device::Cpu).unwrap();
    assert!(loaded.learner.first_non_finite().is_none());
    learner.kill9();
    let mut again = Learner::start(&dir, true, &[]);
    assert!(again.alive());
}

#[test]
fn policy_versions_only_grow_across_a_rollback_so_a_subscriber_gets_the_new_weights() {
    let dir = root("versions");
    // Published every 5 updates; the weights go NaN after update 12, after versions 6 and 11
    // were published, and the learner goes back to its first checkpoint (update 0).
    let learner = Learner::start(&dir, false, &["--fault-diverge-at-update", "12"]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let mut w = c
            .subscribe_weights(pb::SubscribeWeightsRequest {
                actor_id: String::new(),
                have_version: 0,
            })
            .await
            .unwrap()
            .into_inner();
        let mut pusher = client(&learner.addr).await;
        let (_, err) = push(&mut pusher, (0..8).map(|s| batch("a", s, 50)).collect()).await;
        assert!(err.is_none(), "{err:?}");
        let mut versions: Vec<u64> = Vec::new();
        let t0 = std::time::Instant::now();
        loop {
            let s = status(&mut c).await;
            if s.rollbacks == 1 && versions.len() >= 4 {
                break;
            }
            assert!(
                t0.elapsed().as_secs() < 90,
                "rollbacks {}, updates {}, versions seen {versions:?}",
                s.rollbacks,
                s.updates
            );
            if let Ok(Ok(Some(chunk))) =
                tokio::time::timeout(std::time::Duration::from_millis(200), w.message()).await
            {
                if versions.last() != Some(&chunk.version) {
                    versions.push(chunk.version);
                }
            }
        }
        assert!(
            versions.windows(2).all(|p| p[0] < p[1]),
            "versions went back: {versions:?}"
        );
    });
}

#[test]
fn a_run_whose_data_keeps_diverging_stops_with_the_error_instead_of_rolling_back_for_ever() {
    let dir = common::Scratch::new("learner-keeps-diverging");
    std::fs::write(
        dir.join("agent.json"),
        r#"{"sac": {"hidden": 16, "features": 8, "attention": 4, "batch_size": 32},
            "train": {"envs": 2, "warmup": 64, "update_ratio": 0.05, "buffer_size": 100000,
                      "torch_threads": 1, "tfm_threads": 1, "checkpoint_secs": 0.1}}"#,
    )
    .unwrap();
    // Every time the run reaches update 6 its weights go NaN; checkpoints every 0.1 s are
    // written on the way back there, each time.
    let mut child = common::learner_command(
        &dir,
        "127.0.0.1:0",
        false,
        &["--fault-diverge-at-update", "6", "--fault-diverge-repeats"],
    )
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let addr = common::listening_address(&mut child);
    let mut learner = common::Proc(child);
    rt().block_on(async {
        let mut c = client(&addr).await;
        let t0 = std::time::Instant::now();
        // Batches slowly, so that updates (0.05 a transition) come over several checkpoints.
        for seq in 0..400u64 {
            if !learner.alive() {
                break;
            }
            // (A learner that rolls back for ever also owes updates for ever, and holds the
            // acknowledgements: the push is given up after a while.)
            let _ = tokio::time::timeout(
                std::time::Duration::from_secs(2),
                push(&mut c, vec![batch("a", seq, 50)]),
            )
            .await;
            tokio::time::sleep(std::time::Duration::from_millis(150)).await;
            assert!(
                t0.elapsed().as_secs() < 50,
                "the learner still rolls back after {:?}",
                t0.elapsed()
            );
        }
    });
    let status = learner.0.wait().unwrap();
    let mut err = String::new();
    use std::io::Read;
    learner
        .0
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    assert!(!status.success(), "{status:?}");
    assert!(err.contains("did not help"), "{err}");
}
