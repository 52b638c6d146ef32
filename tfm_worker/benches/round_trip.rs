//! The TFM round trip over iceoryx2 against an in-process call on the same batch.
//!
//! A `hexgait-tfm-worker` process (this crate's binary) serves; the bench is its client through
//! [`TfmPool`], the oracle the actors use. Two batches of 16:
//! - `cheap16`: transitions that fail the phase check at once, so the solve is nearly free and
//!   the round trip is almost all overhead (encoding, shared memory, wake-up, decoding);
//! - `full16`: transitions that reach `T_d` (the expensive, realistic check).
//!
//! Overhead per batch = median(iceoryx2) - median(in_process). Run with
//! `cargo bench -p hexgait-tfm-worker --bench round_trip` (`HEXGAIT_BENCH_POOL_SPIN_US=N`: the
//! client spins N microseconds before blocking on its wake-up event, default 50).

#![allow(missing_docs)]

use std::hint::black_box;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use hexgait_core::game::{sample_transitions, FeasibilityOracle};
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::tfm::GaitMode;
use hexgait_core::ModelConfig;
use hexgait_tfm_worker::{PoolOptions, TfmPool};

struct Kill(Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn benches(c: &mut Criterion) {
    let cfg = ModelConfig::default();
    let tfm = cfg.build_tfm(GaitMode::Free).unwrap();
    let terrain = Arc::new(Terrain::generate(EnvKind::E3, 150, 1, &cfg.terrain).unwrap());
    let full = sample_transitions(&tfm, &terrain, &cfg.game, 16, 1, true).unwrap();
    let mut cheap = full.clone();
    for t in &mut cheap {
        t.support = [false; 6];
        t.to = t.from;
    }
    assert!(tfm.check_batch(&cheap).iter().all(|v| v
        .as_ref()
        .is_ok_and(|v| v.failed == Some(hexgait_core::tfm::Check::Phase))));

    let group = format!("bench-{}", std::process::id());
    let _worker = Kill(
        Command::new(env!("CARGO_BIN_EXE_hexgait-tfm-worker"))
            .args(["--group", &group, "--id", "0"])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()
            .expect("starting hexgait-tfm-worker"),
    );
    // HEXGAIT_BENCH_POOL_SPIN_US: the client's spin before it blocks (default: the pool's).
    let mut opts = PoolOptions::new(&group, 1);
    if let Some(us) = std::env::var("HEXGAIT_BENCH_POOL_SPIN_US")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        opts.spin = Duration::from_micros(us);
    }
    eprintln!("pool spin {:?}", opts.spin);
    let mut pool = TfmPool::new(&tfm, opts).unwrap();
    let t0 = Instant::now();
    while pool.ready_workers() == 0 {
        // The first batch connects and configures.
        let _ = pool.check_batch(GaitMode::Free, &cheap[..1]);
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the worker did not come up"
        );
    }
    assert_eq!(
        pool.check_batch(GaitMode::Free, &full).unwrap(),
        tfm.check_batch(&full)
    );

    let mut g = c.benchmark_group("tfm_batch_round_trip");
    for (name, batch) in [("cheap16", &cheap), ("full16", &full)] {
        g.bench_function(format!("in_process/{name}"), |b| {
            b.iter(|| black_box(tfm.check_batch(black_box(batch))))
        });
        g.bench_function(format!("iceoryx2/{name}"), |b| {
            b.iter(|| black_box(pool.check_batch(GaitMode::Free, black_box(batch)).unwrap()))
        });
    }
    g.finish();
    eprintln!("pool: {:?}", pool.stats());
}

criterion_group!(benches_group, benches);
criterion_main!(benches_group);
