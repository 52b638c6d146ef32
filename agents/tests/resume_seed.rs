//! One resume path (`hexgait_agents::checkpoint::resume_run`, what `Trainer::resume` and the learner
//! process both call): libtorch's generator is re-seeded from the run seed and the episodes done,
//! so a resumed run's update draws do not depend on which process resumes it or what ran before
//! in that process. Its own process: libtorch's generator is global.

mod common;

use hexgait_agents::checkpoint::resume_run;
use hexgait_agents::train::Budget;
use hexgait_agents::Method;
use tch::Tensor;

fn draws() -> Vec<f32> {
    Vec::<f32>::try_from(Tensor::randn([8], (tch::Kind::Float, tch::Device::Cpu))).unwrap()
}

#[test]
fn a_resumed_run_reseeds_libtorch_from_its_seed_and_episodes_whatever_ran_before() {
    let dir = common::scratch("resume-seed");
    let mut t = common::trainer(Method::HybridMasac, &dir, 9);
    t.run(
        Budget {
            seconds: None,
            episodes: Some(2),
            transitions: None,
        },
        &mut |_| {},
    )
    .unwrap();
    let episodes = t.meta().counters.episodes;
    assert!(episodes >= 2);
    drop(t);
    // Whatever state the generator is in, resuming puts it in the same one.
    tch::manual_seed(12345);
    let (a, _) = resume_run(&dir).unwrap();
    let after_a = draws();
    let _ = draws();
    let (b, curve) = resume_run(&dir).unwrap();
    let after_b = draws();
    assert_eq!(after_a, after_b, "two resumes, two generator states");
    assert_eq!(a.meta.counters, b.meta.counters);
    assert!(!curve.is_empty(), "the curve comes back with the run");
    // ... and that state is the one of (seed, episodes), not the run seed's first.
    tch::manual_seed((9u64 ^ episodes.rotate_left(20)) as i64);
    assert_eq!(draws(), after_a);
    tch::manual_seed(9);
    assert_ne!(draws(), after_a);
}
