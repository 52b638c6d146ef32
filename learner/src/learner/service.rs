//! The gRPC `Learner` service: the push streams and their acknowledgements, the weight subscriptions, Status and Describe; one actor id's streams counted by its guard.

use super::*;

/// Counts an actor's open streams for `actors_connected`.
struct ActorGuard {
    shared: Arc<LearnerState>,
    id: String,
    /// The actor's share of the writer's budget.
    queue: Arc<tokio::sync::Semaphore>,
}

impl ActorGuard {
    /// Counts a stream of actor `id` (its batches of `incarnation`), unless another process
    /// streams as `id` now: a live stream of another incarnation of it (two processes given one
    /// `--id`: the later is told).
    fn claim(shared: Arc<LearnerState>, id: String, incarnation: u64) -> Result<Self, Status> {
        let queue;
        {
            let mut a = shared
                .actors
                .lock()
                .map_err(|_| Status::internal("actors lock"))?;
            let open = a.entry(id.clone()).or_default();
            if open.streams > 0
                && incarnation != 0
                && open.incarnation != 0
                && open.incarnation != incarnation
            {
                // ABORTED: it may pass (the other process's stream closes once it is gone),
                // so an actor retries rather than stops.
                return Err(Status::aborted(format!(
                    "actor id {id:?} is in use by another process (incarnation {:x}; this one's \
                     {incarnation:x}): give each actor its own --id (if that process is gone, \
                     its stream closes within about 40 s: try again then)",
                    open.incarnation
                )));
            }
            open.streams += 1;
            if incarnation != 0 {
                open.incarnation = incarnation;
            }
            queue = open.queue.clone();
        }
        Ok(Self { shared, id, queue })
    }
}

impl Drop for ActorGuard {
    fn drop(&mut self) {
        if let Ok(mut a) = self.shared.actors.lock() {
            if let Some(open) = a.get_mut(&self.id) {
                open.streams = open.streams.saturating_sub(1);
                if open.streams == 0 {
                    a.remove(&self.id);
                }
            }
        }
    }
}

type AckStream = Pin<Box<dyn Stream<Item = Result<pb::PushAck, Status>> + Send>>;
type WeightsStream = Pin<Box<dyn Stream<Item = Result<pb::PolicyWeights, Status>> + Send>>;

#[tonic::async_trait]
impl pb::learner_server::Learner for LearnerService {
    type PushTransitionsStream = AckStream;
    type SubscribeWeightsStream = WeightsStream;

    async fn push_transitions(
        &self,
        request: Request<Streaming<pb::TransitionBatch>>,
    ) -> Result<Response<AckStream>, Status> {
        let mut inbound = request.into_inner();
        let writer = self
            .writer
            .lock()
            .map_err(|_| Status::internal("writer lock"))?
            .clone()
            .ok_or_else(|| Status::unavailable("the learner is stopping"))?;
        let (out_tx, out_rx) = tokio::sync::mpsc::channel::<Result<pb::PushAck, Status>>(256);
        let (pend_tx, mut pend_rx) = tokio::sync::mpsc::channel::<
            tokio::sync::oneshot::Receiver<Result<pb::PushAck, Status>>,
        >(MAX_UNACKED_PER_STREAM);
        let budget = self.queue_budget.clone();
        let (shared, method, shape, bounds) =
            (self.shared.clone(), self.method, self.shape, self.bounds);
        let run_id = self.run_id.clone();
        // Acknowledgements in the order the batches came.
        let acks_out = out_tx.clone();
        tokio::spawn(async move {
            while let Some(rx) = pend_rx.recv().await {
                let ack = rx
                    .await
                    .unwrap_or_else(|_| Err(Status::unavailable("the learner is stopping")));
                let failed = ack.is_err();
                if acks_out.send(ack).await.is_err() || failed {
                    return;
                }
            }
        });
        let mut closing = shared.closing.subscribe();
        tokio::spawn(async move {
            let mut guard: Option<ActorGuard> = None;
            loop {
                let next = tokio::select! {
                    m = inbound.message() => m,
                    // Stopping: read no more; the acknowledgements owed still go out.
                    _ = closing.wait_for(|c| *c) => return,
                };
                let batch = match next {
                    Ok(Some(b)) => b,
                    Ok(None) => return,
                    Err(e) => {
                        tracing::debug!("push stream ended: {e}");
                        // Closed by the ingest budget (idle holding room others wait for): the
                        // actor is told why, after the acknowledgements owed.
                        if e.code() == tonic::Code::ResourceExhausted {
                            let (tx, rx) = tokio::sync::oneshot::channel();
                            let _ = tx.send(Err(e));
                            let _ = pend_tx.send(rx).await;
                        }
                        return;
                    }
                };
                if let Err(why) = validate_batch(&batch, wire_shape(method, shape, bounds)) {
                    // In order: the acknowledgements of the batches before it go out first.
                    let (tx, rx) = tokio::sync::oneshot::channel();
                    let _ = tx.send(Err(Status::invalid_argument(format!(
                        "batch {} of {:?}: {why}",
                        batch.sequence, batch.actor_id
                    ))));
                    let _ = pend_tx.send(rx).await;
                    return;
                }
                // A batch of another run (a spool left from it) is refused, never stored.
                let refusal = if !batch.run_id.is_empty() && batch.run_id != run_id {
                    Some(Status::failed_precondition(format!(
                        "batch {} of {:?} was played for run {}; this learner trains run {}: a \
                         spool left from another run (move it away or give the actor another \
                         --spool)",
                        batch.sequence, batch.actor_id, batch.run_id, run_id
                    )))
                } else if guard.as_ref().is_none_or(|g| g.id != batch.actor_id) {
                    match ActorGuard::claim(
                        shared.clone(),
                        batch.actor_id.clone(),
                        batch.incarnation,
                    ) {
                        Ok(g) => {
                            guard = Some(g);
                            None
                        }
                        Err(s) => Some(s),
                    }
                } else {
                    None
                };
                if let Some(status) = refusal {
                    // In order: the acknowledgements of the batches before it go out first.
                    let (tx, rx) = tokio::sync::oneshot::channel();
                    let _ = tx.send(Err(status));
                    let _ = pend_tx.send(rx).await;
                    return;
                }
                // Room in the actor's share first, then in the writer's budget (a batch larger
                // than either takes all of it).
                let size = prost::Message::encoded_len(&batch).max(1);
                let Some(share) = guard.as_ref().map(|g| g.queue.clone()) else {
                    return;
                };
                let room = tokio::select! {
                    r = async {
                        let own = share
                            .acquire_many_owned(size.min(ACTOR_QUEUE_BYTES) as u32)
                            .await?;
                        let all = budget
                            .clone()
                            .acquire_many_owned(size.min(WRITER_QUEUE_BYTES) as u32)
                            .await?;
                        Ok::<_, tokio::sync::AcquireError>((all, own))
                    } => r,
                    _ = closing.wait_for(|c| *c) => return,
                };
                let Ok(room) = room else { return };
                let (ack_tx, ack_rx) = tokio::sync::oneshot::channel();
                let incoming = Incoming {
                    batch,
                    ack: ack_tx,
                    room,
                };
                if writer.send(incoming).is_err() || pend_tx.send(ack_rx).await.is_err() {
                    let _ = out_tx
                        .send(Err(Status::unavailable("the learner is stopping")))
                        .await;
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out_rx))))
    }

    async fn subscribe_weights(
        &self,
        request: Request<pb::SubscribeWeightsRequest>,
    ) -> Result<Response<WeightsStream>, Status> {
        let req = request.into_inner();
        if req.actor_id.len() > MAX_ACTOR_ID {
            return Err(Status::invalid_argument(format!(
                "actor_id must have at most {MAX_ACTOR_ID} bytes"
            )));
        }
        let mut rx = self.weights.clone();
        let (tx, out) = tokio::sync::mpsc::channel(4);
        // Counted as connected; it carries no incarnation, so it claims none.
        let guard = (!req.actor_id.is_empty())
            .then(|| ActorGuard::claim(self.shared.clone(), req.actor_id.clone(), 0))
            .transpose()?;
        let mut closing = self.shared.closing.subscribe();
        tokio::spawn(async move {
            let _guard = guard;
            let mut have = req.have_version;
            loop {
                let newest = rx.borrow_and_update().clone();
                // Any other version than the subscriber's: after a learner restart the versions
                // go on from its checkpoint and may be lower than what an actor holds.
                if let Some(w) = newest.filter(|w| w.version != have) {
                    for c in chunks(&w) {
                        if tx.send(Ok(c)).await.is_err() {
                            return;
                        }
                    }
                    have = w.version;
                }
                tokio::select! {
                    changed = rx.changed() => if changed.is_err() { return },
                    _ = tx.closed() => return,
                    _ = closing.wait_for(|c| *c) => return,
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out))))
    }

    async fn status(
        &self,
        _request: Request<pb::StatusRequest>,
    ) -> Result<Response<pb::StatusReply>, Status> {
        Ok(Response::new(self.shared.snapshot(&self.weights)))
    }

    async fn describe(
        &self,
        _request: Request<pb::DescribeRequest>,
    ) -> Result<Response<pb::RunDescription>, Status> {
        Ok(Response::new(pb::RunDescription {
            method: self.method.name().into(),
            checkpoint_json: self.meta_json.clone(),
        }))
    }
}
