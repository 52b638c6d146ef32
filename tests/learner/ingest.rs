//! Pushing transitions: acknowledgements durable and exactly once across `kill -9`, bad and
//! reused batches refused, another run's batches refused, one actor id a stream, and one
//! flooding client holding back no other.

use super::*;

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
