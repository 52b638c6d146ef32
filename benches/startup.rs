//! Start-up of the command line's light commands (issue 34, target 5: under 50 ms): each command
//! run `HEXGAIT_BENCH_RUNS` times (default 21) by `hexgait` (which runs it without libtorch) and
//! by `hexgait-full` (which links libtorch), the two interleaved; the median and the 90th
//! percentile of the wall time from spawn to exit, in milliseconds.
//!
//! `cargo bench --bench startup`; `HEXGAIT_BENCH_JSON=FILE` also writes the figures as JSON.

use std::io::Write;
use std::process::{Command, Stdio};
use std::time::Instant;

const FRONT: &str = env!("CARGO_BIN_EXE_hexgait");
const FULL: &str = env!("CARGO_BIN_EXE_hexgait-full");

/// Milliseconds from spawn to exit of `bin args` with `stdin`.
fn once(bin: &str, args: &[&str], stdin: &[u8]) -> f64 {
    let t0 = Instant::now();
    let mut child = Command::new(bin)
        .args(args)
        .env_remove("HEXGAIT_FULL")
        // An error's backtrace, when asked for, takes ~0.2 s to symbolise: not start-up.
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("the binary starts");
    child.stdin.take().unwrap().write_all(stdin).unwrap();
    child.wait().unwrap();
    t0.elapsed().as_secs_f64() * 1e3
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let runs: usize = std::env::var("HEXGAIT_BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(21);
    let line = Command::new(FRONT)
        .args(["tfm", "sample", "--count", "1"])
        .output()
        .expect("tfm sample")
        .stdout;
    // A port nothing listens on: `status` starts, connects, is refused and says so.
    let closed = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .to_string();
    let cases: Vec<(&str, Vec<&str>, &[u8])> = vec![
        ("--version", vec!["--version"], b""),
        ("terrain", vec!["terrain"], b""),
        ("tfm check, one line", vec!["tfm", "check"], &line),
        ("astar --help", vec!["astar", "--help"], b""),
        ("plan --help", vec!["plan", "--help"], b""),
        ("status --help", vec!["status", "--help"], b""),
        (
            "status, refused",
            vec!["status", "--server", closed.as_str()],
            b"",
        ),
    ];
    let mut rows = Vec::new();
    println!(
        "{:<22} {:>16} {:>16}",
        "command", "hexgait ms", "hexgait-full ms"
    );
    for (name, args, stdin) in &cases {
        let (mut front, mut full) = (Vec::new(), Vec::new());
        once(FRONT, args, stdin);
        once(FULL, args, stdin);
        for _ in 0..runs {
            front.push(once(FRONT, args, stdin));
            full.push(once(FULL, args, stdin));
        }
        let (fm, fp) = (quantile(&mut front, 0.5), quantile(&mut front, 0.9));
        let (gm, gp) = (quantile(&mut full, 0.5), quantile(&mut full, 0.9));
        println!("{name:<22} {fm:>7.1} (p90 {fp:>5.1}) {gm:>7.1} (p90 {gp:>5.1})");
        rows.push(serde_json::json!({
            "command": name,
            "args": args,
            "hexgait_median_ms": fm,
            "hexgait_p90_ms": fp,
            "hexgait_full_median_ms": gm,
            "hexgait_full_p90_ms": gp,
        }));
    }
    if let Ok(path) = std::env::var("HEXGAIT_BENCH_JSON") {
        let v = serde_json::json!({ "runs": runs, "commands": rows });
        std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap() + "\n")
            .expect("writing HEXGAIT_BENCH_JSON");
        println!("wrote {path}");
    }
}
