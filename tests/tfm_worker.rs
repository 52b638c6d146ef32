//! `hexgait tfm-worker` processes over real iceoryx2, reached through the actors' oracle
//! ([`TfmPool`]): a worker killed with SIGKILL mid-request loses no step and answers none twice;
//! a restarted worker is used again; a frozen one (SIGSTOP) is routed around within the request
//! deadline and used again once it thaws (SIGCONT).

use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use hexgait_core::game::{sample_transitions, FeasibilityOracle};
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::tfm::GaitMode;
use hexgait_core::ModelConfig;
use hexgait_tfm_worker::{PoolOptions, TfmPool};

struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn worker(group: &str, id: u32) -> Proc {
    Proc(
        Command::new(env!("CARGO_BIN_EXE_hexgait"))
            .args(["tfm-worker", "--group", group, "--id", &id.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

fn kill9(p: &mut Proc) {
    p.0.kill().unwrap(); // SIGKILL
    p.0.wait().unwrap();
}

/// Drives the pool with small batches until `n` workers are connected and configured.
fn wait_ready(pool: &mut TfmPool, probe: &[hexgait_core::tfm::Transition], n: usize) {
    let t0 = Instant::now();
    while pool.ready_workers() < n {
        pool.check_batch(GaitMode::Free, probe).unwrap();
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "{n} workers not ready: {:?}",
            pool.stats()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_worker_killed_mid_request_loses_no_step_answers_none_twice_and_a_restarted_one_is_used() {
    let group = format!("test-{}-kill", std::process::id());
    let cfg = ModelConfig::default();
    let tfm = cfg.build_tfm(GaitMode::Free).unwrap();
    let terrain = Arc::new(Terrain::generate(EnvKind::E3, 150, 1, &cfg.terrain).unwrap());
    let batch = sample_transitions(&tfm, &terrain, &cfg.game, 600, 5, true).unwrap();
    let want = tfm.check_batch(&batch);
    let mut w0 = worker(&group, 0);
    let mut w1 = worker(&group, 1);
    let mut pool = TfmPool::new(
        &tfm,
        PoolOptions {
            unavailable_after: Duration::from_secs(30),
            ..PoolOptions::new(&group, 2)
        },
    )
    .unwrap();
    wait_ready(&mut pool, &batch[..2], 2);

    // Worker 0 is frozen before the batch goes out, so the part `submit` hands it is certainly
    // unanswered when it is killed: the test does not race the TFM's speed.
    signal(&w0, "-STOP");
    let ticket = pool.submit(GaitMode::Free, batch.clone()).unwrap();
    std::thread::sleep(Duration::from_millis(20));
    kill9(&mut w0);
    let got = loop {
        if let Some(a) = pool.poll(ticket, true).unwrap() {
            break a;
        }
    };
    assert_eq!(got.len(), batch.len());
    assert_eq!(got, want, "every answer once, and the right one");
    let s = pool.stats();
    assert_eq!(s.workers_lost, 1, "{s:?}");
    assert_eq!(s.duplicate_answers, 0, "{s:?}");
    assert!(
        s.parts_resent >= 1,
        "the dead worker's part went elsewhere: {s:?}"
    );

    // Through the survivor alone.
    assert_eq!(pool.check_batch(GaitMode::Free, &batch).unwrap(), want);

    // Worker 0 again (its dead node is cleaned up), then worker 1 killed: worker 0 serves.
    let _w0 = worker(&group, 0);
    wait_ready(&mut pool, &batch[..2], 2);
    kill9(&mut w1);
    assert_eq!(pool.check_batch(GaitMode::Free, &batch).unwrap(), want);
    assert_eq!(pool.stats().workers_lost, 2);
    assert_eq!(pool.stats().duplicate_answers, 0);
}

#[test]
fn a_worker_started_with_a_bad_group_exits_with_a_clear_error() {
    let out = Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args(["tfm-worker", "--group", "no/slashes", "--id", "0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("letters, digits"), "{err}");
}

fn signal(p: &Proc, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &p.0.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig}");
}

#[test]
fn a_frozen_worker_is_routed_around_within_the_deadline_and_used_again_once_it_thaws() {
    let group = format!("test-{}-stop", std::process::id());
    let cfg = ModelConfig::default();
    let tfm = cfg.build_tfm(GaitMode::Free).unwrap();
    let terrain = Arc::new(Terrain::generate(EnvKind::E3, 150, 1, &cfg.terrain).unwrap());
    let batch = sample_transitions(&tfm, &terrain, &cfg.game, 600, 6, true).unwrap();
    let want = tfm.check_batch(&batch);
    let w0 = worker(&group, 0);
    let _w1 = worker(&group, 1);
    let deadline = Duration::from_secs(2);
    let mut pool = TfmPool::new(
        &tfm,
        PoolOptions {
            request_timeout: deadline,
            unavailable_after: Duration::from_secs(30),
            ..PoolOptions::new(&group, 2)
        },
    )
    .unwrap();
    wait_ready(&mut pool, &batch[..2], 2);

    // Worker 0 frozen (SIGSTOP: alive, silent) before the batch goes out, so the part `submit`
    // hands it is certainly unanswered (the TFM's speed is not raced): that part goes to worker
    // 1 once the deadline has passed, and the batch is answered whole, once.
    signal(&w0, "-STOP");
    let t0 = Instant::now();
    let ticket = pool.submit(GaitMode::Free, batch.clone()).unwrap();
    let got = loop {
        if let Some(a) = pool.poll(ticket, true).unwrap() {
            break a;
        }
    };
    let took = t0.elapsed();
    assert_eq!(got, want, "every answer once, and the right one");
    assert!(
        took < deadline * 3,
        "the frozen worker held the batch {took:?}"
    );
    // While frozen, batches go on through worker 1 without waiting for it.
    for _ in 0..3 {
        let t = Instant::now();
        assert_eq!(pool.check_batch(GaitMode::Free, &batch).unwrap(), want);
        assert!(
            t.elapsed() < deadline,
            "a batch waited {:?} for the frozen worker: {:?}",
            t.elapsed(),
            pool.stats()
        );
    }
    let s = pool.stats();
    assert!(
        s.workers_lost >= 1 && s.parts_resent >= 1 && s.duplicate_answers == 0,
        "{s:?}"
    );

    // Thawed (SIGCONT): it answers again and is used again.
    signal(&w0, "-CONT");
    wait_ready(&mut pool, &batch[..2], 2);
    assert_eq!(pool.check_batch(GaitMode::Free, &batch).unwrap(), want);
    assert_eq!(pool.stats().duplicate_answers, 0);
}

#[test]
fn every_worker_frozen_fails_the_step_as_unavailable_in_time_and_a_thawed_worker_is_used_again() {
    let group = format!("test-{}-allstop", std::process::id());
    let cfg = ModelConfig::default();
    let tfm = cfg.build_tfm(GaitMode::Free).unwrap();
    let terrain = Arc::new(Terrain::generate(EnvKind::E3, 150, 1, &cfg.terrain).unwrap());
    let batch = sample_transitions(&tfm, &terrain, &cfg.game, 200, 7, true).unwrap();
    let want = tfm.check_batch(&batch);
    let w0 = worker(&group, 0);
    let w1 = worker(&group, 1);
    let (request_timeout, unavailable_after) = (Duration::from_millis(500), Duration::from_secs(3));
    let mut pool = TfmPool::new(
        &tfm,
        PoolOptions {
            request_timeout,
            unavailable_after,
            ..PoolOptions::new(&group, 2)
        },
    )
    .unwrap();
    wait_ready(&mut pool, &batch[..2], 2);

    // Both frozen: the pool reconnects to them (they are alive) and sends their configuration
    // again, which they never answer; the step fails as unavailable, not as a hang.
    signal(&w0, "-STOP");
    signal(&w1, "-STOP");
    let t0 = Instant::now();
    let ticket = pool.submit(GaitMode::Free, batch.clone()).unwrap();
    let err = loop {
        match pool.poll(ticket, false) {
            Ok(Some(_)) => panic!("frozen workers answered"),
            Ok(None) => std::thread::sleep(Duration::from_millis(5)),
            Err(e) => break e,
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "every worker frozen: the step still waits after {:?}",
            t0.elapsed()
        );
    };
    let took = t0.elapsed();
    assert!(
        matches!(err, hexgait_core::error::OracleError::Unavailable(_)),
        "{err}"
    );
    assert!(
        took >= unavailable_after && took < unavailable_after + 4 * request_timeout,
        "Unavailable after {took:?}, documented {unavailable_after:?}"
    );

    // One thawed: the next batch goes through it.
    signal(&w1, "-CONT");
    let t1 = Instant::now();
    let got = loop {
        match pool.check_batch(GaitMode::Free, &batch) {
            Ok(a) => break a,
            Err(e) => assert!(
                t1.elapsed() < Duration::from_secs(30),
                "the thawed worker was not used again: {e}"
            ),
        }
    };
    assert_eq!(got, want);
    signal(&w0, "-CONT");
}
