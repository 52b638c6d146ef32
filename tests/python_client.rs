//! The Python client of `examples/python/`, its stubs generated from `proto/` by grpcio-tools,
//! run against a real `hexgait serve` on 127.0.0.1. `scripts/test.sh` installs grpcio-tools into
//! `.venv/`; without it the test fails under CI and is skipped (with a message) elsewhere.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

fn python() -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let venv = std::env::var_os("HEXGAIT_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".venv"));
    let py = venv.join("bin").join("python");
    let ok = Command::new(&py)
        .args(["-c", "import grpc, grpc_tools"])
        .status()
        .is_ok_and(|s| s.success());
    ok.then_some(py)
}

#[test]
fn the_python_client_gets_a_plan_and_a_clear_refusal_from_hexgait_serve() {
    let Some(py) = python() else {
        assert!(
            std::env::var_os("CI").is_none(),
            "grpcio-tools is missing from .venv: scripts/test.sh installs it"
        );
        eprintln!("SKIPPED: grpcio-tools is not in .venv (run scripts/test.sh to install it)");
        return;
    };
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let tmp = std::env::temp_dir().join(format!("hexgait-python-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let gen = tmp.join("gen");
    std::fs::create_dir_all(&gen).unwrap();
    let st = Command::new(&py)
        .args(["-m", "grpc_tools.protoc", "-I"])
        .arg(root.join("proto"))
        .arg(format!("--python_out={}", gen.display()))
        .arg(format!("--grpc_python_out={}", gen.display()))
        .arg(root.join("proto/hexgait/v1/hexgait.proto"))
        .status()
        .unwrap();
    assert!(st.success(), "grpc_tools.protoc failed");
    for d in ["hexgait", "hexgait/v1"] {
        std::fs::write(gen.join(d).join("__init__.py"), "").unwrap();
    }
    // A tiny checkpoint to serve.
    std::fs::write(
        tmp.join("agent.json"),
        r#"{"sac": {"hidden": 16, "features": 8, "attention": 4, "batch_size": 32},
            "train": {"envs": 2, "warmup": 64, "update_ratio": 0.5, "buffer_size": 10000,
                      "torch_threads": 1, "tfm_threads": 1}}"#,
    )
    .unwrap();
    let run = tmp.join("run");
    let o = Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args([
            "train",
            "--env",
            "e1",
            "--piles",
            "300",
            "--episodes",
            "1",
            "--no-eval",
        ])
        .args(["--out", run.to_str().unwrap()])
        .args(["--agent-config", tmp.join("agent.json").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut serve = Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args([
            "serve",
            "--checkpoint",
            run.to_str().unwrap(),
            "--listen",
            "127.0.0.1:0",
        ])
        .env_remove("HEXGAIT_TOKEN")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let addr = common::listening_address(&mut serve);
    let client = |start: &str| {
        Command::new(&py)
            .arg(root.join("examples/python/client.py"))
            .args([
                "--server", &addr, "--env", "e1", "--piles", "300", "--seed", "1",
            ])
            .args(["--start", start, "--target", "0.8,0.8", "--max-steps", "20"])
            .env("PYTHONPATH", &gen)
            .output()
            .unwrap()
    };
    let ok = client("0.3,0.3");
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&ok.stdout).unwrap();
    assert_eq!(v["method"], "hybrid-masac");
    assert!(v["steps_tried"].as_u64().unwrap() >= 1);
    for s in v["steps"].as_array().unwrap() {
        assert_eq!(s["phases"].as_array().unwrap().len(), 6);
        assert_eq!(s["feet"].as_array().unwrap().len(), 6);
        assert_eq!(s["feasible"], true);
    }
    let bad = client("5.0,0.3");
    assert_eq!(bad.status.code(), Some(2));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        err.contains("INVALID_ARGUMENT") && err.contains("off the field"),
        "{err}"
    );
    let _ = serve.kill();
    let _ = serve.wait();
    std::fs::remove_dir_all(&tmp).ok();
}
