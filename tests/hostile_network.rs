//! `hexgait learner` as a real process on 127.0.0.1 under clients that open connections and never
//! speak, with the file limit of `deploy/compose.host.yaml` (1 024): it still accepts a new
//! client at once and does not spin; and under clients that push far more than it may hold, or
//! subscribe to its weights past the cap: its memory stays within a fixed bound.

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use hexgait_proto::v1 as pb;

/// CPU seconds (user and system) the process `pid` has used.
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the command's closing parenthesis; utime and stime are the 14th and 15th.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: u64 = f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap();
    ticks as f64 / 100.0
}

#[test]
fn idle_connections_that_never_speak_leave_the_learner_accepting_actors() {
    let dir = common::tiny_run_dir("hostile", "idle");
    // The learner under `ulimit -n 1024`, as the compose files start it.
    let inner = common::learner_command(&dir, "127.0.0.1:0", false, &[]);
    let mut cmd = Command::new("sh");
    cmd.arg("-c")
        .arg("ulimit -n 1024 && exec \"$0\" \"$@\"")
        .arg(inner.get_program())
        .args(inner.get_args())
        .env_remove("HEXGAIT_TOKEN")
        .stdout(Stdio::piped())
        .stderr(Stdio::null());
    let mut child = cmd.spawn().unwrap();
    let addr = common::listening_address(&mut child);
    let learner = common::Proc(child);
    let pid = learner.0.id();

    let rt = common::rt();
    rt.block_on(async {
        // 2 000 connections that never send a byte: more than the file limit.
        let mut idle = Vec::new();
        for i in 0..2000 {
            let c = tokio::time::timeout(
                Duration::from_secs(2),
                tokio::net::TcpStream::connect(&addr),
            )
            .await
            .unwrap_or_else(|_| panic!("connection {i} was not taken within 2 s"))
            .unwrap();
            idle.push(c);
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
        let cpu0 = cpu_seconds(pid);
        let t0 = Instant::now();
        // A new client is answered within a second, several times over.
        for _ in 0..3 {
            let asked = Instant::now();
            let status = tokio::time::timeout(Duration::from_secs(1), async {
                let mut c =
                    pb::learner_client::LearnerClient::connect(format!("http://{addr}")).await?;
                Ok::<_, Box<dyn std::error::Error>>(c.status(pb::StatusRequest {}).await?)
            })
            .await;
            assert!(
                matches!(status, Ok(Ok(_))),
                "a new client was not answered within 1 s behind 2 000 idle connections \
                 ({:?}): {status:?}",
                asked.elapsed()
            );
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
        let cpu = (cpu_seconds(pid) - cpu0) / t0.elapsed().as_secs_f64();
        // An accept loop spinning on EMFILE takes a whole core.
        assert!(
            cpu < 0.25,
            "the learner used {:.0}% of a core while holding idle connections",
            100.0 * cpu
        );
        drop(idle);
    });
    common::stop(learner);
}

/// A valid batch of `n` random hybrid-masac transitions of the learner's game, as actor `id`.
fn batch(id: &str, sequence: u64, n: usize) -> pb::TransitionBatch {
    use rand::SeedableRng;
    let method = hexgait_agents::Method::HybridMasac;
    let shape = hexgait_agents::buffer::ExperienceShape::of(
        method,
        &hexgait_core::game::GameParams::default(),
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(sequence);
    let rows: Vec<_> = (0..n)
        .map(|_| hexgait_agents::buffer::Experience::random(shape, &mut rng))
        .collect();
    hexgait_actor::batch_of(id, sequence, (method, shape), 0, &rows, Vec::new())
}

/// A learner on `dir` (which has its `agent.json`) with `env`, its stderr kept out of the way.
fn learner_with(dir: &std::path::Path, env: &[(&str, &str)]) -> (common::Proc, String) {
    let mut child = common::learner_command(dir, "127.0.0.1:0", false, &[])
        .envs(env.iter().copied())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let addr = common::listening_address(&mut child);
    (common::Proc(child), addr)
}

/// Pushes one small batch of actor `id` on a new stream and waits for its acknowledgement.
async fn push_one(c: &mut Client, id: &str, sequence: u64) -> Result<pb::PushAck, tonic::Status> {
    let mut acks = c
        .push_transitions(tokio_stream::iter(vec![batch(id, sequence, 8)]))
        .await?
        .into_inner();
    acks.message()
        .await?
        .ok_or_else(|| tonic::Status::unavailable("the stream ended without an acknowledgement"))
}

type Client = pb::learner_client::LearnerClient<tonic::transport::Channel>;

/// One HTTP/2 connection speaking gRPC by hand: `streams` `PushTransitions` streams, each
/// sending `messages` batches made of `big` (one encoded batch, shared by every stream, never
/// copied) and a tail that gives the stream its own actor id and sequences (protobuf keeps the
/// last value of a field). No response is ever read. The handles keep the streams open.
async fn flood_connection(
    addr: &str,
    big: &bytes::Bytes,
    k: usize,
    streams: usize,
    messages: u64,
) -> Vec<Box<dyn std::any::Any + Send>> {
    use prost::Message;
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    tcp.set_nodelay(true).unwrap();
    let (client, conn) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(async move {
        let _ = conn.await;
    });
    let mut held: Vec<Box<dyn std::any::Any + Send>> = Vec::new();
    for s in 0..streams {
        let mut c = client.clone().ready().await.unwrap();
        let req = http::Request::builder()
            .method("POST")
            .uri(format!("http://{addr}/hexgait.v1.Learner/PushTransitions"))
            .header("content-type", "application/grpc")
            .header("te", "trailers")
            .body(())
            .unwrap();
        let (response, mut send) = c.send_request(req, false).unwrap();
        for m in 0..messages {
            let tail = pb::TransitionBatch {
                actor_id: format!("flood-{k}-{s}"),
                sequence: m + 1,
                ..Default::default()
            }
            .encode_to_vec();
            let mut head = vec![0u8];
            head.extend(((big.len() + tail.len()) as u32).to_be_bytes());
            send.send_data(head.into(), false).unwrap();
            send.send_data(big.clone(), false).unwrap();
            send.send_data(tail.into(), false).unwrap();
        }
        held.push(Box::new((response, send)));
    }
    held.push(Box::new(client));
    held
}

#[test]
fn four_connections_of_64_streams_pushing_64_mib_batches_under_distinct_ids_keep_the_learner_under_its_fixed_bound_and_another_actor_acknowledged(
) {
    const CONNECTIONS: usize = 4;
    const STREAMS: usize = 64;
    const MESSAGES: u64 = 4;
    const INGEST_MIB: u64 = 128;
    let dir = common::Scratch::new("hostile-flood");
    // A trainer that owes few updates for what it takes, so the writer is held by the log
    // alone; a small buffer keeps the replay's own memory out of the figure.
    std::fs::write(
        dir.join("agent.json"),
        r#"{"sac": {"hidden": 16, "features": 8, "attention": 4, "batch_size": 32},
            "train": {"envs": 2, "warmup": 64, "update_ratio": 0.002, "max_owed_updates": 20,
                      "buffer_size": 5000, "torch_threads": 1, "tfm_threads": 1}}"#,
    )
    .unwrap();
    let (mut learner, addr) = learner_with(&dir, &[("HEXGAIT_INGEST_MIB", "128")]);
    let pid = learner.0.id();
    // The largest batch one message carries: 64 MiB less room for its header fields.
    use prost::Message;
    let per_row = batch("flood", 0, 1000).encoded_len() / 1000 + 1;
    let rows = (hexgait_proto::wire::MAX_MESSAGE_BYTES - (64 << 10)) / per_row;
    let big: bytes::Bytes = batch("flood", 0, rows).encode_to_vec().into();
    assert!(big.len() > 60 << 20, "a flood batch is {} B", big.len());
    let rt = common::rt();
    let (latencies, refused) = rt.block_on(async {
        let mut c = Client::connect(format!("http://{addr}")).await.unwrap();
        push_one(&mut c, "light", 1).await.unwrap();
        let mut floods = Vec::new();
        for k in 0..CONNECTIONS {
            floods.push(flood_connection(&addr, &big, k, STREAMS, MESSAGES).await);
        }
        tokio::time::sleep(Duration::from_secs(3)).await;
        // Another actor, one small batch a stream, during the flood.
        let mut latencies = Vec::new();
        let mut refused = Vec::new();
        for seq in 2..7 {
            let t0 = Instant::now();
            match tokio::time::timeout(Duration::from_secs(30), push_one(&mut c, "light", seq))
                .await
            {
                Ok(Ok(ack)) => assert_eq!(ack.sequence, seq),
                Ok(Err(s)) => refused.push(s.to_string()),
                Err(_) => refused.push(format!("batch {seq}: no acknowledgement within 30 s")),
            }
            latencies.push(t0.elapsed().as_secs_f64());
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
        drop(floods);
        (latencies, refused)
    });
    assert!(learner.alive(), "the learner died under the flood");
    let (_, peak) = common::memory(pid);
    // The bound (docs/service.md, "Memory"): the ingest budget; the writer's budget, twice while
    // a group is written (the batches and their records) and once more for what the trainer has
    // been handed and not yet inserted; one HTTP/2 connection window a connection; 256 MiB for
    // the process itself (libtorch, the trainer, allocator slack). Nothing in it grows with
    // what the clients send.
    let bound = (INGEST_MIB << 20)
        + 3 * hexgait_learner::learner::WRITER_QUEUE_BYTES as u64
        + (CONNECTIONS as u64 + 1) * u64::from(hexgait_proto::wire::HTTP2_CONNECTION_WINDOW_BYTES)
        + (256 << 20);
    let offered = (CONNECTIONS * STREAMS) as u64 * MESSAGES * big.len() as u64;
    eprintln!(
        "flood: {} streams offered {} MiB; the learner's peak resident memory {} MiB (bound {} \
         MiB); the light actor's acknowledgements took {latencies:.2?} s",
        CONNECTIONS * STREAMS,
        offered >> 20,
        peak >> 20,
        bound >> 20
    );
    assert!(
        offered > 8 * bound,
        "the flood offers far more than the bound"
    );
    assert!(
        peak < bound,
        "the learner's peak resident memory {} MiB is over the bound {} MiB",
        peak >> 20,
        bound >> 20
    );
    assert!(refused.is_empty(), "the light actor's batches: {refused:?}");
}

#[test]
fn weight_subscriptions_past_the_cap_are_refused_with_resource_exhausted_and_those_within_it_are_served(
) {
    const CAP: usize = 32;
    const CONNECTIONS: usize = 4;
    const STREAMS: usize = 64;
    let dir = common::tiny_run_dir("hostile", "subscriptions");
    let (mut learner, addr) = learner_with(&dir, &[("HEXGAIT_MAX_SUBSCRIPTIONS", "32")]);
    let pid = learner.0.id();
    let rt = common::rt();
    let (open, refused, fresh) = rt.block_on(async {
        let mut open = Vec::new();
        let mut refused = 0;
        let base = common::memory(pid).0;
        for _ in 0..CONNECTIONS {
            let c = Client::connect(format!("http://{addr}")).await.unwrap();
            for s in 0..STREAMS {
                let mut c = c.clone();
                match c
                    .subscribe_weights(pb::SubscribeWeightsRequest {
                        actor_id: format!("idle-{s}"),
                        have_version: 0,
                    })
                    .await
                {
                    // Held, never read.
                    Ok(stream) => open.push(stream),
                    Err(s) => {
                        assert_eq!(s.code(), tonic::Code::ResourceExhausted, "{s}");
                        refused += 1;
                    }
                }
            }
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
        let grew = common::memory(pid).0.saturating_sub(base);
        eprintln!(
            "subscriptions: {} open, {refused} refused; the learner grew {} KiB",
            open.len(),
            grew >> 10
        );
        // Each open one holds at most a version (one chunk here) on its way, its encoding and
        // its stream's HTTP/2 send buffer (hyper's 400 KiB): a bound fixed by the cap.
        let bound =
            CAP as u64 * (2 * hexgait_proto::weights::CHUNK_BYTES as u64 + (1 << 20)) + (64 << 20);
        assert!(grew < bound, "the learner grew {grew} B, over {bound} B");
        // Once one closes, a new subscriber gets its weights.
        open.pop();
        tokio::time::sleep(Duration::from_millis(300)).await;
        let mut c = Client::connect(format!("http://{addr}")).await.unwrap();
        let mut s = c
            .subscribe_weights(pb::SubscribeWeightsRequest {
                actor_id: "fresh".into(),
                have_version: 0,
            })
            .await
            .unwrap()
            .into_inner();
        let first = tokio::time::timeout(Duration::from_secs(10), s.message()).await;
        (open.len() + 1, refused, matches!(first, Ok(Ok(Some(_)))))
    });
    assert!(learner.alive());
    assert_eq!(open, CAP, "subscriptions held open");
    assert_eq!(
        refused,
        CONNECTIONS * STREAMS - CAP,
        "subscriptions refused"
    );
    assert!(fresh, "a subscriber within the cap got no weights");
}

#[test]
fn a_loop_of_half_open_tls_handshakes_leaves_the_learner_taking_tls_clients_and_each_is_closed_at_the_deadline(
) {
    let dir = common::tiny_run_dir("hostile", "tls");
    let c =
        rcgen::generate_simple_self_signed(vec!["127.0.0.1".into(), "localhost".into()]).unwrap();
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, c.cert.pem()).unwrap();
    std::fs::write(&key, c.key_pair.serialize_pem()).unwrap();
    let (cert_s, key_s) = (cert.to_str().unwrap(), key.to_str().unwrap());
    let mut child = common::learner_command(
        &dir,
        "127.0.0.1:0",
        false,
        &["--tls-cert", cert_s, "--tls-key", key_s],
    )
    // Few slots and a short deadline, so the loop fills the slots many times over.
    .env("HEXGAIT_MAX_CONNECTIONS", "64")
    .env("HEXGAIT_HANDSHAKE_TIMEOUT_SECS", "1")
    .stderr(Stdio::null())
    .spawn()
    .unwrap();
    let addr = common::listening_address(&mut child);
    let mut learner = common::Proc(child);
    let pid = learner.0.id();
    let rt = common::rt();
    let (opened, closed_by_server) = rt.block_on(async {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        // The loop: connections that start a TLS handshake (the first bytes of a ClientHello
        // record) and never finish it, 300 at a time, a fresh one every 5 ms.
        let flood = {
            let (addr, stop) = (addr.clone(), stop.clone());
            tokio::spawn(async move {
                let mut open = std::collections::VecDeque::new();
                let mut opened = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    if let Ok(mut s) = tokio::net::TcpStream::connect(&addr).await {
                        let _ = s.write_all(&[0x16, 0x03, 0x01, 0x02]).await;
                        open.push_back(s);
                        opened += 1;
                    }
                    if open.len() > 300 {
                        open.pop_front();
                    }
                    tokio::time::sleep(Duration::from_millis(5)).await;
                }
                opened
            })
        };
        tokio::time::sleep(Duration::from_secs(2)).await;
        let cpu0 = cpu_seconds(pid);
        let t0 = Instant::now();
        // A client that completes its handshake is answered within a second, several times.
        for _ in 0..3 {
            let asked = Instant::now();
            let (a, ca) = (addr.clone(), cert_s.to_string());
            let out = tokio::task::spawn_blocking(move || {
                Command::new(env!("CARGO_BIN_EXE_hexgait"))
                    .args(["status", "--server", &a, "--tls-ca", &ca, "--json"])
                    .env_remove("HEXGAIT_TOKEN")
                    .env_remove("HEXGAIT_READ_TOKEN")
                    .output()
                    .unwrap()
            })
            .await
            .unwrap();
            let took = asked.elapsed();
            assert!(
                out.status.success(),
                "a TLS client was not answered behind half-open handshakes: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            // The command's own start (it loads no libtorch) is part of this.
            assert!(took < Duration::from_secs(2), "a TLS client took {took:?}");
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
        let cpu = (cpu_seconds(pid) - cpu0) / t0.elapsed().as_secs_f64();
        assert!(
            cpu < 0.25,
            "the learner used {:.0}% of a core under half-open handshakes",
            100.0 * cpu
        );
        // One more half-open handshake, alone: the server closes it at the deadline.
        let mut s = tokio::net::TcpStream::connect(&addr).await.unwrap();
        s.write_all(&[0x16, 0x03, 0x01, 0x02]).await.unwrap();
        let mut buf = [0u8; 64];
        let closed_by_server = tokio::time::timeout(Duration::from_secs(5), async {
            loop {
                match s.read(&mut buf).await {
                    Ok(0) | Err(_) => return,
                    Ok(_) => {}
                }
            }
        })
        .await
        .is_ok();
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        (flood.await.unwrap(), closed_by_server)
    });
    assert!(learner.alive());
    assert!(opened > 300, "the loop opened only {opened} connections");
    assert!(
        closed_by_server,
        "a half-open handshake was still open 5 s after it began (deadline 1 s)"
    );
}
