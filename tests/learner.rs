//! `hexgait learner` as a real process on 127.0.0.1 (port 0), driven over real gRPC: durable,
//! deduplicated acknowledgements across `kill -9`, the weight broadcast, bad batches, the token.
//! The batches are random but valid transitions of Hybrid-MASAC's shape.

mod common;

use std::path::Path;
use std::process::{Child, Command, Stdio};

use hexgait_actor::batch_of;
use hexgait_agents::buffer::Experience;
use hexgait_agents::Method;
use hexgait_proto::v1 as pb;
use pb::learner_client::LearnerClient;
use rand::SeedableRng;
use tonic::transport::Channel;
use tonic::Code;

fn root(name: &str) -> common::Scratch {
    let d = common::Scratch::new(&format!("learner-{name}"));
    std::fs::write(
        d.join("agent.json"),
        r#"{"sac": {"hidden": 16, "features": 8, "attention": 4, "batch_size": 32},
            "train": {"envs": 2, "warmup": 64, "update_ratio": 0.25, "buffer_size": 100000,
                      "torch_threads": 1, "tfm_threads": 1}}"#,
    )
    .unwrap();
    d
}

/// A running `hexgait learner`.
struct Learner {
    child: Child,
    addr: String,
}

impl Learner {
    fn start(dir: &Path, resume: bool, extra: &[&str]) -> Self {
        let mut child = common::learner_command(dir, "127.0.0.1:0", resume, extra)
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let addr = common::listening_address(&mut child);
        Self { child, addr }
    }

    fn kill9(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }
}

impl Drop for Learner {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

use common::rt;

/// A learner client; with a token, it sends `authorization: Bearer TOKEN` on every call.
type Client = LearnerClient<
    tonic::service::interceptor::InterceptedService<Channel, hexgait_proto::client::TokenHeader>,
>;

async fn client(addr: &str) -> Client {
    client_token(addr, None).await
}

async fn client_with(addr: &str, token: &str) -> Client {
    client_token(addr, Some(token)).await
}

async fn client_token(addr: &str, token: Option<&str>) -> Client {
    let channel = Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let auth = hexgait_proto::client::TokenHeader::new(token).unwrap();
    LearnerClient::with_interceptor(channel, auth)
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20)
}

/// `n` random valid Hybrid-MASAC transitions.
fn rows(seed: u64, n: usize) -> Vec<Experience> {
    let shape = hexgait_agents::buffer::ExperienceShape::of(
        Method::HybridMasac,
        &hexgait_core::game::GameParams::default(),
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| Experience::random(shape, &mut rng))
        .collect()
}

fn batch(actor: &str, seq: u64, n: usize) -> pb::TransitionBatch {
    let episodes = vec![pb::EpisodeSummary {
        steps: 100,
        distance_mm: 500.0,
        total_reward: -20.0,
        success: seq.is_multiple_of(2),
        // As the game ends an episode: within the target radius (150 mm) on success.
        remaining_mm: if seq.is_multiple_of(2) { 100.0 } else { 300.0 },
        feasible_share: 0.5,
    }];
    batch_of(
        actor,
        seq,
        (
            Method::HybridMasac,
            hexgait_agents::buffer::ExperienceShape::of(
                Method::HybridMasac,
                &hexgait_core::game::GameParams::default(),
            ),
        ),
        0,
        &rows(seq, n),
        episodes,
    )
}

/// Pushes `batches` on one stream; the acknowledgements (or the status that ended the stream).
async fn push(
    c: &mut Client,
    batches: Vec<pb::TransitionBatch>,
) -> (Vec<pb::PushAck>, Option<tonic::Status>) {
    let n = batches.len();
    let mut acks = Vec::new();
    let mut stream = match c.push_transitions(tokio_stream::iter(batches)).await {
        Ok(r) => r.into_inner(),
        Err(s) => return (acks, Some(s)),
    };
    while acks.len() < n {
        match stream.message().await {
            Ok(Some(a)) => acks.push(a),
            Ok(None) => break,
            Err(s) => return (acks, Some(s)),
        }
    }
    (acks, None)
}

async fn status(c: &mut Client) -> pb::StatusReply {
    c.status(pb::StatusRequest {}).await.unwrap().into_inner()
}

/// The status once the trainer has inserted `replay` transitions (acknowledged batches are
/// durable at once and inserted into the buffer just after).
async fn status_at(c: &mut Client, replay: u64) -> pb::StatusReply {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    loop {
        let s = status(c).await;
        if s.replay_size >= replay || std::time::Instant::now() > deadline {
            return s;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}

#[test]
fn acknowledged_batches_survive_kill_9_exactly_once_and_resends_are_not_stored_twice() {
    let dir = root("durable");
    let mut learner = Learner::start(&dir, false, &[]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let (acks, err) = push(&mut c, (0..20).map(|s| batch("a", s, 50)).collect()).await;
        assert!(err.is_none(), "{err:?}");
        assert_eq!(acks.len(), 20);
        for (s, a) in acks.iter().enumerate() {
            assert_eq!((a.sequence, a.accepted, a.duplicate), (s as u64, 50, false));
        }
        // A resend (an actor that did not see its acknowledgements) is not stored again.
        let (acks, _) = push(&mut c, (5..10).map(|s| batch("a", s, 50)).collect()).await;
        assert!(
            acks.iter().all(|a| a.duplicate && a.accepted == 0),
            "{acks:?}"
        );
        // Another actor's sequence 0 is its own.
        let (acks, _) = push(&mut c, vec![batch("b", 0, 30)]).await;
        assert!(!acks[0].duplicate);
        assert_eq!(status(&mut c).await.transitions_received, 1030);
        let s = status_at(&mut c, 1030).await;
        assert_eq!(s.replay_size, 1030);
        assert_eq!(s.episodes, 21);
        assert_eq!(s.method, "hybrid-masac");
        assert!(s.replay_bytes > 0 && s.replay_capacity == 100_000);
    });
    learner.kill9();
    let learner = Learner::start(&dir, true, &[]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let s = status_at(&mut c, 1030).await;
        assert_eq!(
            s.replay_size, 1030,
            "the replay holds every acknowledged transition once"
        );
        assert_eq!(s.transitions_received, 1030);
        assert_eq!(s.episodes, 21);
        let (acks, _) = push(&mut c, (0..21).map(|s| batch("a", s, 50)).collect()).await;
        assert!(
            acks[..20].iter().all(|a| a.duplicate),
            "after the restart too"
        );
        assert!(!acks[20].duplicate);
        assert_eq!(status_at(&mut c, 1080).await.replay_size, 1080);
    });
}

#[test]
fn weights_reach_a_subscriber_with_increasing_versions_that_load_into_a_policy() {
    let dir = root("weights");
    let learner = Learner::start(&dir, false, &[]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let mut sub = c
            .subscribe_weights(pb::SubscribeWeightsRequest {
                actor_id: "watcher".into(),
                have_version: 0,
            })
            .await
            .unwrap()
            .into_inner();
        let mut re = hexgait_proto::weights::Reassembler::default();
        let mut versions = Vec::new();
        let mut pusher = client(&learner.addr).await;
        let mut seq = 0;
        let run = std::fs::read_to_string(dir.join("run").join("checkpoint.json")).unwrap();
        let meta: hexgait_agents::checkpoint::CheckpointMeta = serde_json::from_str(&run).unwrap();
        let mut policy = hexgait_agents::policy::ActingPolicy::new(
            Method::HybridMasac.net_shape(&hexgait_core::game::GameParams::default()),
            &meta.agent.sac,
            tch::Device::Cpu,
        )
        .unwrap();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
        while versions.len() < 3 {
            assert!(
                std::time::Instant::now() < deadline,
                "versions {versions:?}"
            );
            // Feed the learner so that it updates and publishes.
            push(&mut pusher, vec![batch("feeder", seq, 200)]).await;
            seq += 1;
            let chunk =
                tokio::time::timeout(std::time::Duration::from_millis(500), sub.message()).await;
            if let Ok(Ok(Some(chunk))) = chunk {
                if let Some(w) = re.push(chunk).unwrap() {
                    policy.load_weights(w.version, &w.bytes).unwrap();
                    versions.push(w.version);
                }
            }
        }
        assert!(versions.windows(2).all(|v| v[0] < v[1]), "{versions:?}");
        assert_eq!(policy.version(), *versions.last().unwrap());
        let s = status(&mut c).await;
        assert!(
            s.updates > 0 && s.policy_version >= *versions.last().unwrap(),
            "{s:?} {versions:?}"
        );
        assert!(s.actors_connected >= 1);
        // The learner plans with its newest policy.
        let mut planner =
            pb::planner_client::PlannerClient::connect(format!("http://{}", learner.addr))
                .await
                .unwrap();
        let plan = planner
            .plan(pb::PlanRequest {
                env: "e1".into(),
                piles: 300,
                seed: 1,
                start: Some(pb::Point2 { x: 0.3, y: 0.3 }),
                target: Some(pb::Point2 { x: 0.8, y: 0.8 }),
                max_steps: Some(10),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert!(plan.policy_version >= versions[0]);
    });
}

#[test]
fn a_bad_batch_gets_invalid_argument_and_the_learner_loses_nothing() {
    let dir = root("bad");
    let mut learner = Learner::start(&dir, false, &[]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let (acks, _) = push(&mut c, vec![batch("a", 0, 10)]).await;
        assert_eq!(acks.len(), 1);
        let good = batch("a", 1, 10);
        let mut cases: Vec<(&str, pb::TransitionBatch, &str)> = Vec::new();
        cases.push((
            "another method",
            pb::TransitionBatch {
                method: "masac".into(),
                ..good.clone()
            },
            "method",
        ));
        cases.push((
            "an unknown method",
            pb::TransitionBatch {
                method: "ppo".into(),
                ..good.clone()
            },
            "method",
        ));
        cases.push((
            "the wrong shape",
            pb::TransitionBatch {
                obs_dim: 30,
                ..good.clone()
            },
            "shape",
        ));
        let mut short = good.clone();
        short.obs = short.obs.slice(..short.obs.len() - 4);
        cases.push(("a short obs", short, "obs has"));
        let mut nan = good.clone();
        let mut r = hexgait_proto::wire::f32s(&nan.reward);
        r[3] = f32::NAN;
        nan.reward = hexgait_proto::wire::f32_bytes(&r).into();
        cases.push(("a NaN reward", nan, "not finite"));
        // Finite, but beyond anything the game gives: every reward 3e38, one observation 1e30.
        let mut huge = good.clone();
        let r = vec![3e38_f32; hexgait_proto::wire::f32s(&huge.reward).len()];
        huge.reward = hexgait_proto::wire::f32_bytes(&r).into();
        cases.push((
            "rewards of 3e38",
            huge,
            "reward[0] = 3e38 is outside the game's bound",
        ));
        let mut far = good.clone();
        let mut o = hexgait_proto::wire::f32s(&far.obs);
        o[5] = 1e30;
        far.obs = hexgait_proto::wire::f32_bytes(&o).into();
        cases.push(("an observation of 1e30", far, "obs[5]"));
        let mut long = good.clone();
        long.episodes[0].steps = 101;
        cases.push((
            "an episode longer than the game's",
            long,
            "episodes[0].steps = 101",
        ));
        let mut opt = good.clone();
        let mut o = opt.option.to_vec();
        o[0] = 7;
        opt.option = o.into();
        cases.push(("an option out of range", opt, "option"));
        cases.push((
            "no actor id",
            pb::TransitionBatch {
                actor_id: String::new(),
                ..good.clone()
            },
            "actor_id",
        ));
        cases.push((
            "no transitions",
            pb::TransitionBatch {
                count: 0,
                ..good.clone()
            },
            "count",
        ));
        for (what, b, says) in cases {
            let (acks, err) = push(&mut c, vec![b]).await;
            assert!(acks.is_empty(), "{what}");
            let err = err.unwrap_or_else(|| panic!("{what} was accepted"));
            assert_eq!(err.code(), Code::InvalidArgument, "{what}: {err:?}");
            assert!(err.message().contains(says), "{what}: {}", err.message());
        }
        let s = status(&mut c).await;
        assert_eq!(s.transitions_received, 10);
        // The good batch still goes in.
        let (acks, _) = push(&mut c, vec![good]).await;
        assert_eq!(acks[0].accepted, 10);
    });
    assert!(learner.alive());
}

#[test]
fn a_sequence_reused_for_other_content_is_refused_and_a_true_resend_is_a_duplicate() {
    let d = root("reused");
    let learner = Learner::start(&d, false, &[]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let (acks, err) = push(&mut c, vec![batch("a", 0, 10)]).await;
        assert!(err.is_none() && acks[0].accepted == 10, "{err:?}");
        // Another process with the same id, or an actor that lost its spool, starts again at
        // sequence 0 with other transitions.
        let (acks, err) = push(&mut c, vec![batch("a", 0, 12)]).await;
        assert!(acks.is_empty());
        let err = err.expect("refused");
        assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
        assert!(
            err.message().contains("sequence reused"),
            "{}",
            err.message()
        );
        // The first batch sent again is a duplicate, as before.
        let (acks, _) = push(&mut c, vec![batch("a", 0, 10)]).await;
        assert!(acks[0].duplicate);
        assert_eq!(status(&mut c).await.transitions_received, 10);
    });
}

#[test]
fn a_second_learner_on_the_same_out_is_refused_and_the_first_goes_on() {
    let d = root("two-on-one-out");
    let mut first = Learner::start(&d, false, &[]);
    // The second, on the same folder (with --resume, so it is not refused for a run that is
    // there already): told the folder is in use, and it changes nothing.
    let o = common::learner_command(&d, "127.0.0.1:0", true, &[])
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("is in use by another learner") && err.contains(".learner.lock"),
        "{err}"
    );
    assert!(first.alive(), "the first learner is untouched");
    rt().block_on(async {
        let mut c = client(&first.addr).await;
        let (acks, err) = push(&mut c, vec![batch("a", 0, 10)]).await;
        assert!(err.is_none() && acks.len() == 1, "{err:?}");
    });
    // Once the first is gone (however it ends), the folder is free again.
    first.kill9();
    let mut again = Learner::start(&d, true, &[]);
    assert!(again.alive());
}

#[test]
fn a_learner_whose_output_nobody_reads_stops_cleanly_on_sigterm() {
    // As when the `hexgait up` that started it was killed: its stdout and stderr are pipes with
    // no reader. The lines it writes then are dropped; it must not die of a panic.
    let d = root("closed-output");
    let mut child = common::learner_command(&d, "127.0.0.1:0", false, &[])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Reading its address takes stdout and drops it: both pipes are now closed.
    let _addr = common::listening_address(&mut child);
    drop(child.stderr.take());
    std::thread::sleep(std::time::Duration::from_secs(2));
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    let status = child.wait().unwrap();
    assert!(status.success(), "{status:?}: not a clean stop");
    // It saved its checkpoint on the way out.
    assert!(d.join("run").join("checkpoint.json").exists());
}

#[test]
fn a_short_or_placeholder_token_is_refused_before_the_learner_writes_anything() {
    let d = root("weak-token");
    for (token, says) in [
        ("s3cret", "fewer than 16"),
        ("change-me", "placeholder"),
        ("please-change-me-now", "placeholder"),
    ] {
        let o = common::learner_command(&d, "127.0.0.1:0", false, &["--token", token])
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        assert!(!o.status.success(), "{token}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("the token is refused") && err.contains(says),
            "{token}: {err}"
        );
        assert!(!d.join("run").exists(), "{token}: nothing written");
    }
}

#[test]
fn without_the_token_the_learner_answers_unauthenticated() {
    let dir = root("token");
    let learner = Learner::start(&dir, false, &["--token", "t0ken-t0ken-t0ken-t0ken"]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let err = c.status(pb::StatusRequest {}).await.unwrap_err();
        assert_eq!(err.code(), Code::Unauthenticated);
        let (acks, err) = push(&mut c, vec![batch("a", 0, 5)]).await;
        assert!(acks.is_empty());
        assert_eq!(err.unwrap().code(), Code::Unauthenticated);
        let channel = Channel::from_shared(format!("http://{}", learner.addr))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let token: tonic::metadata::MetadataValue<_> =
            "Bearer t0ken-t0ken-t0ken-t0ken".parse().unwrap();
        let mut ok = LearnerClient::with_interceptor(channel, move |mut r: tonic::Request<()>| {
            r.metadata_mut().insert("authorization", token.clone());
            Ok(r)
        });
        ok.status(pb::StatusRequest {}).await.unwrap();
    });
}

#[test]
fn a_scratch_folder_is_removed_after_a_passing_test_and_kept_after_a_failing_one() {
    let passed = common::Scratch::new("scratch-pass");
    let path = passed.to_path_buf();
    std::fs::write(path.join("f"), b"x").unwrap();
    drop(passed);
    assert!(!path.exists(), "{} is left behind", path.display());
    let kept = std::panic::catch_unwind(|| {
        let failing = common::Scratch::new("scratch-fail");
        let path = failing.to_path_buf();
        std::panic::panic_any(path);
    })
    .unwrap_err()
    .downcast::<std::path::PathBuf>()
    .unwrap();
    assert!(kept.exists(), "{} was removed", kept.display());
    std::fs::remove_dir_all(*kept).unwrap();
}

/// `dir/agent.json` of a learner that takes a flood only as fast as it updates: every
/// 1000-transition batch earns 50 updates and at most 20 may be owed, with a replay buffer of
/// `buffer_size` transitions.
fn write_slow_learner_agent(dir: &std::path::Path, buffer_size: usize) {
    let agent = format!(
        r#"{{"sac": {{"hidden": 16, "features": 8, "attention": 4, "batch_size": 32}},
            "train": {{"envs": 2, "warmup": 64, "update_ratio": 0.05, "max_owed_updates": 20,
                      "buffer_size": {buffer_size}, "torch_threads": 1, "tfm_threads": 1}}}}"#
    );
    std::fs::write(dir.join("agent.json"), agent).unwrap();
}

#[test]
fn a_flooding_actor_does_not_hold_back_another_actors_acknowledgements() {
    let dir = common::Scratch::new("learner-fair");
    // Every 1000-transition batch earns 50 updates and at most 20 may be owed: the writer takes
    // a flood batch only as fast as the trainer does its updates, so the flood waits in the
    // learner, as a deep window does.
    write_slow_learner_agent(&dir, 200_000);
    let mut l = Learner::start(&dir, false, &[]);
    let latencies = rt().block_on(async {
        // One actor with a deep window: four streams, each sending all its batches at once.
        let mut floods = Vec::new();
        for s in 0..4u64 {
            let batches: Vec<_> = (0..25)
                .map(|i| batch("flood", s * 1000 + i, 1000))
                .collect();
            let mut c = client(&l.addr).await;
            floods.push(tokio::spawn(async move { push(&mut c, batches).await }));
        }
        // The other actor: one small batch at a time, each sent when the last was acknowledged.
        tokio::time::sleep(std::time::Duration::from_millis(500)).await;
        let mut c = client(&l.addr).await;
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        let mut acks = c
            .push_transitions(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        let mut latencies = Vec::new();
        for seq in 0..10 {
            let sent = std::time::Instant::now();
            tx.send(batch("light", seq, 8)).await.unwrap();
            let a = acks.message().await.unwrap().expect("an acknowledgement");
            assert_eq!(a.sequence, seq);
            latencies.push(sent.elapsed().as_secs_f64());
        }
        let s = status(&mut client(&l.addr).await).await;
        eprintln!(
            "the light actor's acknowledgements: {latencies:.3?} s; the learner has {} of the \
             flood's 100 000 transitions",
            s.transitions_received - 80
        );
        for f in floods {
            f.abort();
        }
        latencies
    });
    assert!(l.alive());
    let worst = latencies.iter().copied().fold(0.0, f64::max);
    // Served in turn: a light batch waits for about one flood batch's updates, not the flood's.
    assert!(
        worst < 3.0,
        "the light actor waited {worst:.2} s for an acknowledgement behind the flood"
    );
}

#[test]
fn a_client_inventing_actor_ids_cannot_grow_what_the_learner_remembers() {
    let dir = root("many-ids");
    let mut l = Learner::start(&dir, false, &[]);
    rt().block_on(async {
        let mut c = client(&l.addr).await;
        let n = hexgait_learner::learner::MAX_ACTORS_REMEMBERED + 100;
        let batches: Vec<_> = (0..n).map(|i| batch(&format!("id-{i}"), 0, 1)).collect();
        let (acks, err) = push(&mut c, batches).await;
        assert!(err.is_none() && acks.len() == n, "{err:?}");
        let s = status_at(&mut c, n as u64).await;
        assert_eq!(s.transitions_received, n as u64);
        assert_eq!(
            s.actors.len(),
            hexgait_learner::learner::MAX_ACTORS_REMEMBERED,
            "the status lists at most the bound"
        );
        let newest = format!("id-{}", n - 1);
        assert!(
            s.actors.iter().any(|a| a.actor_id == newest),
            "the newest is remembered"
        );
        assert!(
            !s.actors.iter().any(|a| a.actor_id == "id-0"),
            "the oldest is forgotten"
        );
    });
    assert!(l.alive());
}

/// The run id the learner at `addr` describes.
async fn run_id(c: &mut Client) -> String {
    let d = c
        .describe(pb::DescribeRequest {})
        .await
        .unwrap()
        .into_inner();
    let meta: serde_json::Value = serde_json::from_str(&d.checkpoint_json).unwrap();
    meta["run_id"].as_str().unwrap().to_string()
}

#[test]
fn a_batch_of_another_run_is_refused_and_one_of_this_run_is_taken() {
    let dir = root("run-id");
    let mut l = Learner::start(&dir, false, &[]);
    rt().block_on(async {
        let mut c = client(&l.addr).await;
        let id = run_id(&mut c).await;
        assert_eq!(id.len(), 16, "{id:?}");
        let mut other = batch("a", 0, 10);
        other.run_id = "0123456789abcdef".into();
        let (acks, err) = push(&mut c, vec![other]).await;
        let err = err.expect("refused");
        assert!(acks.is_empty());
        assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
        assert!(err.message().contains("another run"), "{}", err.message());
        let mut mine = batch("a", 0, 10);
        mine.run_id = id;
        let (acks, err) = push(&mut c, vec![mine]).await;
        assert!(
            err.is_none() && acks.len() == 1 && acks[0].accepted == 10,
            "{err:?}"
        );
        assert_eq!(status_at(&mut c, 10).await.transitions_received, 10);
    });
    assert!(l.alive());
}

#[test]
fn two_processes_streaming_under_one_actor_id_the_later_is_told() {
    let dir = root("one-id");
    let mut l = Learner::start(&dir, false, &[]);
    rt().block_on(async {
        // The first process: a stream that stays open.
        let mut c1 = client(&l.addr).await;
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let mut acks1 = c1
            .push_transitions(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        let with = |seq: u64, incarnation: u64| {
            let mut b = batch("same", seq, 5);
            b.incarnation = incarnation;
            b
        };
        tx.send(with(0, 11)).await.unwrap();
        assert_eq!(acks1.message().await.unwrap().unwrap().accepted, 5);
        // The second, another incarnation under the same id, while the first streams.
        let mut c2 = client(&l.addr).await;
        let (acks, err) = push(&mut c2, vec![with(0, 22)]).await;
        let err = err.expect("told");
        assert!(acks.is_empty());
        assert_eq!(err.code(), Code::Aborted, "{err:?}");
        assert!(
            err.message().contains("in use by another process"),
            "{}",
            err.message()
        );
        // The first goes on; once it has gone, the id is free for the other.
        tx.send(with(1, 11)).await.unwrap();
        assert_eq!(acks1.message().await.unwrap().unwrap().accepted, 5);
        drop(tx);
        while acks1.message().await.ok().flatten().is_some() {}
        let t0 = std::time::Instant::now();
        loop {
            let (acks, err) = push(&mut c2, vec![with(0, 22)]).await;
            if err.is_none() {
                assert_eq!(acks[0].accepted, 5, "a new incarnation's sequence 0 is new");
                break;
            }
            assert!(t0.elapsed().as_secs() < 10, "the id stayed taken: {err:?}");
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
    });
    assert!(l.alive());
}

/// A run folder whose agent.json has a replay buffer of `buffer` transitions and checkpoints
/// every half second.
fn small_buffer_root(name: &str, buffer: usize) -> common::Scratch {
    let d = common::Scratch::new(&format!("learner-{name}"));
    std::fs::write(
        d.join("agent.json"),
        format!(
            r#"{{"sac": {{"hidden": 16, "features": 8, "attention": 4, "batch_size": 32}},
                "train": {{"envs": 2, "warmup": 64, "update_ratio": 0.05, "buffer_size": {buffer},
                          "torch_threads": 1, "tfm_threads": 1, "checkpoint_secs": 0.5}}}}"#
        ),
    )
    .unwrap();
    d
}

fn segment_files(run: &Path) -> usize {
    std::fs::read_dir(run.join("replay"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .starts_with("segment-")
        })
        .count()
}

#[test]
fn old_log_segments_are_removed_once_checkpointed_and_a_resume_after_kill_9_counts_the_same() {
    let dir = small_buffer_root("retention", 200);
    let run = dir.join("run");
    // Segments of about two 10-transition batches each.
    let mut learner = Learner::start(&dir, false, &["--log-segment-bytes", "20000"]);
    let before = rt().block_on(async {
        let mut c = client(&learner.addr).await;
        for s in 0..60 {
            let (acks, err) = push(&mut c, vec![batch("a", s, 10)]).await;
            assert!(err.is_none() && acks.len() == 1, "{err:?}");
        }
        // A checkpoint after the last batch, then the writer's retention.
        let t0 = std::time::Instant::now();
        loop {
            let s = status(&mut c).await;
            if s.replay_log_records_retired >= 30 && segment_files(&run) <= 25 {
                break s;
            }
            assert!(
                t0.elapsed().as_secs() < 30,
                "no retention: {} records retired, {} segments",
                s.replay_log_records_retired,
                segment_files(&run)
            );
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
    });
    assert_eq!(before.transitions_received, 600);
    assert_eq!(before.replay_size, 200);
    // The log holds what the buffer needs (200 transitions, 20 records) and not the whole run.
    let kept = 60 - before.replay_log_records_retired;
    assert!((20..=40).contains(&kept), "{kept} records kept");
    rt().block_on(async {
        // A batch of a removed segment sent again is still a duplicate.
        let mut c = client(&learner.addr).await;
        let (acks, _) = push(&mut c, vec![batch("a", 0, 10)]).await;
        assert!(acks[0].duplicate, "{acks:?}");
    });
    learner.kill9();
    let learner = Learner::start(&dir, true, &["--log-segment-bytes", "20000"]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let s = status_at(&mut c, 200).await;
        assert_eq!(
            s.replay_size, 200,
            "the buffer refilled from the kept segments"
        );
        assert_eq!(
            s.transitions_received, 600,
            "the counters match the whole run"
        );
        assert_eq!(s.episodes, before.episodes);
        let (acks, _) = push(&mut c, vec![batch("a", 1, 10), batch("a", 60, 10)]).await;
        assert!(acks[0].duplicate && !acks[1].duplicate, "{acks:?}");
    });
}

/// A small tmpfs mounted on a folder while it lives (unmounted when dropped).
struct SmallDisk(std::path::PathBuf);

impl SmallDisk {
    fn mount(at: &Path, size: &str) -> Self {
        std::fs::create_dir_all(at).unwrap();
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(at)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "this test mounts a small tmpfs as the run folder and needs root (CAP_SYS_ADMIN): {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Self(at.to_path_buf())
    }

    /// Fills the disk: a file written until it has no room left.
    fn fill(&self) -> std::path::PathBuf {
        use std::io::Write;
        let path = self.0.join("filler");
        let mut f = std::fs::File::create(&path).unwrap();
        let chunk = vec![1u8; 4096];
        while f.write_all(&chunk).is_ok() {}
        path
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_refuses_batches_with_a_clear_status_keeps_the_checkpoint_and_takes_them_once_there_is_room(
) {
    let dir = small_buffer_root("full-disk", 100_000);
    let run = dir.join("run");
    let disk = SmallDisk::mount(&run, "16m");
    let mut learner = Learner::start(&dir, false, &[]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let (acks, err) = push(&mut c, vec![batch("a", 0, 50)]).await;
        assert!(err.is_none() && !acks[0].duplicate, "{err:?}");
        let filler = disk.fill();
        let (acks, err) = push(&mut c, vec![batch("a", 1, 50)]).await;
        let err = err.expect("refused while the disk is full");
        assert!(acks.is_empty());
        assert_eq!(err.code(), Code::Unavailable, "{err:?}");
        assert!(err.message().contains("space"), "{}", err.message());
        // Status says why, and the checkpoint on disk stays loadable meanwhile.
        let t0 = std::time::Instant::now();
        loop {
            let s = status(&mut c).await;
            if s.storage_error.contains("replay log") && s.storage_error.contains("checkpoint") {
                break;
            }
            assert!(t0.elapsed().as_secs() < 20, "status: {:?}", s.storage_error);
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
        let meta = hexgait_agents::checkpoint::read_checkpoint_meta(&run).unwrap();
        assert!(run.join(&meta.weights).exists());
        assert_eq!(status(&mut c).await.transitions_received, 50);
        // Room again: the same batch is taken, and Status clears.
        std::fs::remove_file(filler).unwrap();
        let (acks, err) = push(&mut c, vec![batch("a", 1, 50)]).await;
        assert!(err.is_none() && !acks[0].duplicate, "{err:?}");
        let t0 = std::time::Instant::now();
        while !status(&mut c).await.storage_error.is_empty() {
            assert!(t0.elapsed().as_secs() < 20, "the error stays");
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
        assert_eq!(status(&mut c).await.transitions_received, 100);
    });
    assert!(learner.alive());
    learner.kill9();
    let learner = Learner::start(&dir, true, &[]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let s = status_at(&mut c, 100).await;
        assert_eq!((s.replay_size, s.transitions_received), (100, 100));
    });
    drop(learner);
    drop(disk);
}

#[test]
fn weights_made_nan_by_an_update_go_back_to_the_last_checkpoint_and_training_goes_on() {
    let dir = root("diverge");
    let run = dir.join("run");
    let mut learner = Learner::start(&dir, false, &["--fault-diverge-at-update", "5"]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let (_, err) = push(&mut c, (0..6).map(|s| batch("a", s, 50)).collect()).await;
        assert!(err.is_none(), "{err:?}");
        let t0 = std::time::Instant::now();
        let s = loop {
            let s = status(&mut c).await;
            if s.rollbacks == 1 && s.updates > 10 {
                break s;
            }
            assert!(
                t0.elapsed().as_secs() < 60,
                "rollbacks {}, updates {}",
                s.rollbacks,
                s.updates
            );
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        };
        assert!(learner.alive(), "the learner goes on");
        // The broadcast holds finite weights of after the rollback.
        let mut w = c
            .subscribe_weights(pb::SubscribeWeightsRequest {
                actor_id: String::new(),
                have_version: 0,
            })
            .await
            .unwrap()
            .into_inner();
        let first = w.message().await.unwrap().unwrap();
        assert!(first.version > 0 && s.policy_version > 0);
        // Batches are still taken.
        let (acks, err) = push(&mut c, vec![batch("a", 6, 50)]).await;
        assert!(err.is_none() && !acks[0].duplicate, "{err:?}");
    });
    // The checkpoint on disk is good: it loads, and a resumed learner goes on from it.
    let loaded = hexgait_agents::checkpoint::load_checkpoint(&run, tch::Device::Cpu).unwrap();
    assert!(loaded.learner.first_non_finite().is_none());
    learner.kill9();
    let mut again = Learner::start(&dir, true, &[]);
    assert!(again.alive());
}

#[test]
fn a_flood_of_streams_that_never_read_acks_leaves_the_learners_memory_bounded_and_others_acknowledged(
) {
    let dir = common::Scratch::new("learner-flood-memory");
    // As in the fairness test, the writer takes a flood batch only as fast as the trainer does
    // its updates: what the flood sends beyond that must wait in bounded queues, or in the
    // clients. A small buffer keeps the replay's own memory out of the figure.
    write_slow_learner_agent(&dir, 5_000);
    let mut l = Learner::start(&dir, false, &[]);
    let pid = l.child.id();
    const CONNECTIONS: u64 = 4;
    const STREAMS: u64 = 16; // per connection
    const PER_STREAM: u64 = 40;
    let one = batch("flood", 0, 1000);
    // Its payload (the encoded batch is a few bytes more).
    let batch_bytes = (one.obs.len() + one.next_obs.len() + one.action.len() + one.reward.len())
        as u64
        + (one.option.len() + one.terminal.len()) as u64;
    let (base, latencies, sent) = rt().block_on(async {
        let mut c = client(&l.addr).await;
        let (_, err) = push(&mut c, vec![batch("light", 0, 8)]).await;
        assert!(err.is_none(), "{err:?}");
        let base = common::memory(pid).0;
        // Many streams on a few connections, each writing large batches as fast as it may
        // and never reading an acknowledgement.
        let sent = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let mut floods = Vec::new();
        for k in 0..CONNECTIONS {
            let c = client(&l.addr).await;
            for s in 0..STREAMS {
                let (mut c, one, sent) = (c.clone(), one.clone(), sent.clone());
                let first = (k * STREAMS + s) * 1000 + 1;
                let batches = (0..PER_STREAM).map(move |i| {
                    sent.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    pb::TransitionBatch {
                        sequence: first + i,
                        ..one.clone()
                    }
                });
                floods.push(tokio::spawn(async move {
                    let _acks_never_read = c.push_transitions(tokio_stream::iter(batches)).await;
                    std::future::pending::<()>().await;
                }));
            }
        }
        tokio::time::sleep(std::time::Duration::from_secs(3)).await;
        // Another actor, one small batch at a time, during the flood.
        let mut latencies = Vec::new();
        for seq in 1..6 {
            let t0 = std::time::Instant::now();
            let (acks, err) = push(&mut c, vec![batch("light", seq, 8)]).await;
            assert!(err.is_none() && acks.len() == 1, "{err:?}");
            latencies.push(t0.elapsed().as_secs_f64());
        }
        tokio::time::sleep(std::time::Duration::from_secs(3)).await;
        let sent = sent.load(std::sync::atomic::Ordering::Relaxed);
        for f in floods {
            f.abort();
        }
        (base, latencies, sent)
    });
    assert!(l.alive());
    let peak = common::memory(pid).1;
    let grew = peak.saturating_sub(base);
    // The bound (docs/service.md): the writer's budget, and per stream one batch decoded and
    // waiting for it plus one being read, and per connection its HTTP/2 window (what all its
    // streams may have in flight together); 64 MiB for the rest (the trainer's work, allocator
    // slack).
    let streams = CONNECTIONS * STREAMS;
    let bound = hexgait_learner::learner::WRITER_QUEUE_BYTES as u64
        + streams * 2 * batch_bytes
        + CONNECTIONS * u64::from(hexgait_proto::wire::HTTP2_CONNECTION_WINDOW_BYTES)
        + (64 << 20);
    eprintln!(
        "flood: {streams} streams offered {} MB ({sent} batches of {batch_bytes} B taken from the \
         iterators); the learner grew {} MB at its peak (bound {} MB); the light actor's \
         acknowledgements took {latencies:.2?} s",
        (streams * PER_STREAM * batch_bytes) >> 20,
        grew >> 20,
        bound >> 20
    );
    assert!(
        streams * PER_STREAM * batch_bytes > 2 * bound,
        "the flood offers more than twice the bound"
    );
    assert!(
        grew < bound,
        "the learner grew {grew} B, over the bound {bound} B"
    );
    let worst = latencies.iter().copied().fold(0.0, f64::max);
    assert!(worst < 5.0, "the light actor waited {worst:.2} s");
}

const WRITE: &str = "wr1te-t0ken-wr1te-t0ken";
const READ: &str = "r3ad-t0ken-r3ad-t0ken";

#[test]
fn a_read_token_gets_status_describe_and_plan_but_cannot_push_or_subscribe_and_the_write_token_can()
{
    let dir = root("read-token");
    let mut child = common::learner_command(&dir, "127.0.0.1:0", false, &["--token", WRITE])
        .env("HEXGAIT_READ_TOKEN", READ)
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let addr = common::listening_address(&mut child);
    let mut learner = Learner { child, addr };
    rt().block_on(async {
        let mut reader = client_with(&learner.addr, READ).await;
        let s = reader
            .status(pb::StatusRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(s.transitions_received, 0);
        reader.describe(pb::DescribeRequest {}).await.unwrap();
        // Plan passes the check: an empty request gets the planner's own answer.
        let channel = Channel::from_shared(format!("http://{}", learner.addr))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let auth = hexgait_proto::client::TokenHeader::new(Some(READ)).unwrap();
        let mut planner = pb::planner_client::PlannerClient::with_interceptor(channel, auth);
        let e = planner.plan(pb::PlanRequest::default()).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        // Pushing and the weights need the write token.
        let (acks, err) = push(&mut reader, vec![batch("r", 0, 5)]).await;
        assert!(acks.is_empty());
        let err = err.expect("the read token pushed");
        assert_eq!(err.code(), Code::PermissionDenied, "{err:?}");
        assert!(err.message().contains("write token"), "{}", err.message());
        let e = reader
            .subscribe_weights(pb::SubscribeWeightsRequest {
                actor_id: "r".into(),
                have_version: 0,
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
        // A wrong token is not a read token.
        let mut stranger = client_with(&learner.addr, "n0t-the-t0ken-n0t-the-t0ken").await;
        let e = stranger.status(pb::StatusRequest {}).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
        // The write token pushes, and reads.
        let mut writer = client_with(&learner.addr, WRITE).await;
        let (acks, err) = push(&mut writer, vec![batch("w", 0, 5)]).await;
        assert!(
            err.is_none() && acks.len() == 1 && acks[0].accepted == 5,
            "{err:?}"
        );
        writer.status(pb::StatusRequest {}).await.unwrap();
        let s = reader
            .status(pb::StatusRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            s.transitions_received, 5,
            "only the writer's batch was taken"
        );
    });
    assert!(learner.alive());
}

#[test]
fn a_read_token_alone_or_equal_to_the_token_or_weak_is_refused_before_the_learner_writes_anything()
{
    let d = root("read-token-bad");
    for (token, read, says) in [
        (None, READ, "needs a token"),
        (Some(WRITE), WRITE, "differ"),
        (Some(WRITE), "short", "the read token is refused"),
    ] {
        let mut cmd = common::learner_command(&d, "127.0.0.1:0", false, &[]);
        if let Some(t) = token {
            cmd.args(["--token", t]);
        }
        let o = cmd
            .env("HEXGAIT_READ_TOKEN", read)
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        assert!(!o.status.success(), "{token:?} {read}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{token:?} {read}: {err}");
        assert!(
            !err.contains(READ) && !err.contains(WRITE),
            "a token is printed: {err}"
        );
        assert!(!d.join("run").exists(), "{read}: nothing written");
    }
}

/// A self-signed certificate for 127.0.0.1 and `localhost`, written as `NAME-cert.pem` and
/// `NAME-key.pem` in `dir`: their paths.
fn self_signed(dir: &Path, name: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let c =
        rcgen::generate_simple_self_signed(vec!["127.0.0.1".into(), "localhost".into()]).unwrap();
    let (cert, key) = (
        dir.join(format!("{name}-cert.pem")),
        dir.join(format!("{name}-key.pem")),
    );
    std::fs::write(&cert, c.cert.pem()).unwrap();
    std::fs::write(&key, c.key_pair.serialize_pem()).unwrap();
    (cert, key)
}

/// `hexgait ARGS` with `HEXGAIT_TOKEN=token` and no read token: its output.
fn hexgait_with_token(token: &str, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args(args)
        .env("HEXGAIT_TOKEN", token)
        .env_remove("HEXGAIT_READ_TOKEN")
        .output()
        .unwrap()
}

#[test]
fn over_tls_a_learner_answers_a_client_trusting_its_certificate_and_no_plain_text_client() {
    let dir = root("tls");
    let (cert, key) = self_signed(&dir, "learner");
    let (other, _) = self_signed(&dir, "other");
    let (cert_s, key_s) = (cert.to_str().unwrap(), key.to_str().unwrap());
    let mut child = common::learner_command(
        &dir,
        "127.0.0.1:0",
        false,
        &["--token", WRITE, "--tls-cert", cert_s, "--tls-key", key_s],
    )
    .stderr(Stdio::inherit())
    .spawn()
    .unwrap();
    let addr = common::listening_address(&mut child);
    let mut learner = Learner { child, addr };
    let a = learner.addr.clone();
    let text = |o: &std::process::Output| {
        String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr)
    };
    // Trusting the certificate (the server's name is the address's host, 127.0.0.1): Status.
    let ok = hexgait_with_token(
        WRITE,
        &["status", "--server", &a, "--tls-ca", cert_s, "--json"],
    );
    assert!(ok.status.success(), "{}", text(&ok));
    let s: serde_json::Value = serde_json::from_slice(&ok.stdout).unwrap();
    assert_eq!(s["method"], "hybrid-masac", "{s}");
    let https = format!("https://{a}");
    let ok = hexgait_with_token(WRITE, &["status", "--server", &https, "--tls-ca", cert_s]);
    assert!(ok.status.success(), "{}", text(&ok));
    let port = a.rsplit(':').next().unwrap();
    let by_name = hexgait_with_token(
        WRITE,
        &[
            "status",
            "--server",
            &format!("localhost:{port}"),
            "--tls-ca",
            cert_s,
        ],
    );
    assert!(by_name.status.success(), "{}", text(&by_name));
    // Health over TLS too (the probes' command).
    let health = hexgait_with_token(WRITE, &["health", "--server", &a, "--tls-ca", cert_s]);
    assert!(health.status.success(), "{}", text(&health));
    // A plain-text client gets nothing; nor does one trusting another certificate, or one
    // expecting another name.
    let plain = hexgait_with_token(WRITE, &["status", "--server", &a]);
    assert!(!plain.status.success(), "{}", text(&plain));
    let other = hexgait_with_token(
        WRITE,
        &[
            "status",
            "--server",
            &a,
            "--tls-ca",
            other.to_str().unwrap(),
        ],
    );
    assert!(!other.status.success(), "{}", text(&other));
    let name = hexgait_with_token(
        WRITE,
        &[
            "status",
            "--server",
            &a,
            "--tls-ca",
            cert_s,
            "--tls-domain",
            "example.invalid",
        ],
    );
    assert!(!name.status.success(), "{}", text(&name));
    // TLS does not replace the token.
    let no_token = hexgait_with_token(
        "n0t-the-t0ken-n0t-the-t0ken",
        &["status", "--server", &a, "--tls-ca", cert_s],
    );
    assert!(
        text(&no_token).contains("Unauthenticated"),
        "{}",
        text(&no_token)
    );
    // Bad client settings are clear errors, not tries.
    let no_ca = hexgait_with_token(WRITE, &["status", "--server", &https]);
    assert!(text(&no_ca).contains("--tls-ca"), "{}", text(&no_ca));
    let http = format!("http://{a}");
    let mixed = hexgait_with_token(WRITE, &["status", "--server", &http, "--tls-ca", cert_s]);
    assert!(text(&mixed).contains("http://"), "{}", text(&mixed));
    for o in [&plain, &other, &name, &no_ca, &mixed] {
        assert!(!text(o).contains("panicked"), "{}", text(o));
    }
    assert!(learner.alive());
}

#[test]
fn a_missing_or_unusable_tls_file_is_a_clear_error_before_the_learner_writes_anything() {
    let d = root("tls-bad");
    let (cert, key) = self_signed(&d, "good");
    let (other_cert, _) = self_signed(&d, "other");
    let garbage = d.join("garbage.pem");
    std::fs::write(&garbage, "not a certificate\n").unwrap();
    let missing = d.join("missing.pem");
    let p = |p: &Path| p.to_str().unwrap().to_string();
    for (c, k, says) in [
        (
            p(&missing),
            p(&key),
            format!("reading --tls-cert {}", p(&missing)),
        ),
        (
            p(&cert),
            p(&missing),
            format!("reading --tls-key {}", p(&missing)),
        ),
        (p(&garbage), p(&key), "unusable".to_string()),
        (p(&cert), p(&garbage), "unusable".to_string()),
        // A key that is not the certificate's.
        (p(&other_cert), p(&key), "unusable".to_string()),
    ] {
        let o = common::learner_command(&d, "127.0.0.1:0", false, &["--tls-cert", &c])
            .args(["--tls-key", &k])
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{c} {k}: started");
        assert!(err.contains(&says), "{c} {k}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        assert!(!d.join("run").exists(), "{c} {k}: nothing written");
    }
    let o = common::learner_command(&d, "127.0.0.1:0", false, &["--tls-cert", &p(&cert)])
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("both --tls-cert and --tls-key"));
    // A client's CA file that holds no certificate.
    let o = hexgait_with_token(
        WRITE,
        &[
            "status",
            "--server",
            "127.0.0.1:1",
            "--tls-ca",
            &p(&garbage),
        ],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("no PEM certificate"),
        "{err}"
    );
}

#[test]
fn policy_versions_only_grow_across_a_rollback_so_a_subscriber_gets_the_new_weights() {
    let dir = root("versions");
    // Published every 5 updates; the weights go NaN after update 12, after versions 6 and 11
    // were published, and the learner goes back to its first checkpoint (update 0).
    let learner = Learner::start(&dir, false, &["--fault-diverge-at-update", "12"]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let mut w = c
            .subscribe_weights(pb::SubscribeWeightsRequest {
                actor_id: String::new(),
                have_version: 0,
            })
            .await
            .unwrap()
            .into_inner();
        let mut pusher = client(&learner.addr).await;
        let (_, err) = push(&mut pusher, (0..8).map(|s| batch("a", s, 50)).collect()).await;
        assert!(err.is_none(), "{err:?}");
        let mut versions: Vec<u64> = Vec::new();
        let t0 = std::time::Instant::now();
        loop {
            let s = status(&mut c).await;
            if s.rollbacks == 1 && versions.len() >= 4 {
                break;
            }
            assert!(
                t0.elapsed().as_secs() < 90,
                "rollbacks {}, updates {}, versions seen {versions:?}",
                s.rollbacks,
                s.updates
            );
            if let Ok(Ok(Some(chunk))) =
                tokio::time::timeout(std::time::Duration::from_millis(200), w.message()).await
            {
                if versions.last() != Some(&chunk.version) {
                    versions.push(chunk.version);
                }
            }
        }
        assert!(
            versions.windows(2).all(|p| p[0] < p[1]),
            "versions went back: {versions:?}"
        );
    });
}

#[test]
fn a_run_whose_data_keeps_diverging_stops_with_the_error_instead_of_rolling_back_for_ever() {
    let dir = common::Scratch::new("learner-keeps-diverging");
    std::fs::write(
        dir.join("agent.json"),
        r#"{"sac": {"hidden": 16, "features": 8, "attention": 4, "batch_size": 32},
            "train": {"envs": 2, "warmup": 64, "update_ratio": 0.05, "buffer_size": 100000,
                      "torch_threads": 1, "tfm_threads": 1, "checkpoint_secs": 0.1}}"#,
    )
    .unwrap();
    // Every time the run reaches update 6 its weights go NaN; checkpoints every 0.1 s are
    // written on the way back there, each time.
    let mut child = common::learner_command(
        &dir,
        "127.0.0.1:0",
        false,
        &["--fault-diverge-at-update", "6", "--fault-diverge-repeats"],
    )
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let addr = common::listening_address(&mut child);
    let mut learner = common::Proc(child);
    rt().block_on(async {
        let mut c = client(&addr).await;
        let t0 = std::time::Instant::now();
        // Batches slowly, so that updates (0.05 a transition) come over several checkpoints.
        for seq in 0..400u64 {
            if !learner.alive() {
                break;
            }
            // (A learner that rolls back for ever also owes updates for ever, and holds the
            // acknowledgements: the push is given up after a while.)
            let _ = tokio::time::timeout(
                std::time::Duration::from_secs(2),
                push(&mut c, vec![batch("a", seq, 50)]),
            )
            .await;
            tokio::time::sleep(std::time::Duration::from_millis(150)).await;
            assert!(
                t0.elapsed().as_secs() < 50,
                "the learner still rolls back after {:?}",
                t0.elapsed()
            );
        }
    });
    let status = learner.0.wait().unwrap();
    let mut err = String::new();
    use std::io::Read;
    learner
        .0
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    assert!(!status.success(), "{status:?}");
    assert!(err.contains("did not help"), "{err}");
}
