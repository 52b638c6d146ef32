//! End-to-end tests of the `hexgait` binary: flags, output formats, bad input.

use std::io::Write;
use std::process::{Command, Stdio};

fn hexgait(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args(args)
        .output()
        .expect("the binary runs")
}

fn stdout(o: &std::process::Output) -> String {
    assert!(
        o.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout.clone()).unwrap()
}

/// Runs `hexgait` with `base` and then `flags`, and checks that it fails with an error that names
/// `named` (the refused flag) and `why` (what refuses it).
fn assert_refused(base: &[&str], flags: &[&str], named: &str, why: &str) {
    let o = hexgait(&[base, flags].concat());
    assert!(!o.status.success(), "{flags:?} was accepted");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains(named) && e.contains(why), "{e}");
}

#[test]
fn terrain_json_is_reproducible_and_loads_back() {
    let args = [
        "terrain", "--env", "e3", "--piles", "150", "--seed", "1", "--json",
    ];
    let a = stdout(&hexgait(&args));
    assert_eq!(a, stdout(&hexgait(&args)));
    let v: serde_json::Value = serde_json::from_str(&a).unwrap();
    assert_eq!(v["piles"].as_array().unwrap().len(), 150);
    assert_eq!(v["kind"], "e3");
    // A user's own field: the same JSON, given back with --terrain.
    let dir = std::env::temp_dir().join(format!("hexgait-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("field.json");
    std::fs::write(&file, &a).unwrap();
    let svg = dir.join("field.svg");
    let summary = stdout(&hexgait(&[
        "terrain",
        "--terrain",
        file.to_str().unwrap(),
        "--svg",
        svg.to_str().unwrap(),
    ]));
    assert!(summary.starts_with("150 piles on e3"), "{summary}");
    assert!(std::fs::read_to_string(&svg).unwrap().contains("<svg"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn config_dumps_every_section_as_json() {
    let v: serde_json::Value = serde_json::from_str(&stdout(&hexgait(&["config"]))).unwrap();
    for k in ["robot", "terrain", "tfm", "game", "astar", "derived"] {
        assert!(v.get(k).is_some(), "missing {k}");
    }
    assert_eq!(v["robot"]["femur_length"], 0.12);
    assert!(v["game"]["reward"]["goal"].is_number());
    assert_eq!(
        v["derived"]["polyhedra"][0]["planes"]
            .as_array()
            .unwrap()
            .len(),
        12
    );
}

#[test]
fn sampled_transitions_are_checked_line_by_line_and_bad_lines_get_errors() {
    let sample = stdout(&hexgait(&[
        "tfm", "sample", "--env", "e3", "--piles", "150", "--seed", "1", "--count", "50",
    ]));
    assert_eq!(sample.lines().count(), 50);
    let mut input = sample.clone();
    input.push_str("{not json}\n");
    let mut child = Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args(["tfm", "check"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(1),
        "a bad line is reported in the exit status"
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 51, "every line, good or bad, gets an answer");
    assert!(lines[..50]
        .iter()
        .all(|v| v["feasible"].is_boolean() && v["margin"].is_number()));
    assert!(lines[..50].iter().any(|v| v["feasible"] == true));
    assert!(lines[50]["error"].as_str().unwrap().contains("line 51"));
}

#[test]
fn astar_prints_aes_and_asr_as_json() {
    let args = [
        "astar",
        "--gait",
        "free",
        "--env",
        "e1",
        "--piles",
        "300",
        "--seed",
        "1",
        "--pairs",
        "5",
        "--pair-seed",
        "2",
        "--json",
    ];
    let a = stdout(&hexgait(&args));
    let v: serde_json::Value = serde_json::from_str(&a).unwrap();
    let asr = v["asr"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&asr));
    assert!(v["aes"].as_f64().unwrap() > 0.0);
    assert_eq!(v["method"], "a*-free");
    let b: serde_json::Value = serde_json::from_str(&stdout(&hexgait(&args))).unwrap();
    assert_eq!(v["aes"], b["aes"], "the same seeds give the same metrics");
    assert_eq!(v["asr"], b["asr"]);
}

#[test]
fn bad_flags_and_bad_config_are_clear_errors() {
    let o = hexgait(&["terrain", "--env", "e9"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("e9"));
    let o = hexgait(&["astar", "--gait", "wobbly"]);
    assert!(!o.status.success());
    let o = hexgait(&["terrain", "--piles", "0"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("--piles must be at least 1"));
    let dir = std::env::temp_dir().join(format!("hexgait-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("bad.json");
    std::fs::write(&cfg, r#"{"tfm": {"friction": 0}}"#).unwrap();
    let o = hexgait(&["--config", cfg.to_str().unwrap(), "config"]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("tfm.friction"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = hexgait(&["terrain", "--terrain", cfg.to_str().unwrap()]);
    assert!(!o.status.success(), "a config is not a terrain");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_main_job_trains_over_a_family_through_the_service_evaluates_on_held_out_fields_and_reports()
{
    let dir = std::env::temp_dir().join(format!("hexgait-run-{}", std::process::id()));
    let dir_s = dir.to_str().unwrap();
    // What `scripts/run.sh` runs, on a small budget: `--obs local` and `--foothold reachable`
    // over a family of fields through the service, the slow-averaged weights evaluated on
    // held-out fields beside A*.
    let main_job_with = |weights: &str, extra: &[&str]| {
        let args = [
            &[
                "run",
                "--obs",
                "local",
                "--foothold",
                "reachable",
                "--weights",
                weights,
                "--env",
                "e1",
                "--piles",
                "300",
                "--fields",
                "3",
                "--pairs",
                "3",
                "--eval-fields",
                "2",
                "--eval-pairs",
                "3",
                "--table1-fields",
                "1",
                "--minutes",
                "0.05",
                "--out",
                dir_s,
            ][..],
            extra,
        ]
        .concat();
        hexgait(&args)
    };
    let main_job = |weights: &str| main_job_with(weights, &[]);
    let o = main_job("slow-averaged");
    let text = stdout(&o);
    assert!(
        text.contains("a*-tripod") && text.contains("a*-free"),
        "{text}"
    );
    assert!(
        text.contains("hybrid-masac on e1") && text.contains("(slow-averaged weights)"),
        "{text}"
    );
    let astar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("astar.json")).unwrap()).unwrap();
    assert_eq!(astar.as_array().unwrap().len(), 2);
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(
        report.contains("## Table 2") && report.contains("| A*-Free |"),
        "{report}"
    );
    // The held-out figures open the report, both files of them, before the own-field tables.
    assert!(
        report.starts_with("# Held-out fields: the figures to quote"),
        "{report}"
    );
    let (held_at, table2_at) = (
        report
            .find("## `eval-fields-candidates-4.json`")
            .expect("both held-out files"),
        report.find("## Table 2").unwrap(),
    );
    assert!(
        report.contains("## `eval-fields.json`") && held_at < table2_at,
        "{report}"
    );
    let run = dir.join("hybrid-masac-e1-300-fields3-s1-local-reachable");
    assert!(
        report.contains("hybrid-masac-e1-300-fields3-s1-local-reachable"),
        "{report}"
    );
    // The command the report quotes gives the same run again: the weights, the foothold rule
    // and the service.
    assert!(
        report.contains("--weights slow-averaged")
            && report.contains("--foothold reachable")
            && report.contains("--actors 1 --tfm-workers 2"),
        "{report}"
    );
    // By default the main job trains through the service: the learner's replay log is there.
    assert!(run.join("replay").is_dir());
    // The run is of the local observation, and the learner took the actor's transitions of it
    // (it refuses rows of another observation length).
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("checkpoint.json")).unwrap())
            .unwrap();
    assert_eq!(meta["model"]["game"]["observation"], "local", "{meta}");
    // The learner, which the service started with the flag passed on, plays the foothold rule.
    assert_eq!(meta["model"]["game"]["foothold"], "reachable", "{meta}");
    // The checkpoint records the family the service trained on.
    assert_eq!(
        meta["family"],
        serde_json::json!({"kinds": ["e1"], "piles": 300, "first_seed": 1, "count": 3}),
        "{meta}"
    );
    // The held-out evaluation: the reporting set's first fields, A* beside on the same pairs.
    let held: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval-fields.json")).unwrap())
            .unwrap();
    assert_eq!(held["held_out"], true, "{held}");
    assert_eq!(held["fields"].as_array().unwrap().len(), 2);
    assert_eq!(held["fields"][0]["seed"], 30001);
    assert_eq!(held["pair_seed"], 21);
    assert_eq!(held["trained_on"], "e1/300 seeds 1-3");
    for f in held["fields"].as_array().unwrap() {
        assert_eq!(f["learned"]["episodes"], 3, "{f}");
        assert_eq!(f["astar_free"]["episodes"], 3, "{f}");
        assert_eq!(f["astar_tripod"]["episodes"], 3, "{f}");
    }
    assert!(held["learned"]["asr"]["mean"].is_number(), "{held}");
    // Beside it on the same pairs: `search`, A*-Free on the 80 x 80 grid and `auto`, with every
    // planner's costs pair by pair, and the commit and command that made the file.
    assert_eq!(held["astar_fine_grid"], 80, "{held}");
    for f in held["fields"].as_array().unwrap() {
        assert_eq!(f["search"]["episodes"], 3, "{f}");
        assert_eq!(f["astar_free_fine"]["episodes"], 3, "{f}");
        assert_eq!(f["auto"]["episodes"], 3, "{f}");
        let planners: Vec<&str> = f["costs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["planner"].as_str().unwrap())
            .collect();
        assert_eq!(
            planners,
            [
                "learned",
                "search",
                "astar-free",
                "astar-tripod",
                "astar-free-fine"
            ],
            "{f}"
        );
    }
    let costs = held["costs"].as_array().unwrap();
    assert_eq!(costs.len(), 5, "{held}");
    assert!(
        costs.iter().all(|c| c["mean_ms"].as_f64().unwrap() > 0.0),
        "{held}"
    );
    assert!(
        held["provenance"]["command"]
            .as_str()
            .unwrap()
            .contains("run"),
        "{held}"
    );
    assert!(run.join("eval-fields-candidates-4.json").exists());
    // Table 1 on held-out fields: one file for each of the paper's nine environments, the
    // reporting set's first field of each, and the report's Table 1 made from them with A*-Free
    // beside each cell.
    let mut table1: Vec<String> = std::fs::read_dir(run.join("table1"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    table1.sort();
    assert_eq!(
        table1,
        [
            "e1-150.json",
            "e1-200.json",
            "e1-300.json",
            "e2-150.json",
            "e2-200.json",
            "e2-300.json",
            "e3-150.json",
            "e3-200.json",
            "e3-300.json"
        ]
    );
    let e2_200: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("table1").join("e2-200.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(e2_200["family"]["kinds"], serde_json::json!(["e2"]));
    assert_eq!(e2_200["family"]["piles"], 200);
    assert_eq!(e2_200["fields"][0]["seed"], 30001);
    assert_eq!(e2_200["candidates"], 1);
    assert_eq!(e2_200["fields"][0]["astar_free"]["episodes"], 3);
    let t1 = &report[report.find("## Table 1").expect("a Table 1")..];
    assert!(
        t1.contains("| E1 ours | E1 A*-Free | E1 paper |") && t1.contains("(1 field)"),
        "{t1}"
    );
    assert!(report.contains("--table1-fields 1"), "{report}");
    assert!(
        meta["counters"]["transitions"].as_u64().unwrap() > 0,
        "{meta}"
    );
    assert!(dir.join("terrain.svg").exists());
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    assert!(metrics["hybrid_masac"]["asr"].is_number(), "{metrics}");
    assert_eq!(metrics["hybrid_masac"]["weights"], "slow-averaged");
    assert_eq!(metrics["hybrid_masac"]["candidates"], 1);
    assert_eq!(metrics["astar"].as_array().unwrap().len(), 2);
    assert_eq!(
        metrics["held_out"].as_array().unwrap().len(),
        2,
        "{metrics}"
    );
    assert_eq!(metrics["held_out"][1]["candidates"], 4, "{metrics}");
    // By default the run is also evaluated with 4 candidate steps a step, kept apart: its own
    // file, its own entry in metrics.json, its own variant in the report, in the quoted command.
    assert!(run.join("eval-candidates-4.json").exists());
    let with = &metrics["hybrid_masac_with_candidates"];
    assert_eq!(with.as_array().map(Vec::len), Some(1), "{metrics}");
    assert_eq!(with[0]["candidates"], 4);
    assert!(with[0]["asr"].is_number(), "{metrics}");
    assert!(text.contains("(4 candidates a step)"), "{text}");
    assert!(
        report.contains("local, reachable footholds, slow-averaged, 4 candidates")
            && report.contains("--candidates 4"),
        "{report}"
    );
    // A second run reuses the finished training run and its evaluation.
    let again = stdout(&main_job("slow-averaged"));
    assert!(!again.contains("hybrid-masac on e1"), "{again}");
    // Other weights evaluate the finished run again, without training it again.
    let current = stdout(&main_job("current"));
    assert!(
        current.contains("hybrid-masac on e1") && !current.contains("weights)"),
        "{current}"
    );
    let after: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("checkpoint.json")).unwrap())
            .unwrap();
    assert_eq!(after["counters"], meta["counters"]);
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(metrics["hybrid_masac"]["weights"], "current");
    // `--candidates 1` keeps the paper's game only: the file of candidate steps goes with it.
    stdout(&main_job_with("current", &["--candidates", "1"]));
    assert!(!run.join("eval-candidates-4.json").exists());
    assert!(!run.join("eval-fields-candidates-4.json").exists());
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(
        metrics["hybrid_masac_with_candidates"],
        serde_json::json!([])
    );
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(!report.contains("4 candidates"), "{report}");
    std::fs::remove_dir_all(&dir).ok();
}

fn tiny_agent_config(dir: &std::path::Path) -> std::path::PathBuf {
    tiny_agent_config_with(dir, "")
}

/// The tiny agent config with `extra` (`, "key": value` pairs) added to its `train` section.
fn tiny_agent_config_with(dir: &std::path::Path, extra: &str) -> std::path::PathBuf {
    let p = dir.join("agent.json");
    std::fs::write(
        &p,
        format!(
            r#"{{"sac": {{"hidden": 16, "features": 8, "attention": 4, "batch_size": 32}},
                "train": {{"envs": 2, "warmup": 64, "update_ratio": 0.5, "buffer_size": 10000,
                          "torch_threads": 1, "tfm_threads": 1{extra}}}}}"#
        ),
    )
    .unwrap();
    p
}

/// `hexgait eval` of `run` on another field, `extra` flags added, written to `out`.
fn eval_transfer(run: &str, env: &str, extra: &[&str], out: &std::path::Path) {
    let flags = [
        &["eval", "--checkpoint", run, "--pairs", "3", "--env", env][..],
        extra,
        &["--out", out.to_str().unwrap()],
    ]
    .concat();
    stdout(&hexgait(&flags));
}

#[test]
fn train_eval_resume_and_report_work_end_to_end() {
    let root = std::env::temp_dir().join(format!("hexgait-train-{}", std::process::id()));
    std::fs::create_dir_all(&root).unwrap();
    let agent = tiny_agent_config(&root);
    let run = root.join("runs").join("h1");
    let (run_s, agent_s) = (run.to_str().unwrap(), agent.to_str().unwrap());
    let text = stdout(&hexgait(&[
        "train",
        "--env",
        "e3",
        "--piles",
        "150",
        "--seed",
        "1",
        "--episodes",
        "2",
        "--pairs",
        "3",
        "--out",
        run_s,
        "--agent-config",
        agent_s,
    ]));
    assert!(
        text.contains("hybrid-masac on e3 (150 piles, seed 1)"),
        "{text}"
    );
    assert!(run.join("eval.json").exists() && run.join("curve.json").exists());
    // Evaluation is repeatable and prints the three metrics.
    let eval = ["eval", "--checkpoint", run_s, "--pairs", "3", "--json"];
    let a = stdout(&hexgait(&eval));
    let timeless = |t: &str| {
        let mut v: serde_json::Value = serde_json::from_str(t).unwrap();
        v.as_object_mut().unwrap().remove("step_ms");
        v
    };
    assert_eq!(timeless(&a), timeless(&stdout(&hexgait(&eval))));
    let v: serde_json::Value = serde_json::from_str(&a).unwrap();
    for k in ["aer", "aes", "asr"] {
        assert!(v[k].is_number(), "{k} missing in {a}");
    }
    assert_eq!(v["same_field"], true);
    assert_eq!(v["policy"], "stochastic");
    // The deterministic policy is a flag away, and repeatable too.
    let det = [&eval[..], &["--policy", "deterministic"]].concat();
    let d = stdout(&hexgait(&det));
    assert_eq!(timeless(&d), timeless(&stdout(&hexgait(&det))));
    assert_eq!(timeless(&d)["policy"], "deterministic");
    assert_eq!(v["weights"], "current");
    // The averaged weights (the target policy) are a flag away, repeatable and recorded.
    let avg = [&eval[..], &["--weights", "averaged"]].concat();
    let w = stdout(&hexgait(&avg));
    assert_eq!(timeless(&w), timeless(&stdout(&hexgait(&avg))));
    assert_eq!(timeless(&w)["weights"], "averaged");
    // Candidate steps are a flag away, repeatable and recorded; the paper's game records 1.
    assert_eq!(v["candidates"], 1);
    let cand = [&eval[..], &["--candidates", "4"]].concat();
    let c = stdout(&hexgait(&cand));
    assert_eq!(timeless(&c), timeless(&stdout(&hexgait(&cand))));
    assert_eq!(timeless(&c)["candidates"], 4);
    for (flags, says) in [
        (
            &["--candidates", "0"][..],
            ["--candidates 0", "must be 1 to 64"],
        ),
        (
            &["--candidates", "65"][..],
            ["--candidates 65", "must be 1 to 64"],
        ),
        (
            &["--candidates", "4", "--policy", "deterministic"][..],
            ["--policy deterministic", "need the stochastic policy"],
        ),
    ] {
        let o = hexgait(&[&eval[..], flags].concat());
        assert!(!o.status.success(), "{flags:?} was accepted");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(says.iter().all(|s| e.contains(s)), "{flags:?}: {e}");
    }
    // Transfer to another field, written where the report finds it.
    let transfer = run.join("transfer-e1.json");
    eval_transfer(run_s, "e1", &["--piles", "300"], &transfer);
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&transfer).unwrap()).unwrap();
    assert_eq!(t["env"], "e1");
    assert_eq!(t["same_field"], false);
    // --resume refuses flags that would change the run, and leaves the checkpoint as it was.
    let before = std::fs::read_to_string(run.join("checkpoint.json")).unwrap();
    let resume = ["train", "--resume", "--episodes", "3", "--out", run_s];
    for (flags, named) in [
        (&["--method", "masac"][..], "--method masac"),
        (&["--env", "e1"][..], "--env e1"),
        (&["--piles", "200"][..], "--piles 200"),
        (&["--seed", "2"][..], "--seed 2"),
        (&["--field-seed", "4"][..], "--field-seed 4"),
        (&["--foothold", "reachable"][..], "--foothold reachable"),
    ] {
        assert_refused(&resume, flags, named, "--resume");
    }
    // Fine-tuning keeps the checkpoint's model: an observation or a foothold rule other than the
    // run's is refused, and nothing is written.
    let tuned = root.join("runs").join("ft");
    let ft = tuned.to_str().unwrap();
    let init = [
        "train",
        "--init",
        run_s,
        "--env",
        "e1",
        "--episodes",
        "1",
        "--out",
        ft,
    ];
    for (flags, named) in [
        (&["--obs", "local"][..], "--obs local"),
        (&["--foothold", "reachable"][..], "--foothold reachable"),
    ] {
        assert_refused(&init, flags, named, "fine-tuning");
        assert!(!tuned.join("checkpoint.json").exists());
    }
    assert_eq!(
        before,
        std::fs::read_to_string(run.join("checkpoint.json")).unwrap()
    );
    // A second train into the same folder needs --resume; with it the counters go on.
    let o = hexgait(&["train", "--episodes", "3", "--out", run_s]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--resume"));
    stdout(&hexgait(&[
        "train",
        "--resume",
        "--episodes",
        "3",
        "--pairs",
        "3",
        "--seed",
        "1",
        "--env",
        "e3",
        "--out",
        run_s,
    ]));
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("checkpoint.json")).unwrap())
            .unwrap();
    assert!(meta["counters"]["episodes"].as_u64().unwrap() >= 3);
    // A transfer played with the averaged weights goes to a Table 5 of its own.
    let averaged = run.join("transfer-e2-averaged.json");
    eval_transfer(run_s, "e2", &["--weights", "averaged"], &averaged);
    // The report finds the run two levels down.
    let report = root.join("report").join("report.md");
    let text = stdout(&hexgait(&[
        "report",
        "--runs",
        root.join("runs").to_str().unwrap(),
        "--out",
        report.to_str().unwrap(),
    ]));
    assert!(text.contains("1 runs"), "{text}");
    let md = std::fs::read_to_string(&report).unwrap();
    assert!(
        md.contains("## Table 1") && md.contains("## Table 5"),
        "{md}"
    );
    // Each variant's Table 5 holds its own transfers only: E1 (trained weights) in `paper`,
    // E2 (averaged weights) in `paper, averaged`.
    let table5 = |var: &str| -> String {
        let head = format!("transferred (variant: {var})");
        let at = md.find(&head).unwrap_or_else(|| panic!("no {head}: {md}"));
        md[at..].split("\n\n").nth(1).unwrap().to_string()
    };
    let direct = |t: &str, env: &str| -> String {
        let row = t
            .lines()
            .find(|l| l.starts_with(&format!("| {env} |")))
            .unwrap();
        row.split('|').nth(2).unwrap().trim().to_string()
    };
    let (plain, avg) = (table5("paper"), table5("paper, averaged"));
    assert!(direct(&plain, "E1").ends_with("(n=1)"), "{plain}");
    assert_eq!(direct(&plain, "E2"), "—", "{plain}");
    assert!(direct(&avg, "E2").ends_with("(n=1)"), "{avg}");
    assert_eq!(direct(&avg, "E1"), "—", "{avg}");
    assert!(root.join("report").join("fig5-asr.svg").exists());
    assert!(root.join("report").join("fig8-coxa.svg").exists());
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn field_seed_fixes_the_field_while_seed_varies_the_run() {
    let root = std::env::temp_dir().join(format!("hexgait-field-seed-{}", std::process::id()));
    std::fs::create_dir_all(&root).unwrap();
    let agent = tiny_agent_config(&root);
    let field = stdout(&hexgait(&[
        "terrain", "--env", "e1", "--piles", "200", "--seed", "4", "--json",
    ]));
    let field: serde_json::Value = serde_json::from_str(&field).unwrap();
    let mut curves = Vec::new();
    for seed in ["2", "3"] {
        let run = root.join(format!("s{seed}"));
        stdout(&hexgait(&[
            "train",
            "--env",
            "e1",
            "--piles",
            "200",
            "--seed",
            seed,
            "--field-seed",
            "4",
            "--episodes",
            "2",
            "--no-eval",
            "--out",
            run.to_str().unwrap(),
            "--agent-config",
            agent.to_str().unwrap(),
        ]));
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("checkpoint.json")).unwrap())
                .unwrap();
        assert_eq!(meta["seed"], seed.parse::<u64>().unwrap());
        assert_eq!(meta["field"]["seed"], 4);
        assert_eq!(meta["terrain"]["piles"], field["piles"]);
        curves.push(std::fs::read_to_string(run.join("curve.json")).unwrap());
    }
    assert_ne!(curves[0], curves[1], "two run seeds gave the same run");
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn train_eval_weights_in_the_agent_config_pick_the_weights_of_every_evaluation_and_eval_makes_the_folder_of_its_out(
) {
    let root = std::env::temp_dir().join(format!("hexgait-eval-weights-{}", std::process::id()));
    std::fs::create_dir_all(&root).unwrap();
    let agent = tiny_agent_config_with(&root, r#", "eval_weights": "averaged""#);
    let run = root.join("r");
    let run_s = run.to_str().unwrap();
    let train = [
        "train",
        "--env",
        "e3",
        "--piles",
        "150",
        "--episodes",
        "2",
        "--pairs",
        "2",
        "--out",
        run_s,
        "--agent-config",
        agent.to_str().unwrap(),
    ];
    let text = stdout(&hexgait(&train));
    assert!(text.contains("(averaged weights)"), "{text}");
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval.json")).unwrap()).unwrap();
    assert_eq!(e["weights"], "averaged");
    // `hexgait eval` plays the run's choice unless told otherwise.
    let eval = ["eval", "--checkpoint", run_s, "--pairs", "2", "--json"];
    let v: serde_json::Value = serde_json::from_str(&stdout(&hexgait(&eval))).unwrap();
    assert_eq!(v["weights"], "averaged");
    let cur = [&eval[..], &["--weights", "current"]].concat();
    let v: serde_json::Value = serde_json::from_str(&stdout(&hexgait(&cur))).unwrap();
    assert_eq!(v["weights"], "current");
    // --out into a folder that is not there yet: made before the work (it was found missing
    // only after it, and the evaluation was lost).
    let nested = root.join("not").join("yet").join("eval.json");
    let to_new = [&eval[..], &["--out", nested.to_str().unwrap()]].concat();
    stdout(&hexgait(&to_new));
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&nested).unwrap()).unwrap();
    assert_eq!(e["weights"], "averaged");
    // A name that is not a weight choice is refused, naming the choices.
    std::fs::write(&agent, r#"{"train": {"eval_weights": "best"}}"#).unwrap();
    let bad = root.join("bad");
    let mut flags = train;
    let out_at = flags.iter().position(|f| *f == "--out").unwrap() + 1;
    flags[out_at] = bad.to_str().unwrap();
    let o = hexgait(&flags);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("best") && err.contains("averaged"), "{err}");
    assert!(!bad.join("checkpoint.json").exists());
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn bad_training_input_is_a_clear_error() {
    let root = std::env::temp_dir().join(format!("hexgait-bad-train-{}", std::process::id()));
    std::fs::create_dir_all(&root).unwrap();
    let out = root.join("r");
    let out_s = out.to_str().unwrap();
    let err = |args: &[&str]| {
        let o = hexgait(args);
        assert!(!o.status.success(), "{args:?} should fail");
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    assert!(err(&[
        "train",
        "--method",
        "ppo",
        "--episodes",
        "1",
        "--out",
        out_s
    ])
    .contains("unknown method"));
    assert!(err(&["train", "--out", out_s]).contains("budget"));
    assert!(err(&["train", "--minutes", "0", "--out", out_s]).contains("--minutes"));
    assert!(
        err(&["eval", "--checkpoint", root.join("none").to_str().unwrap()]).contains("checkpoint")
    );
    assert!(err(&["eval", "--checkpoint", out_s, "--policy", "greedy"])
        .contains("stochastic or deterministic"));
    assert!(err(&["eval", "--checkpoint", out_s, "--weights", "best"])
        .contains("current, averaged or slow-averaged"));
    let bad_agent = root.join("bad.json");
    for (text, message) in [
        (r#"{"sac": {"lr": -1}}"#, "lr"),
        (r#"{"sac": {"learning_rate": 0.1}}"#, "unknown field"),
        (r#"{"train": {"envs": 0}}"#, "envs"),
        (r#"{"train": {"fine_tune_lr": 0}}"#, "fine_tune_lr"),
    ] {
        std::fs::write(&bad_agent, text).unwrap();
        let agent = bad_agent.to_str().unwrap();
        let e = err(&[
            "train",
            "--episodes",
            "1",
            "--out",
            out_s,
            "--agent-config",
            agent,
        ]);
        assert!(e.contains(message), "{text}: {e}");
    }
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("checkpoint.json"), "{ not json").unwrap();
    assert!(err(&["eval", "--checkpoint", out_s]).contains("checkpoint.json"));
    assert!(err(&["train", "--resume", "--episodes", "1", "--out", out_s]).contains("checkpoint"));
    assert_eq!(
        std::fs::read_to_string(out.join("checkpoint.json")).unwrap(),
        "{ not json"
    );
    std::fs::remove_dir_all(&root).ok();
}

/// `--device` (or `HEXGAIT_DEVICE`): cpu works; cuda is refused with a clear error where
/// libtorch sees no CUDA device (and works where it does); anything else names the choices.
#[test]
fn device_cuda_is_refused_clearly_without_a_gpu_and_other_names_are_refused_with_the_choices() {
    // agent-config loads libtorch and nothing else: what it shows is the flag's own check.
    stdout(&hexgait(&["--device", "cpu", "agent-config"]));
    let o = hexgait(&["--device", "cuda", "agent-config"]);
    if tch::Cuda::is_available() {
        stdout(&o);
    } else {
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            e.contains("--device") && e.contains("no CUDA device"),
            "{e}"
        );
    }
    assert_refused(
        &["--device", "gpu"],
        &["agent-config"],
        "gpu",
        "cpu, cuda or auto",
    );
    let o = Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .arg("agent-config")
        .env("HEXGAIT_DEVICE", "tpu")
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("cpu, cuda or auto"));
}
