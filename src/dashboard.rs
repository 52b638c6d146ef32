//! The live view: a small web page served over HTTP (axum, the server tonic is built on) that
//! draws a run's curves, its counters and its newest evaluation plan, and updates without a reload.
//!
//! The page reads everything from the run folder, so a run being trained and a finished one are
//! shown the same way:
//! - `scalars.jsonl`: one line every 10 updates ([`hexgait_agents::stats::ScalarRecord`]);
//! - `evals.jsonl` and `plan.json`: the periodic evaluations ([`hexgait_agents::periodic`]);
//! - `checkpoint.json`: method, field and counters.
//!
//! A live run adds a status object its process refreshes about once a second ([`LiveStatus`]):
//! rates, replay fill, policy version and lag, actors and TFM workers.
//!
//! The API (JSON; an error is `{"error": "..."}` with a 4xx status):
//! - `GET /api/runs`: the runs shown;
//! - `GET /api/scalars?run=NAME&from=BYTE`: the whole lines of `scalars.jsonl` from byte `BYTE`
//!   (0, or the `next` of the last reply), at most [`MAX_BYTES`] of them, with `next`, `more`
//!   (more is there already) and `reset` (the file was rewritten by a resume: the lines are from
//!   its start, drop what you had);
//! - `GET /api/evals?run=NAME`, `GET /api/plan?run=NAME`, `GET /api/status?run=NAME`.
//!
//! With a token (the learner's `--token`), every `/api/` request needs `Authorization: Bearer
//! TOKEN` or `token=TOKEN` in its query; the page passes on the `token` of its own address.
//! The server binds 127.0.0.1 unless given another address.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::{bail, Context, Result};
use axum::extract::{Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde_json::{json, Value};

use hexgait_agents::checkpoint::CHECKPOINT_FILE;
use hexgait_agents::periodic::{EVALS_FILE, PLAN_FILE};
use hexgait_agents::stats::SCALARS_FILE;

/// Bytes of `scalars.jsonl` in one reply at most (about 10 000 lines).
pub const MAX_BYTES: usize = 4 << 20;

/// The status a live run's process refreshes; `null` until the first refresh.
pub type LiveStatus = Arc<Mutex<Value>>;

/// A new, empty live status.
fn live_status() -> LiveStatus {
    Arc::new(Mutex::new(Value::Null))
}

/// Replaces the live status.
pub fn set_status(s: &LiveStatus, v: Value) {
    if let Ok(mut g) = s.lock() {
        *g = v;
    }
}

/// Transitions per second between two calls.
#[derive(Debug)]
pub struct Rate {
    last: Option<(std::time::Instant, u64)>,
    rate: f64,
}

impl Rate {
    /// No sample yet.
    pub fn new() -> Self {
        Self {
            last: None,
            rate: 0.0,
        }
    }

    /// The rate of `count` over the last second or more.
    pub fn of(&mut self, count: u64) -> f64 {
        let now = std::time::Instant::now();
        match self.last {
            None => self.last = Some((now, count)),
            Some((t, c)) => {
                let dt = now.duration_since(t).as_secs_f64();
                if dt >= 1.0 {
                    self.rate = count.saturating_sub(c) as f64 / dt;
                    self.last = Some((now, count));
                }
            }
        }
        self.rate
    }
}

impl Default for Rate {
    fn default() -> Self {
        Self::new()
    }
}

/// The live status of a single-process run (`hexgait train`): the learner's own policy acts, so
/// the lag is 0 and there are no actor processes.
pub fn train_status(p: &hexgait_agents::train::Progress, transitions_per_sec: f64) -> Value {
    let c = &p.counters;
    json!({
        "source": "train",
        "secs": c.train_secs,
        "updates": c.updates,
        "updates_per_sec": p.updates_per_sec,
        "transitions": c.transitions,
        "transitions_per_sec": transitions_per_sec,
        "episodes": c.episodes,
        "replay_size": p.replay_size,
        "replay_capacity": p.replay_capacity,
        "policy_version": c.updates + 1,
        "policy_lag": 0,
        "train_asr": p.recent.asr,
        "alpha_discrete": p.last.alpha_discrete,
        "alpha_continuous": p.last.alpha_continuous,
        "actors": [],
    })
}

/// The live status of a learner (its `Status` reply), with the TFM workers `(alive, total)`
/// where the caller knows them (`hexgait up`).
pub fn status_view(s: &hexgait_proto::v1::StatusReply, workers: Option<(usize, usize)>) -> Value {
    let actors: Vec<Value> = s
        .actors
        .iter()
        .map(|a| {
            json!({
                "id": a.actor_id,
                "transitions": a.transitions,
                "policy_version": a.policy_version,
                "policy_lag": s.policy_version.saturating_sub(a.policy_version),
                "seconds_since_batch": a.seconds_since_batch,
                "connected": a.connected,
            })
        })
        .collect();
    // The lag of the data coming in: the oldest policy among the actors heard from lately.
    let lag = s
        .actors
        .iter()
        .filter(|a| a.connected)
        .map(|a| s.policy_version.saturating_sub(a.policy_version))
        .max()
        .unwrap_or(0);
    let mut v = json!({
        "source": "learner",
        "method": s.method,
        "updates": s.updates,
        "updates_per_sec": s.updates_per_sec,
        "transitions": s.transitions_received,
        "transitions_per_sec": s.transitions_per_sec,
        "episodes": s.episodes,
        "replay_size": s.replay_size,
        "replay_capacity": s.replay_capacity,
        "policy_version": s.policy_version,
        "policy_lag": lag,
        "train_asr": s.train_asr,
        "alpha_discrete": s.alpha_discrete,
        "alpha_continuous": s.alpha_continuous,
        "actors_connected": s.actors_connected,
        "actors": actors,
    });
    if let Some((alive, total)) = workers {
        v["tfm_workers"] = json!({ "alive": alive, "total": total });
    }
    v
}

/// The live view of the run in `dir`, when `listen` is given: its status (refreshed by the
/// caller) and the server, which stops when dropped.
pub fn start_live(
    listen: Option<SocketAddr>,
    dir: &Path,
    access: ViewAccess,
) -> Result<(LiveStatus, Option<Dashboard>)> {
    let status = live_status();
    let server = listen
        .map(|addr| {
            Dashboard::start(
                addr,
                Runs::Live {
                    dir: dir.to_path_buf(),
                    status: status.clone(),
                },
                access.clone(),
            )
        })
        .transpose()?;
    Ok((status, server))
}

/// What the server shows.
#[derive(Debug, Clone)]
pub enum Runs {
    /// One run being trained by this process.
    Live {
        /// Its folder.
        dir: PathBuf,
        /// Its status.
        status: LiveStatus,
    },
    /// Every run folder under a folder (itself, its children and grandchildren), found anew on
    /// each request.
    Folders(PathBuf),
}

/// Who may read a dashboard's API. Its `Debug` shows how many tokens it has, never them.
#[derive(Clone, Default)]
pub struct ViewAccess {
    /// Tokens any one of which opens the API, in the `Authorization` header or the page's
    /// address (none, and no [`Self::header_only`]: it is open).
    pub tokens: Vec<String>,
    /// Tokens that open the API only in the `Authorization` header: a learner's write token,
    /// which must not sit in a page's address (browser history, proxy logs, a shared link).
    pub header_only: Vec<String>,
    /// The token the address printed at the start carries (`?token=`); `None`: the address
    /// carries none (the user knows the token, it is not printed).
    pub link: Option<String>,
}

impl ViewAccess {
    /// `token` opens the API (none: open); the printed address does not carry it.
    pub fn token(token: Option<String>) -> Self {
        Self {
            tokens: token.into_iter().collect(),
            header_only: Vec::new(),
            link: None,
        }
    }

    /// A learner's: its read token opens the API from the page's address as well, its write
    /// token only in the header.
    pub fn learner(write: Option<&str>, read: Option<&str>) -> Self {
        Self {
            tokens: read.map(String::from).into_iter().collect(),
            header_only: write.map(String::from).into_iter().collect(),
            link: None,
        }
    }
}

impl std::fmt::Debug for ViewAccess {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ViewAccess")
            .field("tokens", &self.tokens.len())
            .field("header_only", &self.header_only.len())
            .field("link", &self.link.as_ref().map(|_| "<set>"))
            .finish()
    }
}

struct ViewState {
    runs: Runs,
    tokens: Vec<String>,
    header_only: Vec<String>,
}

impl std::fmt::Debug for ViewState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ViewState")
            .field("runs", &self.runs)
            .field("tokens", &self.tokens.len())
            .field("header_only", &self.header_only.len())
            .finish()
    }
}

/// Whether `given` is one of `tokens`: every token compared, each in constant time (`subtle`,
/// through the learner's check).
fn one_of(given: &str, tokens: &[String]) -> bool {
    tokens.iter().fold(false, |any, want| {
        any | hexgait_learner::server::same_secret(given.as_bytes(), want.as_bytes())
    })
}

/// Parses `--dashboard`: `PORT` (on 127.0.0.1) or `HOST:PORT`.
pub fn parse_listen(s: &str) -> std::result::Result<SocketAddr, String> {
    if let Ok(port) = s.parse::<u16>() {
        return Ok(SocketAddr::from(([127, 0, 0, 1], port)));
    }
    s.parse::<SocketAddr>()
        .map_err(|_| format!("{s:?} is neither a port nor HOST:PORT (e.g. 6006 or 127.0.0.1:6006)"))
}

/// A running dashboard; dropping it stops the server.
#[derive(Debug)]
pub struct Dashboard {
    addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Dashboard {
    /// Binds `listen` now (an address in use is an error here, not later) and serves on a thread
    /// of its own. Prints `dashboard: http://ADDR/` on stderr (`http://ADDR/?token=TOKEN` with
    /// [`ViewAccess::link`]).
    pub fn start(listen: SocketAddr, runs: Runs, access: ViewAccess) -> Result<Self> {
        let std_listener = std::net::TcpListener::bind(listen)
            .with_context(|| format!("dashboard: listening on {listen}"))?;
        std_listener.set_nonblocking(true)?;
        let addr = std_listener.local_addr()?;
        let shared = Arc::new(ViewState {
            runs,
            tokens: access.tokens,
            header_only: access.header_only,
        });
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .context("dashboard: starting its runtime")?;
        let thread = std::thread::Builder::new()
            .name("dashboard".into())
            .spawn(move || {
                rt.block_on(async move {
                    let listener = match tokio::net::TcpListener::from_std(std_listener) {
                        Ok(l) => l,
                        Err(e) => {
                            tracing::error!("dashboard: {e}");
                            return;
                        }
                    };
                    let app = router(shared);
                    let served = axum::serve(listener, app)
                        .with_graceful_shutdown(async {
                            let _ = rx.await;
                        })
                        .await;
                    if let Err(e) = served {
                        tracing::error!("dashboard: {e}");
                    }
                })
            })
            .context("dashboard: starting its thread")?;
        match &access.link {
            Some(t) => eprintln!("dashboard: http://{addr}/?token={t}"),
            None => eprintln!("dashboard: http://{addr}/"),
        }
        Ok(Self {
            addr,
            stop: Some(tx),
            thread: Some(thread),
        })
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }
}

impl Drop for Dashboard {
    fn drop(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Serves folders of finished (or running) runs until Ctrl-C: `hexgait dashboard --runs DIR`.
pub fn serve_folders(root: &Path, listen: SocketAddr, token: Option<String>) -> Result<()> {
    if !root.is_dir() {
        bail!("--runs {}: not a folder", root.display());
    }
    let found = find_runs(root);
    if found.is_empty() {
        bail!(
            "--runs {}: no run folder in it or below it (one holds {SCALARS_FILE} or {CHECKPOINT_FILE})",
            root.display()
        );
    }
    eprintln!("{} runs under {}", found.len(), root.display());
    let _d = Dashboard::start(
        listen,
        Runs::Folders(root.to_path_buf()),
        ViewAccess::token(token),
    )?;
    let rt = hexgait_cli::process::runtime()?;
    rt.block_on(hexgait_cli::process::stop_signal());
    Ok(())
}

const INDEX: &str = include_str!("../assets/dashboard/index.html");
const APP_JS: &str = include_str!("../assets/dashboard/app.js");
const APP_CSS: &str = include_str!("../assets/dashboard/app.css");
const UPLOT_JS: &str = include_str!("../assets/dashboard/vendor/uPlot.iife.min.js");
const UPLOT_CSS: &str = include_str!("../assets/dashboard/vendor/uPlot.min.css");

fn router(shared: Arc<ViewState>) -> Router {
    let asset = |body: &'static str, kind: &'static str| {
        get(move || async move { ([(header::CONTENT_TYPE, kind)], body) })
    };
    Router::new()
        .route("/", asset(INDEX, "text/html; charset=utf-8"))
        .route("/assets/app.js", asset(APP_JS, "text/javascript"))
        .route("/assets/app.css", asset(APP_CSS, "text/css"))
        .route(
            "/assets/uPlot.iife.min.js",
            asset(UPLOT_JS, "text/javascript"),
        )
        .route("/assets/uPlot.min.css", asset(UPLOT_CSS, "text/css"))
        .route("/api/runs", get(api_runs))
        .route("/api/scalars", get(api_scalars))
        .route("/api/evals", get(api_evals))
        .route("/api/plan", get(api_plan))
        .route("/api/status", get(api_status))
        .fallback(|| async { error(StatusCode::NOT_FOUND, "no such page") })
        .with_state(shared)
}

type Params = Result<Query<HashMap<String, String>>, axum::extract::rejection::QueryRejection>;

fn error(code: StatusCode, msg: impl Into<String>) -> Response {
    (code, Json(json!({ "error": msg.into() }))).into_response()
}

/// The query's parameters once the token is checked.
fn admit(
    s: &ViewState,
    headers: &HeaderMap,
    q: Params,
) -> Result<HashMap<String, String>, Response> {
    let Query(q) = q.map_err(|e| error(StatusCode::BAD_REQUEST, format!("bad query: {e}")))?;
    if !s.tokens.is_empty() || !s.header_only.is_empty() {
        let bearer = headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        let in_address = q.get("token").map(String::as_str);
        let admitted = match (bearer, in_address) {
            (Some(b), _) => one_of(b, &s.tokens) | one_of(b, &s.header_only),
            (None, Some(a)) if one_of(a, &s.header_only) => {
                return Err(error(
                    StatusCode::UNAUTHORIZED,
                    "the learner's write token may not be in a page's address (it would stay in \
                     the browser's history and in logs): give the learner a read token \
                     (HEXGAIT_READ_TOKEN) and open the page with ?token=READ_TOKEN, or send the \
                     write token in an Authorization header",
                ));
            }
            (None, Some(a)) => one_of(a, &s.tokens),
            (None, None) => false,
        };
        if !admitted {
            return Err(error(
                StatusCode::UNAUTHORIZED,
                "this dashboard needs the learner's token: add ?token=TOKEN to the page's address",
            ));
        }
    }
    Ok(q)
}

/// [`admit`], then the folder of the run the query names.
fn admit_run(
    s: &ViewState,
    headers: &HeaderMap,
    q: Params,
) -> Result<(HashMap<String, String>, PathBuf), Response> {
    let q = admit(s, headers, q)?;
    let dir = s.run(&q)?;
    Ok((q, dir))
}

/// Run folders under `root`: itself, children and grandchildren, by name (`.` for `root`).
fn find_runs(root: &Path) -> Vec<(String, PathBuf)> {
    let is_run = |d: &Path| d.join(SCALARS_FILE).is_file() || d.join(CHECKPOINT_FILE).is_file();
    let mut out = Vec::new();
    if is_run(root) {
        out.push((".".to_string(), root.to_path_buf()));
    }
    let children = |d: &Path| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(d)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_dir())
            .collect();
        v.sort();
        v
    };
    // As the report does: a run folder's own subfolders (its `best/`) are not runs of their own.
    if !out.is_empty() {
        return out;
    }
    let name = |p: &Path| {
        p.strip_prefix(root)
            .unwrap_or(p)
            .to_string_lossy()
            .replace('\\', "/")
    };
    for c in children(root) {
        if is_run(&c) {
            out.push((name(&c), c));
            continue;
        }
        for g in children(&c) {
            if is_run(&g) {
                out.push((name(&g), g));
            }
        }
    }
    out
}

impl ViewState {
    fn runs(&self) -> Vec<(String, PathBuf)> {
        match &self.runs {
            Runs::Live { dir, .. } => vec![(run_name(dir), dir.clone())],
            Runs::Folders(root) => find_runs(root),
        }
    }

    /// The folder of `run` (required; unknown is a 404).
    fn run(&self, q: &HashMap<String, String>) -> Result<PathBuf, Response> {
        let Some(name) = q.get("run") else {
            return Err(error(StatusCode::BAD_REQUEST, "give the run: ?run=NAME"));
        };
        self.runs()
            .into_iter()
            .find(|(n, _)| n == name)
            .map(|(_, d)| d)
            .ok_or_else(|| {
                error(
                    StatusCode::NOT_FOUND,
                    format!("no run named {name:?}: /api/runs lists them"),
                )
            })
    }
}

fn run_name(dir: &Path) -> String {
    dir.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| dir.display().to_string())
}

fn checkpoint(dir: &Path) -> Option<Value> {
    let text = std::fs::read_to_string(dir.join(CHECKPOINT_FILE)).ok()?;
    let v: Value = serde_json::from_str(&text).ok()?;
    Some(json!({
        "method": v["method"],
        "field": v["field"],
        "seed": v["seed"],
        "counters": v["counters"],
    }))
}

async fn api_runs(State(s): State<Arc<ViewState>>, headers: HeaderMap, q: Params) -> Response {
    if let Err(r) = admit(&s, &headers, q) {
        return r;
    }
    let live = matches!(s.runs, Runs::Live { .. });
    let runs: Vec<Value> = s
        .runs()
        .iter()
        .map(|(name, dir)| {
            let c = checkpoint(dir).unwrap_or(Value::Null);
            json!({ "name": name, "live": live, "checkpoint": c })
        })
        .collect();
    Json(json!({ "live": live, "runs": runs })).into_response()
}

async fn api_scalars(State(s): State<Arc<ViewState>>, headers: HeaderMap, q: Params) -> Response {
    let (q, dir) = match admit_run(&s, &headers, q) {
        Ok(v) => v,
        Err(r) => return r,
    };
    let from = match q.get("from").map(|f| f.parse::<u64>()) {
        None => 0,
        Some(Ok(f)) => f,
        Some(Err(_)) => {
            return error(
                StatusCode::BAD_REQUEST,
                format!(
                    "from={:?}: give a byte offset (0, or the `next` of the last reply)",
                    q["from"]
                ),
            )
        }
    };
    let path = dir.join(SCALARS_FILE);
    match tokio::task::spawn_blocking(move || read_lines(&path, from, MAX_BYTES)).await {
        Ok(Ok(page)) => Json(page).into_response(),
        Ok(Err(e)) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

/// The whole lines of a JSONL file from byte `from`, at most `max` bytes of them. An offset past
/// the end, or not at the start of a line (the file was rewritten: a resumed run drops the lines
/// past its checkpoint), starts again from 0 with `reset: true`.
fn read_lines(path: &Path, from: u64, max: usize) -> std::io::Result<Value> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Ok(
                json!({ "from": 0, "next": 0, "reset": from > 0, "more": false, "records": [] }),
            )
        }
        Err(e) => return Err(e),
    };
    let len = f.metadata()?.len();
    let mut start = from;
    let at_line_start = start == 0 || {
        let mut b = [0u8; 1];
        start <= len && {
            f.seek(SeekFrom::Start(start - 1))?;
            f.read_exact(&mut b).is_ok() && b[0] == b'\n'
        }
    };
    let reset = !at_line_start;
    if reset {
        start = 0;
    }
    f.seek(SeekFrom::Start(start))?;
    let mut buf = Vec::new();
    f.take(max as u64).read_to_end(&mut buf)?;
    // Only whole lines: the writer may be in the middle of one.
    let whole = buf.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    let text = String::from_utf8_lossy(&buf[..whole]);
    let records: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or(Value::Null))
        .collect();
    let next = start + whole as u64;
    Ok(json!({
        "from": start,
        "next": next,
        "reset": reset,
        "more": next < len && whole > 0,
        "records": records,
    }))
}

async fn api_evals(State(s): State<Arc<ViewState>>, headers: HeaderMap, q: Params) -> Response {
    let (_, dir) = match admit_run(&s, &headers, q) {
        Ok(v) => v,
        Err(r) => return r,
    };
    let text = std::fs::read_to_string(dir.join(EVALS_FILE)).unwrap_or_default();
    let records: Vec<Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    Json(json!({ "records": records })).into_response()
}

async fn api_plan(State(s): State<Arc<ViewState>>, headers: HeaderMap, q: Params) -> Response {
    let (_, dir) = match admit_run(&s, &headers, q) {
        Ok(v) => v,
        Err(r) => return r,
    };
    match std::fs::read_to_string(dir.join(PLAN_FILE)) {
        Ok(text) => match serde_json::from_str::<Value>(&text) {
            Ok(v) => Json(v).into_response(),
            Err(e) => error(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("{PLAN_FILE}: {e}"),
            ),
        },
        Err(_) => error(
            StatusCode::NOT_FOUND,
            "no evaluation plan yet: the first periodic evaluation writes one",
        ),
    }
}

async fn api_status(State(s): State<Arc<ViewState>>, headers: HeaderMap, q: Params) -> Response {
    let (_, dir) = match admit_run(&s, &headers, q) {
        Ok(v) => v,
        Err(r) => return r,
    };
    let live = match &s.runs {
        Runs::Live { status, .. } => status.lock().map(|v| v.clone()).unwrap_or(Value::Null),
        Runs::Folders(_) => Value::Null,
    };
    Json(json!({ "live": live, "checkpoint": checkpoint(&dir) })).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalar_pages_give_whole_lines_go_on_from_next_and_restart_after_a_rewrite() {
        let dir = std::env::temp_dir().join(format!("hexgait-lines-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("s.jsonl");
        std::fs::write(&p, "{\"updates\":10}\n{\"updates\":20}\n{\"upd").unwrap();
        let a = read_lines(&p, 0, MAX_BYTES).unwrap();
        assert_eq!(
            a["records"].as_array().unwrap().len(),
            2,
            "the partial line waits"
        );
        assert_eq!(a["reset"], false);
        let next = a["next"].as_u64().unwrap();
        std::fs::write(&p, "{\"updates\":10}\n{\"updates\":20}\n{\"updates\":30}\n").unwrap();
        let b = read_lines(&p, next, MAX_BYTES).unwrap();
        assert_eq!(b["records"][0]["updates"], 30);
        assert_eq!(b["more"], false);
        // Small pages: `more` until the end.
        let c = read_lines(&p, 0, 20).unwrap();
        assert_eq!(c["records"].as_array().unwrap().len(), 1);
        assert_eq!(c["more"], true);
        // A resume rewrote it shorter: an old offset starts again from 0.
        std::fs::write(&p, "{\"updates\":10}\n{\"updates\":11}\n").unwrap();
        let d = read_lines(&p, b["next"].as_u64().unwrap(), MAX_BYTES).unwrap();
        assert_eq!(d["reset"], true);
        assert_eq!(d["records"][1]["updates"], 11);
        // Or longer again, with the old offset inside a line.
        std::fs::write(&p, "{\"updates\":10}\n{\"updates\":1100000}\n").unwrap();
        let e = read_lines(&p, next, MAX_BYTES).unwrap();
        assert_eq!(e["reset"], true);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_port_alone_binds_loopback_and_junk_is_refused_with_examples() {
        assert_eq!(
            parse_listen("6006").unwrap(),
            "127.0.0.1:6006".parse().unwrap()
        );
        assert_eq!(
            parse_listen("0.0.0.0:80").unwrap(),
            "0.0.0.0:80".parse().unwrap()
        );
        assert!(parse_listen("localhost").unwrap_err().contains("6006"));
    }
}
