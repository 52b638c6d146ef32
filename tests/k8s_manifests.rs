//! `deploy/k8s/` against the Kubernetes API schemas, offline: `kubernetes-validate` (PyPI, its
//! schemas bundled), installed into `.venv/` by `scripts/test.sh`; and against the "restricted"
//! Pod Security Standard (`tests/k8s_restricted.py`, with the PyYAML that comes with it).

use std::path::{Path, PathBuf};
use std::process::Command;

fn validator() -> PathBuf {
    let venv = std::env::var_os("HEXGAIT_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv"));
    let v = venv.join("bin").join("kubernetes-validate");
    assert!(
        v.is_file(),
        "{} is missing: run scripts/test.sh (it installs kubernetes-validate into .venv/)",
        v.display()
    );
    v
}

fn manifests() -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("deploy")
        .join("k8s");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "yaml"))
        .collect();
    v.sort();
    v
}

#[test]
fn every_manifest_in_deploy_k8s_validates_strictly_against_the_kubernetes_schemas() {
    let files = manifests();
    assert!(files.len() >= 2, "{files:?}");
    let out = Command::new(validator())
        .arg("--strict")
        .args(&files)
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{text}");
    // Every resource the deployment needs was checked. The token's secret is not shipped: a
    // placeholder would be refused by the learner; deploy/README.md makes it with a command.
    for kind in [
        "service/hexgait-learner",
        "statefulset/hexgait-learner",
        "networkpolicy/hexgait-learner",
        "service/hexgait-actor",
        "statefulset/hexgait-actor",
    ] {
        assert!(
            text.contains(&format!("passed for resource {kind}")),
            "{kind}: {text}"
        );
    }
}

#[test]
fn the_same_check_refuses_a_broken_manifest() {
    let dir = std::env::temp_dir().join(format!("hexgait-k8s-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // The actors' StatefulSet with a misspelt field and a replica count that is not a number.
    let good = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/k8s/actors.yaml"),
    )
    .unwrap();
    for (what, bad) in [
        ("replicas", good.replace("replicas: 2", "replicas: two")),
        (
            "unknown field",
            good.replace("terminationGracePeriodSeconds", "terminationGrace"),
        ),
    ] {
        assert_ne!(bad, good, "{what}: the edit applies");
        let p = dir.join("bad.yaml");
        std::fs::write(&p, bad).unwrap();
        let out = Command::new(validator())
            .arg("--strict")
            .arg(&p)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{what} was accepted");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The venv's python (PyYAML comes with kubernetes-validate).
fn python() -> PathBuf {
    let v = validator();
    v.parent().unwrap().join("python")
}

fn restricted_check(files: &[PathBuf]) -> (bool, String) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/k8s_restricted.py");
    let out = Command::new(python())
        .arg(script)
        .args(files)
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

#[test]
fn every_pod_in_deploy_k8s_meets_the_restricted_pod_security_standard() {
    let files = manifests();
    let (ok, text) = restricted_check(&files);
    assert!(ok, "{text}");
    assert!(
        text.contains("2 pod templates checked, 0 violations"),
        "{text}"
    );
}

#[test]
fn the_restricted_check_refuses_a_container_that_may_escalate_or_keeps_capabilities() {
    let dir = std::env::temp_dir().join(format!("hexgait-k8s-pss-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/k8s/actors.yaml"),
    )
    .unwrap();
    for (what, bad) in [
        (
            "allowPrivilegeEscalation",
            good.replace(
                "allowPrivilegeEscalation: false",
                "allowPrivilegeEscalation: true",
            ),
        ),
        (
            "capabilities.drop",
            good.replace("drop: [\"ALL\"]", "drop: []"),
        ),
        (
            "seccompProfile",
            good.replace("type: RuntimeDefault", "type: Unconfined"),
        ),
        (
            "hostPath",
            good.replace(
                "emptyDir:\n            medium: Memory\n            sizeLimit: 1Gi",
                "hostPath:\n            path: /dev/shm",
            ),
        ),
    ] {
        assert_ne!(bad, good, "{what}: the edit applies");
        let p = dir.join("bad.yaml");
        std::fs::write(&p, bad).unwrap();
        let (ok, text) = restricted_check(&[p]);
        assert!(!ok, "{what} was accepted: {text}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn with_require_tls_and_no_tls_secret_the_learner_and_actors_refuse_to_start() {
    // Each pod's start script, read from the manifest and run by sh here: /tls does not exist,
    // as when the optional Secret is missing.
    for (file, container) in [("learner.yaml", "learner"), ("actors.yaml", "actor")] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("deploy/k8s")
            .join(file);
        let out = Command::new(python())
            .args([
                "-c",
                "import sys, yaml\n\
                 for d in yaml.safe_load_all(open(sys.argv[1])):\n\
                 \x20   if d and d['kind'] == 'StatefulSet':\n\
                 \x20       for c in d['spec']['template']['spec']['containers']:\n\
                 \x20           if c['name'] == sys.argv[2]: print(c['args'][0])",
            ])
            .arg(&path)
            .arg(container)
            .output()
            .unwrap();
        let script = String::from_utf8(out.stdout).unwrap();
        assert!(script.contains("HEXGAIT_REQUIRE_TLS"), "{file}: {script:?}");
        assert!(
            !Path::new("/tls").exists(),
            "this test needs a machine without /tls"
        );
        let run = Command::new("/bin/sh")
            .arg("-c")
            .arg(&script)
            .env("HEXGAIT_REQUIRE_TLS", "1")
            .env("PATH", "/nonexistent")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&run.stderr);
        assert_eq!(run.status.code(), Some(1), "{file}: {err}");
        assert!(err.contains("not mounted"), "{file}: {err}");
    }
}
