//! The learner's run folder as `LearnerProcess::start` finds it (real libtorch, real files).

use std::sync::Arc;

use hexgait_agents::config::AgentConfig;
use hexgait_agents::Method;
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::ModelConfig;
use hexgait_learner::learner::{LearnerError, LearnerOptions, LearnerProcess, RunOpening};

#[test]
fn a_new_run_refuses_a_folder_holding_another_runs_replay_log_and_leaves_it_as_it_was() {
    let dir = std::env::temp_dir().join(format!("hexgait-stale-replay-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let replay = dir.join("replay");
    std::fs::create_dir_all(&replay).unwrap();
    let segment = replay.join("segment-0000000000000001.log");
    std::fs::write(&segment, b"records of another run").unwrap();
    let model = ModelConfig::default();
    let terrain = Arc::new(Terrain::generate(EnvKind::E1, 60, 1, &model.terrain).unwrap());
    let mut agent = AgentConfig::default();
    agent.sac.hidden = 16;
    agent.sac.features = 8;
    agent.sac.attention = 4;
    let new = || RunOpening::New {
        method: Method::HybridMasac,
        model: model.clone(),
        agent: agent.clone(),
        terrain: terrain.clone(),
        family: None,
        seed: 1,
    };
    let e = LearnerProcess::start(new(), LearnerOptions::new(&dir)).unwrap_err();
    assert!(matches!(e, LearnerError::StaleReplay(_)), "{e}");
    assert!(
        e.to_string().contains("segment-0000000000000001.log"),
        "{e}"
    );
    assert_eq!(std::fs::read(&segment).unwrap(), b"records of another run");
    assert!(!dir.join("checkpoint.json").exists(), "nothing written");
    // An empty replay folder (a start cut short before its first checkpoint) is no log.
    std::fs::remove_file(&segment).unwrap();
    let p = LearnerProcess::start(new(), LearnerOptions::new(&dir)).unwrap();
    p.shutdown().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
