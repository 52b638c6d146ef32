//! A scripted walker for sanity checks of the game: the body heads straight for the target at
//! full step and HFG-DRL's rule-based lower layer picks the gait and footholds.
//! `cargo run --release -p hexgait-agents --example scripted -- [env] [piles] [pairs]`; with
//! `SCRIPTED_TRIPOD=k` the walker alternates tripods at `k` times the full body step instead, and
//! `SCRIPTED_FOOTHOLD=reachable` sets `game.foothold`.

use hexgait_agents::spec::hfg_lower_layer;
use hexgait_core::game::{Game, HybridAction, LegAction, Phase};

use hexgait_core::metrics::{evaluation_pairs, EpisodeRecord, Summary};
use hexgait_core::terrain::Terrain;
use hexgait_core::tfm::{GaitMode, TRIPODS};
use hexgait_core::ModelConfig;
use std::sync::Arc;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let env = args
        .get(1)
        .map(String::as_str)
        .unwrap_or("e3")
        .parse()
        .map_err(anyhow::Error::msg)?;
    let piles = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(150);
    let pairs = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(50);
    let mut model = ModelConfig::default();
    // `SCRIPTED_FOOTHOLD=reachable`: the `game.foothold` rule (default: the paper's nearest pile).
    if let Ok(rule) = std::env::var("SCRIPTED_FOOTHOLD") {
        model.game.foothold = serde_json::from_value(serde_json::Value::String(rule))?;
    }
    let terrain = Arc::new(Terrain::generate(env, piles, 1, &model.terrain)?);
    let tfm = model.build_tfm(GaitMode::Free)?;
    let starts = evaluation_pairs(&tfm, &terrain, &model.game, pairs, 2)?;
    let mut records = Vec::new();
    let mut feasible = 0usize;
    let mut total = 0usize;
    for s in starts {
        let mut g = Game::new(tfm.robot().clone(), terrain.clone(), model.game.clone(), s)?;
        if std::env::var("SCRIPTED_TRACE").is_ok() {
            let r = tfm.robot();
            let st = g.state().stance;
            let d = s.target - st.pose.position.xy();
            for k in [0.0, 0.0125, 0.025, 0.05] {
                let mut pose = st.pose;
                pose.position.x += k * d.x / d.norm();
                pose.position.y += k * d.y / d.norm();
                let m: Vec<String> = (0..6)
                    .map(|i| {
                        format!(
                            "{:.4}",
                            r.foot_margin(
                                hexgait_core::robot::LegId(i),
                                &pose,
                                &st.feet[i as usize]
                            )
                        )
                    })
                    .collect();
                let fb: Vec<String> = (0..6)
                    .map(|i| {
                        let p = pose.to_body(&st.feet[i]);
                        format!("({:.3},{:.3},{:.3})", p.x, p.y, p.z)
                    })
                    .collect();
                eprintln!("shift {k}: margins {m:?} feet(body) {fb:?}");
            }
        }
        loop {
            let d = s.target - g.state().stance.pose.position.xy();
            let dir = d / d.norm().max(1e-9);
            let act = if let Ok(speed) = std::env::var("SCRIPTED_TRIPOD") {
                // The simplest walker: alternate tripods, swing feet to the pile nearest their
                // nominal place (a zero swing action), body straight at the target.
                let k: f64 = speed.parse().unwrap_or(1.0);
                let swing = TRIPODS[g.next_swing_tripod()];
                HybridAction {
                    legs: std::array::from_fn(|i| {
                        LegAction::from_normalized(
                            Phase::from_support(!swing[i]),
                            [0.0; 3],
                            [k * dir.x, k * dir.y, 0.0, 0.0, 0.0],
                            &model.game.bounds,
                        )
                    }),
                }
            } else {
                hfg_lower_layer(&g, [dir.x, dir.y, 0.0, 0.0, 0.0])
            };
            let p = g.propose(&act)?;
            let v = tfm.check(&p.transition)?;
            feasible += usize::from(v.feasible);
            if !v.feasible && std::env::var("SCRIPTED_DEBUG").is_ok() {
                eprintln!(
                    "{:?} {:?} {:?} margin {:.4} support {:?} kin_viol {}",
                    v.failed,
                    v.stage,
                    v.leg,
                    v.margin,
                    p.transition.support,
                    p.kinematic_violations()
                );
            }
            total += 1;
            let o = g.apply(&p, &v);
            if std::env::var("SCRIPTED_TRACE").is_ok() {
                let pp = g.state().stance.pose.position;
                eprintln!("step {} body ({:.3},{:.3},{:.3}) target ({:.3},{:.3}) support {:?} feasible {}", g.state().step, pp.x, pp.y, pp.z, s.target.x, s.target.y, p.transition.support, v.feasible);
            }
            if o.done {
                records.push(EpisodeRecord {
                    steps: g.state().step as usize,
                    distance_mm: s.distance() * 1000.0,
                    total_reward: Some(g.total_reward()),
                    success: o.success,
                });
                break;
            }
        }
    }
    let sm = Summary::of(&records);
    println!(
        "scripted on {env}/{piles}: AER {:.3} AES {:.3} ASR {:.0}% feasible steps {:.0}%",
        sm.aer.unwrap_or(0.0),
        sm.aes,
        100.0 * sm.asr,
        100.0 * feasible as f64 / total as f64
    );
    Ok(())
}
