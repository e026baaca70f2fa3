//! Remote envs in a run: the process that hosts the arbiter also hosts
//! `Env.Run`. Its sessions propose with the policy the learner publishes on
//! `ts2c/<run>/policy`, and their transitions go to the learner as a sim
//! worker's do: numbered batches through an outbox, kept until acknowledged,
//! at most [`MAX_UNACKED_BATCHES`] outstanding per session; their episodes
//! and counters go to the recorder on `ts2c/<run>/metrics`, and the
//! evaluation the recorder waits for (`ts2c/<run>/eval`) to every answer.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, watch};
use ts2c_proto::v1 as pb;

use super::config::TrainConfig;
use crate::error::{Result, ServiceError};
use crate::roles::env_session::EnvMode;
use crate::service::{ArbiterHandle, EnvSessions, EnvSessionsConfig, Publication, StudentPolicy};
use crate::stop::Stop;
use crate::wire;
use crate::zenoh::Keys;
use crate::zenoh::outbox::{MAX_UNACKED_BATCHES, Outbox};
use crate::zenoh::pubsub::{
    AllSubscriber, SAMPLE_QUEUE, decode, fetch_policy, publish, subscribe_all, subscribe_latest,
};

/// Publications waiting for the publisher (each holds one tick of one session).
const PUBLICATION_QUEUE: usize = 64;

/// Starts the sessions of run `cfg` on `session`: fetches the learner's
/// policy (in the background: the sessions answer UNAVAILABLE until it
/// comes), follows its new versions and publishes the sessions' output,
/// until `stop` fires.
///
/// # Errors
/// [`ServiceError::Transport`] when a key cannot be subscribed; config errors.
pub async fn start(
    session: &zenoh::Session,
    cfg: &TrainConfig,
    arbiter: ArbiterHandle,
    stop: &Stop,
) -> Result<EnvSessions> {
    let keys = Keys::new(&cfg.name);
    let (policy_tx, policy) = watch::channel(None);
    let (obs_dim, act_dim) = cfg.dims();
    let teacher = cfg
        .task
        .teacher_policy(&cfg.teacher, cfg.dims())?
        .map(Arc::new);
    let (publisher, publications) = mpsc::channel(PUBLICATION_QUEUE);
    let sessions = EnvSessions::new(
        arbiter,
        policy,
        EnvSessionsConfig {
            obs_dim,
            act_dim,
            student_samples: cfg.rule.student_samples(),
            seed: cfg.seed,
            teacher,
            ..EnvSessionsConfig::default()
        },
        Some(publisher),
    )?;
    let evals = subscribe_latest(session, &keys.eval()).await?;
    tokio::spawn(follow_evals(evals, sessions.clone(), stop.clone()));
    let policies = subscribe_latest(session, &keys.policy()).await?;
    tokio::spawn(follow_policy(
        session.clone(),
        keys.clone(),
        policies,
        policy_tx,
        stop.clone(),
    ));
    let resend_after = Duration::from_secs_f64(cfg.resend_after_s.max(0.001));
    tokio::spawn(publish_outputs(
        session.clone(),
        keys,
        resend_after,
        publications,
        stop.clone(),
    ));
    Ok(sessions)
}

/// How long a learner may go unheard (it publishes its status every
/// [`super::learner::STATUS_PERIOD`]) before a remote task's arbiter takes it for
/// gone: generous, for a learner writing a large checkpoint.
pub const LEARNER_SILENCE: Duration = Duration::from_secs(30);

/// Resolves once the learner of `run_id` has not been heard for `silence` (it
/// exited, or its link is down), for an arbiter that waits on it to end: a
/// word it was to send will not come.
///
/// # Errors
/// [`ServiceError::Transport`] when the subscription cannot be declared.
pub async fn learner_silent(
    session: &zenoh::Session,
    run_id: &str,
    silence: Duration,
) -> Result<impl Future<Output = ()> + use<>> {
    let status = subscribe_latest(session, &Keys::new(run_id).learner_status()).await?;
    Ok(async move {
        // Each status heard starts the silence again; a closed subscription is silence too.
        while let Ok(Ok(_)) = tokio::time::timeout(silence, status.recv_async()).await {}
    })
}

/// Fetches the learner's current policy, then hands every newer version it
/// publishes to the sessions.
async fn follow_policy(
    session: zenoh::Session,
    keys: Keys,
    policies: crate::zenoh::pubsub::LatestSubscriber,
    tx: watch::Sender<Option<StudentPolicy>>,
    stop: Stop,
) {
    let stopped = stop.wait();
    tokio::pin!(stopped);
    let initial = tokio::select! {
        p = fetch_policy(&session, &keys) => p,
        () = &mut stopped => return,
    };
    match initial.and_then(|p| {
        Ok(StudentPolicy {
            version: p.version,
            actor: Arc::new(wire::status::decode_policy(&p)?),
        })
    }) {
        Ok(policy) => {
            tx.send_replace(Some(policy));
        }
        Err(e) => {
            tracing::warn!(error = %e, "no initial policy for the env sessions; waiting for a published one")
        }
    }
    loop {
        let sample = tokio::select! {
            s = policies.recv_async() => match s {
                Ok(s) => s,
                Err(_) => break,
            },
            () = &mut stopped => break,
        };
        let taken = decode::<pb::Policy>(&sample, "Policy").and_then(|p| {
            let held = tx.borrow().as_ref().map(|h| h.version);
            if p.safetensors.is_empty() || held.is_some_and(|v| p.version <= v) {
                return Ok(None);
            }
            Ok(Some(StudentPolicy {
                version: p.version,
                actor: Arc::new(wire::status::decode_policy(&p)?),
            }))
        });
        match taken {
            Ok(Some(policy)) => {
                tx.send_replace(Some(policy));
            }
            Ok(None) => {}
            Err(e) => tracing::warn!(error = %e, "published policy not used by the env sessions"),
        }
    }
}

/// Hands each evaluation the recorder asks for to the sessions' answers.
async fn follow_evals(
    evals: crate::zenoh::pubsub::LatestSubscriber,
    sessions: EnvSessions,
    stop: Stop,
) {
    let stopped = stop.wait();
    tokio::pin!(stopped);
    loop {
        let sample = tokio::select! {
            s = evals.recv_async() => match s {
                Ok(s) => s,
                Err(_) => break,
            },
            () = &mut stopped => break,
        };
        match decode::<pb::EvalDue>(&sample, "EvalDue") {
            Ok(d) => sessions.set_eval(wire::env::read_eval_due(&d)),
            Err(e) => tracing::warn!(error = %e, "ignoring an evaluation request"),
        }
    }
}

/// A session's outbox and the subscription its acks arrive on.
struct SessionOutbox {
    outbox: Outbox,
    acks: AllSubscriber,
}

/// Publishes the sessions' transitions (through one outbox per session) and
/// episodes, answering each publication once its batch is within the bound.
async fn publish_outputs(
    session: zenoh::Session,
    keys: Keys,
    resend_after: Duration,
    mut publications: mpsc::Receiver<Publication>,
    stop: Stop,
) {
    let mut outboxes: HashMap<String, SessionOutbox> = HashMap::new();
    let stopped = stop.wait();
    tokio::pin!(stopped);
    loop {
        let p = tokio::select! {
            p = publications.recv() => match p {
                Some(p) => p,
                None => break,
            },
            () = &mut stopped => break,
        };
        let published = publish_one(&session, &keys, resend_after, &mut outboxes, &p).await;
        if let Err(e) = &published {
            tracing::warn!(error = %e, worker = %p.worker_id, "env session output not published");
        }
        let _ = p.done.send(published);
    }
}

async fn publish_one(
    session: &zenoh::Session,
    keys: &Keys,
    resend_after: Duration,
    outboxes: &mut HashMap<String, SessionOutbox>,
    p: &Publication,
) -> Result<()> {
    let run = keys.run().to_string();
    for e in &p.output.episodes {
        let m = match p.mode {
            EnvMode::Train => wire::metrics::episode(&run, &p.worker_id, p.steps, e),
            EnvMode::Test | EnvMode::Teacher => wire::metrics::test_episode(
                &run,
                &p.worker_id,
                p.eval_step,
                p.mode == EnvMode::Teacher,
                e,
            ),
        };
        publish(session, &keys.metrics(), &m).await?;
    }
    if let Some(c) = &p.counters {
        let m = wire::metrics::worker(&run, &p.worker_id, c);
        publish(session, &keys.metrics(), &m).await?;
    }
    if p.output.transitions.is_empty() {
        return Ok(());
    }
    if !outboxes.contains_key(&p.worker_id) {
        let acks = subscribe_all(session, &keys.acks(&p.worker_id), SAMPLE_QUEUE).await?;
        let outbox = Outbox::new(keys.transitions(), resend_after);
        outboxes.insert(p.worker_id.clone(), SessionOutbox { outbox, acks });
    }
    let Some(o) = outboxes.get_mut(&p.worker_id) else {
        return Err(ServiceError::Internal(
            "an outbox just inserted is gone".into(),
        ));
    };
    let req = wire::transitions::push_request(&run, &p.worker_id, &p.output.transitions);
    o.outbox.publish(session, req).await?;
    o.outbox
        .drain_to(session, &o.acks, MAX_UNACKED_BATCHES)
        .await
}
