//! The `hexgait` binary and `hexgait-full` beside it: the commands that need no libtorch run in
//! `hexgait` without loading it, and give what `hexgait-full` gives; every other command is
//! handed to `hexgait-full` with its arguments, and its exit status comes back.

mod common;

use std::io::Write;
use std::process::{Command, Output, Stdio};

const FRONT: &str = env!("CARGO_BIN_EXE_hexgait");
const FULL: &str = env!("CARGO_BIN_EXE_hexgait-full");

fn run(bin: &str, args: &[&str], stdin: &[u8]) -> Output {
    run_env(bin, args, stdin, &[])
}

fn run_env(bin: &str, args: &[&str], stdin: &[u8], env: &[(&str, &str)]) -> Output {
    let mut child = Command::new(bin)
        .args(args)
        .env_remove("HEXGAIT_FULL")
        // A backtrace names the binary's own frames; the errors themselves are compared.
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .envs(env.iter().copied())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the binary starts");
    child.stdin.take().unwrap().write_all(stdin).unwrap();
    child.wait_with_output().unwrap()
}

fn ok(o: &Output, what: &str) -> String {
    assert!(
        o.status.success(),
        "{what}: {}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout.clone()).unwrap()
}

/// Whether the dynamic loader loaded libtorch for `bin args` (glibc's `LD_DEBUG=libs` names every
/// library it initialises on standard error).
fn loads_libtorch(bin: &str, args: &[&str], stdin: &[u8]) -> (Output, bool) {
    let o = run_env(bin, args, stdin, &[("LD_DEBUG", "libs")]);
    let e = String::from_utf8_lossy(&o.stderr);
    let torch = e
        .lines()
        .any(|l| l.contains("calling init:") && l.contains("libtorch_cpu"));
    (o, torch)
}

/// A transition for `tfm check`, as `tfm sample` writes it.
fn sampled(count: &str) -> Vec<u8> {
    let args = ["tfm", "sample", "--count", count, "--seed", "3"];
    ok(&run(FULL, &args, b""), "tfm sample").into_bytes()
}

#[test]
fn the_light_commands_run_without_loading_libtorch() {
    // The probe sees libtorch where it is loaded, so that its absence below means something.
    let (o, torch) = loads_libtorch(FULL, &["terrain"], b"");
    ok(&o, "hexgait-full terrain");
    assert!(
        torch,
        "LD_DEBUG=libs did not show hexgait-full loading libtorch"
    );
    let line = sampled("1");
    let runs: [(&[&str], &[u8]); 10] = [
        (&["--version"], b""),
        (&["terrain", "--env", "e2", "--piles", "60"], b""),
        (&["config"], b""),
        (&["tfm", "check"], &line),
        (&["tfm", "sample", "--count", "2"], b""),
        (&["astar", "--help"], b""),
        (&["plan", "--help"], b""),
        (&["status", "--help"], b""),
        (&["health", "--help"], b""),
        (&["tfm-worker", "--help"], b""),
    ];
    for (args, stdin) in runs {
        let (o, torch) = loads_libtorch(FRONT, args, stdin);
        ok(&o, &format!("hexgait {args:?}"));
        assert!(!torch, "hexgait {args:?} loaded libtorch");
    }
}

#[test]
fn the_light_commands_give_what_hexgait_full_gives() {
    let dir = common::Scratch::new("front-same-output");
    let config = dir.join("model.json");
    std::fs::write(&config, r#"{"terrain": {"pile_radius": 0.03}}"#).unwrap();
    let config = config.to_str().unwrap();
    let lines = sampled("40");
    let runs: [(&[&str], &[u8]); 6] = [
        (
            &["--config", config, "terrain", "--seed", "4", "--json"],
            b"",
        ),
        (
            &[
                "terrain", "--env", "e1", "--piles", "80", "--config", config,
            ],
            b"",
        ),
        (&["--config", config, "config"], b""),
        (&["tfm", "check"], &lines),
        (&["tfm", "check", "--gait", "tripod"], &lines),
        (&["tfm", "sample", "--count", "25", "--gait", "tripod"], b""),
    ];
    for (args, stdin) in runs {
        let front = ok(&run(FRONT, args, stdin), &format!("hexgait {args:?}"));
        let full = ok(&run(FULL, args, stdin), &format!("hexgait-full {args:?}"));
        assert!(!front.is_empty(), "hexgait {args:?} printed nothing");
        assert_eq!(front, full, "hexgait {args:?}");
    }
    // A refusal is the same refusal, with the same exit status.
    let bad = ["terrain", "--fields", "3"];
    let (f, g) = (run(FRONT, &bad, b""), run(FULL, &bad, b""));
    assert!(!f.status.success());
    assert_eq!(f.status.code(), g.status.code());
    let text = |o: &Output| String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(text(&f), text(&g));
    assert!(text(&f).contains("--fields"), "{}", text(&f));
}

#[test]
fn a_command_that_needs_libtorch_is_run_by_hexgait_full_with_its_arguments_and_exit_status() {
    let (o, torch) = loads_libtorch(FRONT, &["agent-config"], b"");
    let front = ok(&o, "hexgait agent-config");
    assert!(
        torch,
        "agent-config ran without libtorch: not in hexgait-full"
    );
    assert_eq!(front, ok(&run(FULL, &["agent-config"], b""), "full"));
    // --config before the command, and a refused flag: clap's exit status 2 comes back.
    let o = run(
        FRONT,
        &["--config", "m.json", "train", "--no-such-flag"],
        b"",
    );
    assert_eq!(o.status.code(), Some(2), "{o:?}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("--no-such-flag"));
    // The help with no command lists every command, light and not.
    let help = ok(&run(FRONT, &["--help"], b""), "--help");
    for c in ["train", "learner", "up", "terrain", "tfm", "plan", "status"] {
        assert!(
            help.contains(&format!("  {c} ")),
            "{c} missing from:\n{help}"
        );
    }
}

#[test]
fn without_hexgait_full_beside_it_light_commands_still_run_and_the_rest_say_what_is_missing() {
    let dir = common::Scratch::new("front-alone");
    let alone = dir.join("hexgait");
    std::fs::copy(FRONT, &alone).unwrap();
    let alone = alone.to_str().unwrap();
    ok(&run(alone, &["terrain"], b""), "terrain, alone");
    let o = run(alone, &["train", "--out", "o"], b"");
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("hexgait-full")
            && e.contains("HEXGAIT_FULL")
            && e.contains(dir.to_str().unwrap()),
        "{e}"
    );
    assert!(!dir.join("o").exists());
    // HEXGAIT_FULL names it.
    let o = run_env(alone, &["agent-config"], b"", &[("HEXGAIT_FULL", FULL)]);
    ok(&o, "agent-config with HEXGAIT_FULL");
    let o = run_env(
        alone,
        &["agent-config"],
        b"",
        &[("HEXGAIT_FULL", "/nonexistent/hexgait-full")],
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr)
        .contains("HEXGAIT_FULL=/nonexistent/hexgait-full is not a file"));
}
