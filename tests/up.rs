//! `hexgait up` on one machine: the learner, two actors and two TFM workers as processes, a
//! killed actor and a killed worker started again, Ctrl-C (SIGINT) stops everything and leaves a
//! checkpoint that counts the episodes.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// An empty scratch folder and, in it, a tiny learner's agent configuration.
fn scratch_with_tiny_agent(name: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let root = std::env::temp_dir().join(format!("hexgait-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let agent = root.join("agent.json");
    std::fs::write(
        &agent,
        r#"{"sac": {"hidden": 16, "features": 8, "attention": 4, "batch_size": 32},
            "train": {"warmup": 100, "update_ratio": 0.1, "buffer_size": 100000,
                      "torch_threads": 1}}"#,
    )
    .unwrap();
    (root, agent)
}

#[test]
fn up_restarts_a_killed_actor_and_worker_and_stops_cleanly_on_ctrl_c_leaving_a_checkpoint() {
    let (root, agent) = scratch_with_tiny_agent("up");
    let out = root.join("run");
    let mut up = Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args(["up", "--actors", "2", "--env", "e1", "--piles", "300"])
        .args([
            "--listen",
            "127.0.0.1:0",
            "--minutes",
            "5",
            "--envs",
            "4",
            "--batch",
            "50",
        ])
        .args([
            "--out",
            out.to_str().unwrap(),
            "--agent-config",
            agent.to_str().unwrap(),
        ])
        .env_remove("HEXGAIT_TOKEN")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (tx, rx) = mpsc::channel::<String>();
    let err = up.stderr.take().unwrap();
    std::thread::spawn(move || {
        for l in BufReader::new(err).lines().map_while(Result::ok) {
            let _ = tx.send(l);
        }
    });
    let wait_line = |what: &str, within: Duration| {
        let t0 = Instant::now();
        loop {
            let left = within.saturating_sub(t0.elapsed());
            match rx.recv_timeout(left) {
                Ok(l) if l.contains(what) => return l,
                Ok(_) => {}
                Err(_) => panic!("no line with {what:?} within {within:?}"),
            }
        }
    };
    wait_line("hexgait up: learner on", Duration::from_secs(60));
    // Wait until the actors have delivered something (an acknowledgement line or the learner's).
    std::thread::sleep(Duration::from_secs(3));
    let pids = Command::new("pgrep")
        .args([
            "-f",
            &format!("actor-0 --spool {}", out.join("spool").display()),
        ])
        .output()
        .unwrap();
    let pid = String::from_utf8_lossy(&pids.stdout)
        .split_whitespace()
        .next()
        .expect("actor-0 runs")
        .to_string();
    Command::new("kill").args(["-KILL", &pid]).status().unwrap();
    wait_line("actor-0 died; restarting", Duration::from_secs(30));
    let group = format!("tfm-worker --group up-{} ", up.id());
    let worker = |id: u32| {
        let o = Command::new("pgrep")
            .args(["-f", &format!("{group}--id {id}")])
            .output()
            .unwrap();
        String::from_utf8_lossy(&o.stdout)
            .split_whitespace()
            .next()
            .map(str::to_string)
    };
    let w0 = worker(0).expect("tfm-worker-0 runs");
    assert!(worker(1).is_some(), "tfm-worker-1 runs");
    Command::new("kill").args(["-KILL", &w0]).status().unwrap();
    wait_line("tfm-worker-0 died; restarting", Duration::from_secs(30));
    std::thread::sleep(Duration::from_secs(2));
    Command::new("kill")
        .args(["-INT", &up.id().to_string()])
        .status()
        .unwrap();
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = up.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "up did not stop");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(status.success(), "{status:?}");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("checkpoint.json")).unwrap())
            .unwrap();
    assert!(
        meta["counters"]["transitions"].as_u64().unwrap() > 0,
        "{meta}"
    );
    assert_eq!(meta["method"], "hybrid-masac");
    // No role is left running.
    let left = Command::new("pgrep")
        .args(["-f", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        left.stdout.is_empty(),
        "left running: {}",
        String::from_utf8_lossy(&left.stdout)
    );
    assert_eq!(
        (worker(0), worker(1)),
        (None, None),
        "TFM workers left running"
    );
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn the_roles_of_an_up_killed_with_sigkill_stop_on_their_own() {
    let (root, agent) = scratch_with_tiny_agent("up-kill");
    let out = root.join("run");
    let (mut up, rx) = spawn_up(&out, &agent, 1);
    let t0 = Instant::now();
    loop {
        match rx.recv_timeout(Duration::from_secs(60).saturating_sub(t0.elapsed())) {
            Ok(l) if l.contains("hexgait up: learner on") => break,
            Ok(_) => {}
            Err(_) => panic!("up did not start its learner"),
        }
    }
    let group = format!("--group up-{} ", up.id());
    let running = |pattern: &str| {
        let o = Command::new("pgrep")
            .args(["-f", "--", pattern])
            .output()
            .unwrap();
        !o.stdout.is_empty()
    };
    let roles = |t: Duration| {
        let t0 = Instant::now();
        loop {
            let any = running(out.to_str().unwrap()) || running(&group);
            if !any || t0.elapsed() >= t {
                return any;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    };
    // The actor and the worker are up (they name the run folder and the group).
    let t1 = Instant::now();
    while !(running(&format!("actor-0 --spool {}", out.join("spool").display())) && running(&group))
    {
        assert!(
            t1.elapsed() < Duration::from_secs(30),
            "the roles did not start"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    up.kill().unwrap();
    up.wait().unwrap();
    assert!(
        !roles(Duration::from_secs(60)),
        "roles still running a minute after up was killed"
    );
    std::fs::remove_dir_all(&root).ok();
}

/// Command lines of every process (`/proc/PID/cmdline`, arguments joined by spaces).
fn command_lines() -> Vec<String> {
    std::fs::read_dir("/proc")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().parse::<u32>().is_ok())
        .filter_map(|e| std::fs::read(e.path().join("cmdline")).ok())
        .map(|c| String::from_utf8_lossy(&c).replace('\0', " "))
        .collect()
}

#[test]
fn up_without_tokens_draws_both_the_read_one_into_a_0600_file_none_on_a_command_line_status_needs_it(
) {
    use std::os::unix::fs::PermissionsExt;
    let (root, agent) = scratch_with_tiny_agent("up-token");
    let out = root.join("run");
    let (mut up, rx) = spawn_up(&out, &agent, 0);
    let t0 = Instant::now();
    let line = loop {
        match rx.recv_timeout(Duration::from_secs(60).saturating_sub(t0.elapsed())) {
            Ok(l) if l.contains("hexgait up: the read token is in") => break l,
            Ok(_) => {}
            Err(_) => panic!("up did not say where its token is"),
        }
    };
    let addr = line
        .split("--server ")
        .nth(1)
        .expect("the line shows the status command")
        .trim()
        .to_string();
    let file = out.join("read-token");
    assert!(line.contains(file.to_str().unwrap()), "{line}");
    let mode = std::fs::metadata(&file).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "the token file is for its owner only");
    let token = std::fs::read_to_string(&file).unwrap().trim().to_string();
    assert_eq!(token.len(), 64, "{token:?}");
    assert!(token.bytes().all(|b| b.is_ascii_hexdigit()), "{token:?}");
    assert!(!line.contains(&token), "the token itself is not printed");
    let status = |token: Option<&str>| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_hexgait"));
        c.args(["status", "--server", &addr, "--json"])
            .env_remove("HEXGAIT_TOKEN")
            .env_remove("HEXGAIT_READ_TOKEN");
        if let Some(t) = token {
            c.env("HEXGAIT_READ_TOKEN", t);
        }
        c.output().unwrap()
    };
    let open = status(None);
    assert!(
        !open.status.success(),
        "the learner answered without a token"
    );
    assert!(
        String::from_utf8_lossy(&open.stderr).contains("Unauthenticated"),
        "{}",
        String::from_utf8_lossy(&open.stderr)
    );
    let ok = status(Some(&token));
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    // The roles run (their command lines name the run folder), none with the token on it.
    let lines = command_lines();
    let roles: Vec<&String> = lines
        .iter()
        .filter(|l| l.contains(out.to_str().unwrap()))
        .collect();
    assert!(roles.len() >= 2, "learner and actor: {roles:?}");
    assert!(
        !lines.iter().any(|l| l.contains(&token)),
        "a command line holds the read token"
    );
    // The actor got the write token (another one: the read token cannot push) and not the
    // read token; neither stands on its command line.
    let actor = std::fs::read_dir("/proc")
        .unwrap()
        .flatten()
        .find(|e| {
            std::fs::read(e.path().join("cmdline")).is_ok_and(|c| {
                String::from_utf8_lossy(&c)
                    .replace('\0', " ")
                    .contains(&format!("actor-0 --spool {}", out.join("spool").display()))
            })
        })
        .expect("actor-0 runs");
    let env = std::fs::read(actor.path().join("environ")).unwrap();
    let env: Vec<String> = env
        .split(|&b| b == 0)
        .map(|v| String::from_utf8_lossy(v).into_owned())
        .collect();
    let write = env
        .iter()
        .find_map(|v| v.strip_prefix("HEXGAIT_TOKEN="))
        .expect("the actor has the write token");
    assert_eq!(write.len(), 64);
    assert_ne!(write, token, "the write token is not the read token");
    assert!(!env.iter().any(|v| v.starts_with("HEXGAIT_READ_TOKEN=")));
    assert!(!lines.iter().any(|l| l.contains(write)));
    Command::new("kill")
        .args(["-INT", &up.id().to_string()])
        .status()
        .unwrap();
    let t1 = Instant::now();
    let s = loop {
        if let Some(s) = up.try_wait().unwrap() {
            break s;
        }
        assert!(t1.elapsed() < Duration::from_secs(120), "up did not stop");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(s.success(), "{s:?}");
    std::fs::remove_dir_all(&root).ok();
}

/// `hexgait up` with one actor and `workers` TFM workers into `out`, for 5 minutes, without a
/// token given; its stderr lines come on the channel.
fn spawn_up(
    out: &std::path::Path,
    agent: &std::path::Path,
    workers: u32,
) -> (std::process::Child, mpsc::Receiver<String>) {
    let mut up = Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args([
            "up",
            "--actors",
            "1",
            "--tfm-workers",
            &workers.to_string(),
            "--env",
            "e1",
        ])
        .args(["--listen", "127.0.0.1:0", "--minutes", "5", "--envs", "2"])
        .args(["--out", out.to_str().unwrap()])
        .args(["--agent-config", agent.to_str().unwrap()])
        .env_remove("HEXGAIT_TOKEN")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let err = up.stderr.take().unwrap();
    let (tx, rx) = mpsc::channel::<String>();
    std::thread::spawn(move || {
        for l in BufReader::new(err).lines().map_while(Result::ok) {
            let _ = tx.send(l);
        }
    });
    (up, rx)
}
