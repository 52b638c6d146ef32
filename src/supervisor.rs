//! `hexgait up`'s supervisor: the learner, the actors and the TFM workers as processes of this
//! binary on one machine, one progress line, a role that dies started again. Its `Role` also
//! runs the TFM workers an actor starts itself (`hexgait actor --spawn-tfm-workers`).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use hexgait_proto::v1 as pb;

use crate::process::{runtime, stop_signal, PARENT_ENV};

/// Options of `hexgait up`.
#[derive(Debug, Clone)]
pub struct UpArgs {
    /// The run as `hexgait train` takes it (method, field, seeds, folder, resume, agent config).
    pub run: crate::learn::TrainArgs,
    /// The `--config` file, passed on to the roles.
    pub config: Option<PathBuf>,
    /// Actor processes.
    pub actors: usize,
    /// The learner's address.
    pub listen: SocketAddr,
    /// Games per actor.
    pub envs: usize,
    /// Transitions per batch.
    pub batch: usize,
    /// Solver threads per actor (with no TFM workers).
    pub tfm_threads: usize,
    /// TFM worker processes shared by the actors (0: threads in each actor).
    pub tfm_workers: u32,
    /// Bearer token for the roles (passed in the environment, not on command lines).
    pub token: Option<String>,
}

/// One role process of `hexgait up`.
pub(crate) struct Role {
    pub(crate) name: String,
    args: Vec<String>,
    child: Option<std::process::Child>,
    restarts: u32,
}

impl Role {
    pub(crate) fn spawn(&mut self, token: Option<&str>) -> Result<()> {
        use std::os::unix::process::CommandExt;
        let exe = std::env::current_exe().context("finding the hexgait binary")?;
        let mut cmd = std::process::Command::new(exe);
        cmd.args(&self.args)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::inherit())
            // Its own process group: Ctrl-C reaches `up`, which stops the roles in order.
            .process_group(0);
        // If `up` dies without stopping its roles (SIGKILL), each stops as on SIGTERM
        // ([`watch_parent`]).
        cmd.env(PARENT_ENV, std::process::id().to_string());
        match token {
            Some(t) => cmd.env("HEXGAIT_TOKEN", t),
            None => cmd.env_remove("HEXGAIT_TOKEN"),
        };
        self.child = Some(
            cmd.spawn()
                .with_context(|| format!("starting the {}", self.name))?,
        );
        Ok(())
    }

    fn alive(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    /// Starts a TFM worker role again when it died, up to [`WORKER_RESTARTS`] times; after
    /// that it stays down (its actors go on with the other workers, or fail as unavailable).
    /// `who` starts the log lines.
    pub(crate) fn revive_worker(&mut self, who: &str) -> Result<()> {
        if self.child.is_none() || self.alive() {
            return Ok(());
        }
        if self.restarts >= WORKER_RESTARTS {
            crate::errln!(
                "{who}: {} died {WORKER_RESTARTS} times; not starting it again",
                self.name
            );
            self.child = None;
            return Ok(());
        }
        self.restarts += 1;
        crate::errln!("{who}: {} died; restarting it", self.name);
        self.spawn(None)
    }

    /// Sends SIGTERM.
    fn signal_term(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = std::process::Command::new("kill")
                .args(["-TERM", &c.id().to_string()])
                .status();
        }
    }

    /// SIGTERM, then wait up to `grace` (SIGKILL after).
    pub(crate) fn stop(&mut self, grace: std::time::Duration) {
        let Some(c) = self.child.as_mut() else {
            return;
        };
        let _ = std::process::Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status();
        let t0 = std::time::Instant::now();
        while matches!(c.try_wait(), Ok(None)) && t0.elapsed() < grace {
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = c.kill();
        let _ = c.wait();
    }
}

/// Restarts of one TFM worker before `up` or an actor leaves it down.
const WORKER_RESTARTS: u32 = 10;

/// Where TFM worker `i` writes its counters (`--stats`) under `dir`.
fn worker_stats_file(dir: &Path, i: u32) -> PathBuf {
    dir.join(format!("worker-{i}.json"))
}

/// TFM workers `0..n` of `group` as roles (`hexgait tfm-worker`), in the iceoryx2 folder
/// `ipc_root`, each writing its counters to `stats_dir/worker-K.json` when given.
pub(crate) fn worker_roles(
    group: &str,
    n: u32,
    ipc_root: Option<&Path>,
    stats_dir: Option<&Path>,
) -> Vec<Role> {
    (0..n)
        .map(|i| {
            let mut args: Vec<String> = vec![
                "tfm-worker".into(),
                "--group".into(),
                group.into(),
                "--id".into(),
                i.to_string(),
            ];
            if let Some(d) = stats_dir {
                args.extend([
                    "--stats".into(),
                    worker_stats_file(d, i).display().to_string(),
                ]);
            }
            if let Some(r) = ipc_root {
                args.extend(["--ipc-root".into(), r.display().to_string()]);
            }
            Role {
                name: format!("tfm-worker-{i}"),
                args,
                child: None,
                restarts: 0,
            }
        })
        .collect()
}

/// Reads the learner's first line (`listening on ADDR`) and returns the address.
fn learner_address(role: &mut Role) -> Result<String> {
    use std::io::BufRead;
    let out = role
        .child
        .as_mut()
        .and_then(|c| c.stdout.take())
        .context("the learner has no output")?;
    let mut reader = std::io::BufReader::new(out);
    let mut line = String::new();
    reader
        .read_line(&mut line)
        .context("reading the learner's address")?;
    // The rest of its output goes to our stderr (and its pipe stays open).
    std::thread::spawn(move || {
        for l in reader.lines().map_while(Result::ok) {
            crate::errln!("{l}");
        }
    });
    line.split_whitespace()
        .find(|w| w.parse::<SocketAddr>().is_ok())
        .map(str::to_string)
        .with_context(|| format!("the learner did not start: {line:?}"))
}

/// `hexgait up`: the learner and `--actors` actors as processes of this binary on this machine,
/// one progress line, a role that dies started again (the learner with `--resume`), Ctrl-C or
/// SIGTERM (or the budget) stops the actors first (they deliver what they hold), then the learner
/// (it writes its checkpoint).
pub fn up(a: &UpArgs) -> Result<()> {
    let r = &a.run;
    crate::service::strong_token(a.token.as_deref())?;
    // Bound before any role starts: an address in use stops nothing half-started.
    let (live, _dashboard) = crate::dashboard::start_live(r.dashboard, &r.out, a.token.clone())?;
    let f = &r.field;
    let mut base = vec![
        "learner".to_string(),
        "--method".into(),
        r.method.name().into(),
        "--env".into(),
        if f.mixed {
            "mixed".to_string()
        } else {
            f.env.to_string()
        },
        "--piles".into(),
        f.piles.to_string(),
        "--seed".into(),
        r.seed.to_string(),
        "--field-seed".into(),
        f.seed.to_string(),
        "--out".into(),
        r.out.display().to_string(),
    ];
    if let Some(t) = &f.file {
        base.extend(["--terrain".into(), t.display().to_string()]);
    }
    if f.family().is_some() {
        base.extend(["--fields".into(), f.fields.to_string()]);
    }
    if let Some(c) = &a.config {
        base.extend(["--config".into(), c.display().to_string()]);
    }
    if let Some(o) = r.given.obs {
        base.extend(["--obs".into(), o.name().into()]);
    }
    if let Some(f) = r.given.foothold {
        base.extend(["--foothold".into(), f.name().into()]);
    }
    let mut first = base.clone();
    first.extend(["--listen".into(), a.listen.to_string()]);
    if r.resume {
        first.push("--resume".into());
    } else if let Some(p) = &r.agent {
        first.extend(["--agent-config".into(), p.display().to_string()]);
    }
    let mut learner = Role {
        name: "learner".into(),
        args: first,
        child: None,
        restarts: 0,
    };
    learner.spawn(a.token.as_deref())?;
    let addr = learner_address(&mut learner)?;
    // A restarted learner resumes its run on the same address.
    learner.args = base;
    learner
        .args
        .extend(["--listen".into(), addr.clone(), "--resume".into()]);
    // This run's own worker group: two `up`s on one machine do not share workers.
    let group = format!("up-{}", std::process::id());
    // Each worker's counters, for the live view.
    let stats_dir = r.out.join("tfm-workers");
    if a.tfm_workers > 0 {
        std::fs::create_dir_all(&stats_dir)
            .with_context(|| format!("creating {}", stats_dir.display()))?;
    }
    let mut workers = worker_roles(&group, a.tfm_workers, None, Some(&stats_dir));
    for w in &mut workers {
        w.spawn(None)?;
    }
    let mut actors: Vec<Role> = (0..a.actors)
        .map(|i| Role {
            name: format!("actor-{i}"),
            args: vec![
                "actor".into(),
                "--learner".into(),
                addr.clone(),
                "--id".into(),
                format!("actor-{i}"),
                "--spool".into(),
                r.out.join("spool").display().to_string(),
                "--envs".into(),
                a.envs.to_string(),
                "--batch".into(),
                a.batch.to_string(),
                "--tfm-threads".into(),
                a.tfm_threads.to_string(),
                "--tfm-workers".into(),
                a.tfm_workers.to_string(),
                "--tfm-group".into(),
                group.clone(),
                // Actor 0 plays the single-process trainer's streams, the others their own.
                "--stream-salt".into(),
                i.to_string(),
            ],
            child: None,
            restarts: 0,
        })
        .collect();
    for act in &mut actors {
        act.spawn(a.token.as_deref())?;
    }
    crate::errln!(
        "hexgait up: learner on {addr}, {} actors, {} TFM workers (group {group}); Ctrl-C stops (actors first, then the learner's checkpoint)",
        a.actors, a.tfm_workers
    );
    let rt = runtime()?;
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let s = stop.clone();
        rt.spawn(async move {
            stop_signal().await;
            s.store(true, std::sync::atomic::Ordering::SeqCst);
        });
    }
    let t0 = std::time::Instant::now();
    let bar = indicatif::ProgressBar::new_spinner();
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last_line = std::time::Instant::now();
    let mut result = Ok(());
    let mut worker_rates: Vec<crate::dashboard::Rate> = workers
        .iter()
        .map(|_| crate::dashboard::Rate::new())
        .collect();
    loop {
        if stop.load(std::sync::atomic::Ordering::SeqCst) {
            break;
        }
        let s = rt.block_on(learner_status(&addr, a.token.as_deref()));
        let alive = actors
            .iter_mut()
            .map(|x| usize::from(x.alive()))
            .sum::<usize>();
        let workers_alive = workers
            .iter_mut()
            .map(|x| usize::from(x.alive()))
            .sum::<usize>();
        if let Some(s) = &s {
            let mut v = crate::dashboard::learner_status(s, Some((workers_alive, workers.len())));
            let per_worker: Vec<serde_json::Value> = workers
                .iter_mut()
                .zip(&mut worker_rates)
                .enumerate()
                .map(|(i, (w, rate))| {
                    let c: serde_json::Value =
                        std::fs::read_to_string(worker_stats_file(&stats_dir, i as u32))
                            .ok()
                            .and_then(|t| serde_json::from_str(&t).ok())
                            .unwrap_or_default();
                    let n = c["transitions"].as_u64().unwrap_or(0);
                    serde_json::json!({
                        "id": i,
                        "alive": w.alive(),
                        "restarts": w.restarts,
                        "transitions": n,
                        "transitions_per_sec": rate.of(n),
                        "refused": c["refused"].as_u64().unwrap_or(0),
                    })
                })
                .collect();
            v["tfm_workers"]["workers"] = serde_json::Value::Array(per_worker);
            crate::dashboard::set_status(&live, v);
            let done_time = r
                .budget
                .seconds
                .is_some_and(|b| t0.elapsed().as_secs_f64() >= b);
            let done_eps = r.budget.episodes.is_some_and(|e| s.episodes >= e);
            let msg = format!(
                "ep {} | ASR(200) {:.0}% | {:.1} upd/s | {:.0} transitions/s | replay {} | policy v{} (lag {} updates) | actors {}/{} alive, {} connected | TFM workers {}/{} alive | restarts {}",
                s.episodes,
                100.0 * s.train_asr,
                s.updates_per_sec,
                s.transitions_per_sec,
                s.replay_size,
                s.policy_version,
                (s.updates + 1).saturating_sub(s.policy_version),
                alive,
                a.actors,
                s.actors_connected,
                workers_alive,
                a.tfm_workers,
                learner.restarts
                    + actors.iter().map(|x| x.restarts).sum::<u32>()
                    + workers.iter().map(|x| x.restarts).sum::<u32>(),
            );
            if tty {
                bar.set_message(msg);
                bar.tick();
            } else if last_line.elapsed().as_secs_f64() >= 10.0 {
                last_line = std::time::Instant::now();
                crate::errln!("[{:>6.0} s] {msg}", t0.elapsed().as_secs_f64());
            }
            if done_time || done_eps {
                break;
            }
        }
        // Restart what died.
        if !learner.alive() {
            if learner.restarts >= 5 {
                result = Err(anyhow::anyhow!("the learner died 5 times; giving up"));
                break;
            }
            learner.restarts += 1;
            crate::errln!("hexgait up: the learner died; restarting it with --resume");
            learner.spawn(a.token.as_deref())?;
            if let Err(e) = learner_address(&mut learner) {
                result = Err(e);
                break;
            }
        }
        for act in &mut actors {
            if !act.alive() {
                act.restarts += 1;
                crate::errln!("hexgait up: {} died; restarting it", act.name);
                act.spawn(a.token.as_deref())?;
            }
        }
        for w in &mut workers {
            w.revive_worker("hexgait up")?;
        }
        std::thread::sleep(std::time::Duration::from_millis(500));
    }
    bar.finish_and_clear();
    crate::errln!("hexgait up: stopping the actors");
    for act in &mut actors {
        act.signal_term();
    }
    for act in &mut actors {
        act.stop(std::time::Duration::from_secs(40));
    }
    for w in &mut workers {
        w.stop(std::time::Duration::from_secs(5));
    }
    crate::errln!("hexgait up: stopping the learner");
    learner.stop(std::time::Duration::from_secs(60));
    if let Some(s) = rt.block_on(learner_status(&addr, a.token.as_deref())) {
        crate::errln!("hexgait up: learner still answers after stop: {s:?}");
    }
    crate::errln!("hexgait up: done; checkpoint in {}", r.out.display());
    result
}

async fn learner_status(addr: &str, token: Option<&str>) -> Option<pb::StatusReply> {
    let never = std::sync::atomic::AtomicBool::new(true);
    let fut = async {
        let mut c = hexgait_actor::connect(addr, token, None, &never)
            .await
            .ok()?;
        c.status(pb::StatusRequest {})
            .await
            .ok()
            .map(|r| r.into_inner())
    };
    tokio::time::timeout(std::time::Duration::from_secs(2), fut)
        .await
        .ok()
        .flatten()
}
