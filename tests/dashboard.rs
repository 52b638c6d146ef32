//! The live view: its JSON API against a real learner process (bad requests get a 4xx with a
//! message, the token is honoured, the learner goes on), and the page itself in headless Chromium
//! during a short `hexgait up` run (curves with points, the plan drawn, the counters agreeing with
//! the learner's `Status`).

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use hexgait_proto::v1 as pb;

mod common;

fn root(name: &str) -> common::Scratch {
    common::Scratch::new(&format!("dash-{name}"))
}

/// A tiny learner whose periodic evaluation comes every 20 updates on 2 pairs.
fn agent_config(dir: &Path) -> PathBuf {
    let p = dir.join("agent.json");
    std::fs::write(
        &p,
        r#"{"sac": {"hidden": 16, "features": 8, "attention": 4, "batch_size": 32},
            "train": {"warmup": 100, "update_ratio": 0.2, "buffer_size": 100000,
                      "torch_threads": 1, "eval_every_updates": 20, "eval_pairs": 2}}"#,
    )
    .unwrap();
    p
}

/// A child process whose stderr lines arrive on a channel; killed when dropped.
struct Proc {
    child: Child,
    lines: mpsc::Receiver<String>,
    seen: Vec<String>,
}

impl Proc {
    fn start(args: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_hexgait"))
            .args(args)
            .env_remove("HEXGAIT_TOKEN")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let (tx, rx) = mpsc::channel::<String>();
        for stream in [
            Box::new(child.stdout.take().unwrap()) as Box<dyn Read + Send>,
            Box::new(child.stderr.take().unwrap()),
        ] {
            let tx = tx.clone();
            std::thread::spawn(move || {
                for l in BufReader::new(stream).lines().map_while(Result::ok) {
                    let _ = tx.send(l);
                }
            });
        }
        Self {
            child,
            lines: rx,
            seen: Vec::new(),
        }
    }

    /// The first line containing `what` (stdout and stderr, in any order).
    fn line(&mut self, what: &str, within: Duration) -> String {
        if let Some(l) = self.seen.iter().find(|l| l.contains(what)) {
            return l.clone();
        }
        let t0 = Instant::now();
        loop {
            match self.lines.recv_timeout(within.saturating_sub(t0.elapsed())) {
                Ok(l) => {
                    self.seen.push(l.clone());
                    if l.contains(what) {
                        return l;
                    }
                }
                Err(_) => panic!("no line with {what:?} within {within:?}: {:?}", self.seen),
            }
        }
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `host:port` from a line `dashboard: http://host:port/` (or `.../?token=TOKEN`).
fn dashboard_addr(line: &str) -> String {
    let url = line.split("http://").nth(1).unwrap();
    url[..url.find('/').unwrap_or(url.len())].to_string()
}

/// The token of a line `dashboard: http://host:port/?token=TOKEN`, if it has one.
fn dashboard_token(line: &str) -> Option<String> {
    line.split_once("/?token=")
        .map(|(_, t)| t.split_whitespace().next().unwrap_or("").to_string())
}

/// A plain HTTP/1.1 GET: status code and body.
fn get(addr: &str, path: &str, headers: &[(&str, &str)]) -> (u16, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let mut req = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    s.write_all(req.as_bytes()).unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).unwrap();
    let text = String::from_utf8_lossy(&raw).into_owned();
    let (head, body) = text.split_once("\r\n\r\n").unwrap();
    let code = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    // Small replies come whole; a chunked one is de-chunked.
    let body = if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        let mut out = String::new();
        let mut rest = body;
        while let Some((len, tail)) = rest.split_once("\r\n") {
            let n = usize::from_str_radix(len.trim(), 16).unwrap_or(0);
            if n == 0 {
                break;
            }
            out.push_str(&tail[..n]);
            rest = &tail[n + 2..];
        }
        out
    } else {
        body.to_string()
    };
    (code, body)
}

fn json(body: &str) -> serde_json::Value {
    serde_json::from_str(body).unwrap_or_else(|e| panic!("{e}: {body}"))
}

#[test]
fn bad_dashboard_requests_get_a_4xx_with_a_message_the_write_token_opens_it_in_a_header_only_and_the_learner_goes_on(
) {
    let dir = root("api");
    let agent = agent_config(&dir);
    let out = dir.join("run");
    let mut learner = Proc::start(&[
        "learner",
        "--env",
        "e1",
        "--piles",
        "300",
        "--listen",
        "127.0.0.1:0",
        "--out",
        out.to_str().unwrap(),
        "--agent-config",
        agent.to_str().unwrap(),
        "--token",
        "s3cret-s3cret-s3cret",
        "--dashboard",
        "0",
    ]);
    let link = learner.line("dashboard: http://127.0.0.1:", Duration::from_secs(60));
    let addr = dashboard_addr(&link);
    // A token the user gave is not printed.
    assert_eq!(dashboard_token(&link), None, "{link}");
    assert!(!link.contains("s3cret"), "{link}");
    learner.line("listening on", Duration::from_secs(60));
    let auth = [("Authorization", "Bearer s3cret-s3cret-s3cret")];

    let (code, body) = get(&addr, "/api/runs", &[]);
    assert_eq!(code, 401, "{body}");
    assert!(json(&body)["error"].as_str().unwrap().contains("token"));
    let (code, _) = get(&addr, "/api/runs?token=wrong", &[]);
    assert_eq!(code, 401);

    // The write token opens the API in the Authorization header only, never from the page's
    // address (browser history, logs).
    let (code, body) = get(&addr, "/api/runs?token=s3cret-s3cret-s3cret", &[]);
    assert_eq!(code, 401, "{body}");
    assert!(
        json(&body)["error"]
            .as_str()
            .unwrap()
            .contains("may not be in a page's address"),
        "{body}"
    );
    let (code, body) = get(&addr, "/api/runs", &auth);
    assert_eq!(code, 200, "{body}");
    let runs = json(&body);
    assert_eq!(runs["live"], true);
    assert_eq!(runs["runs"][0]["name"], "run");
    assert_eq!(runs["runs"][0]["checkpoint"]["method"], "hybrid-masac");

    for (path, want, says) in [
        ("/api/scalars?run=nope", 404, "no run named"),
        ("/api/scalars", 400, "give the run"),
        ("/api/scalars?run=run&from=ten", 400, "byte offset"),
        ("/api/scalars?run=run&from=-1", 400, "byte offset"),
        ("/api/plan?run=run", 404, "no evaluation plan yet"),
        ("/api/nothing-here", 404, "no such page"),
    ] {
        let (code, body) = get(&addr, path, &auth);
        assert_eq!(code, want, "{path}: {body}");
        assert!(
            json(&body)["error"].as_str().unwrap().contains(says),
            "{path}: {body}"
        );
    }
    // An offset past the end (a file rewritten by a resume) starts again from the beginning.
    let (code, body) = get(&addr, "/api/scalars?run=run&from=999999", &auth);
    assert_eq!(code, 200);
    assert_eq!(json(&body)["reset"], true, "{body}");
    assert_eq!(json(&body)["from"], 0, "{body}");
    let (code, body) = get(&addr, "/api/status?run=run", &auth);
    assert_eq!(code, 200);
    assert_eq!(json(&body)["checkpoint"]["method"], "hybrid-masac");
    // The page itself and its assets come from the binary.
    let (code, page) = get(&addr, "/", &[]);
    assert_eq!(code, 200);
    assert!(page.contains("assets/app.js"));
    let (code, js) = get(&addr, "/assets/uPlot.iife.min.js", &[]);
    assert_eq!(code, 200);
    assert!(js.len() > 10_000);
    assert!(learner.alive(), "the learner survives bad requests");
}

/// Chromium from Debian's package (scripts/test.sh installs it where it can).
fn chromium() -> Option<PathBuf> {
    let which = Command::new("sh")
        .args(["-c", "command -v chromium || command -v chromium-browser"])
        .output()
        .ok()?;
    let p = String::from_utf8_lossy(&which.stdout).trim().to_string();
    (!p.is_empty()).then(|| PathBuf::from(p))
}

fn learner_status(addr: &str, token: &str) -> pb::StatusReply {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let auth = hexgait_proto::client::TokenHeader::new(Some(token)).unwrap();
        let mut c = pb::learner_client::LearnerClient::with_interceptor(channel, auth);
        c.status(pb::StatusRequest {}).await.unwrap().into_inner()
    })
}

/// The value of `attr` on the element with `id` in a dumped DOM.
fn attr(dom: &str, id: &str, attr: &str) -> Option<String> {
    let at = dom.find(&format!("id=\"{id}\""))?;
    let start = dom[..at].rfind('<')?;
    let end = at + dom[at..].find('>')?;
    let tag = &dom[start..end];
    let key = format!("{attr}=\"");
    let v = tag.find(&key)? + key.len();
    Some(tag[v..v + tag[v..].find('"')?].to_string())
}

/// The text of the element with `id` (no nested tags).
fn text(dom: &str, id: &str) -> Option<String> {
    let at = dom.find(&format!("id=\"{id}\""))?;
    let open = at + dom[at..].find('>')? + 1;
    let close = open + dom[open..].find('<')?;
    Some(dom[open..close].to_string())
}

#[test]
fn a_short_up_run_shows_curves_a_drawn_plan_and_the_learners_counters_in_headless_chromium() {
    let Some(browser) = chromium() else {
        eprintln!(
            "SKIPPED: no chromium on PATH (scripts/test.sh installs Debian's chromium where it runs as root or with sudo)"
        );
        return;
    };
    let dir = root("browser");
    let agent = agent_config(&dir);
    let out = dir.join("run");
    let mut up = Proc::start(&[
        "up",
        "--actors",
        "1",
        "--tfm-workers",
        "1",
        "--env",
        "e1",
        "--piles",
        "300",
        "--listen",
        "127.0.0.1:0",
        "--minutes",
        "10",
        "--envs",
        "4",
        "--batch",
        "50",
        "--out",
        out.to_str().unwrap(),
        "--agent-config",
        agent.to_str().unwrap(),
        "--dashboard",
        "0",
    ]);
    // `up` drew the token; the address it prints carries it.
    let link = up.line("dashboard: http://127.0.0.1:", Duration::from_secs(60));
    let dash = dashboard_addr(&link);
    let token = dashboard_token(&link).expect("the printed address carries the token");
    let q = format!("&token={token}");
    let learner = up
        .line("hexgait up: learner on", Duration::from_secs(60))
        .split("learner on ")
        .nth(1)
        .unwrap()
        .split(',')
        .next()
        .unwrap()
        .to_string();
    // Wait for scalars and a first evaluation plan through the API.
    let t0 = Instant::now();
    loop {
        assert!(
            t0.elapsed() < Duration::from_secs(240),
            "no plan within 4 minutes"
        );
        let (code, _) = get(&dash, &format!("/api/plan?run=run{q}"), &[]);
        let (_, scalars) = get(&dash, &format!("/api/scalars?run=run{q}"), &[]);
        if code == 200 && !json(&scalars)["records"].as_array().unwrap().is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    let before = learner_status(&learner, &token);
    // `up` refreshes the page's status about every half second: wait until it has passed `before`.
    let t1 = Instant::now();
    loop {
        let (_, st) = get(&dash, &format!("/api/status?run=run{q}"), &[]);
        let live = json(&st)["live"].clone();
        let at_least = |k: &str, v: u64| live[k].as_u64().is_some_and(|x| x >= v);
        if at_least("updates", before.updates)
            && at_least("transitions", before.transitions_received)
        {
            break;
        }
        assert!(
            t1.elapsed() < Duration::from_secs(60),
            "the live status stayed behind Status: {live}"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let shot = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("dashboard.png");
    let run_browser = |extra: &[String]| {
        Command::new(&browser)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-dev-shm-usage",
                "--hide-scrollbars",
                "--window-size=1300,1500",
                "--virtual-time-budget=9000",
            ])
            .args(extra)
            .arg(format!("http://{dash}/?token={token}"))
            .output()
            .unwrap()
    };
    let dumped = run_browser(&["--dump-dom".to_string()]);
    let after = learner_status(&learner, &token);
    let dom = String::from_utf8_lossy(&dumped.stdout).into_owned();
    assert!(
        dom.contains("id=\"chart-asr\""),
        "chromium gave no page: {}",
        String::from_utf8_lossy(&dumped.stderr)
    );
    let num = |id: &str, a: &str| -> u64 {
        attr(&dom, id, a)
            .unwrap_or_else(|| panic!("#{id}[{a}] missing"))
            .parse()
            .unwrap()
    };
    for chart in [
        "chart-asr",
        "chart-aer",
        "chart-aes",
        "chart-alpha",
        "chart-loss",
    ] {
        assert!(num(chart, "data-points") > 0, "{chart} has no points");
    }
    assert!(num("plan", "data-stances") >= 1, "the plan is not drawn");
    assert!(dom.contains("uplot"), "uPlot drew no chart");
    // What the page shows lies between the learner's Status before and after the browser ran.
    let shown: u64 = text(&dom, "st-updates").unwrap().parse().unwrap();
    assert!(
        before.updates <= shown && shown <= after.updates,
        "page says {shown} updates; Status said {} then {}",
        before.updates,
        after.updates
    );
    let transitions: u64 = text(&dom, "st-transitions").unwrap().parse().unwrap();
    assert!(
        before.transitions_received <= transitions && transitions <= after.transitions_received
    );
    assert_eq!(text(&dom, "st-workers").unwrap(), "1 / 1 alive");
    assert!(text(&dom, "st-policy").unwrap().starts_with('v'));
    assert!(dom.contains(">actor-0<"), "the actor is listed");
    assert!(dom.contains("<td>alive</td>"), "the TFM worker is listed");
    // The worker's own counters (`hexgait tfm-worker --stats`), which the page's table shows.
    let w: serde_json::Value =
        json(&std::fs::read_to_string(out.join("tfm-workers").join("worker-0.json")).unwrap());
    assert!(w["transitions"].as_u64().unwrap() > 0, "{w}");
    assert_eq!(
        text(&dom, "message").unwrap_or_default(),
        "",
        "no error shown"
    );
    // A screenshot for people (docs/dashboard.png is one of these).
    let shot_run = run_browser(&[format!("--screenshot={}", shot.display())]);
    assert!(
        shot.is_file(),
        "no screenshot: {}",
        String::from_utf8_lossy(&shot_run.stderr)
    );
    eprintln!("screenshot: {}", shot.display());
    // Ctrl-C: `up` stops its roles in order and leaves a checkpoint.
    Command::new("kill")
        .args(["-INT", &up.child.id().to_string()])
        .status()
        .unwrap();
    let t2 = Instant::now();
    while up.alive() {
        assert!(
            t2.elapsed() < Duration::from_secs(120),
            "up did not stop on SIGINT"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(out.join("checkpoint.json").is_file());
}
