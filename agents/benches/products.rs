//! The update's per-agent layers, libtorch against [`hexgait_agents::kernels`] (issue 45).
//!
//! ```text
//! cargo bench -p hexgait-agents --bench products [-- --json OUT]   (OUT relative to the workspace)
//! ```
//!
//! For each layer shape of one Hybrid-MASAC update at batch 1 024 (six agents, Table 4's and
//! `SacConfig`'s widths; `rows` is `B` or `K B` with `K = 2` options), it times the forward
//! pass (a layer and its activation) and the forward and backward passes (every gradient: the
//! input's, the weights' and the biases'), as [`hexgait_agents::nets::MultiLinear`] does them in
//! libtorch and as the kernels do them, on `HEXGAIT_TORCH_THREADS` threads (default 2: libtorch's
//! intra-op threads, rayon's pool for the kernels). Medians of 9 runs of `reps` calls, after a
//! warm-up, in three rounds of both sides; each figure is the median of its rounds. `update_estimate_ms` weighs each shape by its uses in one update (forward only in the
//! target and for the others' encodings, forward and backward elsewhere): an estimate of what the
//! update's layers cost on either path, which counts a full backward where the update needs only
//! part of one.
#![allow(missing_docs)]

use std::time::Instant;

use hexgait_agents::kernels::{
    multi_linear, multi_linear_backward, Activation, LayerGrads, LayerShape,
};
use serde::Serialize;
use tch::{nn, Device, Kind, Tensor};

const AGENTS: usize = 6;
const B: usize = 1024;

/// A layer of the update and its uses in one update: forward only, and forward with backward.
struct Use {
    name: &'static str,
    rows: usize,
    inputs: usize,
    outputs: usize,
    act: Activation,
    forward_only: usize,
    with_backward: usize,
}

/// The layers of one update (`agents/src/sac.rs::Learner::update`, `agents/src/nets.rs`).
fn uses() -> Vec<Use> {
    use Activation::{Identity, Relu};
    let u = |name, rows, inputs, outputs, act, forward_only, with_backward| Use {
        name,
        rows,
        inputs,
        outputs,
        act,
        forward_only,
        with_backward,
    };
    vec![
        // The policy: the target policy's forward, the policy's forward and backward.
        u("policy l1", B, 29, 64, Relu, 1, 1),
        u("policy l2", B, 64, 64, Relu, 1, 1),
        u("policy logits", B, 64, 2, Identity, 1, 1),
        u("policy mean", B, 64, 8, Identity, 1, 1),
        u("policy log_std", B, 64, 8, Identity, 1, 1),
        // The critics' g: own encodings over K B rows (two target critics forward, two critics
        // in the policy step with backward); the others' over B rows (four forward); the taken
        // option's in the critic loss (two with backward).
        u("critic g, K B rows", 2 * B, 39, 32, Relu, 2, 2),
        u("critic g, B rows", B, 39, 32, Relu, 4, 2),
        // The critics' f: K B rows in the target and the policy step, B in the critic loss.
        u("critic f1, K B rows", 2 * B, 64, 64, Relu, 2, 2),
        u("critic f2, K B rows", 2 * B, 64, 1, Identity, 2, 2),
        u("critic f1, B rows", B, 64, 64, Relu, 0, 2),
        u("critic f2, B rows", B, 64, 1, Identity, 0, 2),
    ]
}

fn median_ms(mut f: impl FnMut(), reps: usize) -> f64 {
    for _ in 0..reps.min(20) {
        f();
    }
    let mut runs: Vec<f64> = (0..9)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..reps {
                f();
            }
            t.elapsed().as_secs_f64() * 1e3 / reps as f64
        })
        .collect();
    runs.sort_by(f64::total_cmp);
    runs[4]
}

#[derive(Serialize)]
struct Row {
    layer: &'static str,
    rows: usize,
    inputs: usize,
    outputs: usize,
    uses_forward_only: usize,
    uses_with_backward: usize,
    gflop_forward: f64,
    libtorch_forward_ms: f64,
    kernels_forward_ms: f64,
    libtorch_forward_backward_ms: f64,
    kernels_forward_backward_ms: f64,
}

fn measure(u: &Use) -> Row {
    let f = (Kind::Float, Device::Cpu);
    let shape = LayerShape {
        agents: AGENTS,
        rows: u.rows,
        inputs: u.inputs,
        outputs: u.outputs,
    };
    let (n, r, i, o) = (
        AGENTS as i64,
        u.rows as i64,
        u.inputs as i64,
        u.outputs as i64,
    );
    let vs = nn::VarStore::new(Device::Cpu);
    let layer = hexgait_agents::nets::MultiLinear::new(&vs.root(), n, i, o);
    let x = Tensor::randn([n, r, i], f).set_requires_grad(true);
    let dy = Tensor::randn([n, r, o], f);
    let act = |z: Tensor| match u.act {
        Activation::Relu => z.relu(),
        Activation::Identity => z,
    };
    let flops = 2.0 * (AGENTS * u.rows * u.inputs * u.outputs) as f64;
    let reps = ((2e8 / flops) as usize).clamp(10, 400);
    let torch_fwd = median_ms(|| drop(tch::no_grad(|| act(layer.forward(&x)))), reps);
    let mut params = vec![
        layer.w.shallow_clone(),
        layer.b.shallow_clone(),
        x.shallow_clone(),
    ];
    let torch_bwd = median_ms(
        || {
            for p in &mut params {
                p.zero_grad();
            }
            // `dy` as the output's gradient (one product and sum more than the layer's own).
            (act(layer.forward(&x)) * &dy).sum(Kind::Float).backward();
        },
        reps,
    );

    let v = |t: &Tensor| Vec::<f32>::try_from(t.detach().contiguous().view([-1])).unwrap();
    let (xs, ws, bs, dys) = (v(&x), v(&layer.w), v(&layer.b), v(&dy));
    let mut y = vec![0.0; AGENTS * u.rows * u.outputs];
    let kern_fwd = median_ms(|| multi_linear(shape, &xs, &ws, &bs, u.act, &mut y), reps);
    let (mut d, mut gx, mut gw, mut gb) = (
        dys.clone(),
        vec![0.0; xs.len()],
        vec![0.0; ws.len()],
        vec![0.0; bs.len()],
    );
    let kern_bwd = median_ms(
        || {
            multi_linear(shape, &xs, &ws, &bs, u.act, &mut y);
            d.copy_from_slice(&dys);
            gw.fill(0.0);
            gb.fill(0.0);
            multi_linear_backward(
                shape,
                &xs,
                &ws,
                &y,
                u.act,
                &mut d,
                LayerGrads {
                    x: Some(&mut gx),
                    w: Some(&mut gw),
                    b: Some(&mut gb),
                },
            );
        },
        reps,
    );
    let r3 = |v: f64| (v * 1e3).round() / 1e3;
    Row {
        layer: u.name,
        rows: u.rows,
        inputs: u.inputs,
        outputs: u.outputs,
        uses_forward_only: u.forward_only,
        uses_with_backward: u.with_backward,
        gflop_forward: r3(flops / 1e9),
        libtorch_forward_ms: r3(torch_fwd),
        kernels_forward_ms: r3(kern_fwd),
        libtorch_forward_backward_ms: r3(torch_bwd),
        kernels_forward_backward_ms: r3(kern_bwd),
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let json = args
        .iter()
        .position(|a| a == "--json")
        .and_then(|k| args.get(k + 1).cloned());
    let threads: usize = std::env::var("HEXGAIT_TORCH_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2);
    tch::set_num_threads(threads as i32);
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .expect("rayon's pool");
    tch::manual_seed(0);
    let mut rows = Vec::new();
    let (mut torch_total, mut kern_total) = (0.0, 0.0);
    println!(
        "{:<22} {:>6} {:>4} {:>4}  {:>9} {:>9}  {:>9} {:>9}  (ms; forward, then forward and backward)",
        "layer", "rows", "in", "out", "libtorch", "kernels", "libtorch", "kernels"
    );
    for u in uses() {
        // This host's speed moves between runs: three rounds of both sides, the median of each.
        let rounds: Vec<Row> = (0..3).map(|_| measure(&u)).collect();
        let mid = |f: fn(&Row) -> f64| {
            let mut v: Vec<f64> = rounds.iter().map(f).collect();
            v.sort_by(f64::total_cmp);
            v[1]
        };
        let row = Row {
            libtorch_forward_ms: mid(|r| r.libtorch_forward_ms),
            kernels_forward_ms: mid(|r| r.kernels_forward_ms),
            libtorch_forward_backward_ms: mid(|r| r.libtorch_forward_backward_ms),
            kernels_forward_backward_ms: mid(|r| r.kernels_forward_backward_ms),
            ..rounds.into_iter().next().expect("three rounds")
        };
        println!(
            "{:<22} {:>6} {:>4} {:>4}  {:>9.3} {:>9.3}  {:>9.3} {:>9.3}",
            row.layer,
            row.rows,
            row.inputs,
            row.outputs,
            row.libtorch_forward_ms,
            row.kernels_forward_ms,
            row.libtorch_forward_backward_ms,
            row.kernels_forward_backward_ms
        );
        torch_total += u.forward_only as f64 * row.libtorch_forward_ms
            + u.with_backward as f64 * row.libtorch_forward_backward_ms;
        kern_total += u.forward_only as f64 * row.kernels_forward_ms
            + u.with_backward as f64 * row.kernels_forward_backward_ms;
        rows.push(row);
    }
    println!(
        "one update's layers: libtorch {torch_total:.2} ms, kernels {kern_total:.2} ms ({:.2}x)",
        torch_total / kern_total
    );
    if let Some(path) = json {
        let commit = std::process::Command::new("git")
            .args(["rev-parse", "--short", "HEAD"])
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .unwrap_or_default();
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|t| {
                t.lines()
                    .find(|l| l.starts_with("model name"))
                    .and_then(|l| l.split(':').nth(1))
                    .map(|m| m.trim().to_string())
            })
            .unwrap_or_else(|| "unknown".into());
        let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
        let out = serde_json::json!({
            "host": format!("{cpu}, {cores} cores"),
            "what": "issue 45: the update's per-agent layers, libtorch (MultiLinear and its activation) against agents/src/kernels.rs (the gemm crate, agents as rayon tasks)",
            "commit": commit,
            "command": format!("cargo bench -p hexgait-agents --bench products -- --json {path}"),
            "threads": threads,
            "agents": AGENTS,
            "rows": "ms: the median of three rounds, each the median of 9 runs of 10 to 400 calls",
            "layers": rows,
            "update_estimate_ms": {
                "libtorch": (torch_total * 100.0).round() / 100.0,
                "kernels": (kern_total * 100.0).round() / 100.0,
            },
        });
        // cargo runs a bench in its package's folder: a relative path is the workspace's.
        let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join(&path);
        std::fs::write(&file, serde_json::to_string_pretty(&out).unwrap() + "\n")
            .unwrap_or_else(|e| panic!("writing {}: {e}", file.display()));
        println!("wrote {path}");
    }
}
