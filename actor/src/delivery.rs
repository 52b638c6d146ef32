//! Delivery: the spooled batches sent over one push stream, in order, and taken out of the spool as they are acknowledged; reconnection, resending and the refusals that stop an actor.

use super::*;

/// How long an actor waits for its id to be freed (the learner's `ABORTED`: another stream holds
/// it) before it stops: longer than a learner takes to drop the stream of a process that is gone
/// (about 40 s, its keepalive window).
pub const ID_IN_USE_PATIENCE: Duration = Duration::from_secs(90);

/// Sends spooled batches and takes acknowledgements, reconnecting and resending on failure,
/// until the rollout has sealed its last batch ([`Outbox::sealed`]) and every batch is
/// acknowledged.
pub(crate) async fn deliver(
    mut client: LearnerClient,
    opts: ActorOptions,
    outbox: Arc<Outbox>,
    counters: Arc<ActorCounters>,
) -> Result<(), ActorError> {
    let mut backoff = Backoff::new();
    // When the learner first said this actor's id is in use by another stream (reset by an
    // acknowledgement).
    let mut aborted_since: Option<std::time::Instant> = None;
    loop {
        let (tx, rx) = tokio::sync::mpsc::channel::<pb::TransitionBatch>(opts.max_unacked.max(1));
        let resp = client
            .push_transitions(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await;
        let mut acks = match resp {
            Ok(r) => r.into_inner(),
            Err(s) => {
                let wait = backoff.next_wait();
                tracing::info!("PushTransitions: {}; retrying in {wait:?}", s.message());
                if outbox.sealed.load(Ordering::SeqCst)
                    && outbox.spool.lock().map(|s| s.is_empty()).unwrap_or(true)
                {
                    return Ok(());
                }
                tokio::time::sleep(wait).await;
                counters.reconnects.fetch_add(1, Ordering::Relaxed);
                continue;
            }
        };
        // The backoff is reset by an acknowledgement, not by an open stream: a learner that
        // opens streams and refuses what comes on them (a full disk) is not sent the whole spool
        // again at the shortest wait.
        // Everything spooled goes (again) first, in order; then new batches as they come.
        let mut sent_upto: Option<u64> = None;
        let result: Result<bool, tonic::Status> = loop {
            let to_send: Vec<pb::TransitionBatch> = outbox
                .spool
                .lock()
                .map(|s| {
                    s.batches()
                        .filter(|b| sent_upto.is_none_or(|u| b.sequence > u))
                        .cloned()
                        .collect()
                })
                .unwrap_or_default();
            for b in to_send {
                sent_upto = Some(b.sequence);
                if tx.send(b).await.is_err() {
                    break;
                }
            }
            // Done once the rollout has sealed its last batch and all are acknowledged (a
            // stopping rollout seals after `stop` is set).
            let empty = outbox.spool.lock().map(|s| s.is_empty()).unwrap_or(true);
            if outbox.sealed.load(Ordering::SeqCst) && empty {
                break Ok(true);
            }
            tokio::select! {
                _ = outbox.wake.notified() => {},
                _ = tokio::time::sleep(Duration::from_millis(200)) => {},
                ack = acks.message() => match ack {
                    Ok(Some(a)) => {
                        backoff.reset();
                        aborted_since = None;
                        let mut s = match outbox.spool.lock() {
                            Ok(s) => s,
                            Err(_) => break Ok(true),
                        };
                        s.acknowledged(a.sequence)?;
                        drop(s);
                        if a.duplicate {
                            counters.duplicates.fetch_add(1, Ordering::Relaxed);
                        } else {
                            counters.acknowledged.fetch_add(u64::from(a.accepted), Ordering::Relaxed);
                        }
                        let _g = outbox.space_lock.lock();
                        outbox.space.notify_all();
                    }
                    Ok(None) => break Err(tonic::Status::unavailable("the learner closed the stream")),
                    Err(s) => break Err(s),
                },
            }
        };
        match result {
            Ok(_) => return Ok(()),
            Err(s)
                if matches!(
                    s.code(),
                    tonic::Code::InvalidArgument | tonic::Code::FailedPrecondition
                ) =>
            {
                return Err(ActorError::Refused {
                    sequence: sent_upto.unwrap_or(0),
                    message: s.message().into(),
                })
            }
            Err(s) if s.code() == tonic::Code::Aborted => {
                // The id is held by another stream (another process, or this one's previous life
                // whose stream the learner has not dropped yet): it may pass, so the actor waits
                // with backoff, and stops only if it lasts ID_IN_USE_PATIENCE.
                let since = *aborted_since.get_or_insert_with(std::time::Instant::now);
                if since.elapsed() >= ID_IN_USE_PATIENCE {
                    return Err(ActorError::Refused {
                        sequence: sent_upto.unwrap_or(0),
                        message: format!(
                            "{} (still so after {:?})",
                            s.message(),
                            ID_IN_USE_PATIENCE
                        ),
                    });
                }
                tracing::warn!("{}; retrying", s.message());
                counters.reconnects.fetch_add(1, Ordering::Relaxed);
                backoff.wait().await;
            }
            Err(s) => {
                tracing::info!("the learner stream ended ({}); reconnecting", s.message());
                counters.reconnects.fetch_add(1, Ordering::Relaxed);
                backoff.wait().await;
            }
        }
    }
}
