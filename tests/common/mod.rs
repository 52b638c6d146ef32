//! Helpers shared by the multi-process tests.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod scratch;
pub use scratch::Scratch;

/// `hexgait learner` on E1/300 into `dir/run`, listening on `listen`, publishing every 5
/// updates; a new run takes `dir/agent.json`, `resume` continues the one there. Stdout is piped
/// for [`listening_address`].
pub fn learner_command(dir: &Path, listen: &str, resume: bool, extra: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_hexgait"));
    cmd.args([
        "learner", "--env", "e1", "--piles", "300", "--listen", listen,
    ])
    .args(["--out", dir.join("run").to_str().unwrap()])
    .args(["--publish-every", "5"])
    .args(extra)
    .env_remove("HEXGAIT_TOKEN")
    .stdout(Stdio::piped());
    if resume {
        cmd.arg("--resume");
    } else {
        cmd.args(["--agent-config", dir.join("agent.json").to_str().unwrap()]);
    }
    cmd
}

/// Reads a server's first line (`... listening on 127.0.0.1:PORT ...`) and returns the address.
pub fn listening_address(child: &mut Child) -> String {
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("stdout is piped"))
        .read_line(&mut line)
        .unwrap();
    line.split_whitespace()
        .find(|w| w.starts_with("127.0.0.1:"))
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string()
}

/// A multi-threaded tokio runtime for a test.
pub fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// A child process killed (and reaped) when dropped.
pub struct Proc(pub Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Proc {
    /// Not exited yet.
    pub fn alive(&mut self) -> bool {
        self.0.try_wait().unwrap().is_none()
    }
}

/// A [`Scratch`] folder `TMP/hexgait-PREFIX-NAME-PID` with `agent.json`: tiny networks, a short
/// warm-up, checkpoints every 2 s (for [`learner_command`]).
pub fn tiny_run_dir(prefix: &str, name: &str) -> Scratch {
    let d = Scratch::new(&format!("{prefix}-{name}"));
    std::fs::write(
        d.join("agent.json"),
        r#"{"sac": {"hidden": 16, "features": 8, "attention": 4, "batch_size": 32},
            "train": {"warmup": 100, "update_ratio": 0.1, "buffer_size": 100000,
                      "torch_threads": 1, "checkpoint_secs": 2}}"#,
    )
    .unwrap();
    d
}

/// Polls `f` every 100 ms until it gives a value; panics after `within`, naming `what`.
pub fn wait_until<T>(what: &str, within: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let t0 = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(t0.elapsed() < within, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Stops a server with SIGTERM and waits (at most 30 s) for it to exit, as Ctrl-C would.
pub fn stop(mut p: Proc) {
    let _ = Command::new("kill")
        .args(["-TERM", &p.0.id().to_string()])
        .status();
    let t0 = Instant::now();
    while p.0.try_wait().unwrap().is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the process did not stop"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

// The roles of a local cluster, as the multi-process tests start them.

/// Starts `hexgait learner` in `dir/run`, on `listen`; returns it and its address.
pub fn learner(dir: &Path, listen: &str, resume: bool) -> (Proc, String) {
    learner_env(dir, listen, resume, &[])
}

/// [`learner`] with more environment.
pub fn learner_env(dir: &Path, listen: &str, resume: bool, env: &[(&str, &str)]) -> (Proc, String) {
    let mut child = learner_command(dir, listen, resume, &[])
        .envs(env.iter().copied())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let addr = listening_address(&mut child);
    (Proc(child), addr)
}

pub fn actor(dir: &Path, addr: &str, id: &str, max: u64) -> Proc {
    actor_with(dir, addr, id, max, &[])
}

/// An actor with more flags (`--tfm-workers`, `--tfm-group`).
pub fn actor_with(dir: &Path, addr: &str, id: &str, max: u64, extra: &[&str]) -> Proc {
    actor_env(dir, addr, id, max, extra, &[])
}

/// [`actor_with`] with more environment.
pub fn actor_env(
    dir: &Path,
    addr: &str,
    id: &str,
    max: u64,
    extra: &[&str],
    env: &[(&str, &str)],
) -> Proc {
    let child = Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args([
            "actor",
            "--learner",
            addr,
            "--id",
            id,
            "--envs",
            "4",
            "--batch",
            "50",
        ])
        .args(["--tfm-threads", "1", "--max-transitions", &max.to_string()])
        .args(["--spool", dir.join("spool").to_str().unwrap()])
        .args(extra)
        .envs(env.iter().copied())
        .env_remove("HEXGAIT_TOKEN")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    Proc(child)
}

/// `hexgait tfm-worker --group GROUP --id ID`.
pub fn tfm_worker(group: &str, id: u32) -> Proc {
    let child = Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args(["tfm-worker", "--group", group, "--id", &id.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    Proc(child)
}

/// Waits for an actor to finish; its final line's numbers (made, acknowledged, policy version).
pub fn finish(p: Proc, within: Duration) -> (u64, u64, u64) {
    let n = finish_all(p, within);
    (n[0], n[1], n[3])
}

/// Waits for an actor to finish; every number of its final line.
pub fn finish_all(mut p: Proc, within: Duration) -> Vec<u64> {
    let t0 = Instant::now();
    loop {
        if let Some(st) = p.0.try_wait().unwrap() {
            assert!(st.success(), "the actor failed: {st:?}");
            break;
        }
        assert!(
            t0.elapsed() < within,
            "the actor did not finish in {within:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut out = String::new();
    p.0.stdout.take().unwrap().read_to_string(&mut out).unwrap();
    let nums: Vec<u64> = out
        .split(|c: char| !c.is_ascii_digit())
        .filter_map(|w| w.parse().ok())
        .collect();
    // "actor done: M transitions made, A acknowledged, D duplicate batches, policy version V,
    // R reconnects"
    assert!(nums.len() >= 5, "{out}");
    nums
}

pub fn signal(pid: u32, sig: &str) {
    assert!(Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .unwrap()
        .success());
}

/// Resident memory now (`VmRSS`) and at its peak (`VmHWM`) of process `pid`, bytes.
pub fn memory(pid: u32) -> (u64, u64) {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kib = |key: &str| -> u64 {
        s.lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no {key} in /proc/{pid}/status"))
    };
    (kib("VmRSS:") << 10, kib("VmHWM:") << 10)
}
