//! The writer thread: groups of batches appended to the replay log with one fsync, acknowledged, passed on to the trainer; old segments retired once a checkpoint counts them.

use super::*;

/// Removes the log segments the newest durable checkpoint and the replay buffer no longer need
/// ([`ReplayLog::retire`]); a failure is reported and changes nothing.
fn retire(log: &mut ReplayLog, shared: &LearnerState, capacity: u64, done: &mut u64) {
    let counted = shared.checkpointed.load(Ordering::SeqCst);
    if counted > *done {
        *done = counted;
        match log.retire(counted, capacity) {
            Ok(r) if r.segments > 0 => tracing::info!(
                "replay log: removed {} old segments ({} records, {} transitions): the \
                 checkpoint counts them and the buffer holds newer ones",
                r.segments,
                r.records,
                r.transitions
            ),
            Ok(_) => {}
            Err(e) => tracing::warn!("replay log: old segments kept: {e}"),
        }
    }
    shared.log_bytes.store(log.bytes(), Ordering::SeqCst);
    shared
        .log_retired
        .store(log.retired_records(), Ordering::SeqCst);
}

pub(super) fn writer_loop(
    mut log: ReplayLog,
    rx: mpsc::Receiver<Incoming>,
    train: mpsc::Sender<pb::TransitionBatch>,
    shared: &LearnerState,
    limiter: &Mutex<RateLimiter>,
    capacity: u64,
) {
    let mut waiting = Waiting::default();
    let stopping = || shared.stop.load(Ordering::SeqCst);
    let mut retired_at = 0;
    loop {
        retire(&mut log, shared, capacity, &mut retired_at);
        // Back-pressure: while the learner is far behind, do not take more.
        while !lock_limiter(limiter).insert_allowed(0) && !stopping() {
            std::thread::sleep(Duration::from_millis(5));
        }
        rx.try_iter().for_each(|i| waiting.push(i));
        if stopping() {
            // What is queued now is logged and acknowledged; then the writer ends.
            let rest = waiting.drain();
            if !rest.is_empty() {
                commit(&mut log, rest, &train, shared, limiter);
            }
            return;
        }
        if waiting.is_empty() {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(i) => waiting.push(i),
                Err(mpsc::RecvTimeoutError::Timeout) => continue,
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    let rest = waiting.drain();
                    if !rest.is_empty() {
                        commit(&mut log, rest, &train, shared, limiter);
                    }
                    return;
                }
            }
        }
        let Some(first) = waiting.pop() else {
            continue;
        };
        let mut extra = u64::from(first.batch.count);
        let mut bytes = first.batch.obs.len() * 2;
        let mut group = vec![first];
        // A group holds what waits, each actor in turn, up to 32 MB and what the pace allows.
        while bytes < (32 << 20) && lock_limiter(limiter).insert_allowed(extra) {
            let Some(i) = waiting.pop() else { break };
            bytes += i.batch.obs.len() * 2;
            extra += u64::from(i.batch.count);
            group.push(i);
        }
        commit(&mut log, group, &train, shared, limiter);
    }
}

fn commit(
    log: &mut ReplayLog,
    group: Vec<Incoming>,
    train: &mpsc::Sender<pb::TransitionBatch>,
    shared: &LearnerState,
    limiter: &Mutex<RateLimiter>,
) {
    // The batches' room in the writer's budget is given back once they are logged.
    let mut rooms = Vec::with_capacity(group.len());
    let (batches, acks): (Vec<pb::TransitionBatch>, Vec<_>) = group
        .into_iter()
        .map(|i| {
            rooms.push(i.room);
            (i.batch, i.ack)
        })
        .unzip();
    match log.append(&batches) {
        Ok(results) => {
            for ((ack_tx, res), batch) in acks.into_iter().zip(results).zip(batches) {
                if res == Appended::Reused {
                    let _ = ack_tx.send(Err(Status::failed_precondition(format!(
                        "sequence reused: actor {:?} sent batch {} before with other content \
                         (two actors with one id, or an actor that lost its spool); nothing stored",
                        batch.actor_id, batch.sequence
                    ))));
                    continue;
                }
                let duplicate = res == Appended::Duplicate;
                let ack = pb::PushAck {
                    actor_id: batch.actor_id.clone(),
                    sequence: batch.sequence,
                    accepted: if duplicate { 0 } else { batch.count },
                    duplicate,
                };
                if !duplicate {
                    shared
                        .received
                        .fetch_add(u64::from(batch.count), Ordering::SeqCst);
                    // Taken: the limiter counts it before the trainer inserts it.
                    lock_limiter(limiter).acknowledged(u64::from(batch.count));
                }
                if !duplicate && train.send(batch).is_err() {
                    shared.fail("the trainer thread has stopped".into());
                }
                let _ = ack_tx.send(Ok(ack));
            }
        }
        Err(e @ LogError::NotWritten { .. }) => {
            // Nothing stored, the log as it was: refuse these (their actors keep them and send
            // them again) and go on; Status says why until a group is stored again.
            let why = format!("the replay log cannot store batches now: {e}");
            if shared.log_refusing.lock().is_ok_and(|r| r.is_none()) {
                tracing::error!("{why}; the learner takes batches again once they can be stored");
            }
            LearnerState::set(&shared.log_refusing, Some(why.clone()));
            for ack_tx in acks {
                let _ = ack_tx.send(Err(Status::unavailable(format!(
                    "{why}; send it again later"
                ))));
            }
            // Not at once: a full disk does not empty itself in a moment.
            std::thread::sleep(Duration::from_millis(250));
            return;
        }
        Err(e) => {
            let why = format!("replay log: {e}");
            for ack_tx in acks {
                let _ = ack_tx.send(Err(Status::unavailable(why.clone())));
            }
            shared.fail(why);
            return;
        }
    }
    if shared.log_refusing.lock().is_ok_and(|r| r.is_some()) {
        tracing::info!("the replay log stores batches again");
        LearnerState::set(&shared.log_refusing, None);
    }
}
