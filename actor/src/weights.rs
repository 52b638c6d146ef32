//! The link for weights: a subscription that keeps the newest broadcast policy, reconnecting with backoff.

use super::*;

/// Keeps `newest` at the learner's newest weights, reconnecting as needed.
pub(crate) async fn follow_weights(
    mut client: LearnerClient,
    id: String,
    newest: Arc<Mutex<Option<Arc<Weights>>>>,
    stop: Arc<AtomicBool>,
) {
    let mut backoff = Backoff::new();
    while !stop.load(Ordering::SeqCst) {
        let have = newest
            .lock()
            .ok()
            .and_then(|w| w.as_ref().map(|w| w.version))
            .unwrap_or(0);
        let req = pb::SubscribeWeightsRequest {
            actor_id: id.clone(),
            have_version: have,
        };
        match client.subscribe_weights(req).await {
            Ok(s) => {
                backoff.reset();
                let mut s = s.into_inner();
                let mut re = Reassembler::default();
                while let Ok(Some(chunk)) = s.message().await {
                    match re.push(chunk) {
                        Ok(Some(w)) => {
                            if let Ok(mut n) = newest.lock() {
                                *n = Some(Arc::new(w));
                            }
                        }
                        Ok(None) => {}
                        Err(e) => tracing::warn!("weights: {e}"),
                    }
                }
            }
            // The learner's subscriptions are all taken (`HEXGAIT_MAX_SUBSCRIPTIONS`): said
            // once a try, as it lasts until one closes.
            Err(e) if e.code() == tonic::Code::ResourceExhausted => {
                tracing::warn!("SubscribeWeights: {}; trying again", e.message())
            }
            Err(e) => tracing::debug!("SubscribeWeights: {e}"),
        }
        backoff.wait().await;
    }
}
