//! `deploy/k8s/` against the Kubernetes API schemas, offline: `kubernetes-validate` (PyPI, its
//! schemas bundled), installed into `.venv/` by `scripts/test.sh`.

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
        "deployment/hexgait-actor",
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
    // The actors' Deployment with a misspelt field and a replica count that is not a number.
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
