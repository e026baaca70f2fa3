//! Remote env sessions on the process that hosts the arbiter: per session
//! name its [`EnvSession`], the student's proposals from the newest policy
//! the learner published, and the arbiter's decisions; what a tick produces
//! (transitions, episodes) goes back to the caller, which publishes it as a
//! sim worker does.
//!
//! Sessions outlive the streams that drive them: a client that reconnects
//! under the same name resumes where it stood (its last tick is answered
//! again). Their number is bounded; a session idle for longer than the
//! configured time makes room for a new one.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::watch;
use ts2c_core::{Branch, Decision, PolicyCache, SquashedGaussian};

use super::eval_episodes::EvalEpisodes;
use super::{ArbiterHandle, DecideOutcome};
use crate::error::{Result, ServiceError};
use crate::roles::arbiter::{ArbiterDecision, DecideQuery};
use crate::roles::env_session::{
    EnvMode, EnvReport, EnvSession, Planned, Tick, TickAnswer, TickOutput, TickPlan,
};
use crate::roles::worker::WorkerCounters;

/// A finished run's clients are taken to have stopped once none has stepped for this long...
const CLIENTS_QUIET: Duration = Duration::from_secs(1);
/// ...and are waited for this long at most.
const CLIENTS_LINGER: Duration = Duration::from_secs(10);

/// The student's policy the sessions propose with, as the learner published it.
#[derive(Clone)]
pub struct StudentPolicy {
    /// Its version (0: the initial one).
    pub version: u64,
    /// The actor.
    pub actor: Arc<SquashedGaussian<f32>>,
}

/// Bounds and shapes of a process's sessions.
#[derive(Clone, Debug)]
pub struct EnvSessionsConfig {
    /// Observation width of the run.
    pub obs_dim: usize,
    /// Action width of the run.
    pub act_dim: usize,
    /// Draws of the student's policy per state for K-sample rules (0: none).
    pub student_samples: usize,
    /// Sessions held at once.
    pub max_sessions: usize,
    /// Envs one session may have.
    pub max_envs: usize,
    /// A session idle this long may be dropped to make room for a new one.
    pub idle: Duration,
    /// Seeds the sessions' proposal noise.
    pub seed: u64,
    /// The run's teacher when it is a policy this process hosts: it acts in
    /// teacher sessions (else their clients send their teacher's actions).
    pub teacher: Option<Arc<SquashedGaussian<f32>>>,
}

impl Default for EnvSessionsConfig {
    fn default() -> Self {
        Self {
            obs_dim: 0,
            act_dim: 0,
            student_samples: 0,
            max_sessions: 64,
            max_envs: 256,
            idle: Duration::from_secs(600),
            seed: 0,
            teacher: None,
        }
    }
}

/// An evaluation the run's recorder waits for (remote tasks, whose envs only
/// the clients have): every answer carries it, and the episodes of test and
/// teacher sessions that end while it is due count for it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EvalDue {
    /// The learner's env steps it is for (0: none due).
    pub step: u64,
    /// Test episodes of the student it waits for.
    pub episodes: u32,
    /// Test episodes of the teacher it waits for.
    pub teacher_episodes: u32,
    /// The final evaluation: the run ends once it is in.
    pub final_eval: bool,
    /// The run is finished and its report written.
    pub run_finished: bool,
    /// Test episodes of the student counted so far.
    pub episodes_in: u32,
    /// Test episodes of the teacher counted so far.
    pub teacher_episodes_in: u32,
}

/// A tick's output on its way to the learner and the recorder: the sessions
/// wait for `done` before answering the tick, so a slow learner slows the clients.
pub struct Publication {
    /// The id the transitions carry.
    pub worker_id: String,
    /// What the session's episodes are for (test episodes are scores, not training).
    pub mode: EnvMode,
    /// The evaluation due when the tick was answered (its step tags test episodes).
    pub eval_step: u64,
    /// What the tick produced.
    pub output: TickOutput,
    /// The session's counters, about once a second (as a sim worker reports them).
    pub counters: Option<WorkerCounters>,
    /// Transitions the session has produced so far (the episodes' step in the metrics).
    pub steps: u64,
    /// Answered once the transitions are published within the back-pressure bound.
    pub done: tokio::sync::oneshot::Sender<Result<()>>,
}

/// How a client opens (or reopens) a session.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SessionOpen {
    /// The session's name: letters, digits, '-', '_', '.'; at most 100 bytes.
    pub name: String,
    /// Its envs.
    pub num_envs: usize,
    /// Train or test.
    pub mode: EnvMode,
}

/// The answer to one tick and what it produced.
#[derive(Debug)]
pub struct TickReply {
    /// Per env of the tick: the decision and the student's proposal.
    pub answer: TickAnswer,
    /// Transitions and episodes, for the learner and the recorder (empty for a repeated tick).
    pub output: TickOutput,
    /// The policy version the proposals came from.
    pub policy_version: u64,
    /// Decided in warmup.
    pub warmup: bool,
    /// The id the session's transitions carry.
    pub worker_id: String,
    /// The evaluation the run waits for.
    pub eval: EvalDue,
    /// A test or teacher session's envs: the episode of the evaluation each
    /// runs next, -1 where none is left (empty for a training session).
    pub eval_episode: Vec<i64>,
}

/// A session with the way it was opened (read without waiting for its lock).
struct Held {
    open: SessionOpen,
    entry: Arc<tokio::sync::Mutex<Entry>>,
}

struct Entry {
    session: EnvSession,
    cache: PolicyCache<f32>,
    rng: ChaCha8Rng,
    last_used: Instant,
    counters: WorkerCounters,
    last_report: Option<Instant>,
    /// The policy version and warmup flag of the last tick's answer, which a
    /// repeat of that tick gets again with it.
    last_answered: (u64, bool),
    /// The stream that opened the session last: the one allowed to tick it.
    stream: u64,
}

/// A session as an open finds it: where its client goes on from, and the
/// stream that now drives it (see [`EnvSessions::tick_from`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OpenedSession {
    /// The id the session's transitions carry.
    pub worker_id: String,
    /// Its last tick (0 for a new session).
    pub last_tick: u64,
    /// The opening stream's number.
    pub stream: u64,
}

/// How often a session's counters go to the recorder.
const REPORT_EVERY: Duration = Duration::from_secs(1);

/// How long a tick waits for the learner's first policy before it is refused.
const FIRST_POLICY_WAIT: Duration = Duration::from_secs(10);

/// The sessions of one process (cheap to clone).
#[derive(Clone)]
pub struct EnvSessions {
    inner: Arc<Inner>,
}

struct Inner {
    arbiter: ArbiterHandle,
    policy: watch::Receiver<Option<StudentPolicy>>,
    config: EnvSessionsConfig,
    sessions: Mutex<HashMap<String, Held>>,
    incarnation: u64,
    publisher: Option<tokio::sync::mpsc::Sender<Publication>>,
    eval: watch::Sender<EvalDue>,
    eval_episodes: Mutex<EvalEpisodes>,
    /// When a client last opened a session or sent a tick.
    last_heard: Mutex<Instant>,
    /// Numbers the streams that open sessions.
    streams: std::sync::atomic::AtomicU64,
}

impl EnvSessions {
    /// Sessions deciding with `arbiter` and proposing with the newest policy on
    /// `policy` (ticks are answered UNAVAILABLE until there is one); with a
    /// `publisher`, every tick's output goes there (and is waited for) before
    /// the tick is answered.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when the config's shapes do not fit the arbiter's.
    pub fn new(
        arbiter: ArbiterHandle,
        policy: watch::Receiver<Option<StudentPolicy>>,
        config: EnvSessionsConfig,
        publisher: Option<tokio::sync::mpsc::Sender<Publication>>,
    ) -> Result<Self> {
        let limits = arbiter.limits();
        if (limits.obs_dim, limits.act_dim) != (config.obs_dim, config.act_dim) {
            return Err(ServiceError::InvalidArgument(format!(
                "sessions for obs {} / act {}, the arbiter decides obs {} / act {}",
                config.obs_dim, config.act_dim, limits.obs_dim, limits.act_dim
            )));
        }
        // Names this process's sessions apart from an earlier process's: their
        // seqs start again at 0, and the learner must not take them for duplicates.
        let incarnation = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_micros() as u64 & 0xff_ffff_ffff);
        Ok(Self {
            inner: Arc::new(Inner {
                arbiter,
                policy,
                config,
                sessions: Mutex::new(HashMap::new()),
                incarnation,
                publisher,
                eval: watch::Sender::new(EvalDue::default()),
                eval_episodes: Mutex::new(EvalEpisodes::default()),
                last_heard: Mutex::new(Instant::now()),
                streams: std::sync::atomic::AtomicU64::new(0),
            }),
        })
    }

    /// The run the sessions belong to (the arbiter's).
    pub fn run_id(&self) -> &str {
        self.inner.arbiter.run_id()
    }

    /// Opens the session `open` names, or finds it held (opened the same
    /// way), for a new stream: from now on only that stream's ticks are
    /// taken ([`EnvSessions::tick_from`]), so a client that reconnects takes
    /// its session back from the broken stream, and a second client under the
    /// same name is told so instead of getting the first one's actions.
    ///
    /// # Errors
    /// As the ticks' session lookup ([`EnvSessions::tick`]).
    pub async fn open(&self, open: &SessionOpen) -> Result<OpenedSession> {
        self.heard();
        let stream = self
            .inner
            .streams
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed)
            + 1;
        let entry = self.entry(open)?;
        let mut entry = entry.lock().await;
        entry.stream = stream;
        Ok(OpenedSession {
            worker_id: entry.session.worker_id().to_string(),
            last_tick: entry.session.last_tick(),
            stream,
        })
    }

    /// Sets the evaluation the run waits for (from its recorder).
    pub fn set_eval(&self, due: EvalDue) {
        self.inner.eval.send_replace(due);
    }

    /// The evaluation the run waits for.
    pub fn eval(&self) -> EvalDue {
        *self.inner.eval.borrow()
    }

    /// The episodes of the due evaluation the envs of the session `open`
    /// names run next for `due` (see [`TickReply::eval_episode`]), as an open answers them.
    pub fn eval_episodes(&self, open: &SessionOpen, due: &EvalDue) -> Vec<i64> {
        self.assign_episodes(open, due, &[], &[])
    }

    /// [`EvalEpisodes::assign`] for `open`'s session after a tick.
    fn assign_episodes(
        &self,
        open: &SessionOpen,
        due: &EvalDue,
        stepped: &[u32],
        ended: &[u32],
    ) -> Vec<i64> {
        // Assignments are whole under the lock: a panic inside leaves them as they were.
        let mut episodes = self
            .inner
            .eval_episodes
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        episodes.assign(due, open, stepped, ended, Instant::now())
    }

    /// Serves a finished run's clients to its end: until its recorder says the
    /// run is finished and its report written ([`EvalDue::run_finished`]: a
    /// remote task's final evaluation comes from these clients after the
    /// learner's last update) or `gone` resolves (the recorder's process is
    /// gone, so the word will never come), then until the clients have gone
    /// quiet (none heard from for 1 s, 10 s at most), so that each one still
    /// stepping is answered that the run has finished rather than finding the
    /// server gone in the middle of a step.
    pub async fn serve_to_the_end(&self, gone: impl Future<Output = ()>) {
        let mut due = self.inner.eval.subscribe();
        tokio::select! {
            // The sender lives in `self`: this wait ends only when the word comes.
            _ = due.wait_for(|d| d.run_finished) => {}
            () = gone => tracing::warn!(
                "the learner went before the run's report; Env.Run stops serving"
            ),
        }
        self.until_quiet(CLIENTS_QUIET, CLIENTS_LINGER).await;
    }

    /// Waits until no client has opened a session or sent a tick for
    /// `quiet`, `limit` at most.
    async fn until_quiet(&self, quiet: Duration, limit: Duration) {
        let deadline = Instant::now() + limit;
        loop {
            let heard = *self
                .inner
                .last_heard
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            let now = Instant::now();
            let quiet_at = heard + quiet;
            if quiet_at <= now || deadline <= now {
                return;
            }
            tokio::time::sleep(quiet_at.min(deadline) - now).await;
        }
    }

    /// Notes that a client was heard from now.
    fn heard(&self) {
        *self
            .inner
            .last_heard
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Instant::now();
    }

    /// The shapes and bounds of the sessions.
    pub fn config(&self) -> &EnvSessionsConfig {
        &self.inner.config
    }

    /// Sessions held now.
    pub fn len(&self) -> usize {
        self.sessions().len()
    }

    /// No session is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn sessions(&self) -> std::sync::MutexGuard<'_, HashMap<String, Held>> {
        // A panic while holding the map leaves it consistent (inserts and removes only).
        self.inner
            .sessions
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The session `open` names: the one held under that name (it must have
    /// been opened the same way), or a new one.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a bad name, no envs or too many,
    /// or a name held by a session of another shape;
    /// [`ServiceError::ResourceExhausted`] when every place is held by a session in use.
    fn entry(&self, open: &SessionOpen) -> Result<Arc<tokio::sync::Mutex<Entry>>> {
        let cfg = &self.inner.config;
        if open.name.len() > 100 {
            return Err(ServiceError::InvalidArgument(format!(
                "session name of {} bytes exceeds 100",
                open.name.len()
            )));
        }
        crate::wire::check_worker_id(&open.name)
            .map_err(|e| ServiceError::InvalidArgument(format!("session name: {e}")))?;
        if open.num_envs == 0 || open.num_envs > cfg.max_envs {
            return Err(ServiceError::InvalidArgument(format!(
                "a session has 1 to {} envs, not {}",
                cfg.max_envs, open.num_envs
            )));
        }
        let mut sessions = self.sessions();
        if let Some(held) = sessions.get(&open.name) {
            if held.open != *open {
                return Err(ServiceError::InvalidArgument(format!(
                    "session {:?} has {} envs in {:?} mode, not {} in {:?} mode",
                    open.name, held.open.num_envs, held.open.mode, open.num_envs, open.mode
                )));
            }
            return Ok(held.entry.clone());
        }
        if sessions.len() >= cfg.max_sessions {
            let idle = sessions
                .iter()
                .filter_map(|(name, held)| {
                    held.entry
                        .try_lock()
                        .ok()
                        .filter(|e| e.last_used.elapsed() >= cfg.idle)
                        .map(|e| (name.clone(), e.last_used))
                })
                .min_by_key(|(_, used)| *used);
            let Some((name, _)) = idle else {
                return Err(ServiceError::ResourceExhausted(format!(
                    "{} sessions are open, none idle for {:?}",
                    sessions.len(),
                    cfg.idle
                )));
            };
            tracing::info!(session = %name, "idle session dropped for a new one");
            sessions.remove(&name);
        }
        let worker_id = format!("{}-{:010x}", open.name, self.inner.incarnation);
        let session = EnvSession::new(
            &worker_id,
            open.num_envs,
            cfg.obs_dim,
            cfg.act_dim,
            open.mode,
        )?;
        let seed = cfg.seed ^ fnv1a(open.name.as_bytes());
        let entry = Arc::new(tokio::sync::Mutex::new(Entry {
            session,
            cache: PolicyCache::default(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            last_used: Instant::now(),
            counters: WorkerCounters::default(),
            last_report: None,
            last_answered: (0, false),
            stream: 0,
        }));
        sessions.insert(
            open.name.clone(),
            Held {
                open: open.clone(),
                entry: entry.clone(),
            },
        );
        tracing::info!(session = %open.name, envs = open.num_envs, mode = ?open.mode, "session opened");
        Ok(entry)
    }

    /// The newest policy; at a run's start, the first one once the learner
    /// publishes it, within [`FIRST_POLICY_WAIT`] (a client's first tick
    /// often comes before it).
    async fn first_policy(&self) -> Option<StudentPolicy> {
        let mut policy = self.inner.policy.clone();
        let first = tokio::time::timeout(FIRST_POLICY_WAIT, policy.wait_for(Option::is_some));
        match first.await {
            Ok(Ok(p)) => p.clone(),
            _ => None,
        }
    }

    /// Answers `tick` of the session `open` names: the student's proposals
    /// from the newest policy, the arbiter's decisions (train mode) or the
    /// student's deterministic actions (test mode), and what the tick completed.
    /// Ticks of one session are answered one at a time, in order.
    ///
    /// # Errors
    /// As [`EnvSession::plan`] and the session lookup; the arbiter's errors
    /// (the tick is not applied and may be sent again).
    pub async fn tick(&self, open: &SessionOpen, tick: Tick) -> Result<TickReply> {
        self.tick_checked(open, None, tick).await
    }

    /// [`EnvSessions::tick`] from the stream `stream` ([`OpenedSession::stream`]).
    ///
    /// # Errors
    /// [`ServiceError::FailedPrecondition`] when another stream has opened the
    /// session since (two clients under one name, or this one's reconnect
    /// took it over); as [`EnvSessions::tick`].
    pub async fn tick_from(
        &self,
        open: &SessionOpen,
        stream: u64,
        tick: Tick,
    ) -> Result<TickReply> {
        self.tick_checked(open, Some(stream), tick).await
    }

    async fn tick_checked(
        &self,
        open: &SessionOpen,
        stream: Option<u64>,
        tick: Tick,
    ) -> Result<TickReply> {
        self.heard();
        let entry = self.entry(open)?;
        let mut entry = entry.lock().await;
        if let Some(stream) = stream
            && entry.stream != stream
        {
            return Err(ServiceError::FailedPrecondition(format!(
                "session {:?} was opened again by another stream: one client per session \
                 name (give a second client a name of its own)",
                open.name
            )));
        }
        entry.last_used = Instant::now();
        let worker_id = entry.session.worker_id().to_string();
        let Some(policy) = self.first_policy().await else {
            return Err(ServiceError::Unavailable(
                "no policy from the learner yet; send the tick again".into(),
            ));
        };
        let eval = self.eval();
        let (stepped, ended) = stepped_and_ended(&tick);
        let plan = match entry.session.plan(tick)? {
            Planned::Repeat(answer) => {
                let (policy_version, warmup) = entry.last_answered;
                return Ok(TickReply {
                    answer,
                    output: TickOutput::default(),
                    policy_version,
                    warmup,
                    worker_id,
                    eval,
                    eval_episode: self.assign_episodes(open, &eval, &[], &[]),
                });
            }
            Planned::New(plan) => plan,
        };
        let mode = entry.session.mode();
        let (proposals, decisions, warmup) = match mode {
            EnvMode::Train => {
                let (proposals, outcome) = self.decide(&mut entry, &policy, &plan).await?;
                entry.counters.note_decisions(
                    &outcome.decisions,
                    outcome.ensemble_updates,
                    outcome.thresholds,
                );
                (proposals, outcome.decisions, outcome.warmup)
            }
            EnvMode::Test => {
                let actions = self.student_actions(&mut entry, &policy, &plan);
                let decisions = untrained(&actions, self.inner.config.act_dim, false);
                (actions, decisions, false)
            }
            EnvMode::Teacher => {
                let actions = self.teacher_actions(&mut entry, &plan)?;
                let proposals = self.student_actions(&mut entry, &policy, &plan);
                let decisions = untrained(&actions, self.inner.config.act_dim, true);
                (proposals, decisions, false)
            }
        };
        let (answer, output) = entry.session.apply(plan, &proposals, &decisions)?;
        entry.last_answered = (policy.version, warmup);
        let steps = entry.session.steps();
        let mut counters = None;
        if mode.trains() {
            entry.counters.note_steps(&output.steps);
            entry.counters.policy_version = policy.version;
            if entry
                .last_report
                .is_none_or(|at| at.elapsed() >= REPORT_EVERY)
            {
                entry.last_report = Some(Instant::now());
                counters = Some(entry.counters);
            }
        }
        if let Some(publisher) = &self.inner.publisher
            && !(output.transitions.is_empty() && output.episodes.is_empty() && counters.is_none())
        {
            let (done, published) = tokio::sync::oneshot::channel();
            let publication = Publication {
                worker_id: worker_id.clone(),
                mode,
                eval_step: eval.step,
                output: TickOutput {
                    transitions: output.transitions.clone(),
                    episodes: output.episodes.clone(),
                    steps: output.steps,
                },
                counters,
                steps,
                done,
            };
            let gone = || ServiceError::Unavailable("the transitions' publisher stopped".into());
            publisher.send(publication).await.map_err(|_| gone())?;
            published.await.map_err(|_| gone())??;
        }
        // The evaluation as it is now, not as the tick began: it may have
        // changed while the tick waited for the arbiter and the publisher.
        let eval = self.eval();
        Ok(TickReply {
            answer,
            output,
            policy_version: policy.version,
            warmup,
            worker_id,
            eval,
            eval_episode: self.assign_episodes(open, &eval, &stepped, &ended),
        })
    }

    /// The student's deterministic actions on the plan's states (its test episodes).
    fn student_actions(
        &self,
        entry: &mut Entry,
        policy: &StudentPolicy,
        plan: &TickPlan,
    ) -> Vec<f32> {
        let (n, ad) = (plan.batch(), self.inner.config.act_dim);
        let mut actions = vec![0.0; n * ad];
        policy
            .actor
            .deterministic(&plan.obs, n, &mut entry.cache, &mut actions);
        actions
    }

    /// The teacher's actions on the plan's states in a teacher session: the
    /// client's own, or the hosted policy teacher's deterministic ones.
    ///
    /// # Errors
    /// [`ServiceError::FailedPrecondition`] when the client sent none and the
    /// run's teacher is not a policy this process hosts.
    fn teacher_actions(&self, entry: &mut Entry, plan: &TickPlan) -> Result<Vec<f32>> {
        if let Some(a) = &plan.teacher_action {
            return Ok(a.clone());
        }
        if plan.batch() == 0 {
            // Every env of the tick ended its episode: no state to act in.
            return Ok(Vec::new());
        }
        let Some(teacher) = &self.inner.config.teacher else {
            return Err(ServiceError::FailedPrecondition(
                "the run's teacher is not a policy this server hosts: send teacher_action \
                 with each state of a teacher session"
                    .into(),
            ));
        };
        let (n, ad) = (plan.batch(), self.inner.config.act_dim);
        let mut actions = vec![0.0; n * ad];
        teacher.deterministic(&plan.obs, n, &mut entry.cache, &mut actions);
        Ok(actions)
    }

    /// The student's sampled proposals on the plan's states and the arbiter's decisions there.
    async fn decide(
        &self,
        entry: &mut Entry,
        policy: &StudentPolicy,
        plan: &TickPlan,
    ) -> Result<(Vec<f32>, DecideOutcome)> {
        let n = plan.batch();
        let Entry { cache, rng, .. } = entry;
        policy.actor.sample(&plan.obs, n, cache, rng);
        let proposals = cache.action().to_vec();
        let k = self.inner.config.student_samples;
        let student_samples = (k > 0).then(|| {
            let mut out = Vec::new();
            policy.actor.sample_k(&plan.obs, n, k, cache, rng, &mut out);
            out
        });
        let outcome = self
            .inner
            .arbiter
            .decide(DecideQuery {
                batch: n,
                obs: plan.obs.clone(),
                student_action: proposals.clone(),
                student_samples,
                episode_step: plan.episode_step.clone(),
                teacher_action: plan.teacher_action.clone(),
                env_steps: true,
                ..DecideQuery::default()
            })
            .await?;
        Ok((proposals, outcome))
    }
}

/// The envs of `tick` that took a step, and those whose episode the step ended.
fn stepped_and_ended(tick: &Tick) -> (Vec<u32>, Vec<u32>) {
    let mut stepped = Vec::new();
    let mut ended = Vec::new();
    for item in &tick.items {
        if let EnvReport::Step {
            terminated,
            truncated,
            ..
        } = &item.report
        {
            stepped.push(item.env_id);
            if *terminated || *truncated {
                ended.push(item.env_id);
            }
        }
    }
    (stepped, ended)
}

/// Decisions of a session that stores nothing: `actions` apply as they are,
/// the teacher's (`teacher`) or the student's.
fn untrained(actions: &[f32], act_dim: usize, teacher: bool) -> Vec<ArbiterDecision> {
    let branch = if teacher {
        Branch::Always
    } else {
        Branch::Student
    };
    actions
        .chunks_exact(act_dim)
        .map(|a| ArbiterDecision {
            action: a.to_vec(),
            teacher_action: Vec::new(),
            decision: Decision::plain(teacher, branch),
            warmup: false,
            fallback: false,
            human: false,
        })
        .collect()
}

/// FNV-1a of `bytes`: a stable seed per session name (std's hasher is seeded per process).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}
