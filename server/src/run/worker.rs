//! A simulator worker's loop in a run: per step it proposes the student's
//! actions, asks the arbiter over `ts2c/<run>/decide`, steps its envs and
//! publishes the completed transitions through its outbox; it takes new
//! policies as the learner publishes them and stops at its share of the steps
//! or when the learner reports the run finished.

use std::time::{Duration, Instant};

use ts2c_proto::v1 as pb;

use super::config::{ARBITER_TIMEOUT, TrainConfig, stored_from_slot};
use super::scene_feed::SceneFeed;
use crate::error::{Result, ServiceError};
use crate::roles::arbiter::DecideQuery;
use crate::roles::worker::{StepOutput, Worker, WorkerCounters};
use crate::service::DecideOutcome;
use crate::wire;
use crate::zenoh::outbox::{MAX_UNACKED_BATCHES, Outbox};
use crate::zenoh::pubsub::{
    AllSubscriber, LatestSubscriber, PEER_WAIT, SAMPLE_QUEUE, decode, fetch_policy, publish,
    subscribe_all, subscribe_latest,
};
use crate::zenoh::{DecideClient, Keys};

/// A worker reports its counters every this many steps of its batch.
const REPORT_EVERY_STEPS: u64 = 50;

/// Tries of one decision before a worker gives up, however long they took.
const DECIDE_TRIES: u32 = 5;

/// Runs worker number `index` of `cfg` over `session` for its share of the
/// run's steps (the caller holds the slot's token): waits for the learner's
/// policy and the arbiter, then per step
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
    let mut run = WorkerRun::start(session, cfg, index).await?;
    // A restarted worker (a resumed run, a crash) takes only the rest of its slot's share,
    // and nothing of a run the learner has finished meanwhile.
    let first = run.first_status().await?;
    if first.finished {
        tracing::info!("the learner has the run's steps already; stepping nothing");
        return run.report_done().await;
    }
    let stored = stored_from_slot(&first.stored_by_worker, index);
    let budget = cfg.worker_steps().saturating_sub(stored);
    if stored > 0 {
        tracing::info!(
            stored,
            budget,
            "the learner holds earlier transitions of this worker slot"
        );
    }
    while run.counters.steps < budget {
        if let Some(why) = run.told_to_stop(index) {
            tracing::info!(steps = run.counters.steps, "{why}; stopping");
            return run.report_done().await;
        }
        run.step().await?;
    }
    run.complete_last().await?;
    run.report_done().await
}

/// A worker with its keys, subscriptions and outbox.
struct WorkerRun<'a> {
    session: &'a zenoh::Session,
    cfg: &'a TrainConfig,
    keys: Keys,
    worker: Worker,
    source: String,
    decide: DecideClient,
    outbox: Outbox,
    acks: AllSubscriber,
    policies: LatestSubscriber,
    status: LatestSubscriber,
    counters: WorkerCounters,
    scenes: SceneFeed,
}

impl<'a> WorkerRun<'a> {
    /// Subscribes, fetches the learner's policy and builds worker `index`.
    async fn start(
        session: &'a zenoh::Session,
        cfg: &'a TrainConfig,
        index: usize,
    ) -> Result<Self> {
        let keys = Keys::new(&cfg.name);
        let policies = subscribe_latest(session, &keys.policy()).await?;
        let status = subscribe_latest(session, &keys.learner_status()).await?;
        let initial = fetch_policy(session, &keys).await?;
        let worker = cfg.worker(
            index,
            wire::status::decode_policy(&initial)?,
            initial.version,
        )?;
        let source = worker.worker_id().to_string();
        let acks = subscribe_all(session, &keys.acks(&source), SAMPLE_QUEUE).await?;
        let scenes = SceneFeed::start(session, &keys, index, worker.num_envs()).await?;
        let resend_after = Duration::from_secs_f64(cfg.resend_after_s.max(0.001));
        Ok(Self {
            decide: DecideClient::new(session.clone(), &cfg.name, ARBITER_TIMEOUT),
            outbox: Outbox::new(keys.transitions(), resend_after),
            counters: WorkerCounters {
                policy_version: worker.policy_version(),
                ..WorkerCounters::default()
            },
            session,
            cfg,
            keys,
            worker,
            source,
            acks,
            policies,
            status,
            scenes,
        })
    }

    /// The learner's first status: what it holds from earlier workers of this
    /// worker's slot (ids `worker-<index>-<incarnation>`), and whether it is done.
    async fn first_status(&self) -> Result<pb::LearnerStats> {
        let sample = tokio::time::timeout(PEER_WAIT, self.status.recv_async())
            .await
            .map_err(|_| {
                ServiceError::Unavailable(format!(
                    "no learner status on {} within {PEER_WAIT:?}",
                    self.keys.learner_status()
                ))
            })?
            .map_err(|e| ServiceError::Transport(format!("learner status: {e}")))?;
        decode(&sample, "LearnerStats")
    }

    /// Why the learner's newest status stops this worker, if it does: the run
    /// is finished, or slot `index`'s share is stored already (another worker
    /// ran as this slot too: a spare that took it up while this one was cut off).
    fn told_to_stop(&self, index: usize) -> Option<&'static str> {
        let sample = self.status.try_recv().ok()??;
        let stats = decode::<pb::LearnerStats>(&sample, "LearnerStats").ok()?;
        if stats.finished {
            return Some("the learner has the run's steps");
        }
        (stored_from_slot(&stats.stored_by_worker, index) >= self.cfg.worker_steps())
            .then_some("the learner has this slot's share (another worker ran as it too)")
    }

    /// One step of the whole batch: decide, step, publish, take a new policy.
    async fn step(&mut self) -> Result<()> {
        let query = self.worker.propose();
        let outcome = self.decide(&query).await?;
        let out = self.worker.apply(&query, &outcome.decisions)?;
        let n = self.worker.num_envs() as u64;
        self.counters.note_decisions(
            &outcome.decisions,
            outcome.ensemble_updates,
            outcome.thresholds,
        );
        self.counters.note_steps(&out.steps);
        self.publish(&out).await?;
        self.scenes
            .publish(
                self.session,
                &self.worker,
                &query,
                &outcome.decisions,
                outcome.thresholds,
                &out.ended,
            )
            .await?;
        self.take_new_policy();
        self.outbox
            .drain_to(self.session, &self.acks, MAX_UNACKED_BATCHES)
            .await?;
        if self.counters.steps.is_multiple_of(n * REPORT_EVERY_STEPS) {
            self.report().await?;
        }
        Ok(())
    }

    /// Publishes a step's completed transitions and finished episodes.
    async fn publish(&mut self, out: &StepOutput) -> Result<()> {
        if !out.transitions.is_empty() {
            let req =
                wire::transitions::push_request(&self.cfg.name, &self.source, &out.transitions);
            self.outbox.publish(self.session, req).await?;
        }
        for e in &out.episodes {
            let m = wire::metrics::episode(&self.cfg.name, &self.source, self.counters.steps, e);
            publish(self.session, &self.keys.metrics(), &m).await?;
        }
        Ok(())
    }

    /// Acts with the newest policy the learner published, if any.
    fn take_new_policy(&mut self) {
        let Ok(Some(sample)) = self.policies.try_recv() else {
            return;
        };
        let taken = decode::<pb::Policy>(&sample, "Policy").and_then(|p| {
            if p.safetensors.is_empty() {
                return Ok(());
            }
            self.worker
                .set_policy(wire::status::decode_policy(&p)?, p.version)
        });
        match taken {
            Ok(()) => self.counters.policy_version = self.worker.policy_version(),
            Err(e) => tracing::warn!(error = %e, "published policy not used"),
        }
    }

    /// The last step's transitions wait for takeover(s'): one more decision
    /// completes them; then every batch must be acknowledged.
    async fn complete_last(&mut self) -> Result<()> {
        let query = DecideQuery {
            // No env is stepped with these answers: the schedule does not advance.
            env_steps: false,
            ..self.worker.propose()
        };
        let outcome = self.decide(&query).await?;
        let last = self.worker.finish(&outcome.decisions)?;
        if !last.is_empty() {
            let req = wire::transitions::push_request(&self.cfg.name, &self.source, &last);
            self.outbox.publish(self.session, req).await?;
        }
        self.outbox.drain_to(self.session, &self.acks, 0).await
    }

    /// Publishes the worker's counters.
    async fn report(&mut self) -> Result<()> {
        self.counters.resent = self.outbox.resent();
        let m = wire::metrics::worker(&self.cfg.name, &self.source, &self.counters);
        publish(self.session, &self.keys.metrics(), &m).await
    }

    /// Publishes the final counters (`done`) and returns them.
    async fn report_done(mut self) -> Result<WorkerCounters> {
        self.counters.done = true;
        self.report().await?;
        Ok(self.counters)
    }

    /// Decides `query`, retrying with backoff (100 ms doubling to 5 s, until
    /// [`PEER_WAIT`] has passed and [`DECIDE_TRIES`] tries were made; a try waits
    /// at most `ARBITER_TIMEOUT` for its answer) while no arbiter
    /// answers or its queue is full: a restarted or busy arbiter does not stop
    /// the worker, nor does a pause of the process longer than the wait (a
    /// stopped process, a suspended machine: the try under way when it resumes
    /// has timed out, and the arbiter may be back by the next).
    async fn decide(&self, query: &DecideQuery) -> Result<DecideOutcome> {
        let req = wire::decide::request(&self.cfg.name, &self.source, query);
        let deadline = Instant::now() + PEER_WAIT;
        let mut wait = Duration::from_millis(100);
        let mut tries = 0;
        loop {
            tries += 1;
            match self.decide.decide(&req).await {
                Err(e)
                    if e.is_transient() && (tries < DECIDE_TRIES || Instant::now() < deadline) =>
                {
                    tracing::warn!(error = %e, retry_in = ?wait, "no decision; retrying");
                    tokio::time::sleep(wait).await;
                    wait = (wait * 2).min(Duration::from_secs(5));
                }
                Ok(resp) => {
                    let ad = query.student_action.len() / query.batch.max(1);
                    return wire::decide::outcome(resp, query.batch, ad);
                }
                Err(e) => return Err(e),
            }
        }
    }
}
