//! Helpers shared by the multi-process tests.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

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
