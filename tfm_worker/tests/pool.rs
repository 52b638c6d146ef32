//! The pool against real workers over real iceoryx2 (worker threads in this process; the
//! process-level kill -9 test is `tests/tfm_worker.rs` of the CLI).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use hexgait_core::error::OracleError;
use hexgait_core::game::{sample_transitions, FeasibilityOracle};
use hexgait_core::terrain::{EnvKind, Terrain};
use hexgait_core::tfm::{GaitMode, Tfm, Transition};
use hexgait_core::ModelConfig;
use hexgait_tfm_worker::ipc;
use hexgait_tfm_worker::wire::{Reply, Request, TfmSpec};
use hexgait_tfm_worker::{serve, PoolOptions, TfmPool, WorkerCounters, WorkerOptions};
use iceoryx2::prelude::*;

fn group(name: &str) -> String {
    format!("test-{}-{name}", std::process::id())
}

struct Worker {
    stop: Arc<AtomicBool>,
    counters: Arc<WorkerCounters>,
    thread: Option<JoinHandle<()>>,
}

impl Worker {
    fn start(group: &str, id: u32) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(WorkerCounters::default());
        let (s, c, opts) = (
            stop.clone(),
            counters.clone(),
            WorkerOptions::new(group, id),
        );
        let thread = std::thread::spawn(move || serve(&opts, &s, &c).expect("worker serves"));
        let w = Self {
            stop,
            counters,
            thread: Some(thread),
        };
        // Ready once its service has a server.
        let node = ipc::node("hexgait-test-probe", false, None).unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if let Ok(rr) = ipc::request_response(&node, group, id, false) {
                if rr.dynamic_config().number_of_servers() == 1 {
                    return w;
                }
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        panic!("worker {id} of {group} did not come up");
    }

    fn stop(mut self) {
        self.stop.store(true, Ordering::SeqCst);
        self.thread.take().unwrap().join().unwrap();
    }
}

fn model() -> (Tfm, Vec<Transition>) {
    let cfg = ModelConfig::default();
    let tfm = cfg.build_tfm(GaitMode::Free).unwrap();
    let terrain = Arc::new(Terrain::generate(EnvKind::E3, 150, 1, &cfg.terrain).unwrap());
    let batch = sample_transitions(&tfm, &terrain, &cfg.game, 40, 7, false).unwrap();
    (tfm, batch)
}

fn options(group: &str, workers: u32) -> PoolOptions {
    PoolOptions {
        unavailable_after: Duration::from_secs(20),
        ..PoolOptions::new(group, workers)
    }
}

#[test]
fn answers_from_two_workers_equal_the_in_process_model_in_both_gaits() {
    let g = group("equal");
    let workers = [Worker::start(&g, 0), Worker::start(&g, 1)];
    let (tfm, batch) = model();
    let mut pool = TfmPool::new(&tfm, options(&g, 2)).unwrap();
    // A worker is configured on its first request, and an idle configured worker takes the next
    // part: until both are configured one of them may serve a whole batch. Warm up until both are.
    let deadline = Instant::now() + Duration::from_secs(10);
    while pool.ready_workers() < 2 {
        assert!(Instant::now() < deadline, "both workers configured");
        pool.check_batch(GaitMode::Free, &batch[..2]).unwrap();
    }
    let before: Vec<u64> = workers
        .iter()
        .map(|w| w.counters.transitions.load(Ordering::Relaxed))
        .collect();
    for mode in [GaitMode::Free, GaitMode::Tripod] {
        let got = pool.check_batch(mode, &batch).unwrap();
        assert_eq!(got, tfm.with_mode(mode).check_batch(&batch), "{mode:?}");
    }
    // Both workers took part: with both idle and configured, two parts go one to each.
    for (w, b) in workers.iter().zip(&before) {
        assert!(w.counters.transitions.load(Ordering::Relaxed) > *b);
    }
    assert!(pool.stats().parts_sent >= 4);
    for w in workers {
        w.stop();
    }
}

#[test]
fn many_batches_in_flight_each_get_their_own_answers() {
    let g = group("inflight");
    let workers = [Worker::start(&g, 0), Worker::start(&g, 1)];
    let (tfm, batch) = model();
    let mut pool = TfmPool::new(&tfm, options(&g, 2)).unwrap();
    let tickets: Vec<_> = batch
        .chunks(5)
        .map(|c| pool.submit(GaitMode::Free, c.to_vec()).unwrap())
        .collect();
    // Collected in reverse order of submission.
    for (t, c) in tickets.iter().zip(batch.chunks(5)).rev() {
        let a = loop {
            if let Some(a) = pool.poll(*t, true).unwrap() {
                break a;
            }
        };
        assert_eq!(a, tfm.check_batch(c));
    }
    assert!(matches!(
        pool.poll(tickets[0], false),
        Err(OracleError::UnknownTicket(_))
    ));
    for w in workers {
        w.stop();
    }
}

/// Sends raw bytes to worker 0 of `group` and reads the reply.
fn raw_request(group: &str, bytes: &[u8]) -> Reply {
    let node = ipc::node("hexgait-test-raw", false, None).unwrap();
    let rr = ipc::request_response(&node, group, 0, false).unwrap();
    let wake = ipc::wake(&node, group, 0, false).unwrap();
    let client = rr
        .client_builder()
        .initial_max_slice_len(64 * 1024)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .unwrap();
    let notifier = wake.notifier_builder().create().unwrap();
    let pending = client
        .loan_slice_uninit(bytes.len())
        .unwrap()
        .write_from_slice(bytes)
        .send()
        .unwrap();
    notifier.notify().unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        if let Some(r) = pending.receive().unwrap() {
            return Reply::decode(r.payload()).unwrap();
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    panic!("no reply");
}

#[test]
fn malformed_requests_get_error_replies_and_the_worker_keeps_serving() {
    let g = group("malformed");
    let w = Worker::start(&g, 0);
    let (tfm, batch) = model();
    let (spec, fp) = TfmSpec {
        robot: tfm.robot().params().clone(),
        tfm: tfm.params().clone(),
    }
    .encoded();
    let mut truncated = Request::Check {
        fingerprint: fp,
        mode: GaitMode::Free,
        transitions: batch[..2].to_vec(),
    }
    .encode();
    truncated.truncate(truncated.len() - 3);
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (b"garbage".to_vec(), "bad magic"),
        (vec![], "truncated"),
        (truncated, "need"),
        (
            Request::Configure {
                fingerprint: fp ^ 1,
                spec: spec.clone(),
                wake: String::new(),
            }
            .encode(),
            "does not match",
        ),
        (
            Request::Configure {
                fingerprint: hexgait_tfm_worker::wire::fingerprint(b"{}"),
                spec: "{}".into(),
                wake: String::new(),
            }
            .encode(),
            "configuration",
        ),
    ];
    for (bytes, want) in cases {
        match raw_request(&g, &bytes) {
            Reply::Error(m) => assert!(m.contains(want), "{m:?} should say {want:?}"),
            other => panic!("{want}: got {other:?}"),
        }
    }
    // A check before any configuration: the worker says it does not know the model.
    let check = Request::Check {
        fingerprint: fp,
        mode: GaitMode::Free,
        transitions: batch[..2].to_vec(),
    }
    .encode();
    assert_eq!(raw_request(&g, &check), Reply::UnknownConfig(fp));
    // Still serving, and right.
    let mut pool = TfmPool::new(&tfm, options(&g, 1)).unwrap();
    assert_eq!(
        pool.check_batch(GaitMode::Free, &batch).unwrap(),
        tfm.check_batch(&batch)
    );
    assert_eq!(w.counters.refused.load(Ordering::Relaxed), 6);
    w.stop();
}

#[test]
fn with_no_worker_a_batch_fails_as_unavailable_not_as_a_verdict() {
    let g = group("none");
    let (tfm, batch) = model();
    let t0 = Instant::now();
    let mut pool = TfmPool::new(
        &tfm,
        PoolOptions {
            unavailable_after: Duration::from_millis(300),
            ..PoolOptions::new(&g, 2)
        },
    )
    .unwrap();
    let e = pool.check_batch(GaitMode::Free, &batch).unwrap_err();
    assert!(matches!(e, OracleError::Unavailable(_)), "{e:?}");
    assert!(e.to_string().contains("hexgait tfm-worker"), "{e}");
    assert!(t0.elapsed() >= Duration::from_millis(300));
}

#[test]
fn a_worker_that_starts_late_or_restarts_is_used() {
    let g = group("late");
    let (tfm, batch) = model();
    let mut pool = TfmPool::new(&tfm, options(&g, 1)).unwrap();
    assert_eq!(pool.stats().connected, 0);
    // Started after the pool: the waiting batch is answered once it is up.
    let t = pool.submit(GaitMode::Free, batch.clone()).unwrap();
    let w = Worker::start(&g, 0);
    let a = loop {
        if let Some(a) = pool.poll(t, true).unwrap() {
            break a;
        }
    };
    assert_eq!(a, tfm.check_batch(&batch));
    w.stop();
    // Stopped and started again under the same id: found, configured again, used.
    let w = Worker::start(&g, 0);
    assert_eq!(
        pool.check_batch(GaitMode::Free, &batch).unwrap(),
        tfm.check_batch(&batch)
    );
    assert!(w.counters.transitions.load(Ordering::Relaxed) as usize >= batch.len());
    w.stop();
}

#[test]
fn a_second_worker_with_the_same_id_is_refused() {
    let g = group("twice");
    let w = Worker::start(&g, 0);
    let stop = AtomicBool::new(false);
    let e = serve(
        &WorkerOptions::new(&g, 0),
        &stop,
        &WorkerCounters::default(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("another live worker"), "{e}");
    w.stop();
}

#[test]
fn a_bad_group_name_is_refused_with_what_to_use() {
    let stop = AtomicBool::new(false);
    let e = serve(
        &WorkerOptions::new("a/b", 0),
        &stop,
        &WorkerCounters::default(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("letters, digits"), "{e}");
}
