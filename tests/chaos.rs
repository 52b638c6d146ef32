//! A chaos test: a learner, 3 actors and 4 TFM workers train on 127.0.0.1 while a seeded
//! schedule kills (-9), stops and continues random processes, the learner among them (killed
//! once, and stopped). At the end every batch an actor sealed is in the replay log exactly once
//! or still in its spool, the learner's counters equal the log, the learner resumes, and no
//! weight is non-finite.
//!
//! The schedule runs `HEXGAIT_CHAOS_SECS` seconds (default 30, the suite's budget) from seed
//! `HEXGAIT_CHAOS_SEED` (default 1); `HEXGAIT_CHAOS_SECS=600 cargo test --release --test chaos
//! -- --nocapture` is the long run. `HEXGAIT_CHAOS_FIGURES=FILE` writes the figures there as
//! JSON (faults injected, transitions sealed, acknowledged, stored, duplicates refused, lost).

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::{Duration, Instant};

use common::{actor_env, finish_all, learner_env, signal, stop, tfm_worker, Proc};
use hexgait_learner::replay_log::{LogOptions, ReplayLog};
use hexgait_proto::v1 as pb;
use rand::{Rng, SeedableRng};

const ACTORS: usize = 3;
const WORKERS: usize = 4;
/// Keepalives of 1 s, so a stopped peer is noticed within the test's short pauses.
const ENV: [(&str, &str); 1] = [("HEXGAIT_KEEPALIVE_SECS", "1")];

fn env_or(key: &str, default: u64) -> u64 {
    std::env::var(key)
        .ok()
        .map(|v| {
            v.parse()
                .unwrap_or_else(|_| panic!("{key}={v:?} is not a number"))
        })
        .unwrap_or(default)
}

fn status(addr: &str) -> Option<pb::StatusReply> {
    let rt = common::rt();
    rt.block_on(async {
        let ep = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
            .ok()?
            .connect_timeout(Duration::from_secs(2))
            .timeout(Duration::from_secs(2));
        let mut c = pb::learner_client::LearnerClient::new(ep.connect().await.ok()?);
        Some(c.status(pb::StatusRequest {}).await.ok()?.into_inner())
    })
}

/// One of the processes the schedule picks from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Who {
    Learner,
    Actor(usize),
    Worker(usize),
}

struct Cluster<'a> {
    dir: &'a Path,
    addr: String,
    group: String,
    learner: Option<Proc>,
    actors: Vec<Option<Proc>>,
    workers: Vec<Option<Proc>>,
    /// Processes stopped now, and when each is continued.
    stopped: BTreeMap<Who, Instant>,
    learner_killed: bool,
    /// The actors' last lines of the processes that ended by themselves.
    duplicates: u64,
}

impl Cluster<'_> {
    fn actor(&self, i: usize) -> Proc {
        let pool = ["--tfm-workers", "4", "--tfm-group", &self.group];
        actor_env(
            self.dir,
            &self.addr,
            &format!("a{i}"),
            1_000_000,
            &pool,
            &ENV,
        )
    }

    fn proc(&mut self, who: Who) -> &mut Option<Proc> {
        match who {
            Who::Learner => &mut self.learner,
            Who::Actor(i) => &mut self.actors[i],
            Who::Worker(i) => &mut self.workers[i],
        }
    }

    fn pid(&mut self, who: Who) -> u32 {
        self.proc(who).as_ref().expect("running").0.id()
    }

    fn kill9(&mut self, who: Who) {
        self.stopped.remove(&who);
        let mut p = self.proc(who).take().expect("running");
        p.0.kill().unwrap();
        p.0.wait().unwrap();
        drop(p);
        // Started again: a learner resumes on its address, an actor on its id and spool.
        let again = match who {
            Who::Learner => {
                self.learner_killed = true;
                let (p, addr) = learner_env(self.dir, &self.addr, true, &ENV);
                assert_eq!(addr, self.addr);
                p
            }
            Who::Actor(i) => self.actor(i),
            Who::Worker(i) => tfm_worker(&self.group, i as u32),
        };
        *self.proc(who) = Some(again);
    }

    fn continue_due(&mut self, all: bool) {
        let due: Vec<Who> = self
            .stopped
            .iter()
            .filter(|(_, at)| all || **at <= Instant::now())
            .map(|(w, _)| *w)
            .collect();
        for w in due {
            self.stopped.remove(&w);
            let pid = self.pid(w);
            signal(pid, "-CONT");
        }
    }
}

#[test]
fn under_seeded_kills_and_stops_every_sealed_batch_is_stored_once_or_spooled_and_the_counters_hold()
{
    let secs = env_or("HEXGAIT_CHAOS_SECS", 30);
    let seed = env_or("HEXGAIT_CHAOS_SEED", 1);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let dir = common::tiny_run_dir("chaos", &format!("s{seed}"));
    let group = format!("test-{}-chaos", std::process::id());
    let workers = (0..WORKERS)
        .map(|j| Some(tfm_worker(&group, j as u32)))
        .collect();
    let (learner, addr) = learner_env(&dir, "127.0.0.1:0", false, &ENV);
    let mut c = Cluster {
        dir: &dir,
        addr,
        group,
        learner: Some(learner),
        actors: Vec::new(),
        workers,
        stopped: BTreeMap::new(),
        learner_killed: false,
        duplicates: 0,
    };
    c.actors = (0..ACTORS).map(|i| Some(c.actor(i))).collect();
    common::wait_until("the first batches", Duration::from_secs(120), || {
        status(&c.addr).filter(|s| s.transitions_received >= 200)
    });
    // The schedule: a fault every 0.5 to 2 s; the learner is killed once, half way.
    let t0 = Instant::now();
    let mut faults: BTreeMap<String, u64> = BTreeMap::new();
    while t0.elapsed() < Duration::from_secs(secs) {
        std::thread::sleep(Duration::from_millis(rng.random_range(500..2000)));
        c.continue_due(false);
        if !c.learner_killed && t0.elapsed() >= Duration::from_secs(secs / 2) {
            c.kill9(Who::Learner);
            *faults.entry("kill -9 learner".into()).or_default() += 1;
            continue;
        }
        let who = match rng.random_range(0..10) {
            0 => Who::Learner,
            1..=5 => Who::Actor(rng.random_range(0..ACTORS)),
            _ => Who::Worker(rng.random_range(0..WORKERS)),
        };
        if c.stopped.contains_key(&who) {
            continue;
        }
        let kind = match who {
            Who::Learner => "learner",
            Who::Actor(_) => "actor",
            Who::Worker(_) => "worker",
        };
        if who != Who::Learner && rng.random_bool(0.5) {
            c.kill9(who);
            *faults.entry(format!("kill -9 {kind}")).or_default() += 1;
        } else {
            let pid = c.pid(who);
            signal(pid, "-STOP");
            let pause = Duration::from_millis(rng.random_range(500..4000));
            c.stopped.insert(who, Instant::now() + pause);
            *faults.entry(format!("stop {kind}")).or_default() += 1;
        }
    }
    c.continue_due(true);
    // The actors stop (SIGTERM: they deliver what they sealed, for up to 30 s).
    // One started again just now may end by the signal itself, before it handles it (it has
    // sealed nothing then): the checks below hold either way.
    let mut ended_by_themselves = 0;
    for i in 0..ACTORS {
        let mut p = c.actors[i].take().unwrap();
        signal(p.0.id(), "-TERM");
        let t = Instant::now();
        let st = loop {
            if let Some(st) = p.0.try_wait().unwrap() {
                break st;
            }
            assert!(
                t.elapsed() < Duration::from_secs(60),
                "actor a{i} did not stop"
            );
            std::thread::sleep(Duration::from_millis(100));
        };
        if st.success() {
            let n = finish_all(p, Duration::from_secs(1));
            c.duplicates += n[2];
            ended_by_themselves += 1;
        } else {
            use std::os::unix::process::ExitStatusExt;
            assert_eq!(st.signal(), Some(15), "actor a{i} failed: {st:?}");
        }
    }
    let s = common::wait_until(
        "the learner's last inserts",
        Duration::from_secs(30),
        || {
            status(&c.addr)
                .filter(|s| s.replay_size >= s.transitions_received.min(s.replay_capacity))
        },
    );
    stop(c.learner.take().unwrap());
    drop(std::mem::take(&mut c.workers));

    // What each actor sealed (its spool's sequence numbers are contiguous from 0), what is
    // still spooled, and what the log holds.
    let mut log: BTreeMap<String, Vec<(u64, u64)>> = BTreeMap::new();
    let mut records = 0u64;
    ReplayLog::open(
        &dir.join("run").join("replay"),
        LogOptions::default(),
        |_, b| {
            records += 1;
            log.entry(b.actor_id.clone())
                .or_default()
                .push((b.sequence, u64::from(b.count)));
        },
    )
    .unwrap();
    let stored: u64 = log.values().flatten().map(|(_, n)| n).sum();
    let (mut sealed, mut spooled, mut lost) = (0u64, 0u64, 0u64);
    for i in 0..ACTORS {
        let id = format!("a{i}");
        let spool = hexgait_actor::Spool::open(&dir.join("spool").join(&id)).unwrap();
        let in_log: BTreeMap<u64, u64> = log.get(&id).into_iter().flatten().copied().collect();
        assert_eq!(
            in_log.len(),
            log.get(&id).map_or(0, Vec::len),
            "{id}: a batch is in the log twice"
        );
        let in_spool: BTreeSet<u64> = spool.batches().map(|b| b.sequence).collect();
        spooled += spool
            .batches()
            .filter(|b| !in_log.contains_key(&b.sequence))
            .map(|b| u64::from(b.count))
            .sum::<u64>();
        for q in 0..spool.next_sequence() {
            match in_log.get(&q) {
                Some(n) => sealed += n,
                None if in_spool.contains(&q) => {}
                None => lost += 1,
            }
        }
        assert!(
            in_log.keys().all(|q| *q < spool.next_sequence()),
            "{id}: the log holds a batch the actor never sealed"
        );
    }
    sealed += spooled;
    let figures = serde_json::json!({
        "seed": seed,
        "chaos_secs": secs,
        "faults": faults,
        "faults_total": faults.values().sum::<u64>(),
        "transitions_sealed": sealed,
        "transitions_acknowledged_by_the_learner": s.transitions_received,
        "transitions_stored": stored,
        "transitions_still_spooled": spooled,
        "log_records": records,
        "duplicate_batches_refused": c.duplicates,
        "actors_that_ended_by_themselves": ended_by_themselves,
        "batches_lost": lost,
    });
    eprintln!("chaos figures: {figures:#}");
    if let Ok(path) = std::env::var("HEXGAIT_CHAOS_FIGURES") {
        std::fs::write(&path, format!("{figures:#}\n")).unwrap();
    }
    assert_eq!(lost, 0, "sealed batches neither stored nor spooled");
    assert_eq!(s.transitions_received, stored, "the counters equal the log");
    assert!(faults.values().sum::<u64>() >= secs / 2, "{faults:?}");

    // The learner resumes from it all, with the same counters, and its weights are finite.
    let (l, addr) = learner_env(&dir, "127.0.0.1:0", true, &ENV);
    let again = common::wait_until("the resumed learner", Duration::from_secs(30), || {
        status(&addr)
    });
    assert_eq!(again.transitions_received, stored);
    stop(l);
    let loaded =
        hexgait_agents::checkpoint::load_checkpoint(&dir.join("run"), tch::Device::Cpu).unwrap();
    assert!(loaded.learner.first_non_finite().is_none());
}
