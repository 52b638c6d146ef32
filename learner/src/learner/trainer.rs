//! The trainer thread: batches into the run's learning step, the updates the rate limiter allows, the broadcast and the checkpoints.

use super::*;

impl TrainerThread {
    /// Inserts a batch into the learning step.
    pub(super) fn insert(
        &mut self,
        b: &pb::TransitionBatch,
        origin: Origin,
    ) -> Result<(), AgentError> {
        let d = DecodedBatch::of(b);
        for t in 0..d.count() {
            self.step.push_row(&d.row(t))?;
        }
        if origin == Origin::Counted {
            return Ok(());
        }
        if origin == Origin::Live {
            if self.actors.len() >= MAX_ACTORS_REMEMBERED && !self.actors.contains_key(&b.actor_id)
            {
                // The one heard from longest ago makes room.
                if let Some(oldest) = self
                    .actors
                    .iter()
                    .min_by_key(|(_, a)| a.at)
                    .map(|(id, _)| id.clone())
                {
                    self.actors.remove(&oldest);
                }
            }
            let a = self.actors.entry(b.actor_id.clone()).or_insert(ActorSeen {
                transitions: 0,
                policy_version: 0,
                at: Instant::now(),
            });
            *a = ActorSeen {
                transitions: a.transitions + u64::from(b.count),
                policy_version: b.policy_version,
                at: Instant::now(),
            };
        }
        self.step.inserted(b.count as usize);
        for e in &b.episodes {
            let r = EpisodeRecord {
                steps: e.steps as usize,
                distance_mm: e.distance_mm,
                total_reward: Some(e.total_reward),
                success: e.success,
            };
            let end = EpisodeEnd {
                remaining_mm: e.remaining_mm,
                feasible_share: e.feasible_share,
            };
            self.step.finish_episode(r, Some(end));
        }
        Ok(())
    }

    /// Writes the counters into a status snapshot.
    pub(super) fn fill_status(&self, s: &mut StatusSnapshot, wtx: &WeightsTx, rates: Rates) {
        let sum = self.step.recent();
        let buffer = self.step.buffer();
        let counters = self.step.meta().counters;
        let last = self.step.last();
        s.replay_size = buffer.len() as u64;
        s.replay_capacity = buffer.capacity() as u64;
        s.replay_bytes = buffer.memory_bytes();
        s.updates = counters.updates;
        s.policy_version = wtx.borrow().as_ref().map_or(0, |w| w.version);
        s.episodes = counters.episodes;
        s.train_asr = sum.asr;
        s.train_aer = sum.aer.unwrap_or(0.0);
        s.train_aes = sum.aes;
        s.updates_per_sec = rates.updates;
        s.transitions_per_sec = rates.transitions;
        s.owed_updates = self.step.owed();
        s.alpha_discrete = last.alpha_discrete;
        s.alpha_continuous = last.alpha_continuous;
        s.rollbacks = self.step.rollbacks();
        let mut actors: Vec<pb::ActorStatus> = self
            .actors
            .iter()
            .map(|(id, a)| pb::ActorStatus {
                actor_id: id.clone(),
                transitions: a.transitions,
                policy_version: a.policy_version,
                seconds_since_batch: a.at.elapsed().as_secs_f64(),
                connected: false,
            })
            .collect();
        actors.sort_by(|a, b| a.actor_id.cmp(&b.actor_id));
        s.actors = actors;
    }

    pub(super) fn save(&mut self) -> Result<(), AgentError> {
        self.step.meta_mut().replay_log_records = Some(self.log_records);
        self.step.save()
    }

    pub(super) fn publish(&self, tx: &WeightsTx) -> Result<(), AgentError> {
        let bytes = self.step.learner().policy_weights()?;
        let meta = self.step.meta();
        // Versions only grow: after a rollback the update count repeats, and a version number
        // a subscriber already holds must not name other weights.
        let after = tx.borrow().as_ref().map_or(0, |w| w.version + 1);
        tx.send_replace(Some(Arc::new(Weights {
            version: (meta.counters.updates + 1).max(after),
            method: meta.method.name().into(),
            bytes,
        })));
        Ok(())
    }
}

pub(super) fn trainer_loop(
    mut t: TrainerThread,
    rx: mpsc::Receiver<pb::TransitionBatch>,
    wtx: &WeightsTx,
    shared: &LearnerState,
    opts: &LearnerOptions,
) {
    let updates = |t: &TrainerThread| t.step.meta().counters.updates;
    let transitions = |t: &TrainerThread| t.step.meta().counters.transitions;
    // Updates this learner may still do (`--max-updates`).
    let room = |t: &TrainerThread| {
        opts.max_updates
            .map_or(u64::MAX, |m| m.saturating_sub(updates(t)))
    };
    let mut last_rate = (Instant::now(), updates(&t), transitions(&t));
    let mut rates = Rates::default();
    let mut since_publish = 0u64;
    t.step.begin();
    let result = (|| -> Result<(), AgentError> {
        loop {
            // Take every batch waiting; block briefly when nothing is owed.
            let wait = if t.step.owed() >= 1.0 && room(&t) > 0 {
                Duration::ZERO
            } else {
                Duration::from_millis(50)
            };
            let mut got = match rx.recv_timeout(wait) {
                Ok(b) => vec![b],
                Err(mpsc::RecvTimeoutError::Timeout) => Vec::new(),
                // The writer has ended (it drains its queue first when stopping).
                Err(mpsc::RecvTimeoutError::Disconnected) => return Ok(()),
            };
            got.extend(rx.try_iter());
            for b in &got {
                t.insert(b, Origin::Live)?;
                t.log_records += 1;
            }
            // A few updates at a time, so new batches go in between.
            let done = t.step.update(room(&t).min(4) as usize)?;
            shared.updates.store(updates(&t), Ordering::SeqCst);
            since_publish += done as u64;
            if since_publish >= opts.publish_every {
                t.publish(wtx)?;
                since_publish = 0;
            }
            t.step.tick();
            t.step.evaluate_if_due();
            let dt = last_rate.0.elapsed().as_secs_f64();
            if dt >= 1.0 {
                rates = Rates {
                    updates: (updates(&t) - last_rate.1) as f64 / dt,
                    transitions: (transitions(&t) - last_rate.2) as f64 / dt,
                };
                last_rate = (Instant::now(), updates(&t), transitions(&t));
            }
            if let Ok(mut s) = shared.status.lock() {
                t.fill_status(&mut s, wtx, rates);
            }
            if t.step.checkpoint_due() {
                saved(t.save(), &t, shared)?;
            }
            if room(&t) == 0 {
                shared.stop.store(true, Ordering::SeqCst);
            }
        }
    })();
    if since_publish > 0 {
        let _ = t.publish(wtx);
    }
    let saved = t.save();
    match result.and(saved) {
        Ok(()) => {}
        Err(e) => shared.fail(format!("trainer: {e}")),
    }
}

/// What a periodic checkpoint's outcome means: written, the log records it counts may be
/// retired; not written for want of disk (or any I/O), the previous checkpoint stands, Status
/// says why and training goes on (the next one is tried when due); any other failure stops.
fn saved(
    r: Result<(), AgentError>,
    t: &TrainerThread,
    shared: &LearnerState,
) -> Result<(), AgentError> {
    match r {
        Ok(()) => {
            shared.checkpointed.store(t.log_records, Ordering::SeqCst);
            if shared.save_failing.lock().is_ok_and(|f| f.is_some()) {
                tracing::info!("checkpoints are written again");
                LearnerState::set(&shared.save_failing, None);
            }
            Ok(())
        }
        Err(e @ (AgentError::Io { .. } | AgentError::Torch(_))) => {
            let why = format!(
                "the checkpoint at update {} could not be written ({e}); the previous one is kept",
                t.step.meta().counters.updates,
            );
            tracing::error!("{why}");
            LearnerState::set(&shared.save_failing, Some(why));
            Ok(())
        }
        Err(e) => Err(e),
    }
}
