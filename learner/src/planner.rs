//! The `Planner` service: walks a trained policy from a start to a target on a field and returns
//! the steps the TFM accepted. Served by `hexgait serve --checkpoint DIR` (a fixed policy) and by
//! the learner (its newest policy, through [`PolicySource::Watch`]).
//!
//! A learned plan is one seeded episode of the rollout's own evaluation path
//! ([`hexgait_agents::rollout::evaluate`]) on one start, and a `search` plan is
//! [`hexgait_agents::search::search`] from it: the same policy, decoder, game and TFM as training
//! and `hexgait eval`, nothing written twice. Planning runs on tokio's blocking pool;
//! the policy is behind a mutex (a libtorch tensor is `Send`, not `Sync`), so plans share the
//! policy one at a time while their feasibility checks run in their own threads.
//!
//! Every request is validated before any work ([`validate`]); a bad one gets `INVALID_ARGUMENT`
//! with what is wrong, and the server goes on.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};

use nalgebra::Point2;
use tonic::{Request, Response, Status};

use hexgait_agents::policy::ActingPolicy;
use hexgait_agents::rollout::{check_candidates, evaluate, EvalPolicy, ThreadedTfm};
use hexgait_agents::search::{search, SearchParams};
use hexgait_agents::Method;
use hexgait_core::game::{stance_at, stance_is_valid, Counted, EpisodeStart};
use hexgait_core::metrics::{EpisodeRecord, Summary};
use hexgait_core::robot::Robot;
use hexgait_core::terrain::{EnvKind, Pile, Terrain, TerrainData};
use hexgait_core::tfm::GaitMode;
use hexgait_core::ModelConfig;
use hexgait_proto::v1 as pb;

use crate::weights::WeightsRx;

/// Most piles a request may generate or send.
pub const MAX_PILES: usize = 5000;
/// Largest `max_steps` a request may ask for.
pub const MAX_STEPS: u32 = 1000;
/// Most TFM solves one plan may ask for: its step limit times its candidates a step. 16 000 is
/// 1000 steps of 16 candidates or 250 of 64, a few seconds of one planner thread; the model's 100
/// steps take any number of candidates up to 64.
pub const MAX_PLAN_SOLVES: u64 = 16_000;

/// Most steps a `search` plan may ask the policy for: its node budget times its samples (the
/// default 300 x 16 is 4 800; 64 000 is a few seconds of one planner thread).
pub const MAX_SEARCH_PROPOSALS: u64 = 64_000;
/// Longest deadline a `search` request may set [ms].
pub const MAX_DEADLINE_MS: u32 = 60_000;

/// Largest `Plan` request the server decodes (larger ones are refused before they are read
/// whole, `OUT_OF_RANGE`): the largest valid request, a field of [`MAX_PILES`] piles, is about
/// 140 KB.
pub const MAX_PLAN_REQUEST_BYTES: usize = 1 << 20;

/// Where the planner's policy comes from.
#[derive(Debug)]
pub enum PolicySource {
    /// A fixed policy (a checkpoint's).
    Fixed,
    /// The learner's broadcast: the newest version is loaded before a plan.
    Watch(WeightsRx),
}

/// What a plan needs: the policy, its method and the model it was trained with.
#[derive(Debug)]
pub struct PlannerCore {
    /// Copies of the policy free to plan with: a running plan takes one for itself
    /// ([`PlannerCore::with_copies`]), so plans run in parallel, each on its own weights.
    pool: Mutex<Vec<ActingPolicy>>,
    /// Signalled when a copy comes back.
    returned: Condvar,
    /// The version of the newest weights a copy holds.
    newest: AtomicU64,
    source: PolicySource,
    method: Method,
    model: ModelConfig,
    robot: Robot,
    /// Plans running now, and the most that ever ran at once ([`PlannerCore::plans_running`]).
    running: AtomicUsize,
    peak: AtomicUsize,
}

/// Counts a plan as running while it lives.
struct Running<'a>(&'a PlannerCore);

impl<'a> Running<'a> {
    fn new(core: &'a PlannerCore) -> Self {
        let now = core.running.fetch_add(1, Ordering::SeqCst) + 1;
        core.peak.fetch_max(now, Ordering::SeqCst);
        Self(core)
    }
}

impl Drop for Running<'_> {
    fn drop(&mut self) {
        self.0.running.fetch_sub(1, Ordering::SeqCst);
    }
}

impl PlannerCore {
    /// A planner for `policy` of `method` trained on `model`.
    pub fn new(
        policy: ActingPolicy,
        method: Method,
        model: ModelConfig,
        source: PolicySource,
    ) -> Result<Self, hexgait_core::ConfigError> {
        let robot = Robot::new(model.robot.clone())?;
        Ok(Self {
            newest: AtomicU64::new(policy.version()),
            pool: Mutex::new(vec![policy]),
            returned: Condvar::new(),
            source,
            method,
            model,
            robot,
            running: AtomicUsize::new(0),
            peak: AtomicUsize::new(0),
        })
    }

    /// Plans running now, and the most that have run at once since the planner was made.
    pub fn plans_running(&self) -> (usize, usize) {
        (
            self.running.load(Ordering::SeqCst),
            self.peak.load(Ordering::SeqCst),
        )
    }

    /// The policy saved in a checkpoint folder or a policy export (`hexgait export`), fixed.
    pub fn from_checkpoint(dir: &std::path::Path) -> Result<Self, hexgait_agents::AgentError> {
        let (policy, method, model) = ActingPolicy::from_dir(dir, tch::Device::Cpu)?;
        Ok(Self::new(policy, method, model, PolicySource::Fixed)?)
    }

    /// Keeps `n` copies of the policy (at least 1), so that up to `n` plans run at once, each
    /// with its own ([`ActingPolicy::try_clone`]); call it before serving.
    pub fn with_copies(self, n: usize) -> Result<Self, hexgait_agents::AgentError> {
        {
            let mut pool = lock(&self.pool);
            pool.truncate(n.max(1));
            while pool.len() < n {
                let copy = pool[0].try_clone()?;
                pool.push(copy);
            }
        }
        Ok(self)
    }

    /// The version of the newest weights the planner holds.
    pub fn policy_version(&self) -> u64 {
        self.newest.load(Ordering::SeqCst)
    }

    /// A copy of the policy for one plan, waiting while every copy is planning; it goes back
    /// when the lease is dropped.
    fn lease(&self) -> Lease<'_> {
        let mut pool = lock(&self.pool);
        loop {
            if let Some(p) = pool.pop() {
                return Lease {
                    core: self,
                    policy: Some(p),
                };
            }
            pool = self
                .returned
                .wait(pool)
                .unwrap_or_else(std::sync::PoisonError::into_inner);
        }
    }

    /// Plans one request (blocking: call it off the async runtime).
    pub fn plan(&self, req: &pb::PlanRequest) -> Result<pb::PlanReply, Status> {
        self.plan_valid(validate(req, &self.model)?)
    }

    /// Plans a request [`validate`] has checked; its `plan_ms` counts the validation too.
    fn plan_valid(&self, valid: Valid) -> Result<pb::PlanReply, Status> {
        let _running = Running::new(self);
        let t0 = std::time::Instant::now();
        let checked_in = valid.checked_in;
        let mut reply = self.plan_timed(valid)?;
        reply.plan_ms = 1000.0 * (checked_in + t0.elapsed()).as_secs_f64();
        Ok(reply)
    }

    fn plan_timed(&self, valid: Valid) -> Result<pb::PlanReply, Status> {
        let terrain = Arc::new(match valid.field {
            FieldChoice::Generated { env, piles, seed } => {
                Terrain::generate(env, piles, seed, &self.model.terrain).map_err(|e| {
                    Status::invalid_argument(format!(
                        "cannot generate {env} with {piles} piles: {e}"
                    ))
                })?
            }
            FieldChoice::Given(data) => Terrain::from_data(data)
                .map_err(|e| Status::invalid_argument(format!("field: {e}")))?,
        });
        let tfm = self
            .model
            .build_tfm(GaitMode::Free)
            .map_err(|e| Status::internal(format!("model: {e}")))?;
        let g = &self.model.game;
        let stance = stance_at(
            &self.robot,
            &terrain,
            valid.start,
            g.yaw,
            g.stance_candidates,
            g.stance_margin,
        )
        .filter(|s| stance_is_valid(&tfm, s))
        .ok_or_else(|| {
            Status::invalid_argument(format!(
                "no stance stands at start ({:.3}, {:.3}): no pile within reach of every leg there",
                valid.start.x, valid.start.y
            ))
        })?;
        let start = EpisodeStart {
            stance,
            target: valid.target,
        };
        let mut model = self.model.clone();
        if let Some(n) = valid.max_steps {
            model.game.max_steps = n;
        }
        let astar = |mode: GaitMode| -> Result<pb::PlanReply, Status> {
            let mut planner = hexgait_core::astar::Planner::new(
                tfm.with_mode(mode),
                &terrain,
                model.game.clone(),
                &model.astar,
            )
            .map_err(|e| Status::internal(format!("model: {e}")))?;
            let r = planner.plan(&start);
            let record = r.record();
            let plan = r.plan.unwrap_or_else(|| hexgait_core::astar::Plan {
                stances: vec![start.stance],
                phases: Vec::new(),
            });
            let mut out = reply(&plan, &record, &start, 0, mode_name(mode));
            out.tfm_solves = r.tfm_solves;
            Ok(out)
        };
        match valid.method {
            PlanMethod::Astar(mode) => return astar(mode),
            PlanMethod::Learned | PlanMethod::Search | PlanMethod::Auto => {}
        }
        let mut lease = self.lease();
        self.refresh(lease.policy())?;
        let policy = lease.policy();
        let mut oracle = Counted::new(ThreadedTfm::new(tfm.with_mode(self.method.gait()), 1));
        let version = policy.version();
        if matches!(valid.method, PlanMethod::Search | PlanMethod::Auto) {
            let s = search(
                policy.as_ref(),
                self.method,
                &model,
                terrain.clone(),
                &start,
                &valid.search,
                valid.policy_seed,
                valid.deadline,
                &mut oracle,
            )
            .map_err(|e| Status::internal(format!("planning failed: {e}")))?;
            drop(lease);
            let mut searched = reply(&s.plan, &s.record, &start, version, "search");
            searched.tfm_solves = oracle.submitted;
            searched.search_stop = s.stop.name().into();
            searched.search_expansions = s.expansions as u32;
            if valid.method == PlanMethod::Auto && !searched.success {
                let mut fallback = astar(GaitMode::Free)?;
                // Both planners' solves: what the answer cost.
                fallback.tfm_solves += searched.tfm_solves;
                fallback.search_stop = searched.search_stop.clone();
                fallback.search_expansions = searched.search_expansions;
                searched.tfm_solves = fallback.tfm_solves;
                if fallback.success {
                    return Ok(fallback);
                }
            }
            return Ok(searched);
        }
        let done = evaluate(
            policy.as_ref(),
            self.method,
            &model,
            terrain.clone(),
            std::slice::from_ref(&start),
            valid.policy,
            valid.candidates,
            valid.policy_seed,
            &mut oracle,
        )
        .map_err(|e| Status::internal(format!("planning failed: {e}")))?;
        drop(lease);
        let e = done
            .into_iter()
            .next()
            .ok_or_else(|| Status::internal("no episode"))?;
        let mut learned = reply(&e.plan, &e.record, &start, version, self.method.name());
        learned.tfm_solves = oracle.submitted;
        Ok(learned)
    }

    /// Loads the newest broadcast weights into `p`, if the planner follows a learner.
    fn refresh(&self, p: &mut ActingPolicy) -> Result<(), Status> {
        let PolicySource::Watch(rx) = &self.source else {
            return Ok(());
        };
        let newest = rx.borrow().clone();
        let Some(w) = newest else {
            return Err(Status::unavailable("the learner has no policy weights yet"));
        };
        if p.version() != w.version || p.version() == 0 {
            p.load_weights(w.version, &w.bytes)
                .map_err(|e| Status::internal(format!("loading weights: {e}")))?;
            self.newest.fetch_max(w.version, Ordering::SeqCst);
        }
        Ok(())
    }
}

/// The pool, whichever plan panicked while holding its lock (the copies stay usable).
fn lock(pool: &Mutex<Vec<ActingPolicy>>) -> std::sync::MutexGuard<'_, Vec<ActingPolicy>> {
    pool.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// One plan's copy of the policy, given back to the pool when dropped (a plan that fails or
/// panics gives it back too).
struct Lease<'a> {
    core: &'a PlannerCore,
    policy: Option<ActingPolicy>,
}

impl Lease<'_> {
    fn policy(&mut self) -> &mut ActingPolicy {
        self.policy.as_mut().expect("held until dropped")
    }
}

impl Drop for Lease<'_> {
    fn drop(&mut self) {
        if let Some(p) = self.policy.take() {
            lock(&self.core.pool).push(p);
            self.core.returned.notify_one();
        }
    }
}

/// The field of a validated request.
#[derive(Debug)]
enum FieldChoice {
    Generated {
        env: EnvKind,
        piles: usize,
        seed: u64,
    },
    Given(TerrainData),
}

/// Which planner a request asks for (`PlanRequest.method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlanMethod {
    /// The served policy (`learned`, the default).
    Learned,
    /// The policy-guided search ([`hexgait_agents::search`], `search`).
    Search,
    /// A* of appendix D with this gait (`astar-free`, `astar-tripod`).
    Astar(GaitMode),
    /// `search`, then A*-Free where it fails (`auto`): the order that measured best on the
    /// tuning set (docs/results/search.md).
    Auto,
}

impl PlanMethod {
    /// Parses `learned` (or empty), `search`, `astar-free`, `astar-tripod` or `auto`.
    pub fn parse(s: &str) -> Result<Self, String> {
        match s {
            "" | "learned" => Ok(Self::Learned),
            "search" => Ok(Self::Search),
            "astar-free" => Ok(Self::Astar(GaitMode::Free)),
            "astar-tripod" => Ok(Self::Astar(GaitMode::Tripod)),
            "auto" => Ok(Self::Auto),
            other => Err(format!(
                "unknown method {other:?}: learned, search, astar-free, astar-tripod or auto"
            )),
        }
    }
}

fn mode_name(mode: GaitMode) -> &'static str {
    match mode {
        GaitMode::Free => "astar-free",
        GaitMode::Tripod => "astar-tripod",
    }
}

/// A validated request.
#[derive(Debug)]
struct Valid {
    field: FieldChoice,
    start: Point2<f64>,
    target: Point2<f64>,
    max_steps: Option<u32>,
    policy: EvalPolicy,
    policy_seed: u64,
    candidates: usize,
    method: PlanMethod,
    /// `search`'s settings (its defaults, with the request's budget and samples).
    search: SearchParams,
    /// `search`'s deadline.
    deadline: Option<std::time::Duration>,
    /// The time the validation took.
    checked_in: std::time::Duration,
}

fn bad(msg: impl Into<String>) -> Status {
    Status::invalid_argument(msg.into())
}

fn point(name: &str, p: Option<&pb::Point2>, size: f64) -> Result<Point2<f64>, Status> {
    let p = p.ok_or_else(|| bad(format!("{name} is missing")))?;
    if !(p.x.is_finite() && p.y.is_finite()) {
        return Err(bad(format!("{name} is not finite: ({}, {})", p.x, p.y)));
    }
    if !(0.0..=size).contains(&p.x) || !(0.0..=size).contains(&p.y) {
        return Err(bad(format!(
            "{name} ({}, {}) is off the field [0, {size}] m square",
            p.x, p.y
        )));
    }
    Ok(Point2::new(p.x, p.y))
}

/// Checks every field of a request against the model (sizes, finiteness, spacing, bounds).
fn validate(req: &pb::PlanRequest, model: &ModelConfig) -> Result<Valid, Status> {
    let t0 = std::time::Instant::now();
    let size = model.terrain.size;
    let field = if req.field.is_empty() {
        let env: EnvKind = req
            .env
            .parse()
            .map_err(|e| bad(format!("env {:?}: {e} (or send a field)", req.env)))?;
        let piles = req.piles as usize;
        if piles == 0 || piles > MAX_PILES {
            return Err(bad(format!(
                "piles must be in 1..={MAX_PILES}, got {piles}"
            )));
        }
        let fit = model.terrain.max_piles();
        if piles > fit {
            return Err(bad(format!(
                "{piles} piles cannot fit the {} m field at the minimum spacing of {:.1} mm: at \
                 most {fit} could",
                model.terrain.size,
                1000.0 * model.terrain.min_spacing
            )));
        }
        FieldChoice::Generated {
            env,
            piles,
            seed: req.seed,
        }
    } else {
        if req.field.len() > MAX_PILES {
            return Err(bad(format!(
                "the field has {} piles, at most {MAX_PILES} are accepted",
                req.field.len()
            )));
        }
        let mut piles = Vec::with_capacity(req.field.len());
        for (i, p) in req.field.iter().enumerate() {
            if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
                return Err(bad(format!("pile {i} is not finite")));
            }
            if !(0.0..=size).contains(&p.x) || !(0.0..=size).contains(&p.y) {
                return Err(bad(format!(
                    "pile {i} ({}, {}) is off the field [0, {size}] m square",
                    p.x, p.y
                )));
            }
            piles.push(Pile {
                top: nalgebra::Point3::new(p.x, p.y, p.z),
            });
        }
        if let Some((i, j, d)) = closest_pair_below(&piles, model.terrain.min_spacing) {
            return Err(bad(format!(
                "piles {i} and {j} are {:.1} mm apart, closer than the minimum spacing of {:.1} mm",
                1000.0 * d,
                1000.0 * model.terrain.min_spacing
            )));
        }
        FieldChoice::Given(TerrainData {
            kind: EnvKind::Custom,
            size,
            pile_radius: model.terrain.pile_radius,
            seed: None,
            piles,
        })
    };
    let start = point("start", req.start.as_ref(), size)?;
    let target = point("target", req.target.as_ref(), size)?;
    if let Some(n) = req.max_steps {
        if n == 0 || n > MAX_STEPS {
            return Err(bad(format!(
                "max_steps must be in 1..={MAX_STEPS}, got {n}"
            )));
        }
    }
    let policy = match req.policy.as_str() {
        "" => EvalPolicy::Stochastic,
        s => EvalPolicy::parse(s).map_err(|e| bad(e.to_string()))?,
    };
    let method = PlanMethod::parse(&req.method).map_err(bad)?;
    let candidates = req.candidates.map_or(1, |m| m as usize);
    check_candidates(candidates, policy).map_err(|e| bad(e.to_string()))?;
    let searching = matches!(method, PlanMethod::Search | PlanMethod::Auto);
    if !searching
        && (req.search_expansions.is_some()
            || req.search_samples.is_some()
            || req.deadline_ms.is_some())
    {
        return Err(bad(format!(
            "search_expansions, search_samples and deadline_ms are for the methods search and \
             auto, not {:?}",
            req.method
        )));
    }
    if searching && req.candidates.is_some() {
        return Err(bad(
            "candidates is for the method learned; search asks the policy for search_samples \
             steps a node",
        ));
    }
    let mut search = SearchParams::default();
    if let Some(n) = req.search_expansions {
        search.max_expansions = n as usize;
    }
    if let Some(n) = req.search_samples {
        search.samples = n as usize;
    }
    search.validate().map_err(|e| bad(e.to_string()))?;
    let proposals = search.max_expansions as u64 * search.samples as u64;
    if proposals > MAX_SEARCH_PROPOSALS {
        return Err(bad(format!(
            "search_expansions {} times search_samples {} is {proposals} proposals, more than \
             the {MAX_SEARCH_PROPOSALS} a plan may ask for",
            search.max_expansions, search.samples
        )));
    }
    let deadline = match req.deadline_ms {
        Some(ms) if ms == 0 || ms > MAX_DEADLINE_MS => {
            return Err(bad(format!(
                "deadline_ms must be in 1..={MAX_DEADLINE_MS}, got {ms}"
            )))
        }
        Some(ms) => Some(std::time::Duration::from_millis(u64::from(ms))),
        None => None,
    };
    let steps = req.max_steps.unwrap_or(model.game.max_steps);
    let solves = u64::from(steps) * candidates as u64;
    if solves > MAX_PLAN_SOLVES {
        return Err(bad(format!(
            "max_steps {steps} times candidates {candidates} is up to {solves} TFM solves, more \
             than the {MAX_PLAN_SOLVES} a plan may ask for: lower max_steps or candidates"
        )));
    }
    Ok(Valid {
        field,
        start,
        target,
        max_steps: req.max_steps,
        policy,
        policy_seed: req.policy_seed,
        candidates,
        method,
        search,
        deadline,
        checked_in: t0.elapsed(),
    })
}

/// The first pair of piles closer than `min` in x-y (sweep over x), if any.
fn closest_pair_below(piles: &[Pile], min: f64) -> Option<(usize, usize, f64)> {
    let mut order: Vec<usize> = (0..piles.len()).collect();
    order.sort_by(|&a, &b| piles[a].top.x.total_cmp(&piles[b].top.x));
    for (k, &a) in order.iter().enumerate() {
        for &b in &order[k + 1..] {
            let (pa, pb) = (piles[a].top, piles[b].top);
            if pb.x - pa.x >= min {
                break;
            }
            let d = (pa.xy() - pb.xy()).norm();
            if d < min {
                return Some((a.min(b), a.max(b), d));
            }
        }
    }
    None
}

fn reply(
    plan: &hexgait_core::astar::Plan,
    record: &EpisodeRecord,
    start: &EpisodeStart,
    version: u64,
    method: &str,
) -> pb::PlanReply {
    let steps = hexgait_proto::plan::steps(plan);
    pb::PlanReply {
        steps,
        success: record.success,
        aes: Summary::of(std::slice::from_ref(record)).aes,
        policy_version: version,
        start: Some(hexgait_proto::plan::stance(&start.stance)),
        method: method.into(),
        steps_tried: record.steps as u32,
        tfm_solves: 0,
        plan_ms: 0.0,
        search_stop: String::new(),
        search_expansions: 0,
    }
}

/// Plans that run at once (each on a blocking thread): one per core, at least 2.
pub fn default_running_plans() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get().max(2))
}

/// Plans that run at once on the learner: the cores its trainer leaves (`cores` less the
/// trainer's `trainer_threads`, libtorch's intra-op threads), at least 1; 1 when the trainer takes
/// libtorch's default (0: every core). Plans there share the machine with the updates, which
/// one slot a core would starve.
pub fn learner_running_plans(cores: usize, trainer_threads: usize) -> usize {
    if trainer_threads == 0 {
        return 1;
    }
    cores.saturating_sub(trainer_threads).max(1)
}

/// Plans that may wait for a free slot; one more is refused with `RESOURCE_EXHAUSTED`.
pub const MAX_WAITING_PLANS: usize = 256;

/// The tonic service over a shared [`PlannerCore`]: at most `running` plans at once (more would
/// only share the cores and hold memory), at most `waiting` more queued; beyond that a call is
/// refused with `RESOURCE_EXHAUSTED` at once and the server goes on.
#[derive(Debug, Clone)]
pub struct PlannerService {
    core: Arc<PlannerCore>,
    running: Arc<tokio::sync::Semaphore>,
    admitted: Arc<std::sync::atomic::AtomicUsize>,
    limit: usize,
}

impl PlannerService {
    /// Serves `core` with the default bounds ([`default_running_plans`], [`MAX_WAITING_PLANS`]).
    pub fn new(core: Arc<PlannerCore>) -> Self {
        Self::with_limits(core, default_running_plans(), MAX_WAITING_PLANS)
    }

    /// Serves `core` with `running` plans at once (at least 1) and `waiting` queued.
    pub fn with_limits(core: Arc<PlannerCore>, running: usize, waiting: usize) -> Self {
        let running = running.max(1);
        Self {
            core,
            running: Arc::new(tokio::sync::Semaphore::new(running)),
            admitted: Arc::new(std::sync::atomic::AtomicUsize::new(0)),
            limit: running + waiting,
        }
    }
}

/// Counts a call as admitted while it lives.
struct Admitted(Arc<std::sync::atomic::AtomicUsize>);

impl Drop for Admitted {
    fn drop(&mut self) {
        self.0.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
    }
}

#[tonic::async_trait]
impl pb::planner_server::Planner for PlannerService {
    async fn plan(
        &self,
        request: Request<pb::PlanRequest>,
    ) -> Result<Response<pb::PlanReply>, Status> {
        use std::sync::atomic::Ordering;
        if self.admitted.fetch_add(1, Ordering::SeqCst) >= self.limit {
            self.admitted.fetch_sub(1, Ordering::SeqCst);
            return Err(Status::resource_exhausted(format!(
                "{} plans are running or waiting, the most this server takes; try again later",
                self.limit
            )));
        }
        let admitted = Admitted(self.admitted.clone());
        let req = request.into_inner();
        // Refused before it waits: a request that cannot plan takes no slot. Validated once,
        // here; the job plans what was checked.
        let valid = validate(&req, &self.core.model)?;
        let slot = self
            .running
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| Status::unavailable("the planner is shutting down"))?;
        let core = self.core.clone();
        let span = tracing::info_span!("plan", env = %req.env, piles = req.piles);
        // The slot and the admission go with the blocking job, not with this call: a call the
        // client cancels drops this future, but its job runs to its end on the thread, and until
        // then it holds its slot, so cancelled calls never run more plans than the slots.
        let out = tokio::task::spawn_blocking(move || {
            let _held = (slot, admitted);
            span.in_scope(|| core.plan_valid(valid))
        })
        .await
        .map_err(|e| Status::internal(format!("the planning task failed: {e}")))??;
        Ok(Response::new(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plans_on_the_learner_take_only_the_cores_its_trainer_leaves() {
        assert_eq!(learner_running_plans(2, 2), 1);
        assert_eq!(learner_running_plans(16, 2), 14);
        assert_eq!(learner_running_plans(1, 1), 1);
        assert_eq!(learner_running_plans(8, 0), 1);
    }
    use prost::Message;

    #[test]
    fn the_largest_valid_plan_request_is_well_under_the_decode_limit() {
        // Every field at its largest valid size: the most piles, each coordinate a full double.
        let p = |i: usize| pb::Pile {
            x: 1.234_567_890_123 + i as f64,
            y: -1.234_567_890_123,
            z: 0.123_456_789_012_3,
        };
        let point = pb::Point2 { x: 1.1, y: -1.1 };
        let req = pb::PlanRequest {
            env: "e3".into(),
            piles: MAX_PILES as u32,
            seed: u64::MAX,
            field: (0..MAX_PILES).map(p).collect(),
            start: Some(point),
            target: Some(point),
            max_steps: Some(MAX_STEPS),
            policy: "stochastic".into(),
            policy_seed: u64::MAX,
            candidates: Some(64),
            method: "astar-tripod".into(),
            search_expansions: Some(u32::MAX),
            search_samples: Some(u32::MAX),
            deadline_ms: Some(u32::MAX),
        };
        let n = req.encoded_len();
        assert!(
            n * 4 < MAX_PLAN_REQUEST_BYTES,
            "{n} bytes: the limit must leave room"
        );
    }

    fn pile(x: f64, y: f64) -> Pile {
        Pile {
            top: nalgebra::Point3::new(x, y, 0.0),
        }
    }

    #[test]
    fn plans_lease_their_own_copy_of_the_policy_so_several_run_at_once() {
        let model = ModelConfig::default();
        let m = Method::HybridMasac;
        let policy = ActingPolicy::new(
            m.net_shape(&model.game),
            &hexgait_agents::sac::SacConfig {
                hidden: 16,
                features: 8,
                attention: 4,
                ..Default::default()
            },
            tch::Device::Cpu,
        )
        .unwrap();
        let sut = PlannerCore::new(policy, m, model, PolicySource::Fixed)
            .unwrap()
            .with_copies(3)
            .unwrap();
        // Three plans hold three copies at once; a fourth would wait for one to come back.
        let (a, b, c) = (sut.lease(), sut.lease(), sut.lease());
        assert!(lock(&sut.pool).is_empty());
        drop(b);
        assert_eq!(lock(&sut.pool).len(), 1);
        let d = sut.lease();
        drop((a, c, d));
        assert_eq!(lock(&sut.pool).len(), 3);
        // A copy holds the same weights as the policy it copies.
        let mut l = sut.lease();
        let copy = l.policy().try_clone().unwrap();
        let obs = tch::Tensor::ones(
            [6, 1, copy.shape().obs],
            (tch::Kind::Float, tch::Device::Cpu),
        );
        let (o1, a1) = l
            .policy()
            .as_ref()
            .act(&obs, hexgait_agents::policy::Draw::Mean)
            .unwrap();
        let (o2, a2) = copy
            .as_ref()
            .act(&obs, hexgait_agents::policy::Draw::Mean)
            .unwrap();
        assert!(o1.equal(&o2) && a1.equal(&a2));
    }

    #[test]
    fn the_closest_pair_sweep_finds_piles_closer_than_the_spacing() {
        let ok = [pile(0.0, 0.0), pile(0.05, 0.0), pile(0.0, 0.05)];
        assert_eq!(closest_pair_below(&ok, 0.04), None);
        let close = [pile(0.5, 0.5), pile(0.1, 0.1), pile(0.51, 0.52)];
        let (i, j, d) = closest_pair_below(&close, 0.04).unwrap();
        assert_eq!((i, j), (0, 2));
        assert!((d - (0.0005f64).sqrt()).abs() < 1e-12);
    }
}
