//! The rollout thread: the games stepped on the newest weights, their transitions sealed into batches of the run's wire shape and spooled.

use super::*;

/// The rollout thread: steps the games, seals batches into the spool.
pub(crate) fn rollout(
    opts: &ActorOptions,
    meta: &CheckpointMeta,
    outbox: &Outbox,
    newest: &Mutex<Option<Arc<Weights>>>,
    stop: &Arc<AtomicBool>,
    counters: &ActorCounters,
) -> Result<(), ActorError> {
    let method = meta.method;
    let terrain = Arc::new(Terrain::from_data(meta.terrain.clone()).map_err(AgentError::from)?);
    // The actor's own streams: the trainer's, mixed with its salt (a hash of its id by default).
    // A restarted actor (its spool already past batch 0) must not replay its previous life's
    // episodes: the batches it has sealed are mixed in (nothing on a first start).
    let salt = opts.stream_salt.unwrap_or_else(|| actor_salt(&opts.id));
    let life = outbox.spool.lock().map_or(0, |s| s.next_sequence());
    // The trainer's acting step and warm-up rule: a run the learner has not updated yet plays
    // its first `warmup` transitions at random, then the policy the learner published.
    let mut acting = ActingStep::new(
        meta,
        &terrain,
        opts.envs.max(1),
        RunStart::of(meta),
        salt ^ life.wrapping_mul(0x9e37_79b9_7f4a_7c15),
    )?;
    let tfm = meta
        .model
        .build_tfm(method.gait())
        .map_err(AgentError::from)?;
    // Made on this thread: iceoryx2's ports stay on the thread that made them.
    let mut oracle: Box<dyn FeasibilityOracle> = match &opts.tfm_workers {
        None => Box::new(ThreadedTfm::new(tfm, opts.tfm_threads)),
        Some(pool) => Box::new(
            hexgait_tfm_worker::TfmPool::new(&tfm, pool.clone())
                .map_err(|e| ActorError::Run(format!("the TFM worker pool: {e}")))?
                .with_stop(stop.clone()),
        ),
    };
    let sealer = Sealer {
        opts,
        run_id: &meta.run_id,
        method,
        shape: ExperienceShape::of(method, &meta.model.game),
        bounds: ExperienceBounds::of(&meta.model.game, &terrain, meta.agent.sac.n_step),
        outbox,
        stop,
    };
    batch_fits(
        opts.batch,
        &wire_shape(sealer.method, sealer.shape, sealer.bounds),
    )?;
    let mut policy = ActingPolicy::new(
        method.net_shape(&meta.model.game),
        &meta.agent.sac,
        tch::Device::Cpu,
    )?;
    let mut rows: Vec<Experience> = Vec::with_capacity(opts.batch);
    let mut episodes = Vec::new();
    let mut made = 0u64;
    loop {
        let ending = stop.load(Ordering::SeqCst) || opts.max_transitions.is_some_and(|m| made >= m);
        if ending {
            // What is left goes out as a last, shorter batch.
            if !rows.is_empty() {
                sealer.seal(&policy, &mut rows, &mut episodes)?;
            }
            return Ok(());
        }
        let latest = newest.lock().ok().and_then(|w| w.clone());
        if let Some(w) = latest.filter(|w| w.version != policy.version()) {
            policy.load_weights(w.version, &w.bytes)?;
            counters.policy_version.store(w.version, Ordering::Relaxed);
        }
        if !acting.acts_randomly() && policy.version() == 0 {
            // The warm-up is over and no weights have come yet (the learner publishes its
            // first version as soon as it starts).
            std::thread::sleep(Duration::from_millis(20));
            continue;
        }
        let steps = match acting.step(policy.as_ref(), oracle.as_mut()) {
            Ok(steps) => steps,
            // Told to stop while the TFM workers had not answered: the step is dropped whole
            // (none of its transitions was made); what was made goes out.
            Err(_) if stop.load(Ordering::SeqCst) => continue,
            Err(e) => return Err(e.into()),
        };
        for s in steps {
            if let (Some(r), Some(end)) = (s.finished, s.end) {
                episodes.push(pb::EpisodeSummary {
                    steps: r.steps as u32,
                    distance_mm: r.distance_mm,
                    total_reward: r.total_reward.unwrap_or(0.0),
                    success: r.success,
                    remaining_mm: end.remaining_mm,
                    feasible_share: end.feasible_share,
                });
            }
            rows.extend(s.experiences);
            made += 1;
            counters.transitions.fetch_add(1, Ordering::Relaxed);
            if rows.len() >= opts.batch {
                sealer.seal(&policy, &mut rows, &mut episodes)?;
            }
        }
    }
}

/// Whether batches of `batch` transitions of `shape` fit in one message.
pub(crate) fn batch_fits(batch: usize, shape: &BatchShape<'_>) -> Result<(), ActorError> {
    let max = shape.max_batch();
    if batch > max {
        return Err(ActorError::BatchTooLarge {
            batch,
            bytes: shape.transition_bytes(),
            max,
        });
    }
    Ok(())
}

/// The wire shape of `method`'s batches with the run's bounds (what the learner checks).
fn wire_shape(
    method: hexgait_agents::Method,
    s: ExperienceShape,
    b: ExperienceBounds,
) -> BatchShape<'static> {
    BatchShape::new(method.name(), s.agents, s.obs, s.action, s.options)
        .with_bounds(b.obs, b.reward, b.max_steps)
        .with_target_radius_mm(b.target_radius_mm)
}

/// The batch of `rows` (experiences of `method` of `shape`) that the actor `id` sends as its
/// `sequence`th ([`hexgait_proto::wire::encode_batch`]).
pub fn batch_of(
    id: &str,
    sequence: u64,
    (method, shape): (hexgait_agents::Method, ExperienceShape),
    policy_version: u64,
    rows: &[Experience],
    episodes: Vec<pb::EpisodeSummary>,
) -> pb::TransitionBatch {
    encode_batch(
        id,
        sequence,
        BatchShape::new(
            method.name(),
            shape.agents,
            shape.obs,
            shape.action,
            shape.options,
        ),
        policy_version,
        rows.iter().map(Experience::row),
        episodes,
    )
}

/// Seals the rollout's rows into the spool's next batch.
struct Sealer<'a> {
    opts: &'a ActorOptions,
    /// The run the batches are played for (the learner's `run_id`).
    run_id: &'a str,
    method: hexgait_agents::Method,
    shape: ExperienceShape,
    bounds: ExperienceBounds,
    outbox: &'a Outbox,
    stop: &'a AtomicBool,
}

impl Sealer<'_> {
    /// Waits for room in the spool (unless stopping), then seals `rows` and `episodes`, played
    /// by `policy`, into the next batch and wakes the delivery.
    fn seal(
        &self,
        policy: &ActingPolicy,
        rows: &mut Vec<Experience>,
        episodes: &mut Vec<pb::EpisodeSummary>,
    ) -> Result<(), ActorError> {
        let Self {
            opts,
            run_id,
            method,
            shape,
            bounds,
            outbox,
            stop,
        } = *self;
        // Wait for room (bounded unacknowledged batches), unless stopping.
        loop {
            let full = outbox
                .spool
                .lock()
                .map(|s| s.len() >= opts.max_unacked.max(1))
                .unwrap_or(false);
            if !full || stop.load(Ordering::SeqCst) {
                break;
            }
            let g = outbox
                .space_lock
                .lock()
                .map_err(|_| ActorError::Run("lock".into()))?;
            let _ = outbox.space.wait_timeout(g, Duration::from_millis(100));
        }
        let mut s = outbox
            .spool
            .lock()
            .map_err(|_| ActorError::Run("the spool lock is poisoned".into()))?;
        let mut b = batch_of(
            &opts.id,
            s.next_sequence(),
            (method, shape),
            policy.version(),
            rows,
            std::mem::take(episodes),
        );
        b.incarnation = s.incarnation();
        b.run_id = run_id.to_string();
        // A batch the learner would refuse must not enter the spool (it would be refused forever).
        validate_batch(&b, wire_shape(method, shape, bounds)).map_err(|message| {
            ActorError::Refused {
                sequence: b.sequence,
                message: format!("made an invalid batch: {message}"),
            }
        })?;
        s.add(b)?;
        drop(s);
        rows.clear();
        outbox.wake.notify_one();
        Ok(())
    }
}
