//! Plays a checkpoint's stochastic policy on a few pairs and prints every step (diagnostics).
//! `cargo run --release -p hexgait-agents --example trace -- DIR [pairs]`
use hexgait_agents::checkpoint::load_checkpoint;
use hexgait_agents::policy::Draw;
use hexgait_agents::rollout::game_major;
use hexgait_core::game::Game;
use hexgait_core::metrics::evaluation_pairs;
use hexgait_core::tfm::GaitMode;
use rand::SeedableRng;
use tch::Tensor;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(&args[1]);
    let pairs: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(3);
    let l = load_checkpoint(&dir, tch::Device::Cpu)?;
    let m = l.meta.method;
    let model = &l.meta.model;
    let tfm = model.build_tfm(m.gait())?;
    let starts = evaluation_pairs(
        &model.build_tfm(GaitMode::Free)?,
        &l.terrain,
        &model.game,
        pairs,
        2,
    )?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    for s in starts {
        let mut g = Game::new(
            tfm.robot().clone(),
            l.terrain.clone(),
            model.game.clone(),
            s,
        )?;
        println!("pair: distance {:.0} mm", 1000.0 * s.distance());
        loop {
            let mut flat = Vec::new();
            m.observe(&g, &mut flat);
            let obs = Tensor::from_slice(&flat)
                .view([1, m.agents() as i64, m.obs_dim(&model.game) as i64])
                .permute([1, 0, 2])
                .contiguous();
            let (o, a) = l.learner.policy().act(&obs, Draw::Sample(&mut rng))?;
            let (o, a) = game_major(&o, &a)?;
            let act = m.decode(&g, &o, &a)?;
            let p = g.propose(&act)?;
            let v = tfm.check(&p.transition)?;
            let before = g.state().stance.pose.position;
            let d0 = (before.xy() - s.target).norm();
            let out = g.apply(&p, &v);
            let after = g.state().stance.pose.position;
            let d1 = (after.xy() - s.target).norm();
            let sup: String = p
                .transition
                .support
                .iter()
                .map(|x| if *x { 'S' } else { 'w' })
                .collect();
            let db = p.transition.to.pose.position - before;
            println!(
                "{:3} {sup} body ({:+.3},{:+.3},{:+.3}) {} {:?}/{:?} kin {} dist {:.0}->{:.0} r {:.2}",
                g.state().step, db.x, db.y, db.z,
                if v.feasible { "ok " } else { "BAD" }, v.failed, v.leg, p.kinematic_violations(),
                1000.0 * d0, 1000.0 * d1, out.rewards.iter().sum::<f64>() / 6.0
            );
            if out.done {
                println!("success {}", out.success);
                break;
            }
        }
    }
    Ok(())
}
