//! `hexgait learner` as a real process on 127.0.0.1 under clients that open connections and never
//! speak, with the file limit of `deploy/compose.host.yaml` (1 024): it still accepts a new
//! client at once and does not spin.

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
