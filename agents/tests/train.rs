//! Training, checkpoints, resume and evaluation on tiny budgets.

mod common;

use hexgait_agents::checkpoint::{load_checkpoint, CHECKPOINT_FILE, CURVE_FILE};
use hexgait_agents::config::AgentConfig;
use hexgait_agents::rollout::{evaluate, EvalPolicy, EvalWeights, ThreadedTfm};
use hexgait_agents::stats::{ScalarRecord, SCALARS_EVERY, SCALARS_FILE};
use hexgait_agents::train::{Budget, Trainer};
use hexgait_agents::{AgentError, Method};
use hexgait_core::metrics::evaluation_pairs;
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::tfm::GaitMode;
use hexgait_core::ModelConfig;
use tch::Device;

fn episodes(n: u64) -> Budget {
    Budget {
        seconds: None,
        episodes: Some(n),
        transitions: None,
    }
}

#[test]
fn every_learned_method_trains_and_checkpoints() {
    for m in Method::ALL {
        let dir = common::scratch(&format!("all-{m}"));
        let mut sut = common::trainer(m, &dir, 1);
        let mut calls = 0;
        sut.run(episodes(2), &mut |_| calls += 1).unwrap();
        assert!(calls >= 1, "{m}: progress was never reported");
        assert!(sut.meta().counters.episodes >= 2, "{m}");
        assert!(sut.meta().counters.updates > 0, "{m}: no update ran");
        let l = load_checkpoint(&dir, Device::Cpu).unwrap();
        assert_eq!(l.meta.method, m);
        assert_eq!(l.meta.counters, sut.meta().counters);
    }
}

#[test]
fn resume_continues_the_counters_and_the_curve() {
    let dir = common::scratch("resume");
    let mut first = common::trainer(Method::HybridMasac, &dir, 2);
    first.run(episodes(2), &mut |_| {}).unwrap();
    let c1 = first.meta().counters;
    let w1 = first.meta().weights.clone();
    drop(first);
    let mut sut = Trainer::resume(&dir).unwrap();
    assert_eq!(sut.meta().counters, c1);
    sut.run(episodes(4), &mut |_| {}).unwrap();
    let c2 = sut.meta().counters;
    assert!(c2.episodes >= 4 && c2.updates > c1.updates && c2.train_secs > c1.train_secs);
    assert_eq!(sut.curve().len() as u64, c2.episodes);
    let curve: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.join(CURVE_FILE)).unwrap()).unwrap();
    assert_eq!(curve.len() as u64, c2.episodes);
    // The old tensor file is gone, the new one is named in the checkpoint.
    assert!(!dir.join(&w1).exists());
    assert!(dir.join(&sut.meta().weights).exists());
}

fn scalars(dir: &std::path::Path) -> Vec<ScalarRecord> {
    std::fs::read_to_string(dir.join(SCALARS_FILE))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn the_scalar_log_grows_every_ten_updates_and_a_resume_drops_lines_past_the_checkpoint() {
    let dir = common::scratch("scalars");
    let mut first = common::trainer(Method::HybridMasac, &dir, 3);
    first.run(episodes(2), &mut |_| {}).unwrap();
    let c1 = first.meta().counters;
    drop(first);
    let s1 = scalars(&dir);
    assert_eq!(s1.len() as u64, c1.updates / SCALARS_EVERY, "{c1:?}");
    for (k, r) in s1.iter().enumerate() {
        assert_eq!(r.updates, (k as u64 + 1) * SCALARS_EVERY);
        assert!(r.transitions <= c1.transitions && r.last.critic_loss.is_finite());
        assert!(r.last.alpha_continuous > 0.0);
    }
    // A run killed after its checkpoint had written past it.
    let mut stale = s1.last().copied().unwrap();
    stale.updates = c1.updates + 3;
    let mut text = std::fs::read_to_string(dir.join(SCALARS_FILE)).unwrap();
    text.push_str(&serde_json::to_string(&stale).unwrap());
    text.push('\n');
    std::fs::write(dir.join(SCALARS_FILE), text).unwrap();

    let mut sut = Trainer::resume(&dir).unwrap();
    sut.run(episodes(4), &mut |_| {}).unwrap();
    let s2 = scalars(&dir);
    assert!(s2.len() > s1.len());
    assert_eq!(
        &s2[..s1.len()],
        &s1[..],
        "the lines up to the checkpoint are kept"
    );
    for w in s2.windows(2) {
        assert!(
            w[1].updates > w[0].updates,
            "each update count once, in order"
        );
        assert!(w[1].updates - w[0].updates >= SCALARS_EVERY);
    }
    assert!(
        !s2.iter().any(|r| r.updates == c1.updates + 3),
        "the stale line is gone"
    );
}

#[test]
fn a_damaged_checkpoint_is_a_clear_error_and_is_left_alone() {
    let dir = common::scratch("damaged");
    let mut t = common::trainer(Method::SacTripod, &dir, 3);
    t.run(episodes(1), &mut |_| {}).unwrap();
    let weights = dir.join(&t.meta().weights);
    drop(t);
    // Garbage tensors.
    let good = std::fs::read(&weights).unwrap();
    std::fs::write(&weights, b"not a tensor file").unwrap();
    let e = load_checkpoint(&dir, Device::Cpu).unwrap_err();
    assert!(matches!(e, AgentError::Checkpoint(_)), "{e}");
    assert!(Trainer::resume(&dir).is_err());
    assert_eq!(std::fs::read(&weights).unwrap(), b"not a tensor file");
    std::fs::write(&weights, &good).unwrap();
    // A truncated description.
    let json = std::fs::read_to_string(dir.join(CHECKPOINT_FILE)).unwrap();
    std::fs::write(dir.join(CHECKPOINT_FILE), &json[..json.len() / 2]).unwrap();
    let e = load_checkpoint(&dir, Device::Cpu).unwrap_err();
    assert!(e.to_string().contains("checkpoint.json"), "{e}");
    // A weights name that escapes the folder.
    let bad = json.replace(&format!("\"{}\"", t_weights_name(&json)), "\"../x.ot\"");
    std::fs::write(dir.join(CHECKPOINT_FILE), bad).unwrap();
    assert!(load_checkpoint(&dir, Device::Cpu).is_err());
    std::fs::write(dir.join(CHECKPOINT_FILE), &json).unwrap();
    assert!(load_checkpoint(&dir, Device::Cpu).is_ok());
}

fn t_weights_name(json: &str) -> String {
    let v: serde_json::Value = serde_json::from_str(json).unwrap();
    v["weights"].as_str().unwrap().to_string()
}

#[test]
fn evaluation_of_a_checkpoint_is_repeatable() {
    let dir = common::scratch("eval");
    let mut t = common::trainer(Method::HybridMasac, &dir, 4);
    t.run(episodes(2), &mut |_| {}).unwrap();
    drop(t);
    let l = load_checkpoint(&dir, Device::Cpu).unwrap();
    let model = ModelConfig::default();
    let tfm = model.build_tfm(GaitMode::Free).unwrap();
    let pairs = evaluation_pairs(&tfm, &l.terrain, &model.game, 6, 2).unwrap();
    // Two threads and one solve the same batches: the answers must not depend on it.
    let play = |threads: usize, policy: EvalPolicy| {
        let mut oracle = ThreadedTfm::new(tfm.clone(), threads);
        evaluate(
            l.learner.policy(),
            l.meta.method,
            &model,
            l.terrain.clone(),
            &pairs,
            policy,
            1,
            9,
            &mut oracle,
        )
        .unwrap()
    };
    for policy in [EvalPolicy::Stochastic, EvalPolicy::Deterministic] {
        let (a, b) = (play(2, policy), play(1, policy));
        assert_eq!(a.len(), 6);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.record, y.record);
            assert_eq!(x.plan, y.plan);
            assert!(x.record.steps >= 1 && x.record.steps <= 100);
            assert_eq!(x.plan.stances.len(), x.plan.phases.len() + 1);
        }
    }
}

#[test]
fn fine_tuning_starts_from_the_saved_policy_on_another_field() {
    let (src, other) = fine_tune_source("ft-src");
    let dst = common::scratch("ft-dst");
    let mut sut = Trainer::fine_tune(&src, other, 9, &dst, None).unwrap();
    // Every network variable starts equal to the saved one.
    let saved = load_checkpoint(&src, Device::Cpu).unwrap();
    let (want, _) = saved.learner.state();
    let (got, _) = sut.learner().state();
    let vars = |v: Vec<(String, tch::Tensor)>| -> Vec<(String, tch::Tensor)> {
        v.into_iter()
            .filter(|(k, _)| k.starts_with("var."))
            .collect()
    };
    let (want, got) = (vars(want), vars(got));
    assert!(!want.is_empty());
    assert_eq!(want.len(), got.len());
    for ((kw, tw), (kg, tg)) in want.iter().zip(&got) {
        assert_eq!(kw, kg);
        assert!(tw.equal(tg), "{kw} differs from the saved policy");
    }
    // A fresh learner with another seed is not equal: the comparison can fail.
    let fresh_dir = common::scratch("ft-fresh");
    let fresh = common::trainer(Method::HybridMasac, &fresh_dir, 77);
    let (other_vars, _) = fresh.learner().state();
    assert!(vars(other_vars)
        .iter()
        .zip(&want)
        .any(|((_, a), (_, b))| !a.equal(b)));
    assert_eq!(sut.meta().counters.episodes, 0);
    assert_eq!(sut.meta().field.env, "e1");
    sut.run(episodes(1), &mut |_| {}).unwrap();
    let l = load_checkpoint(&dst, Device::Cpu).unwrap();
    assert!(l.meta.init_from.is_some());
    assert_eq!(l.meta.field.piles, 200);
}

/// A tiny Hybrid-MASAC checkpoint in scratch folder `name` (one episode), and an E1 field to
/// fine-tune it on.
fn fine_tune_source(name: &str) -> (common::Scratch, std::sync::Arc<Terrain>) {
    let src = common::scratch(name);
    let mut t = common::trainer(Method::HybridMasac, &src, 5);
    t.run(episodes(1), &mut |_| {}).unwrap();
    let other = Terrain::generate(EnvKind::E1, 200, 9, &ModelConfig::default().terrain).unwrap();
    (src, std::sync::Arc::new(other))
}

#[test]
fn a_fine_tune_waits_for_its_warm_up_of_policy_transitions_before_its_first_update() {
    let (src, other) = fine_tune_source("ftw-src");
    let with_warmup = |w: usize, name: &str| {
        let mut agent = common::tiny_agent();
        agent.train.fine_tune_warmup = w;
        let dst = common::scratch(name);
        let mut sut = Trainer::fine_tune(&src, other.clone(), 9, &dst, Some(agent)).unwrap();
        sut.run(episodes(2), &mut |_| {}).unwrap();
        (sut.meta().counters.transitions, sut.meta().counters.updates)
    };
    let (transitions, updates) = with_warmup(1_000_000, "ftw-long");
    assert!(transitions > 64, "{transitions} transitions");
    assert_eq!(updates, 0, "updated before the warm-up was in");
    // Without a warm-up the same episodes update once a minibatch (32) is in.
    let (_, updates) = with_warmup(0, "ftw-none");
    assert!(updates > 0);
}

#[test]
fn a_fine_tune_steps_with_train_fine_tune_lr_or_else_sac_lr_and_refuses_another_network_shape() {
    let (src, other) = fine_tune_source("ftl-src");
    let saved = load_checkpoint(&src, Device::Cpu).unwrap();
    let source_lr = saved.meta.agent.sac.lr;
    assert_ne!(
        source_lr, 1e-3,
        "the source must differ from the fine-tune's default"
    );
    assert_eq!(saved.learner.learning_rates(), [source_lr; 3]);
    let rates = |agent: Option<AgentConfig>, name: &str| {
        let dst = common::scratch(name);
        let sut = Trainer::fine_tune(&src, other.clone(), 9, &dst, agent).unwrap();
        assert_eq!(sut.learner().config().lr, sut.meta().agent.sac.lr);
        sut.learner().learning_rates()
    };
    // The source's own train.fine_tune_lr (the default, 1e-3) applies without an agent config.
    assert_eq!(rates(None, "ftl-default"), [1e-3; 3]);
    let mut agent = common::tiny_agent();
    agent.train.fine_tune_lr = Some(1e-4);
    assert_eq!(rates(Some(agent.clone()), "ftl-set"), [1e-4; 3]);
    // Without one the agent config's sac.lr applies.
    agent.train.fine_tune_lr = None;
    agent.sac.lr = 2e-4;
    assert_eq!(rates(Some(agent.clone()), "ftl-sac"), [2e-4; 3]);
    agent.sac.hidden = 32;
    let dst = common::scratch("ftl-wider");
    let err = Trainer::fine_tune(&src, other, 9, &dst, Some(agent)).unwrap_err();
    assert!(err.to_string().contains("sac.hidden"), "{err}");
    assert!(!dst.join(CHECKPOINT_FILE).exists());
}

/// Three episodes of a tiny Hybrid-MASAC run in scratch folder `name`, evaluating `pairs` pairs
/// with `weights` every 10 updates: its folder, its updates and its `evals.jsonl` records.
fn train_with_periodic_evals(
    name: &str,
    pairs: usize,
    weights: EvalWeights,
) -> (
    common::Scratch,
    u64,
    Vec<hexgait_agents::periodic::EvalRecord>,
) {
    let dir = common::scratch(name);
    let mut agent = common::tiny_agent();
    agent.train.eval_every_updates = 10;
    agent.train.eval_pairs = pairs;
    agent.train.eval_weights = weights;
    let mut sut = Trainer::new(
        Method::HybridMasac,
        ModelConfig::default(),
        agent,
        common::field(),
        4,
        &dir,
    )
    .unwrap();
    sut.run(episodes(3), &mut |_| {}).unwrap();
    let updates = sut.meta().counters.updates;
    let evals = std::fs::read_to_string(dir.join(hexgait_agents::periodic::EVALS_FILE))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    (dir, updates, evals)
}

#[test]
fn periodic_evaluations_write_records_a_plan_and_a_loadable_best_checkpoint() {
    use hexgait_agents::periodic::{PlanView, BEST_DIR, PLAN_FILE};
    use hexgait_agents::policy::ActingPolicy;
    let (dir, updates, evals) = train_with_periodic_evals("periodic-a", 2, EvalWeights::Current);
    assert!(updates >= 20, "the budget gives two evaluations: {updates}");
    assert_eq!(evals.len() as u64, updates / 10, "one every 10 updates");
    for (k, e) in evals.iter().enumerate() {
        assert_eq!(e.updates, (k as u64 + 1) * 10);
        assert_eq!(e.pairs, 2);
        assert!((0.0..=1.0).contains(&e.asr) && e.aes > 0.0);
    }
    assert!(evals[0].best, "the first evaluation is the best so far");
    // `best` marks exactly the strict improvements (ASR, then AER).
    let mut top = (evals[0].asr, evals[0].aer);
    for e in &evals[1..] {
        assert_eq!(e.best, (e.asr, e.aer) > top, "{e:?}");
        if e.best {
            top = (e.asr, e.aer);
        }
    }
    let view: PlanView =
        serde_json::from_str(&std::fs::read_to_string(dir.join(PLAN_FILE)).unwrap()).unwrap();
    assert_eq!(view.updates, evals.last().unwrap().updates);
    assert!(!view.stances.is_empty() && view.piles.len() == 150);
    for s in &view.stances {
        assert_eq!(s.feet.len(), 6);
        assert_eq!(s.outline.len(), 7);
        assert_eq!(s.outline[0], s.outline[6], "the outline closes");
    }
    let best = dir.join(BEST_DIR);
    let meta = hexgait_agents::checkpoint::read_checkpoint_meta(&best).unwrap();
    let best_updates = evals.iter().rev().find(|e| e.best).unwrap().updates;
    assert_eq!(meta.counters.updates, best_updates);
    assert!(best.join(&meta.weights).is_file());
    assert_eq!(
        std::fs::read_dir(&best)
            .unwrap()
            .filter(|e| e
                .as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "ot"))
            .count(),
        1,
        "one weights file in best/"
    );
    ActingPolicy::from_checkpoint(&best, Device::Cpu).unwrap();
}

#[test]
fn periodic_evaluations_play_the_weights_that_train_eval_weights_names() {
    use hexgait_agents::periodic::BEST_DIR;
    let (dir, _, evals) = train_with_periodic_evals("periodic-averaged", 3, EvalWeights::Averaged);
    assert!(!evals.is_empty());
    assert!(evals.iter().all(|e| e.weights == EvalWeights::Averaged));
    // Replaying the best evaluation from `best/` gives its record with the averaged weights,
    // and not with the policy's own.
    let rec = *evals.iter().rev().find(|e| e.best).unwrap();
    let l = load_checkpoint(&dir.join(BEST_DIR), Device::Cpu).unwrap();
    assert_eq!(l.meta.counters.updates, rec.updates);
    let m = &l.meta.model;
    let t = &l.meta.agent.train;
    let free = m.build_tfm(GaitMode::Free).unwrap();
    let starts = evaluation_pairs(&free, &l.terrain, &m.game, t.eval_pairs, t.eval_seed).unwrap();
    let replay = |w: EvalWeights| {
        let mut oracle = ThreadedTfm::new(m.build_tfm(l.meta.method.gait()).unwrap(), 1);
        let done = evaluate(
            l.learner.policy_of(w),
            l.meta.method,
            m,
            l.terrain.clone(),
            &starts,
            EvalPolicy::Stochastic,
            1,
            t.eval_seed,
            &mut oracle,
        )
        .unwrap();
        let records: Vec<_> = done.iter().map(|e| e.record).collect();
        let s = hexgait_core::metrics::Summary::of(&records);
        (s.asr, s.aer.unwrap_or(0.0), s.aes, done)
    };
    let (asr, aer, aes, avg) = replay(EvalWeights::Averaged);
    assert_eq!((asr, aer, aes), (rec.asr, rec.aer, rec.aes));
    let (_, _, _, cur) = replay(EvalWeights::Current);
    let plans = |d: &[hexgait_agents::rollout::Evaluated]| {
        d.iter()
            .map(|e| format!("{:?}", e.plan))
            .collect::<Vec<_>>()
    };
    assert_ne!(plans(&avg), plans(&cur), "the two weights must play apart");
}

#[test]
fn every_method_trains_with_local_observations_hybrid_masac_with_sectors_and_their_checkpoints_load(
) {
    use hexgait_core::game::ObservationMode;
    // Every method with `local`; Hybrid-MASAC also with `sectors` (the same width, another order).
    let runs = Method::ALL
        .iter()
        .map(|&m| (ObservationMode::Local, m))
        .chain([(ObservationMode::Sectors, Method::HybridMasac)]);
    for (mode, m) in runs {
        let mut model = ModelConfig::default();
        model.game.observation = mode;
        let paper = m.obs_dim(&ModelConfig::default().game);
        let local = m.obs_dim(&model.game);
        let per_leg = 3 * model.game.local_piles;
        assert_eq!(
            local - paper,
            if m.agents() == 6 {
                per_leg
            } else {
                6 * per_leg
            }
        );
        let dir = common::scratch(&format!("{}-{m}", mode.name()));
        let mut sut = Trainer::new(
            m,
            model.clone(),
            common::tiny_agent(),
            common::field(),
            5,
            &dir,
        )
        .unwrap();
        sut.run(episodes(2), &mut |_| {}).unwrap();
        assert!(sut.meta().counters.updates > 0, "{m}");
        assert_eq!(
            sut.buffer().shape().obs,
            local,
            "{m}: the replay holds the wider rows"
        );
        let l = load_checkpoint(&dir, Device::Cpu).unwrap();
        assert_eq!(l.meta.model.game.observation, mode);
        assert_eq!(l.learner.shape().obs, local as i64, "{m}");
    }
}
