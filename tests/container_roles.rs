//! What the containers of `deploy/` rely on, against a real learner on 127.0.0.1: `hexgait health`
//! (the compose health check), `hexgait status --json` (deploy/smoke.sh), and `hexgait actor
//! --spawn-tfm-workers` (one container holds an actor and only its own TFM workers).

mod common;

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::Duration;

use common::{wait_until, Proc};

fn learner(dir: &Path, extra: &[&str]) -> (Proc, String) {
    let mut child = common::learner_command(dir, "127.0.0.1:0", false, extra)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let addr = common::listening_address(&mut child);
    (Proc(child), addr)
}

fn hexgait(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args(args)
        .env_remove("HEXGAIT_TOKEN")
        .output()
        .unwrap()
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Pids of live `hexgait tfm-worker` processes of `group`.
fn workers_of(group: &str) -> Vec<u32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmd
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        let zombie = std::fs::read_to_string(e.path().join("stat"))
            .map(|s| s.contains(") Z "))
            .unwrap_or(true);
        if !zombie
            && args.iter().any(|a| a == "tfm-worker")
            && args.windows(2).any(|w| w[0] == "--group" && w[1] == group)
        {
            pids.push(pid);
        }
    }
    pids.sort();
    pids
}

#[test]
fn health_and_status_answer_for_a_live_learner_and_fail_clearly_otherwise() {
    let dir = common::tiny_run_dir("roles", "health");
    let (mut l, addr) = learner(&dir, &["--token", "s3cret-s3cret-s3cret"]);
    // Health needs no token (probes carry none).
    let ok = hexgait(&["health", "--server", &addr]);
    assert!(ok.status.success(), "{}", text(&ok.stderr));
    assert!(text(&ok.stdout).contains("SERVING"));
    let svc = hexgait(&[
        "health",
        "--server",
        &addr,
        "--service",
        "hexgait.v1.Learner",
    ]);
    assert!(svc.status.success(), "{}", text(&svc.stderr));
    let unknown = hexgait(&["health", "--server", &addr, "--service", "no.Such"]);
    assert!(!unknown.status.success());
    assert!(
        text(&unknown.stderr).contains("NotFound"),
        "{}",
        text(&unknown.stderr)
    );
    // Nothing listens on a port just freed.
    let free = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let closed = free.local_addr().unwrap().to_string();
    drop(free);
    let down = hexgait(&["health", "--server", &closed]);
    assert!(!down.status.success());
    assert!(
        text(&down.stderr).contains("connecting to"),
        "{}",
        text(&down.stderr)
    );

    let st = hexgait(&[
        "status",
        "--server",
        &addr,
        "--token",
        "s3cret-s3cret-s3cret",
        "--json",
    ]);
    assert!(st.status.success(), "{}", text(&st.stderr));
    let v: serde_json::Value = serde_json::from_slice(&st.stdout).unwrap();
    assert_eq!(v["method"], "hybrid-masac");
    assert_eq!(v["transitions_received"], 0);
    assert!(v["actors"].as_array().unwrap().is_empty());
    let refused = hexgait(&["status", "--server", &addr, "--json"]);
    assert!(!refused.status.success());
    assert!(
        text(&refused.stderr).contains("Unauthenticated"),
        "{}",
        text(&refused.stderr)
    );
    assert!(
        l.0.try_wait().unwrap().is_none(),
        "the learner is still running"
    );
}

#[test]
fn an_actor_spawning_its_tfm_workers_restarts_one_that_dies_and_stops_them_when_done() {
    let dir = common::tiny_run_dir("roles", "spawn");
    let (_l, addr) = learner(&dir, &[]);
    let group = format!("roles-{}", std::process::id());
    let ipc = dir.join("iceoryx2");
    let mut actor = Proc(
        Command::new(env!("CARGO_BIN_EXE_hexgait"))
            .args(["actor", "--learner", &addr, "--id", "a0", "--envs", "4"])
            .args(["--batch", "50", "--max-transitions", "4000"])
            .args([
                "--tfm-workers",
                "2",
                "--tfm-group",
                &group,
                "--spawn-tfm-workers",
            ])
            .arg("--ipc-root")
            .arg(&ipc)
            .arg("--spool")
            .arg(dir.join("spool"))
            .env_remove("HEXGAIT_TOKEN")
            .env_remove("HEXGAIT_IPC_ROOT")
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let first = wait_until("two workers", Duration::from_secs(30), || {
        let w = workers_of(&group);
        (w.len() == 2).then_some(w)
    });
    // A worker killed: the actor starts another and goes on.
    Command::new("kill")
        .args(["-KILL", &first[0].to_string()])
        .status()
        .unwrap();
    let again = wait_until("a worker started again", Duration::from_secs(30), || {
        let w = workers_of(&group);
        (w.len() == 2 && !w.contains(&first[0])).then_some(w)
    });
    assert!(again.contains(&first[1]));
    let status = wait_until("the actor to finish", Duration::from_secs(240), || {
        actor.0.try_wait().unwrap()
    });
    assert!(status.success(), "the actor failed: {status:?}");
    let mut out = String::new();
    std::io::Read::read_to_string(&mut actor.0.stdout.take().unwrap(), &mut out).unwrap();
    assert!(
        out.contains("4000 transitions made, 4000 acknowledged"),
        "{out}"
    );
    // Done: its workers are gone with it.
    wait_until("the workers to stop", Duration::from_secs(15), || {
        workers_of(&group).is_empty().then_some(())
    });
}
