//! The roles of a run and the zenoh keys that connect them:
//!
//! - `ts2c/<run>/decide`: the arbiter's queryable (one query per worker step);
//! - `ts2c/<run>/transitions`: workers publish completed transitions; the
//!   learner stores them (and acks each batch on `ts2c/<run>/acks/<worker>`),
//!   the arbiter trains its ensemble on them during warmup;
//! - `ts2c/<run>/policy`: the learner publishes each new policy version and
//!   answers queries for the current one (late workers);
//! - `ts2c/<run>/metrics`: workers publish episodes and counters, the
//!   evaluator publishes test scores; the recorder writes them down;
//! - `ts2c/<run>/status/learner`: the learner's counters, published every
//!   [`STATUS_PERIOD`]; `finished` tells every role the run is over.
//!
//! The same loops run in one process on one session (`ts2c train`) and in
//! separate processes (`ts2c arbiter|learner|worker`). Payloads are the
//! prost-encoded `ts2c.v1` messages, published with congestion control
//! `Block` so that nothing is dropped under load.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use prost::Message;
use ts2c_proto::v1 as pb;
use zenoh::qos::CongestionControl;

use crate::config::TrainConfig;
use crate::error::{Result, ServiceError};
use crate::learner_service::LearnerHandle;
use crate::service::ArbiterHandle;
use crate::zenoh_io::{self, DecideClient};

/// How often the learner publishes its status (and new policies).
pub const STATUS_PERIOD: Duration = Duration::from_millis(100);
/// Transition batches a worker may have published without an ack.
pub const MAX_UNACKED_BATCHES: usize = 4;
/// Longest wait between re-publications of unacked batches (the first wait is
/// the config's `resend_after_s`; each silent wait doubles it).
pub const MAX_RESEND_AFTER: Duration = Duration::from_secs(300);
/// How long a role waits for its peers to appear (the arbiter's decide, the learner's policy).
pub const PEER_WAIT: Duration = Duration::from_secs(120);
/// How often the arbiter checkpoints its ensemble and counters.
pub const ARBITER_CHECKPOINT_PERIOD: Duration = Duration::from_secs(60);
/// Workers whose batch numbers the arbiter remembers (to skip re-published batches).
const MAX_TRACKED_WORKERS: usize = 4096;

/// The zenoh keys of one run.
#[derive(Clone, Debug)]
pub struct Keys {
    run: String,
}

impl Keys {
    /// The keys of run `run`.
    pub fn new(run: &str) -> Self {
        Self { run: run.into() }
    }
    /// Transitions published by workers.
    pub fn transitions(&self) -> String {
        format!("ts2c/{}/transitions", self.run)
    }
    /// The learner's acks to `worker`.
    pub fn acks(&self, worker: &str) -> String {
        format!("ts2c/{}/acks/{worker}", self.run)
    }
    /// Policy versions (put) and the current policy (queryable).
    pub fn policy(&self) -> String {
        format!("ts2c/{}/policy", self.run)
    }
    /// Episodes, worker counters and evaluations.
    pub fn metrics(&self) -> String {
        format!("ts2c/{}/metrics", self.run)
    }
    /// The learner's status.
    pub fn learner_status(&self) -> String {
        format!("ts2c/{}/status/learner", self.run)
    }
}

fn transport(what: &str) -> impl FnOnce(zenoh::Error) -> ServiceError + '_ {
    move |e| ServiceError::Transport(format!("{what}: {e}"))
}

/// Publishes `msg` on `key`, blocking (not dropping) when the network is congested.
///
/// # Errors
/// [`ServiceError::Transport`] when the session refuses the put.
pub async fn publish(session: &zenoh::Session, key: &str, msg: &impl Message) -> Result<()> {
    put_bytes(session, key, msg.encode_to_vec().into()).await
}

/// Puts `bytes` on `key`, blocking (not dropping) when the network is congested.
async fn put_bytes(session: &zenoh::Session, key: &str, bytes: zenoh::bytes::ZBytes) -> Result<()> {
    session
        .put(key, bytes)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(transport(key))
}

/// A subscriber that keeps only the newest sample on `key` (status, policy versions).
///
/// # Errors
/// [`ServiceError::Transport`] when the subscriber cannot be declared.
pub async fn subscribe_latest(
    session: &zenoh::Session,
    key: &str,
) -> Result<zenoh::pubsub::Subscriber<zenoh::handlers::RingChannelHandler<zenoh::sample::Sample>>> {
    session
        .declare_subscriber(key)
        .with(zenoh::handlers::RingChannel::new(1))
        .await
        .map_err(transport(key))
}

/// A subscriber that queues every sample on `key`, in order, up to `depth`
/// (a full queue makes publishers wait: nothing is dropped).
///
/// # Errors
/// [`ServiceError::Transport`] when the subscriber cannot be declared.
pub async fn subscribe_all(
    session: &zenoh::Session,
    key: &str,
    depth: usize,
) -> Result<zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>> {
    session
        .declare_subscriber(key)
        .with(zenoh::handlers::FifoChannel::new(depth))
        .await
        .map_err(transport(key))
}

/// Queue depth of subscribers that must see every sample.
pub const QUEUE_DEPTH: usize = 256;

pub(crate) fn decode<M: Message + Default>(
    sample: &zenoh::sample::Sample,
    what: &str,
) -> Result<M> {
    M::decode(&*sample.payload().to_bytes())
        .map_err(|e| ServiceError::InvalidArgument(format!("not a {what}: {e}")))
}

/// Serves the arbiter's side of a run: the decide queryable and, during
/// warmup, the ensemble's training transitions; checkpoints the arbiter into
/// `checkpoint_dir` every [`ARBITER_CHECKPOINT_PERIOD`] and on the way out;
/// returns when `shutdown` resolves or the learner reports the run finished.
///
/// # Errors
/// [`ServiceError::Transport`] when a key cannot be declared; checkpoint errors.
///
/// # Cancel safety
/// Not cancel safe: resolve `shutdown` to undeclare cleanly and checkpoint.
pub async fn serve_arbiter(
    session: &zenoh::Session,
    handle: ArbiterHandle,
    checkpoint_dir: &std::path::Path,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<()> {
    let keys = Keys::new(handle.run_id());
    let transitions = subscribe_all(session, &keys.transitions(), QUEUE_DEPTH).await?;
    let status = subscribe_latest(session, &keys.learner_status()).await?;
    let mut observed_batches: std::collections::HashMap<String, u64> = Default::default();
    let (stop_decide, decide_stopped) = tokio::sync::oneshot::channel::<()>();
    let decide = zenoh_io::serve_decide(session, handle.clone(), async {
        let _ = decide_stopped.await;
    });
    tokio::pin!(decide, shutdown);
    let mut checkpoints = tokio::time::interval(ARBITER_CHECKPOINT_PERIOD);
    checkpoints.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    checkpoints.reset();
    let result = loop {
        tokio::select! {
            r = &mut decide => break r,
            () = &mut shutdown => break Ok(()),
            _ = checkpoints.tick() => {
                if let Err(e) = handle.checkpoint(checkpoint_dir).await {
                    break Err(e);
                }
            }
            sample = transitions.recv_async() => {
                let Ok(sample) = sample else { break Ok(()) };
                // After warmup the ensemble no longer learns: nothing to decode or queue.
                if !handle.ensemble_learning() {
                    continue;
                }
                let observed = match decode::<pb::PushTransitionsRequest>(&sample, "PushTransitionsRequest") {
                    // A batch published again (its ack went missing) was already observed.
                    Ok(req) if observed_batches.get(&req.worker_id).is_some_and(|&b| req.batch <= b) => Ok(()),
                    Ok(req) => {
                        if observed_batches.len() < MAX_TRACKED_WORKERS || observed_batches.contains_key(&req.worker_id) {
                            observed_batches.insert(req.worker_id.clone(), req.batch);
                        }
                        handle.observe_wire(&req).await
                    }
                    Err(e) => Err(e),
                };
                if let Err(e) = observed {
                    tracing::warn!(error = %e, "transitions not observed by the arbiter");
                }
            }
            sample = status.recv_async() => {
                let Ok(sample) = sample else { break Ok(()) };
                if decode::<pb::LearnerStats>(&sample, "LearnerStats").is_ok_and(|s| s.finished) {
                    tracing::info!("the learner reports the run finished");
                    break Ok(());
                }
            }
        }
    };
    let _ = stop_decide.send(());
    decide.await?;
    let saved = handle.checkpoint(checkpoint_dir).await;
    if saved.is_ok() {
        tracing::info!(dir = %checkpoint_dir.display(), "arbiter checkpoint");
    }
    result.and(saved)
}

/// Serves the learner's side of a run until `shutdown` resolves: stores the
/// published transitions and acks them under back-pressure, publishes policy
/// versions and its status, answers policy queries, and checkpoints every
/// `checkpoint_every` updates, when the run finishes and on shutdown.
///
/// # Errors
/// [`ServiceError::Transport`] when a key cannot be declared; checkpoint errors.
///
/// # Cancel safety
/// Not cancel safe: resolve `shutdown` so that the final checkpoint is written.
pub async fn serve_learner(
    session: &zenoh::Session,
    handle: LearnerHandle,
    cfg: &TrainConfig,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<()> {
    let keys = Keys::new(&cfg.name);
    let transitions = subscribe_all(session, &keys.transitions(), QUEUE_DEPTH).await?;
    let policy_queries = session
        .declare_queryable(keys.policy())
        .await
        .map_err(transport("declaring the policy queryable"))?;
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
    let checkpoint_dir = cfg.learner_checkpoint_dir();
    let mut ticker = tokio::time::interval(STATUS_PERIOD);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut tick = LearnerTick {
        published: 0,
        next_checkpoint: cfg.checkpoint_every,
        finished: false,
        checkpoint_dir: checkpoint_dir.clone(),
    };
    tokio::pin!(shutdown);
    let result = loop {
        tokio::select! {
            () = &mut shutdown => break Ok(()),
            query = policy_queries.recv_async() => {
                let Ok(query) = query else { break Ok(()) };
                let newer_than = query
                    .payload()
                    .and_then(|p| pb::GetPolicyRequest::decode(&*p.to_bytes()).ok())
                    .map_or(0, |r| r.newer_than);
                let sent = match handle.policy(newer_than).await {
                    Ok(p) => query.reply(query.key_expr().clone(), p.encode_to_vec()).await,
                    Err(e) => query.reply_err(e.to_string()).await,
                };
                if let Err(e) = sent {
                    tracing::debug!(error = %e, "policy reply not delivered");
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
    checkpoint_dir: std::path::PathBuf,
}

impl LearnerTick {
    async fn run(
        &mut self,
        session: &zenoh::Session,
        handle: &LearnerHandle,
        keys: &Keys,
        cfg: &TrainConfig,
    ) -> Result<()> {
        let mut stats = handle.stats().await?;
        if stats.policy_version > self.published {
            let policy = handle.policy(self.published).await?;
            publish(session, &keys.policy(), &policy).await?;
            self.published = policy.version;
        }
        if cfg.checkpoint_every > 0 && stats.updates >= self.next_checkpoint {
            self.next_checkpoint = stats.updates + cfg.checkpoint_every;
            handle.checkpoint(&self.checkpoint_dir).await?;
            tracing::info!(updates = stats.updates, dir = %self.checkpoint_dir.display(), "learner checkpoint");
        }
        if !self.finished && stats.env_steps >= cfg.expected_steps() && stats.updates_owed == 0 {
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

async fn store_and_ack(
    session: &zenoh::Session,
    handle: &LearnerHandle,
    keys: &Keys,
    sample: &zenoh::sample::Sample,
) -> Result<()> {
    let req: pb::PushTransitionsRequest = decode(sample, "PushTransitionsRequest")?;
    if req.worker_id.is_empty() {
        return Err(ServiceError::InvalidArgument(
            "a published batch must name its worker_id".into(),
        ));
    }
    let ack = match handle.push(&req).await {
        Ok(r) => pb::TransitionsAck {
            worker_id: req.worker_id.clone(),
            batch: req.batch,
            accepted: r.accepted,
            duplicates: r.duplicates,
            error: String::new(),
        },
        // A refusal is final: say so. A busy or stopping learner acks nothing,
        // and the worker publishes the batch again.
        Err(
            e @ (ServiceError::InvalidArgument(_)
            | ServiceError::ResourceExhausted(_)
            | ServiceError::NotFound(_)),
        ) => pb::TransitionsAck {
            worker_id: req.worker_id.clone(),
            batch: req.batch,
            error: e.to_string(),
            ..Default::default()
        },
        Err(e) => return Err(e),
    };
    publish(session, &keys.acks(&req.worker_id), &ack).await
}

/// Asks the learner for its current policy until one answers (at most [`PEER_WAIT`]).
///
/// # Errors
/// [`ServiceError::Unavailable`] when no learner answers in time.
pub async fn fetch_policy(session: &zenoh::Session, keys: &Keys) -> Result<pb::Policy> {
    let deadline = Instant::now() + PEER_WAIT;
    let req = pb::GetPolicyRequest::default().encode_to_vec();
    loop {
        let replies = session
            .get(keys.policy())
            .payload(req.clone())
            .timeout(Duration::from_secs(5))
            .await
            .map_err(transport("policy query"))?;
        if let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => return decode(sample, "Policy"),
                Err(e) => tracing::warn!(
                    error = %e.payload().try_to_string().unwrap_or_default(),
                    "policy query refused"
                ),
            }
        }
        if Instant::now() > deadline {
            return Err(ServiceError::Unavailable(format!(
                "no learner answered on {} within {PEER_WAIT:?}",
                keys.policy()
            )));
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// What a worker did, as it reports it on `ts2c/<run>/metrics` (kind "worker").
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct WorkerCounters {
    /// Env steps.
    pub steps: u64,
    /// Env steps decided after warmup.
    pub steps_after_warmup: u64,
    /// Teacher takeovers after warmup.
    pub takeovers_after_warmup: u64,
    /// The arbiter's ensemble updates, as of the last decision.
    pub ensemble_updates: u64,
    /// Policy version the worker acts with.
    pub policy_version: u64,
    /// Transition batches re-published after a missing ack.
    pub resent: u64,
    /// The worker has run its share and every batch is acknowledged.
    pub done: bool,
}

impl WorkerCounters {
    fn to_metrics(self, run: &str, source: &str) -> pb::Metrics {
        let values = [
            ("steps", self.steps as f64),
            ("steps_after_warmup", self.steps_after_warmup as f64),
            ("takeovers_after_warmup", self.takeovers_after_warmup as f64),
            ("ensemble_updates", self.ensemble_updates as f64),
            ("policy_version", self.policy_version as f64),
            ("resent", self.resent as f64),
            ("done", f64::from(u8::from(self.done))),
        ];
        pb::Metrics {
            run_id: run.into(),
            source: source.into(),
            step: self.steps,
            values: values.into_iter().map(|(k, v)| (k.into(), v)).collect(),
            kind: "worker".into(),
        }
    }

    /// Reads counters back from a "worker" metrics message.
    pub fn from_metrics(m: &pb::Metrics) -> Self {
        let v = |k: &str| m.values.get(k).copied().unwrap_or(0.0) as u64;
        Self {
            steps: v("steps"),
            steps_after_warmup: v("steps_after_warmup"),
            takeovers_after_warmup: v("takeovers_after_warmup"),
            ensemble_updates: v("ensemble_updates"),
            policy_version: v("policy_version"),
            resent: v("resent"),
            done: v("done") == 1,
        }
    }
}

/// A worker's published, not yet acknowledged transition batches.
struct Outbox {
    key: String,
    next_batch: u64,
    unacked: VecDeque<(u64, zenoh::bytes::ZBytes)>,
    first_resend_after: Duration,
    resend_after: Duration,
    resent: u64,
}

impl Outbox {
    async fn publish(
        &mut self,
        session: &zenoh::Session,
        mut req: pb::PushTransitionsRequest,
    ) -> Result<()> {
        req.batch = self.next_batch;
        self.next_batch += 1;
        let bytes: zenoh::bytes::ZBytes = req.encode_to_vec().into();
        put_bytes(session, &self.key, bytes.clone()).await?;
        self.unacked.push_back((req.batch, bytes));
        Ok(())
    }

    /// Waits for acks until at most `max_unacked` batches are outstanding,
    /// re-publishing them when the learner stays silent.
    async fn drain_to(
        &mut self,
        session: &zenoh::Session,
        acks: &zenoh::pubsub::Subscriber<
            zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>,
        >,
        max_unacked: usize,
    ) -> Result<()> {
        while self.unacked.len() > max_unacked {
            match tokio::time::timeout(self.resend_after, acks.recv_async()).await {
                Ok(Ok(sample)) => {
                    let ack: pb::TransitionsAck = match decode(&sample, "TransitionsAck") {
                        Ok(ack) => ack,
                        Err(e) => {
                            tracing::warn!(error = %e, "ignoring a malformed ack");
                            continue;
                        }
                    };
                    if !ack.error.is_empty() {
                        return Err(ServiceError::InvalidArgument(format!(
                            "the learner refused batch {}: {}",
                            ack.batch, ack.error
                        )));
                    }
                    self.unacked.retain(|(b, _)| *b != ack.batch);
                    self.resend_after = self.first_resend_after;
                }
                Ok(Err(_)) => {
                    return Err(ServiceError::Unavailable("ack subscriber closed".into()));
                }
                Err(_) => {
                    tracing::warn!(
                        batches = self.unacked.len(),
                        waited = ?self.resend_after,
                        "no ack from the learner; publishing the unacked batches again"
                    );
                    for (_, bytes) in &self.unacked {
                        put_bytes(session, &self.key, bytes.clone()).await?;
                        self.resent += 1;
                    }
                    self.resend_after =
                        (self.resend_after * 2).min(MAX_RESEND_AFTER.max(self.first_resend_after));
                }
            }
        }
        Ok(())
    }
}

/// Runs worker number `index` of `cfg` over `session` for its share of the
/// run's steps: waits for the learner's policy and the arbiter, then per step
/// proposes, decides, steps and publishes; ends by completing its last
/// transitions and waiting until every batch is acknowledged.
///
/// # Errors
/// Config errors; [`ServiceError::Unavailable`] when a peer does not appear;
/// a refused decide or batch (a bug: the worker only sends what it produced).
///
/// # Cancel safety
/// Cancelling stops the worker; unacknowledged transitions are lost with it
/// (the learner drops nothing it acknowledged).
#[tracing::instrument(skip_all, fields(run = %cfg.name, worker = index))]
pub async fn run_worker(
    session: &zenoh::Session,
    cfg: &TrainConfig,
    index: usize,
) -> Result<WorkerCounters> {
    let keys = Keys::new(&cfg.name);
    let policies = subscribe_latest(session, &keys.policy()).await?;
    let status = subscribe_latest(session, &keys.learner_status()).await?;
    let initial = fetch_policy(session, &keys).await?;
    let mut worker = cfg.worker(index, &initial)?;
    let source = worker.worker_id().to_string();
    let acks = subscribe_all(session, &keys.acks(&source), QUEUE_DEPTH).await?;
    let decide = DecideClient::new(session.clone(), &cfg.name, crate::config::ARBITER_TIMEOUT);
    let resend_after = Duration::from_secs_f64(cfg.resend_after_s.max(0.001));
    let mut outbox = Outbox {
        key: keys.transitions(),
        next_batch: 0,
        unacked: VecDeque::new(),
        first_resend_after: resend_after,
        resend_after,
        resent: 0,
    };
    let mut counters = WorkerCounters {
        policy_version: worker.policy_version(),
        ..WorkerCounters::default()
    };
    let n = worker.num_envs() as u64;
    let budget = cfg.worker_steps();
    let mut learner_finished = false;
    while counters.steps < budget {
        if let Ok(Some(sample)) = status.try_recv()
            && decode::<pb::LearnerStats>(&sample, "LearnerStats").is_ok_and(|s| s.finished)
        {
            tracing::info!(
                steps = counters.steps,
                "the learner has the run's steps; stopping"
            );
            learner_finished = true;
            break;
        }
        let req = worker.propose();
        let resp = decide_with_backoff(&decide, &req).await?;
        let out = worker.apply(&req, &resp)?;
        counters.steps += n;
        counters.ensemble_updates = resp.ensemble_updates;
        if !resp.warmup {
            counters.steps_after_warmup += n;
            counters.takeovers_after_warmup += out.takeovers as u64;
        }
        if !out.transitions.is_empty() {
            outbox
                .publish(session, push_request(cfg, &source, &out.transitions))
                .await?;
        }
        for e in &out.episodes {
            publish(
                session,
                &keys.metrics(),
                &episode_metrics(cfg, &source, counters.steps, e),
            )
            .await?;
        }
        if let Ok(Some(sample)) = policies.try_recv() {
            match decode::<pb::Policy>(&sample, "Policy").and_then(|p| worker.set_policy(&p)) {
                Ok(()) => counters.policy_version = worker.policy_version(),
                Err(e) => tracing::warn!(error = %e, "published policy not used"),
            }
        }
        outbox.drain_to(session, &acks, MAX_UNACKED_BATCHES).await?;
        if counters.steps.is_multiple_of(n * 50) {
            counters.resent = outbox.resent;
            publish(
                session,
                &keys.metrics(),
                &counters.to_metrics(&cfg.name, &source),
            )
            .await?;
        }
    }
    if !learner_finished {
        // The last step's transitions wait for takeover(s'): one more decision completes them.
        let req = worker.propose();
        let resp = decide_with_backoff(&decide, &req).await?;
        let last = worker.finish(&resp)?;
        if !last.is_empty() {
            outbox
                .publish(session, push_request(cfg, &source, &last))
                .await?;
        }
        outbox.drain_to(session, &acks, 0).await?;
    }
    counters.resent = outbox.resent;
    counters.done = true;
    publish(
        session,
        &keys.metrics(),
        &counters.to_metrics(&cfg.name, &source),
    )
    .await?;
    Ok(counters)
}

/// Decides `req`, retrying with backoff (100 ms doubling to 5 s, for at most
/// [`PEER_WAIT`]) while no arbiter answers or its queue is full: a restarted or
/// busy arbiter does not stop the worker.
async fn decide_with_backoff(
    decide: &DecideClient,
    req: &pb::DecideRequest,
) -> Result<pb::DecideResponse> {
    let deadline = Instant::now() + PEER_WAIT;
    let mut wait = Duration::from_millis(100);
    loop {
        match decide.decide(req).await {
            Err(
                e @ (ServiceError::Unavailable(_)
                | ServiceError::Transport(_)
                | ServiceError::DeadlineExceeded(_)
                | ServiceError::ResourceExhausted(_)),
            ) if Instant::now() < deadline => {
                tracing::warn!(error = %e, retry_in = ?wait, "no decision; retrying");
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(Duration::from_secs(5));
            }
            other => return other,
        }
    }
}

fn push_request(
    cfg: &TrainConfig,
    worker: &str,
    transitions: &[crate::learner::OwnedTransition],
) -> pb::PushTransitionsRequest {
    pb::PushTransitionsRequest {
        run_id: cfg.name.clone(),
        transitions: crate::convert::transitions_to_wire(transitions),
        worker_id: worker.into(),
        batch: 0,
    }
}

fn episode_metrics(
    cfg: &TrainConfig,
    source: &str,
    step: u64,
    e: &crate::worker::EpisodeStats,
) -> pb::Metrics {
    let values = [
        ("reward", e.reward),
        ("cost", e.cost),
        ("length", e.length as f64),
        ("takeover_rate", e.takeover_rate),
    ];
    pb::Metrics {
        run_id: cfg.name.clone(),
        source: source.into(),
        step,
        values: values.into_iter().map(|(k, v)| (k.into(), v)).collect(),
        kind: "episode".into(),
    }
}
