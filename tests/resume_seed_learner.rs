//! One resume path (issue 32): a learner that opens a run folder again re-seeds libtorch's
//! generator as a resumed single-process trainer does (`hexgait_agents::checkpoint::resume_run`, from
//! the run seed and the episodes done), whatever ran before it in the process. Its own process:
//! libtorch's generator is global.

mod common;

use std::sync::Arc;

use hexgait_agents::train::{Budget, Trainer};
use hexgait_core::terrain::Terrain;
use hexgait_learner::learner::{LearnerOptions, LearnerProcess, RunOpening};
use tch::Tensor;

fn draws() -> Vec<f32> {
    Vec::<f32>::try_from(Tensor::randn([8], (tch::Kind::Float, tch::Device::Cpu))).unwrap()
}

#[test]
fn a_resumed_learner_reseeds_libtorch_as_a_resumed_trainer_does() {
    let dir = common::tiny_run_dir("resume-seed", "learner");
    let run = dir.join("run");
    // A run of a few episodes by the single-process trainer.
    let agent: hexgait_agents::config::AgentConfig =
        serde_json::from_str(&std::fs::read_to_string(dir.join("agent.json")).unwrap()).unwrap();
    let model = hexgait_core::ModelConfig::default();
    let terrain = Arc::new(
        Terrain::generate(hexgait_core::terrain::EnvKind::E1, 300, 1, &model.terrain).unwrap(),
    );
    let mut t = Trainer::new(
        hexgait_agents::Method::HybridMasac,
        model,
        agent,
        terrain,
        11,
        &run,
    )
    .unwrap();
    let budget = Budget {
        seconds: None,
        episodes: Some(3),
        transitions: None,
    };
    t.run(budget, &mut |_| {}).unwrap();
    let episodes = t.meta().counters.episodes;
    assert!(episodes >= 3);
    drop(t);

    // The learner resumes it, after other draws in this process.
    tch::manual_seed(4242);
    let _ = draws();
    let learner = LearnerProcess::start(RunOpening::Resume, LearnerOptions::new(&run)).unwrap();
    // No actor: its trainer thread draws nothing, so the generator is where the resume left it.
    let after_learner = draws();
    learner.shutdown().unwrap();

    // The trainer resumes the same run, after other draws again.
    tch::manual_seed(99);
    let _ = draws();
    let trainer = Trainer::resume(&run).unwrap();
    assert_eq!(trainer.meta().counters.episodes, episodes);
    let after_trainer = draws();
    assert_eq!(
        after_learner, after_trainer,
        "the learner and the trainer resume libtorch's generator differently"
    );
    // ... and it is the state of (seed, episodes), not the run seed's first.
    tch::manual_seed(11);
    assert_ne!(draws(), after_learner);
}
