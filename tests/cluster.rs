//! The service as processes on 127.0.0.1: one `hexgait learner`, `hexgait actor`s, `hexgait
//! tfm-worker`s, real gRPC, real iceoryx2, real libtorch, real Clarabel (in the workers, or the
//! actors' in-process TFM pool). Kill -9 an actor or the
//! learner: nothing acknowledged is lost, nothing is counted twice, the actors reconnect.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::stop;
use hexgait_learner::replay_log::{LogOptions, ReplayLog};
use hexgait_proto::v1 as pb;

fn root(name: &str) -> common::Scratch {
    common::tiny_run_dir("cluster", name)
}

use common::{
    actor, actor_env, actor_with, finish, finish_all, learner, learner_env, signal, tfm_worker,
};

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

fn status(addr: &str) -> pb::StatusReply {
    rt().block_on(async {
        let mut c = pb::learner_client::LearnerClient::connect(format!("http://{addr}"))
            .await
            .unwrap();
        c.status(pb::StatusRequest {}).await.unwrap().into_inner()
    })
}

fn wait_for(
    addr: &str,
    what: &str,
    within: Duration,
    f: impl Fn(&pb::StatusReply) -> bool,
) -> pb::StatusReply {
    let t0 = Instant::now();
    loop {
        let s = status(addr);
        if f(&s) {
            return s;
        }
        assert!(t0.elapsed() < within, "{what}: {s:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Each actor's sequences in the learner's log, and the transitions per actor.
fn logged(dir: &Path) -> std::collections::BTreeMap<String, (Vec<u64>, u64)> {
    let mut out: std::collections::BTreeMap<String, (Vec<u64>, u64)> = Default::default();
    ReplayLog::open(
        &dir.join("run").join("replay"),
        LogOptions::default(),
        |_, b| {
            let e = out.entry(b.actor_id.clone()).or_default();
            e.0.push(b.sequence);
            e.1 += u64::from(b.count);
        },
    )
    .unwrap();
    out
}

fn contiguous(seqs: &[u64]) -> bool {
    let mut s = seqs.to_vec();
    s.sort();
    s.iter().enumerate().all(|(i, &q)| q == i as u64)
}

#[test]
fn two_actors_and_two_tfm_workers_train_a_learner_and_the_replay_holds_exactly_what_was_acknowledged(
) {
    let dir = root("two");
    let group = format!("test-{}-cluster", std::process::id());
    let _workers = [tfm_worker(&group, 0), tfm_worker(&group, 1)];
    let (l, addr) = learner(&dir, "127.0.0.1:0", false);
    let pool = ["--tfm-workers", "2", "--tfm-group", &group];
    let (a, b) = (
        actor_with(&dir, &addr, "a0", 3000, &pool),
        actor_with(&dir, &addr, "a1", 3000, &pool),
    );
    let (made_a, acked_a, version_a) = finish(a, Duration::from_secs(240));
    let (made_b, acked_b, version_b) = finish(b, Duration::from_secs(240));
    assert_eq!((made_a, acked_a, made_b, acked_b), (3000, 3000, 3000, 3000));
    let s = wait_for(&addr, "the replay", Duration::from_secs(30), |s| {
        s.replay_size >= 6000
    });
    assert_eq!(s.transitions_received, 6000);
    assert_eq!(s.replay_size, 6000);
    assert!(s.updates > 0, "the learner updated");
    // Status names each actor with what it delivered and the policy it played.
    let mut actors: Vec<(String, u64)> = s
        .actors
        .iter()
        .map(|a| (a.actor_id.clone(), a.transitions))
        .collect();
    actors.sort();
    assert_eq!(actors, [("a0".to_string(), 3000), ("a1".to_string(), 3000)]);
    assert!(s
        .actors
        .iter()
        .all(|a| a.policy_version <= s.policy_version));
    assert!(s.alpha_continuous > 0.0 && s.alpha_discrete > 0.0);
    assert!(
        version_a > 1 && version_b > 1,
        "weights reached both actors: {version_a} {version_b}"
    );
    stop(l);
    // The learner's scalars, every 10 updates (`scalars.jsonl`).
    let scalars = std::fs::read_to_string(dir.join("run").join("scalars.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = scalars
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("run").join("checkpoint.json")).unwrap(),
    )
    .unwrap();
    let updates = meta["counters"]["updates"].as_u64().unwrap();
    assert!(updates >= s.updates);
    assert_eq!(lines.len() as u64, updates / 10, "{scalars}");
    assert!(lines.iter().all(|l| l["critic_loss"].is_f64()));
    let log = logged(&dir);
    assert_eq!(log.len(), 2);
    for (id, (seqs, n)) in &log {
        assert!(contiguous(seqs), "{id}: {seqs:?}");
        assert_eq!(*n, 3000, "{id}");
    }
}

#[test]
fn a_tfm_worker_killed_mid_run_the_actor_goes_on_through_the_other_and_nothing_is_lost() {
    let dir = root("worker-kill");
    let group = format!("test-{}-wkill", std::process::id());
    let mut w0 = tfm_worker(&group, 0);
    let _w1 = tfm_worker(&group, 1);
    let (l, addr) = learner(&dir, "127.0.0.1:0", false);
    let a = actor_with(
        &dir,
        &addr,
        "a0",
        3000,
        &["--tfm-workers", "2", "--tfm-group", &group],
    );
    wait_for(&addr, "the first batches", Duration::from_secs(120), |s| {
        s.replay_size >= 500
    });
    w0.0.kill().unwrap(); // SIGKILL, while the actor is stepping its games through both
    w0.0.wait().unwrap();
    let (made, acked, _) = finish(a, Duration::from_secs(240));
    assert_eq!((made, acked), (3000, 3000));
    let s = wait_for(&addr, "the replay", Duration::from_secs(30), |s| {
        s.replay_size >= 3000
    });
    assert_eq!((s.transitions_received, s.replay_size), (3000, 3000));
    stop(l);
    let log = logged(&dir);
    let (seqs, n) = &log["a0"];
    assert!(contiguous(seqs), "{seqs:?}");
    assert_eq!(*n, 3000);
}

#[test]
fn a_killed_actor_restarted_resends_its_spool_and_nothing_is_lost_or_counted_twice() {
    let dir = root("actor-kill");
    let (l, addr) = learner(&dir, "127.0.0.1:0", false);
    let mut a = actor(&dir, &addr, "a0", 100_000);
    wait_for(&addr, "first batches", Duration::from_secs(120), |s| {
        s.transitions_received >= 300
    });
    a.0.kill().unwrap();
    a.0.wait().unwrap();
    let before = status(&addr).transitions_received;
    // The same id and spool: it resends what was not acknowledged, then goes on.
    let (_, acked, _) = finish(actor(&dir, &addr, "a0", 200), Duration::from_secs(240));
    let s = wait_for(&addr, "the replay", Duration::from_secs(30), |s| {
        s.replay_size >= s.transitions_received
    });
    assert!(s.transitions_received >= before + 200, "{s:?}");
    assert_eq!(s.transitions_received, before + acked);
    stop(l);
    let log = logged(&dir);
    let (seqs, n) = &log["a0"];
    assert!(contiguous(seqs), "a sequence is missing or twice: {seqs:?}");
    assert_eq!(*n, s.transitions_received);
}

#[test]
fn a_killed_learner_resumes_with_its_replay_and_the_actors_reconnect_by_themselves() {
    let dir = root("learner-kill");
    let (mut l, addr) = learner(&dir, "127.0.0.1:0", false);
    let a = actor(&dir, &addr, "a0", 1500);
    let s = wait_for(&addr, "first batches", Duration::from_secs(120), |s| {
        s.transitions_received >= 300 && s.updates > 0
    });
    std::thread::sleep(Duration::from_millis(2500)); // a periodic checkpoint (every 2 s)
    let before = status(&addr);
    assert!(before.transitions_received >= s.transitions_received);
    l.0.kill().unwrap();
    l.0.wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let (l, addr2) = learner(&dir, &addr, true);
    assert_eq!(addr2, addr);
    let after = status(&addr);
    assert!(
        after.transitions_received >= before.transitions_received,
        "{after:?} {before:?}"
    );
    assert!(
        after.policy_version > 1,
        "the policy version comes back from the checkpoint"
    );
    let (made, _, _) = finish(a, Duration::from_secs(240));
    assert_eq!(made, 1500);
    let s = wait_for(&addr, "the replay", Duration::from_secs(30), |s| {
        s.replay_size >= 1500
    });
    assert_eq!(s.transitions_received, 1500, "every transition once");
    assert_eq!(s.replay_size, 1500);
    stop(l);
    let log = logged(&dir);
    assert!(contiguous(&log["a0"].0));
}

#[test]
fn a_learner_told_to_stop_while_an_actor_is_connected_exits_and_leaves_a_checkpoint() {
    let dir = root("stop");
    let (l, addr) = learner(&dir, "127.0.0.1:0", false);
    let _a = actor(&dir, &addr, "a0", 1_000_000);
    wait_for(&addr, "an actor streaming", Duration::from_secs(120), |s| {
        s.transitions_received >= 200 && s.actors_connected >= 1
    });
    let before = status(&addr).transitions_received;
    // SIGTERM with the actor still pushing and subscribed: the learner must not wait for it.
    stop(l);
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("run").join("checkpoint.json")).unwrap(),
    )
    .unwrap();
    assert!(
        meta["counters"]["transitions"].as_u64().unwrap() >= before,
        "{meta}"
    );
    let log = logged(&dir);
    assert!(contiguous(&log["a0"].0));
}

#[test]
fn an_actor_whose_only_tfm_worker_froze_stops_on_sigterm_and_delivers_what_it_made() {
    let dir = root("worker-frozen");
    let group = format!("test-{}-wfrozen", std::process::id());
    let w0 = tfm_worker(&group, 0);
    let (l, addr) = learner(&dir, "127.0.0.1:0", false);
    let a = actor_with(
        &dir,
        &addr,
        "a0",
        1_000_000,
        &["--tfm-workers", "1", "--tfm-group", &group],
    );
    wait_for(&addr, "the first batches", Duration::from_secs(120), |s| {
        s.replay_size >= 200
    });
    // Frozen (alive, silent): the actor's step waits for answers that do not come.
    signal(w0.0.id(), "-STOP");
    std::thread::sleep(Duration::from_secs(1));
    signal(a.0.id(), "-TERM");
    let (made, acked, _) = finish(a, Duration::from_secs(20));
    assert_eq!(made, acked, "what it made is delivered");
    let s = wait_for(&addr, "the replay", Duration::from_secs(30), |s| {
        s.transitions_received >= acked
    });
    assert_eq!(s.transitions_received, acked);
    signal(w0.0.id(), "-CONT");
    stop(l);
}

#[test]
fn an_actor_whose_spool_was_lost_starts_a_new_incarnation_and_every_new_transition_arrives() {
    let dir = root("spool-lost");
    let (l, addr) = learner(&dir, "127.0.0.1:0", false);
    let (made, acked, _) = finish(actor(&dir, &addr, "a0", 200), Duration::from_secs(240));
    assert_eq!((made, acked), (200, 200));
    // The spool is gone (a new disk, a wiped container): the same id starts at sequence 0
    // again, under a new incarnation, and nothing it sends is taken for its old batches.
    std::fs::remove_dir_all(dir.join("spool")).unwrap();
    let (made, acked, _) = finish(actor(&dir, &addr, "a0", 200), Duration::from_secs(240));
    assert_eq!((made, acked), (200, 200), "every new transition was taken");
    let s = wait_for(&addr, "the replay", Duration::from_secs(30), |s| {
        s.replay_size >= 400
    });
    assert_eq!(s.transitions_received, 400);
    stop(l);
}

#[test]
fn a_silent_peer_is_noticed_within_the_keepalive_window_and_the_actor_resends_after_the_partition()
{
    // Keepalives of 1 s (ping every second, 1 s to answer) instead of 20 s, so the partitions
    // below can be short: 6 s is three windows.
    let ka = [("HEXGAIT_KEEPALIVE_SECS", "1")];
    let dir = root("partition");
    let (l, addr) = learner_env(&dir, "127.0.0.1:0", false, &ka);
    let a = actor_env(&dir, &addr, "a0", 1500, &[], &ka);
    wait_for(&addr, "first batches", Duration::from_secs(120), |s| {
        s.transitions_received >= 200 && s.actors.iter().any(|a| a.connected)
    });
    // The actor goes silent: the learner drops its streams and says so.
    signal(a.0.id(), "-STOP");
    let t0 = Instant::now();
    wait_for(
        &addr,
        "the stopped actor marked not connected",
        Duration::from_secs(10),
        |s| s.actors_connected == 0 && s.actors.iter().all(|a| !a.connected),
    );
    let noticed = t0.elapsed();
    signal(a.0.id(), "-CONT");
    wait_for(&addr, "the actor back", Duration::from_secs(20), |s| {
        s.actors.iter().any(|a| a.connected)
    });
    // The learner goes silent for three windows: the actor notices, keeps spooling,
    // reconnects once the learner answers again and resends what was not acknowledged.
    signal(l.0.id(), "-STOP");
    std::thread::sleep(Duration::from_secs(6));
    signal(l.0.id(), "-CONT");
    let n = finish_all(a, Duration::from_secs(240));
    // Batches stored whose acknowledgements the partition cut came back as duplicates (50
    // transitions each).
    assert_eq!((n[0], n[1] + 50 * n[2]), (1500, 1500), "{n:?}");
    assert!(
        n[4] >= 2,
        "the actor reconnected after each partition: {n:?}"
    );
    let s = wait_for(&addr, "the replay", Duration::from_secs(30), |s| {
        s.replay_size >= 1500
    });
    assert_eq!(s.transitions_received, 1500, "every transition once");
    stop(l);
    let log = logged(&dir);
    assert!(contiguous(&log["a0"].0));
    eprintln!("the stopped actor was marked not connected after {noticed:?}");
}
