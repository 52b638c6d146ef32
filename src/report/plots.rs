//! The report's figures (SVG beside the report, a Markdown line each): Fig. 5 (learning curves,
//! and training ASR against minutes), Fig. 4b and Fig. 8 (a trained plan and its coxa angles),
//! Fig. 7 (gait types), Fig. 9 (passable areas).

use anyhow::Result;

use hexgait_agents::Method;
use hexgait_core::robot::{LegId, Robot, LEGS};
use hexgait_core::terrain::Terrain;

use super::tables::PAPER_VARIANT;
use super::{running_asr, Inputs, Run};
use crate::charts::{heat_map, line_chart, palette, stacked_bars, Line};
use crate::learn::EvalReport;

/// Moving average of the last `w` values.
fn moving(v: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(v.len());
    let mut sum = 0.0;
    for i in 0..v.len() {
        sum += v[i].1;
        if i >= w {
            sum -= v[i - w].1;
        }
        out.push((v[i].0, sum / (i + 1).min(w) as f64));
    }
    out
}

fn coxa_angles(robot: &Robot, plan: &hexgait_core::astar::Plan) -> Vec<Vec<(f64, f64)>> {
    (0..LEGS)
        .map(|i| {
            plan.stances
                .iter()
                .enumerate()
                .filter_map(|(k, s)| {
                    let leg = LegId(i as u8);
                    let q = robot.ik_body(leg, &s.pose.to_body(&s.feet[i])).ok()?;
                    Some((k as f64, q.coxa.to_degrees()))
                })
                .collect()
        })
        .collect()
}

fn passable(evals: &[&EvalReport], size: f64, n: usize) -> Vec<Vec<f64>> {
    let mut grid = vec![vec![0.0; n]; n];
    for e in evals {
        for p in e.pairs.iter().filter(|p| p.record.success) {
            let mut seen = vec![vec![false; n]; n];
            for s in &p.plan.stances {
                let c = ((s.pose.position.x / size) * n as f64)
                    .floor()
                    .clamp(0.0, (n - 1) as f64) as usize;
                let r = ((s.pose.position.y / size) * n as f64)
                    .floor()
                    .clamp(0.0, (n - 1) as f64) as usize;
                if !seen[r][c] {
                    seen[r][c] = true;
                    grid[r][c] += 1.0;
                }
            }
        }
    }
    let max = grid.iter().flatten().copied().fold(0.0, f64::max);
    if max > 0.0 {
        for row in &mut grid {
            for v in row {
                *v /= max;
            }
        }
    }
    grid
}

/// Fig. 5: learning curves in E3/150, and the training ASR at 5, 10, ... 30 minutes.
pub(super) fn fig5(x: &Inputs) -> Result<String> {
    let (dir, sources) = (x.dir, &x.sources);
    let mut s = String::new();
    let e3: Vec<&Run> = sources.clone();
    if !e3.is_empty() {
        for (name, file, fixed, minutes) in [
            ("AER", "fig5-aer.svg", None, false),
            ("AES", "fig5-aes.svg", None, false),
            ("ASR", "fig5-asr.svg", Some((0.0, 1.0)), false),
            ("ASR", "fig5-asr-minutes.svg", Some((0.0, 1.0)), true),
        ] {
            let lines: Vec<Line> = e3
                .iter()
                .enumerate()
                .map(|(i, r)| {
                    let raw: Vec<(f64, f64)> = r
                        .curve
                        .iter()
                        .map(|p| {
                            (
                                if minutes {
                                    p.secs / 60.0
                                } else {
                                    p.episode as f64
                                },
                                match name {
                                    "AER" => p.reward_per_step,
                                    "AES" => p.steps_per_mm,
                                    _ => f64::from(u8::from(p.success)),
                                },
                            )
                        })
                        .collect();
                    Line {
                        points: moving(&raw, 200),
                        colour: palette(i),
                        label: format!(
                            "seed {} ({})",
                            r.meta.seed,
                            r.meta.model.game.observation.name()
                        ),
                    }
                })
                .collect();
            line_chart(
                &dir.join(file),
                &format!(
                    "Fig. 5: {name} while training, E3, 150 piles (mean of last 200 episodes)"
                ),
                if minutes {
                    "training minutes"
                } else {
                    "episode"
                },
                name,
                &lines,
                fixed,
            )?;
            s.push_str(&format!("![Fig. 5 {name}]({file})\n"));
        }
        s.push_str("\nTraining ASR (last 200 episodes) against training minutes:\n\n| run | observation | 5 min | 10 min | 15 min | 20 min | 25 min | 30 min | end |\n|---|---|---|---|---|---|---|---|---|\n");
        for r in &e3 {
            let asr = running_asr(&r.curve, r.meta.agent.train.window);
            let at = |mins: f64| -> String {
                let n = r.curve.iter().take_while(|p| p.secs <= 60.0 * mins).count();
                match (n, r.curve.last()) {
                    (0, _) => "—".into(),
                    (_, Some(last)) if last.secs < 60.0 * mins - 30.0 => "—".into(),
                    _ => format!("{:.0}%", 100.0 * asr[n - 1]),
                }
            };
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                r.dir.display(),
                r.meta.model.game.observation.name(),
                at(5.0),
                at(10.0),
                at(15.0),
                at(20.0),
                at(25.0),
                at(30.0),
                asr.last()
                    .map_or("—".into(), |a| format!("{:.0}%", 100.0 * a)),
            ));
        }
        s.push('\n');
    }
    Ok(s)
}

/// Fig. 4b and Fig. 8: a trained plan (the first that reached its target) and its coxa angles.
pub(super) fn fig4b_fig8(x: &Inputs) -> Result<String> {
    let (dir, e3) = (x.dir, &x.sources);
    let mut s = String::new();
    if let Some((run, e)) = e3.iter().find_map(|r| r.eval.as_ref().map(|e| (r, e))) {
        let terrain = Terrain::from_data(run.meta.terrain.clone())?;
        let robot = Robot::new(run.meta.model.robot.clone())?;
        let pick = e
            .pairs
            .iter()
            .position(|p| p.record.success)
            .or(if e.pairs.is_empty() { None } else { Some(0) });
        if let Some(i) = pick {
            let p = &e.pairs[i];
            hexgait_cli::draw::plan_svg(
                &terrain,
                &robot,
                &p.plan,
                &p.start,
                run.meta.model.game.target_radius,
                &dir.join("fig4b-plan.svg"),
            )?;
            s.push_str(&format!("Fig. 4b: pair {i} of the evaluation of {} ({}; {} steps): ![Fig. 4b](fig4b-plan.svg)\n\n", run.dir.display(), if p.record.success { "reached the target" } else { "did not reach the target" }, p.record.steps));
            let lines: Vec<Line> = coxa_angles(&robot, &p.plan)
                .into_iter()
                .enumerate()
                .map(|(l, pts)| Line {
                    points: pts,
                    colour: palette(l),
                    label: LegId(l as u8).name().to_string(),
                })
                .collect();
            line_chart(
                &dir.join("fig8-coxa.svg"),
                "Fig. 8: coxa angles along the plan of Fig. 4b (limits ±45°)",
                "step",
                "coxa angle [deg]",
                &lines,
                Some((-50.0, 50.0)),
            )?;
            s.push_str("![Fig. 8](fig8-coxa.svg)\n\n");
        }
    }
    Ok(s)
}

/// Fig. 7: gait types of the paper's variant, and their table.
pub(super) fn fig7(x: &Inputs) -> Result<String> {
    let (dir, groups) = (x.dir, &x.groups);
    let mut s = String::new();
    let mut bars = Vec::new();
    for piles in [300, 200, 150] {
        for env in ["e1", "e2", "e3"] {
            if let Some(g) = groups.get(&(
                "hybrid-masac".into(),
                env.into(),
                piles,
                PAPER_VARIANT.to_string(),
            )) {
                let n = g.len() as f64;
                let avg = |f: fn(&EvalReport) -> f64| g.iter().map(|e| f(e)).sum::<f64>() / n;
                bars.push((
                    format!("{}/{piles}", env.to_uppercase()),
                    vec![
                        avg(|e| e.gaits.tripod),
                        avg(|e| e.gaits.quadruped),
                        avg(|e| e.gaits.wave),
                        avg(|e| e.gaits.other),
                    ],
                ));
            }
        }
    }
    if !bars.is_empty() {
        stacked_bars(
            &dir.join("fig7-gaits.svg"),
            "Fig. 7: gait types of Hybrid-MASAC plans (share of steps; variant paper)",
            &bars,
            &["tripod", "quadruped", "wave", "other"],
        )?;
        s.push_str("![Fig. 7](fig7-gaits.svg)\n\n");
        s.push_str("| field | tripod | quadruped | wave | other |\n|---|---|---|---|---|\n");
        for (name, v) in &bars {
            s.push_str(&format!(
                "| {name} | {:.0}% | {:.0}% | {:.0}% | {:.0}% |\n",
                100.0 * v[0],
                100.0 * v[1],
                100.0 * v[2],
                100.0 * v[3]
            ));
        }
        s.push('\n');
    }
    Ok(s)
}

/// Fig. 9: passable areas, free (Hybrid-MASAC) against tripod (SAC-Tripod).
pub(super) fn fig9(x: &Inputs) -> Result<String> {
    let (dir, scratch) = (x.dir, &x.scratch);
    let mut s = String::new();
    for (m, file, title) in [
        (
            Method::HybridMasac,
            "fig9-free.svg",
            "Fig. 9a: COM cells passed by successful plans, free gait (Hybrid-MASAC)",
        ),
        (
            Method::SacTripod,
            "fig9-tripod.svg",
            "Fig. 9b: the same, tripod gait (SAC-Tripod)",
        ),
    ] {
        let evals: Vec<&EvalReport> = scratch
            .iter()
            .filter(|r| r.meta.method == m && r.meta.field.env == "e3" && r.meta.field.piles == 150)
            .filter_map(|r| r.eval.as_ref())
            .collect();
        if let Some(first) = scratch
            .iter()
            .find(|r| r.meta.method == m && r.meta.field.env == "e3" && r.meta.field.piles == 150)
        {
            heat_map(
                &dir.join(file),
                title,
                &passable(&evals, first.meta.terrain.size, 20),
                first.meta.terrain.size,
            )?;
            s.push_str(&format!("![{title}]({file})\n"));
        }
    }
    Ok(s)
}
