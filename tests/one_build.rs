//! One build for the README's two commands: the binaries `./scripts/run.sh` builds
//! (`cargo build --release --bin hexgait --bin hexgait-full`) must resolve every dependency with
//! the features the test suite's build (`cargo test --workspace --release`) gives it, or the
//! second command recompiles the crates that differ and everything above them (issue 43: 19
//! crates, 2 min 10 s, when a dev-dependency turned on approx's `std` under nalgebra). The root
//! `Cargo.toml` names the crates whose features dev-dependencies would otherwise change.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;

/// Each package of `cargo tree ARGS` with the union of its features.
fn features(args: &[&str]) -> BTreeMap<String, BTreeSet<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")))
        .args([
            "tree",
            "--offline",
            "--locked",
            "--prefix",
            "none",
            "--no-dedupe",
        ])
        .args(["-f", "{p} [{f}]"])
        .args(args)
        .output()
        .expect("cargo tree runs");
    assert!(
        out.status.success(),
        "cargo tree {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut map: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let Some((package, rest)) = line.split_once(" [") else {
            continue;
        };
        let listed = rest.trim_end_matches(" (*)").trim_end_matches(']');
        map.entry(package.to_string()).or_default().extend(
            listed
                .split(',')
                .filter(|f| !f.is_empty())
                .map(String::from),
        );
    }
    map
}

#[test]
fn the_binaries_resolve_every_dependency_with_the_test_suites_features() {
    // Target units only (build scripts and their dependencies are built apart in both).
    let suite = features(&["--workspace", "-e", "normal,dev"]);
    let binaries = features(&["-p", "hexgait", "-e", "normal"]);
    assert!(
        binaries.keys().any(|p| p.starts_with("nalgebra "))
            && binaries.keys().any(|p| p.starts_with("tokio ")),
        "the binaries' graph was not read: {:?}",
        binaries.keys().take(5).collect::<Vec<_>>()
    );
    let differ: Vec<String> = binaries
        .iter()
        .filter_map(|(p, f)| {
            let s = suite.get(p)?;
            (s != f).then(|| {
                format!(
                    "{p}: the suite adds {:?}, the binaries add {:?}",
                    s.difference(f).collect::<Vec<_>>(),
                    f.difference(s).collect::<Vec<_>>()
                )
            })
        })
        .collect();
    assert!(
        differ.is_empty(),
        "name these features in the root Cargo.toml's [dependencies] (or drop them from the \
         dev-dependency that turns them on):\n{}",
        differ.join("\n")
    );
}
