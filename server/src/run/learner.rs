//! The learner's loop in a run: stores the workers' transition batches and
//! acks them under back-pressure, publishes what it stored (any path: zenoh or
//! gRPC) for the arbiter's ensemble, publishes policy versions and its status,
//! answers policy queries and checkpoints.

use std::time::Duration;

use prost::Message;
use tokio::sync::mpsc;
use ts2c_proto::v1 as pb;

use super::config::TrainConfig;
use super::slots::{SlotLedger, answer_claim};
use crate::error::Result;
use crate::roles::transition::OwnedTransition;
use crate::service::LearnerHandle;
use crate::wire;
use crate::zenoh::Keys;
use crate::zenoh::pubsub::{SAMPLE_QUEUE, decode, publish, subscribe_all, transport};

/// How often the learner publishes its status (and new policies).
pub const STATUS_PERIOD: Duration = Duration::from_millis(100);

/// Stored batches waiting to be published for the arbiter.
pub const STORED_QUEUE: usize = 64;

/// Serves the learner's side of a run until `shutdown` resolves: stores the
/// published transitions and acks them under back-pressure, publishes policy
/// versions and its status, answers policy queries, and checkpoints every
/// `checkpoint_every` updates, when the run finishes and on shutdown.
///
/// # Errors
/// [`crate::ServiceError::Transport`] when a key cannot be declared; checkpoint errors.
///
/// # Cancel safety
/// Not cancel safe: resolve `shutdown` so that the final checkpoint is written.
pub async fn serve_learner(
    session: &zenoh::Session,
    handle: LearnerHandle,
    stored: mpsc::Receiver<Vec<OwnedTransition>>,
    cfg: &TrainConfig,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<()> {
    let keys = Keys::new(&cfg.name);
    let transitions = subscribe_all(session, &keys.transitions(), SAMPLE_QUEUE).await?;
    let policy_queries = session
        .declare_queryable(keys.policy())
        .await
        .map_err(transport("declaring the policy queryable"))?;
    let slot_claims = session
        .declare_queryable(keys.slot_claims())
        .await
        .map_err(transport("declaring the worker slot queryable"))?;
    let slot_tokens = session
        .liveliness()
        .declare_subscriber(keys.slot_tokens())
        .history(true)
        .await
        .map_err(transport("watching the workers' slot tokens"))?;
    let mut ledger = SlotLedger::new(cfg.workers);
    // Stores and acks batches in arrival order on a task of its own, so that a
    // held ack (back-pressure) never delays the status or policy replies.
    let store = {
        let (session, handle, keys) = (session.clone(), handle.clone(), keys.clone());
        tokio::spawn(async move {
            while let Ok(sample) = transitions.recv_async().await {
                if let Err(e) = store_and_ack(&session, &handle, &keys, &sample).await {
                    tracing::warn!(error = %e, "transitions batch not acknowledged");
                }
            }
        })
    };
    let forward = tokio::spawn(forward_stored(session.clone(), cfg.name.clone(), stored));
    let checkpoint_dir = cfg.learner_checkpoint_dir();
    let mut ticker = tokio::time::interval(STATUS_PERIOD);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut tick = LearnerTick {
        published: 0,
        next_checkpoint: cfg.checkpoint_every,
        finished: false,
        updates_needed: cfg.learner_config()?.updates_for(cfg.expected_steps()),
        checkpoint_dir: checkpoint_dir.clone(),
        slots: SlotWatch::new(cfg),
    };
    tokio::pin!(shutdown);
    let result = loop {
        tokio::select! {
            () = &mut shutdown => break Ok(()),
            query = policy_queries.recv_async() => {
                let Ok(query) = query else { break Ok(()) };
                answer_policy(&handle, &query).await;
            }
            query = slot_claims.recv_async() => {
                let Ok(query) = query else { break Ok(()) };
                match handle.status().await {
                    Ok(status) => answer_claim(&mut ledger, &query, &status.stored_by_worker, cfg).await,
                    Err(e) => {
                        let _ = query.reply_err(e.to_reply()).await;
                    }
                }
            }
            token = slot_tokens.recv_async() => {
                let Ok(token) = token else { break Ok(()) };
                if let Some((index, holder)) = keys.parse_slot_token(token.key_expr().as_str()) {
                    let alive = token.kind() == zenoh::sample::SampleKind::Put;
                    ledger.token(index, &holder, alive);
                }
            }
            _ = ticker.tick() => {
                if let Err(e) = tick.run(session, &handle, &keys, cfg).await {
                    break Err(e);
                }
            }
        }
    };
    store.abort();
    forward.abort();
    // Checkpoint on the way out, after an error too (what is stored is still good).
    let saved = handle.checkpoint(&checkpoint_dir).await;
    if saved.is_ok() {
        tracing::info!(dir = %checkpoint_dir.display(), "learner checkpoint at shutdown");
    }
    result.and(saved)
}

/// The learner's periodic work: status, new policies, checkpoints, the end of the run.
struct LearnerTick {
    published: u64,
    next_checkpoint: u64,
    finished: bool,
    /// The updates the run's expected steps call for: done once made (steps
    /// stored past the budget, as remote clients' until their final
    /// evaluation, call for none: [`crate::roles::learner::LearnerConfig::budget_steps`]).
    updates_needed: u64,
    checkpoint_dir: std::path::PathBuf,
    /// Worker slots that stopped storing.
    slots: SlotWatch,
}

impl LearnerTick {
    async fn run(
        &mut self,
        session: &zenoh::Session,
        handle: &LearnerHandle,
        keys: &Keys,
        cfg: &TrainConfig,
    ) -> Result<()> {
        let status = handle.status().await?;
        let mut stats = wire::status::learner_stats(&status, false);
        if stats.policy_version > self.published {
            let (version, bytes) = handle.policy().await?;
            publish(
                session,
                &keys.policy(),
                &wire::status::policy(version, bytes, 0),
            )
            .await?;
            self.published = version;
        }
        if cfg.checkpoint_every > 0 && stats.updates >= self.next_checkpoint {
            self.next_checkpoint = stats.updates + cfg.checkpoint_every;
            handle.checkpoint(&self.checkpoint_dir).await?;
            tracing::info!(updates = stats.updates, dir = %self.checkpoint_dir.display(), "learner checkpoint");
        }
        let given_up = self.slots.watch(&status.stored_by_worker, cfg);
        let expected = cfg.expected_steps().saturating_sub(given_up);
        let updates_needed = if given_up > 0 {
            cfg.learner_config()?.updates_for(expected)
        } else {
            self.updates_needed
        };
        if !self.finished && stats.env_steps >= expected && stats.updates >= updates_needed {
            self.finished = true;
            handle.checkpoint(&self.checkpoint_dir).await?;
            tracing::info!(
                env_steps = stats.env_steps,
                updates = stats.updates,
                "run finished"
            );
        }
        stats.finished = self.finished;
        publish(session, &keys.learner_status(), &stats).await
    }
}

/// Watches each worker slot's stored steps: a slot that stores nothing for
/// `worker_timeout_s` before its share is in is reported, again every
/// `worker_timeout_s` while it stays away; with `on_missing_worker = "finish"`
/// the rest of its share is given up, so the run finishes without it.
struct SlotWatch {
    /// Per slot: stored steps last seen and when they last moved.
    seen: Vec<(u64, std::time::Instant)>,
    /// Per slot: when it was last reported missing.
    reported: Vec<Option<std::time::Instant>>,
    /// Per slot: the steps of its share given up (`finish`).
    given_up: Vec<u64>,
}

impl SlotWatch {
    fn new(cfg: &TrainConfig) -> Self {
        let now = std::time::Instant::now();
        Self {
            seen: vec![(0, now); cfg.workers],
            reported: vec![None; cfg.workers],
            given_up: vec![0; cfg.workers],
        }
    }

    /// Updates the slots from `stored_by_worker`; returns the steps given up so far.
    fn watch(
        &mut self,
        stored_by_worker: &std::collections::BTreeMap<String, u64>,
        cfg: &TrainConfig,
    ) -> u64 {
        if cfg.worker_timeout_s <= 0.0 {
            return 0;
        }
        let timeout = Duration::from_secs_f64(cfg.worker_timeout_s);
        let now = std::time::Instant::now();
        let share = cfg.worker_steps();
        for (index, (last, since)) in self.seen.iter_mut().enumerate() {
            let stored = super::config::stored_from_slot(stored_by_worker, index);
            if stored != *last {
                (*last, *since) = (stored, now);
                if self.given_up[index] > 0 {
                    // Back after all: it stores the rest of its share again.
                    self.given_up[index] = 0;
                    tracing::warn!(worker = index, stored, "a worker given up on is back");
                }
                continue;
            }
            let away = now.duration_since(*since);
            let due = self.reported[index].is_none_or(|at| now.duration_since(at) >= timeout);
            if stored >= share || away < timeout || !due {
                continue;
            }
            self.reported[index] = Some(now);
            match cfg.on_missing_worker {
                super::config::MissingWorker::Wait => tracing::warn!(
                    worker = index,
                    stored,
                    share,
                    away_s = away.as_secs(),
                    "worker slot {index} has stored nothing for {} s ({stored} of its {share} \
                     steps); the run waits for it (start `ts2c worker --index {index}` or \
                     `--index auto`, or set on_missing_worker = \"finish\")",
                    away.as_secs()
                ),
                super::config::MissingWorker::Finish => {
                    self.given_up[index] = share - stored;
                    tracing::warn!(
                        worker = index,
                        stored,
                        share,
                        "worker slot {index} has stored nothing for {} s ({stored} of its \
                         {share} steps); the run finishes without the other {} \
                         (on_missing_worker = \"finish\")",
                        away.as_secs(),
                        share - stored
                    );
                }
            }
        }
        self.given_up.iter().sum()
    }
}

async fn store_and_ack(
    session: &zenoh::Session,
    handle: &LearnerHandle,
    keys: &Keys,
    sample: &zenoh::sample::Sample,
) -> Result<()> {
    let req: pb::PushTransitionsRequest = decode(sample, "PushTransitionsRequest")?;
    // The worker id names the ack key: it must be a valid one (and every item's).
    wire::check_worker_id(&req.worker_id)?;
    let pushed = match wire::transitions::checked(&req, handle) {
        Ok(batch) => handle.push(batch).await,
        Err(e) => Err(e),
    };
    let ack = match pushed {
        Ok(r) => pb::TransitionsAck {
            worker_id: req.worker_id.clone(),
            batch: req.batch,
            accepted: r.accepted,
            duplicates: r.duplicates,
            error: String::new(),
        },
        // A refusal is final: say so. A busy or stopping learner acks nothing,
        // and the worker publishes the batch again.
        Err(e) if e.is_refusal() => pb::TransitionsAck {
            worker_id: req.worker_id.clone(),
            batch: req.batch,
            error: e.to_string(),
            ..Default::default()
        },
        Err(e) => return Err(e),
    };
    publish(session, &keys.acks(&req.worker_id), &ack).await
}

/// Answers one policy query with the current policy (its bytes only when newer
/// than the query's `newer_than`).
async fn answer_policy(handle: &LearnerHandle, query: &zenoh::query::Query) {
    let newer_than = query
        .payload()
        .and_then(|p| pb::GetPolicyRequest::decode(&*p.to_bytes()).ok())
        .map_or(0, |r| r.newer_than);
    let sent = match handle.policy().await {
        Ok((version, bytes)) => {
            let policy = wire::status::policy(version, bytes, newer_than);
            query
                .reply(query.key_expr().clone(), policy.encode_to_vec())
                .await
        }
        Err(e) => query.reply_err(e.to_reply()).await,
    };
    if let Err(e) = sent {
        tracing::debug!(error = %e, "policy reply not delivered");
    }
}

/// Publishes every batch the learner stored on `ts2c/<run>/stored`, in order.
async fn forward_stored(
    session: zenoh::Session,
    run: String,
    mut stored: mpsc::Receiver<Vec<OwnedTransition>>,
) {
    let key = Keys::new(&run).stored();
    while let Some(batch) = stored.recv().await {
        let req = wire::transitions::push_request(&run, "", &batch);
        if let Err(e) = publish(&session, &key, &req).await {
            tracing::warn!(error = %e, "stored transitions not published for the arbiter");
        }
    }
}
