//! `search` ([`hexgait_agents::search`]) with the committed policy (`policies/default`), real
//! libtorch and the real TFM: its plans pass the TFM step by step, it repeats with its seed,
//! keeps its node budget and deadline, and its prefilter saves solves without changing a plan.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use hexgait_agents::policy::ActingPolicy;
use hexgait_agents::rollout::ThreadedTfm;
use hexgait_agents::search::{search, SearchParams, Searched, Stop};
use hexgait_agents::Method;
use hexgait_core::game::{Counted, EpisodeStart};
use hexgait_core::metrics::evaluation_pairs;
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::tfm::{GaitMode, Transition};
use hexgait_core::ModelConfig;

/// The committed policy of the main command.
fn policy_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../policies/default")
}

struct Setup {
    policy: ActingPolicy,
    method: Method,
    model: ModelConfig,
    field: Arc<Terrain>,
    pairs: Vec<EpisodeStart>,
}

/// The committed policy, a tuning-set field (E3/150, seed 20 001) and `n` of its pairs.
fn setup(n: usize) -> Setup {
    let (policy, method, model) = ActingPolicy::from_dir(&policy_dir(), tch::Device::Cpu).unwrap();
    let field = Arc::new(Terrain::generate(EnvKind::E3, 150, 20_001, &model.terrain).unwrap());
    let tfm = model.build_tfm(GaitMode::Free).unwrap();
    let pairs = evaluation_pairs(&tfm, &field, &model.game, n, 11).unwrap();
    Setup {
        policy,
        method,
        model,
        field,
        pairs,
    }
}

impl Setup {
    /// One search from pair `i`; also the TFM solves it asked for.
    fn search(
        &self,
        i: usize,
        params: &SearchParams,
        seed: u64,
        deadline: Option<Duration>,
    ) -> (Searched, u64) {
        let tfm = self.model.build_tfm(self.method.gait()).unwrap();
        let mut oracle = Counted::new(ThreadedTfm::new(tfm, 1));
        let r = search(
            self.policy.as_ref(),
            self.method,
            &self.model,
            self.field.clone(),
            &self.pairs[i],
            params,
            seed,
            deadline,
            &mut oracle,
        )
        .unwrap();
        (r, oracle.submitted)
    }
}

#[test]
fn a_search_reaches_most_targets_and_every_step_of_its_plans_passes_the_tfm_checked_again() {
    let s = setup(6);
    let tfm = s.model.build_tfm(GaitMode::Free).unwrap();
    let mut reached = 0;
    for i in 0..s.pairs.len() {
        let (r, solves) = s.search(i, &SearchParams::default(), 1, None);
        let plan = &r.plan;
        assert_eq!(
            plan.stances[0], s.pairs[i].stance,
            "a plan starts at the start"
        );
        assert_eq!(plan.stances.len(), plan.phases.len() + 1);
        assert!(solves > 0 && r.expansions >= 1);
        for (k, support) in plan.phases.iter().enumerate() {
            let t = Transition {
                from: plan.stances[k],
                to: plan.stances[k + 1],
                support: *support,
                normals: [nalgebra::Vector3::z(); 6],
            };
            let v = tfm.check(&t).unwrap();
            assert!(v.feasible, "pair {i} step {k}: {v:?}");
        }
        assert_eq!(r.record.success, r.stop == Stop::Reached);
        if r.record.success {
            reached += 1;
            assert_eq!(r.record.steps, plan.steps());
            assert!(plan.steps() <= s.model.game.max_steps as usize);
            let end = plan.stances.last().unwrap().pose.position.xy();
            assert!((end - s.pairs[i].target).norm() <= s.model.game.target_radius);
        } else {
            assert_eq!(r.record.steps, s.model.game.max_steps as usize);
        }
    }
    // The tuning set measured 99% (docs/results/search.md); 4 of 6 leaves room for the machine.
    assert!(
        reached >= 4,
        "only {reached} of 6 searches reached the target"
    );
}

#[test]
fn the_same_seed_gives_the_same_plan_and_solves() {
    let s = setup(2);
    let p = SearchParams::default();
    let (a, na) = s.search(1, &p, 7, None);
    let (b, nb) = s.search(1, &p, 7, None);
    assert_eq!(a.plan, b.plan);
    assert_eq!((a.expansions, na, a.stop), (b.expansions, nb, b.stop));
}

#[test]
fn the_node_budget_is_kept_and_a_passed_deadline_stops_before_any_expansion() {
    let s = setup(1);
    let one = SearchParams {
        max_expansions: 1,
        ..SearchParams::default()
    };
    let (r, _) = s.search(0, &one, 1, None);
    assert_eq!(r.expansions, 1);
    assert_eq!(
        r.stop,
        Stop::Budget,
        "one node cannot reach a target metres away"
    );
    assert!(!r.record.success);
    let (r, solves) = s.search(0, &SearchParams::default(), 1, Some(Duration::ZERO));
    assert_eq!((r.stop, r.expansions, solves), (Stop::Deadline, 0, 0));
    assert_eq!(r.plan.stances, vec![s.pairs[0].stance], "the start alone");
}

#[test]
fn the_prefilter_saves_solves_and_changes_no_plan() {
    // Every proposal the prefilter drops is one the TFM refuses, so without it the search
    // grows the same tree and only asks more.
    let s = setup(3);
    for i in 0..3 {
        let with = SearchParams::default();
        let without = SearchParams {
            prefilter: false,
            ..with
        };
        let (a, na) = s.search(i, &with, 2, None);
        let (b, nb) = s.search(i, &without, 2, None);
        assert_eq!(a.plan, b.plan, "pair {i}");
        assert_eq!((a.expansions, a.stop), (b.expansions, b.stop), "pair {i}");
        assert!(
            na < nb,
            "pair {i}: {na} solves with the prefilter, {nb} without"
        );
    }
}

#[test]
fn bad_settings_are_refused_with_their_name() {
    for (p, name) in [
        (
            SearchParams {
                samples: 0,
                ..SearchParams::default()
            },
            "search.samples",
        ),
        (
            SearchParams {
                max_expansions: 0,
                ..SearchParams::default()
            },
            "search.max_expansions",
        ),
        (
            SearchParams {
                weight: f64::NAN,
                ..SearchParams::default()
            },
            "search.weight",
        ),
        (
            SearchParams {
                visits: 0,
                ..SearchParams::default()
            },
            "search.visits",
        ),
    ] {
        let e = p.validate().unwrap_err().to_string();
        assert!(e.contains(name), "{e}");
    }
}
