//! The choice of `tfm.closed_form_tangent_share` on the tuning fields (docs/results/protocol.md:
//! E3/150 field seeds 20001-20004; the benches report on field seed 1): for each share, how many
//! of the transitions that reach the dynamics the closed form accepts without Clarabel, and the
//! mean time of a check of those transitions. Prints one JSON object.
//!
//! `cargo run --release -p hexgait-core --example closed_form_sweep > FILE`

use std::sync::Arc;
use std::time::Instant;

use hexgait_core::game::sample_transitions;
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::tfm::{Check, GaitMode};
use hexgait_core::ModelConfig;

fn main() {
    let mut cfg = ModelConfig::default();
    cfg.tfm.closed_form_accept = false;
    let clarabel = cfg.build_tfm(GaitMode::Free).unwrap();
    let mut reaching = Vec::new();
    for seed in 20_001..=20_004 {
        let terrain = Arc::new(Terrain::generate(EnvKind::E3, 150, seed, &cfg.terrain).unwrap());
        let ts = sample_transitions(&clarabel, &terrain, &cfg.game, 500, seed, true).unwrap();
        for t in ts {
            let v = clarabel.check(&t).unwrap();
            if v.feasible || v.failed == Some(Check::Dynamics) {
                reaching.push((t, v));
            }
        }
    }
    let feasible = reaching.iter().filter(|(_, v)| v.feasible).count();
    let mut rows = Vec::new();
    for share in [1.0, 0.5, 0.25, 0.1, 0.05, 0.02] {
        let mut c = cfg.clone();
        c.tfm.closed_form_accept = true;
        c.tfm.closed_form_tangent_share = share;
        let tfm = c.build_tfm(GaitMode::Free).unwrap();
        let mut accepted = 0;
        for (t, v) in &reaching {
            let w = tfm.check(t).unwrap();
            assert_eq!(w.feasible, v.feasible, "a verdict changed at share {share}");
            accepted += usize::from((w.margin - v.margin).abs() > 1e-4);
        }
        let t0 = Instant::now();
        for _ in 0..3 {
            for (t, _) in &reaching {
                std::hint::black_box(tfm.check(t).unwrap());
            }
        }
        let mean_us = t0.elapsed().as_secs_f64() * 1e6 / (3 * reaching.len()) as f64;
        rows.push(serde_json::json!({
            "share": share,
            "accepted_without_clarabel": accepted,
            "mean_check_us": (mean_us * 10.0).round() / 10.0,
        }));
    }
    let out = serde_json::json!({
        "what": "tfm.closed_form_tangent_share on the tuning fields: transitions accepted without Clarabel",
        "fields": "E3/150, field seeds 20001-20004, 500 sampled transitions each (sample_transitions, full_only)",
        "reaching_dynamics": reaching.len(),
        "feasible": feasible,
        "rows": rows,
    });
    println!("{}", serde_json::to_string_pretty(&out).unwrap());
}
