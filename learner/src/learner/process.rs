//! The learner process's life: opening the run (new or resumed) under the folder's lock, replaying the log, starting the writer and trainer threads; its status, its stop and its service.

use super::trainer::trainer_loop;
use super::writer::writer_loop;
use super::*;

/// Takes the run folder's lock, or says another learner holds it.
fn lock_run_folder(out: &std::path::Path) -> Result<std::fs::File, LearnerError> {
    let path = out.join(LOCK_FILE);
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| AgentError::io(&path, e))?;
    match f.try_lock() {
        Ok(()) => Ok(f),
        Err(std::fs::TryLockError::WouldBlock) => {
            Err(LearnerError::Busy(out.display().to_string()))
        }
        Err(std::fs::TryLockError::Error(e)) => Err(AgentError::io(&path, e).into()),
    }
}

impl LearnerProcess {
    /// Opens the run (new or resumed), replays the log and starts the writer and trainer threads.
    pub fn start(start: RunOpening, opts: LearnerOptions) -> Result<Self, LearnerError> {
        let out = &opts.out;
        std::fs::create_dir_all(out).map_err(|e| AgentError::io(out, e))?;
        let lock = lock_run_folder(out)?;
        let ckpt = out.join(hexgait_agents::checkpoint::CHECKPOINT_FILE);
        let (meta, learner, curve, terrain) = match start {
            RunOpening::New {
                method,
                model,
                agent,
                terrain,
                family,
                seed,
            } => {
                if ckpt.exists() {
                    return Err(LearnerError::Exists(out.display().to_string()));
                }
                if let Some(found) = stale_replay(&out.join("replay")) {
                    return Err(LearnerError::StaleReplay(found));
                }
                let (mut meta, learner) = new_run(method, model, agent, &terrain, seed)?;
                meta.family = family;
                (meta, learner, Vec::new(), terrain)
            }
            RunOpening::Resume => {
                // The trainer's resume: libtorch re-seeded from (seed, episodes) as well.
                let (l, curve) = resume_run(out)?;
                (l.meta, l.learner, curve, l.terrain)
            }
        };
        let mut meta = meta;
        if meta.run_id.is_empty() {
            // A run from before run ids: it gets one now (saved with the first checkpoint).
            meta.run_id = hexgait_agents::checkpoint::new_run_id();
        }
        let method = meta.method;
        let shape = ExperienceShape::of(method, &meta.model.game);
        let bounds = ExperienceBounds::of(&meta.model.game, &terrain, meta.agent.sac.n_step);
        // The rule of every wiring: a run not updated yet waits for its warm-up, one continued
        // from an update for a batch.
        let run_start = RunStart::of(&meta);
        let counted = meta.replay_log_records.unwrap_or(0);
        let run = Loaded::new_run(meta, learner, terrain);
        let mut step = LearningStep::new(run, out, curve, run_start)?;
        if opts.fault_diverge_repeats {
            step.diverge_every_time_at(opts.fault_diverge_at);
        } else {
            step.diverge_at(opts.fault_diverge_at);
        }
        let mut trainer = TrainerThread {
            step,
            log_records: 0,
            actors: HashMap::new(),
        };
        // Refill the buffer from the log; records after the checkpoint count again.
        let mut replay_err = None;
        let log = ReplayLog::open(&out.join("replay"), opts.log.clone(), |index, b| {
            if replay_err.is_some() {
                return;
            }
            if let Err(e) = validate_batch(&b, wire_shape(method, shape, bounds)) {
                replay_err = Some(e);
                return;
            }
            let origin = if index >= counted {
                Origin::Replayed
            } else {
                Origin::Counted
            };
            if let Err(e) = trainer.insert(&b, origin) {
                replay_err = Some(e.to_string());
            }
        })?;
        if let Some(e) = replay_err {
            return Err(LearnerError::Mismatch(e));
        }
        if log.retired_records() > counted {
            // Retention removed records this checkpoint does not count: an older checkpoint
            // than the log's (put back by hand); its counters cannot be made to match.
            return Err(LearnerError::Mismatch(format!(
                "the log removed {} records, but the checkpoint counts only {counted}: the \
                 checkpoint is older than the log",
                log.retired_records()
            )));
        }
        trainer.log_records = log.records();
        let (wtx, wrx) = weights::channel();
        trainer.publish(&wtx)?;
        trainer.save()?;
        let checkpointed = trainer.log_records;
        let capacity = trainer.step.buffer().capacity() as u64;
        let (log_bytes, log_retired) = (log.bytes(), log.retired_records());
        let meta = trainer.step.meta();
        let run_id = meta.run_id.clone();
        let meta_json =
            serde_json::to_string(meta).map_err(|e| AgentError::Checkpoint(e.to_string()))?;
        let model = meta.model.clone();
        let agent = meta.agent.clone();
        let received = meta.counters.transitions;
        let updates0 = meta.counters.updates;
        let limiter = trainer.step.limiter();
        let mut first = StatusSnapshot {
            method: method.name().into(),
            ..Default::default()
        };
        trainer.fill_status(&mut first, &wtx, Rates::default());
        let shared = Arc::new(LearnerState {
            status: Mutex::new(first),
            actors: Mutex::new(HashMap::new()),
            received: AtomicU64::new(received),
            updates: AtomicU64::new(updates0),
            stop: AtomicBool::new(false),
            failed: Mutex::new(None),
            log_refusing: Mutex::new(None),
            save_failing: Mutex::new(None),
            checkpointed: AtomicU64::new(checkpointed),
            log_bytes: AtomicU64::new(log_bytes),
            log_retired: AtomicU64::new(log_retired),
            closing: tokio::sync::watch::channel(false).0,
        });
        let (writer_tx, writer_rx) = mpsc::channel::<Incoming>();
        let (train_tx, train_rx) = mpsc::channel::<pb::TransitionBatch>();
        let stopped = Arc::new(tokio::sync::Notify::new());
        let w = {
            let shared = shared.clone();

            std::thread::Builder::new()
                .name("replay-writer".into())
                .spawn(move || writer_loop(log, writer_rx, train_tx, &shared, &limiter, capacity))
                .map_err(|e| AgentError::io(out, e))?
        };
        let tr = {
            let shared = shared.clone();
            let opts = opts.clone();
            let stopped = stopped.clone();
            std::thread::Builder::new()
                .name("trainer".into())
                .spawn(move || {
                    /// Whatever ends the trainer (a return or a panic) stops the learner.
                    struct Ended(Arc<LearnerState>, Arc<tokio::sync::Notify>);
                    impl Drop for Ended {
                        fn drop(&mut self) {
                            if std::thread::panicking() {
                                self.0.fail("the trainer thread panicked".into());
                            }
                            self.0.close();
                            self.1.notify_waiters();
                            self.1.notify_one();
                        }
                    }
                    let _ended = Ended(shared.clone(), stopped);
                    trainer_loop(trainer, train_rx, &wtx, &shared, &opts);
                })
                .map_err(|e| AgentError::io(out, e))?
        };
        Ok(Self {
            shared,
            writer_tx: Some(writer_tx),
            queue_budget: Arc::new(tokio::sync::Semaphore::new(WRITER_QUEUE_BYTES)),
            threads: vec![w, tr],
            weights: wrx,
            method,
            meta_json,
            run_id,
            model,
            agent,
            bounds,
            stopped,
            _lock: lock,
        })
    }

    /// The newest weights.
    pub fn weights(&self) -> WeightsRx {
        self.weights.clone()
    }

    /// A snapshot of the counters.
    pub fn status(&self) -> StatusSnapshot {
        self.shared.snapshot(&self.weights)
    }

    /// libtorch's intra-op threads the trainer uses (`train.torch_threads`; 0: libtorch's
    /// default, every core).
    pub fn trainer_threads(&self) -> usize {
        self.agent.train.torch_threads
    }

    /// The planner over the newest weights.
    pub fn planner(&self) -> Result<crate::PlannerCore, AgentError> {
        let policy = ActingPolicy::new(
            self.method.net_shape(&self.model.game),
            &self.agent.sac,
            tch::Device::Cpu,
        )?;
        Ok(crate::PlannerCore::new(
            policy,
            self.method,
            self.model.clone(),
            crate::PolicySource::Watch(self.weights.clone()),
        )?)
    }

    /// Resolves when the learner has stopped or is stopping (told to, a budget reached, or a
    /// failure in any of its threads).
    pub async fn stopped(&self) {
        loop {
            if self.threads.iter().any(|t| t.is_finished())
                || self.shared.stop.load(Ordering::SeqCst)
            {
                return;
            }
            tokio::select! {
                _ = self.stopped.notified() => {},
                _ = tokio::time::sleep(Duration::from_millis(200)) => {},
            }
        }
    }

    /// Begins to stop: no new batches, every open stream ends (acknowledgements still owed are
    /// sent first), so the gRPC server can close. [`LearnerProcess::shutdown`] then waits.
    pub fn close(&self) {
        self.shared.close();
    }

    /// Stops: no new batches, the queued ones logged and inserted, a final checkpoint. Returns the
    /// failure that stopped the learner, if one did.
    pub fn shutdown(mut self) -> Result<(), String> {
        self.writer_tx = None;
        self.shared.close();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        match self.shared.failed.lock().map(|f| f.clone()) {
            Ok(Some(why)) => Err(why),
            _ => Ok(()),
        }
    }

    /// The tonic service of `Learner`.
    pub fn service(&self) -> LearnerService {
        LearnerService {
            shared: self.shared.clone(),
            writer: Arc::new(Mutex::new(self.writer_tx.clone())),
            queue_budget: self.queue_budget.clone(),
            weights: self.weights.clone(),
            method: self.method,
            shape: ExperienceShape::of(self.method, &self.model.game),
            bounds: self.bounds,
            meta_json: self.meta_json.clone(),
            run_id: self.run_id.clone(),
        }
    }
}

/// What in `dir` says it holds another run's replay log (a segment with bytes in it, or the
/// record of retired segments), if anything: a new run must not take those transitions in.
fn stale_replay(dir: &Path) -> Option<String> {
    let entries = std::fs::read_dir(dir).ok()?;
    entries.flatten().find_map(|e| {
        let name = e.file_name().to_string_lossy().to_string();
        let holds = (name.starts_with("segment-")
            && name.ends_with(".log")
            && e.metadata().is_ok_and(|m| m.len() > 0))
            || name == "retired.json";
        holds.then(|| e.path().display().to_string())
    })
}
