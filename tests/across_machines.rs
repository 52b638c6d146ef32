//! Across machines, simulated on one: the learner is one "machine", two actor groups are two
//! others. Each group has its own iceoryx2 folder (`--ipc-root`), its own two TFM worker
//! processes, its own spool, and the same group name as the other group, so the only thing that
//! keeps them apart is what keeps two machines apart: nothing of their shared memory is shared.
//! Everything crosses to the learner over gRPC with the token on. One group is killed whole
//! (SIGKILL, actor and workers); the other goes on, and the learner with it.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use common::{wait_until, Proc};

use hexgait_proto::v1 as pb;

const TOKEN: &str = "across-machines-t0ken";

/// One simulated machine: its own iceoryx2 root, two TFM workers, one actor.
struct Machine {
    dir: PathBuf,
    workers: Vec<Proc>,
    actor: Proc,
}

impl Machine {
    fn start(dir: &Path, name: &str, learner: &str) -> Self {
        let dir = dir.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let root = dir.join("iceoryx2");
        let workers = (0..2)
            .map(|id| {
                let stats = dir.join(format!("worker-{id}.json"));
                Proc(
                    Command::new(env!("CARGO_BIN_EXE_hexgait"))
                        .args(["tfm-worker", "--group", "default", "--id", &id.to_string()])
                        .arg("--ipc-root")
                        .arg(&root)
                        .arg("--stats")
                        .arg(&stats)
                        .env_remove("HEXGAIT_IPC_ROOT")
                        .stdout(Stdio::null())
                        .stderr(Stdio::null())
                        .spawn()
                        .unwrap(),
                )
            })
            .collect();
        let actor = Proc(
            Command::new(env!("CARGO_BIN_EXE_hexgait"))
                .args(["actor", "--learner", learner, "--id", name])
                .args([
                    "--envs",
                    "4",
                    "--batch",
                    "50",
                    "--max-transitions",
                    "1000000",
                ])
                .args(["--tfm-workers", "2", "--tfm-group", "default"])
                .arg("--ipc-root")
                .arg(&root)
                .arg("--spool")
                .arg(dir.join("spool"))
                .args(["--token", TOKEN])
                .env_remove("HEXGAIT_TOKEN")
                .env_remove("HEXGAIT_IPC_ROOT")
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap(),
        );
        Self {
            dir,
            workers,
            actor,
        }
    }

    /// Transitions each of this machine's workers has checked (from its `--stats` file).
    fn checked(&self) -> Vec<u64> {
        (0..self.workers.len())
            .map(|id| {
                std::fs::read_to_string(self.dir.join(format!("worker-{id}.json")))
                    .ok()
                    .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
                    .and_then(|v| v["transitions"].as_u64())
                    .unwrap_or(0)
            })
            .collect()
    }

    fn kill_whole(&mut self) {
        for p in std::iter::once(&mut self.actor).chain(self.workers.iter_mut()) {
            p.0.kill().unwrap();
            p.0.wait().unwrap();
        }
    }
}

fn status(addr: &str) -> pb::StatusReply {
    common::rt().block_on(async {
        let channel = tonic::transport::Channel::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let token: tonic::metadata::MetadataValue<_> = format!("Bearer {TOKEN}").parse().unwrap();
        let mut c = pb::learner_client::LearnerClient::with_interceptor(
            channel,
            move |mut r: tonic::Request<()>| {
                r.metadata_mut().insert("authorization", token.clone());
                Ok(r)
            },
        );
        c.status(pb::StatusRequest {}).await.unwrap().into_inner()
    })
}

fn delivered(s: &pb::StatusReply, id: &str) -> u64 {
    s.actors
        .iter()
        .find(|a| a.actor_id == id)
        .map_or(0, |a| a.transitions)
}

#[test]
fn two_actor_machines_with_their_own_shared_memory_train_one_learner_and_one_survives_the_other_dying(
) {
    let dir = common::tiny_run_dir("across", "machines");
    let mut child = common::learner_command(&dir, "127.0.0.1:0", false, &["--token", TOKEN])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let addr = common::listening_address(&mut child);
    let mut learner = Proc(child);
    let mut a = Machine::start(&dir, "machine-a", &addr);
    let mut b = Machine::start(&dir, "machine-b", &addr);

    // Both machines deliver, each through its own two workers: with one shared root, two workers
    // of group "default" with the same id could not both serve.
    wait_until("both machines to deliver", Duration::from_secs(180), || {
        let s = status(&addr);
        (delivered(&s, "machine-a") >= 300 && delivered(&s, "machine-b") >= 300).then_some(())
    });
    let (_, cb) = wait_until("every worker to check", Duration::from_secs(60), || {
        let (ca, cb) = (a.checked(), b.checked());
        (ca.iter().chain(&cb).all(|&n| n > 0)).then_some((ca, cb))
    });
    assert!(a.actor.alive() && b.actor.alive());
    assert!(a
        .workers
        .iter_mut()
        .chain(b.workers.iter_mut())
        .all(Proc::alive));

    // Machine A dies whole.
    a.kill_whole();
    // What A had delivered reaches the per-actor counts within a status refresh (1 s).
    std::thread::sleep(Duration::from_secs(3));
    let s0 = status(&addr);
    let (a0, b0) = (delivered(&s0, "machine-a"), delivered(&s0, "machine-b"));
    // B goes on, through its own workers, and the learner takes it and updates.
    let s1 = wait_until("machine B to go on", Duration::from_secs(120), || {
        let s = status(&addr);
        (delivered(&s, "machine-b") >= b0 + 500
            && s.transitions_received > s0.transitions_received + 200
            && s.updates > s0.updates)
            .then_some(s)
    });
    // The total received covers both machines' counts (those trail it by up to a refresh).
    assert_eq!(
        delivered(&s1, "machine-a"),
        a0,
        "a dead machine delivers nothing more"
    );
    assert!(s1.transitions_received >= a0 + delivered(&s1, "machine-b"));
    wait_until("B's workers to go on", Duration::from_secs(30), || {
        (b.checked().iter().sum::<u64>() > cb.iter().sum::<u64>()).then_some(())
    });
    // The learner sees A's stream closed and B's open.
    let s2 = wait_until("A's stream to close", Duration::from_secs(60), || {
        let s = status(&addr);
        let open = |id: &str| {
            s.actors
                .iter()
                .find(|x| x.actor_id == id)
                .map(|x| x.connected)
        };
        (open("machine-a") == Some(false) && open("machine-b") == Some(true)).then_some(s)
    });
    assert!(delivered(&s2, "machine-b") > b0);
    assert!(learner.alive() && b.actor.alive());
    assert!(b.workers.iter_mut().all(Proc::alive));
}
