//! The simulator worker: a batch of environments, the student's local policy,
//! one decide query per step for the whole batch, and transitions published
//! once `takeover(s')` is known (one step later).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ts2c_core::{Branch, PolicyCache, SquashedGaussian};
use ts2c_sim::driving::{DrivingConfig, DrivingEnv, RuleTeacher, Teacher};
use ts2c_sim::{BatchedEnv, Pendulum, StepBatch};

use crate::error::{Result, ServiceError};
use crate::roles::arbiter::{ArbiterDecision, DecideQuery};
use crate::roles::streams::{EnvOutcome, TransitionStreams};
use crate::roles::transition::{DecidedBy, OwnedTransition};

pub use crate::roles::streams::EpisodeStats;

/// The environments a worker can drive.
pub enum WorkerEnv {
    /// Pendulum; its teacher runs in the arbiter (from observations).
    Pendulum(Pendulum),
    /// Driving scenes, with one rule teacher per env reading its scene (boxed:
    /// the env is large); none where the teacher is a policy the arbiter hosts.
    Driving(Box<DrivingEnv>, Vec<RuleTeacher>),
}

impl WorkerEnv {
    /// `n` driving envs over `cfg` with the rule teacher `teacher`, or with
    /// no teacher of their own when `teacher` is a policy file (the arbiter hosts it).
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a bad config or unknown teacher.
    pub fn driving(n: usize, cfg: DrivingConfig, teacher: &str) -> Result<Self> {
        let env =
            DrivingEnv::new(n, cfg).map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
        let teachers = if crate::roles::task::is_policy_file(teacher) {
            Vec::new()
        } else {
            (0..n)
                .map(|_| RuleTeacher::named(teacher))
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?
        };
        Ok(Self::Driving(Box::new(env), teachers))
    }

    /// The envs, as a batch.
    pub fn env(&mut self) -> &mut dyn BatchedEnv {
        match self {
            Self::Pendulum(e) => e,
            Self::Driving(e, _) => e.as_mut(),
        }
    }

    fn env_ref(&self) -> &dyn BatchedEnv {
        match self {
            Self::Pendulum(e) => e,
            Self::Driving(e, _) => e.as_ref(),
        }
    }

    /// Teacher actions for every env, when the teacher runs with the envs
    /// (false, and nothing written, otherwise).
    pub fn teacher_actions(&mut self, out: &mut Vec<f32>) -> bool {
        match self {
            Self::Pendulum(_) => false,
            Self::Driving(_, teachers) if teachers.is_empty() => false,
            Self::Driving(env, teachers) => {
                out.resize(teachers.len() * 2, 0.0);
                for (i, t) in teachers.iter_mut().enumerate() {
                    t.act(env.scene(i), &mut out[2 * i..2 * i + 2]);
                }
                true
            }
        }
    }

    /// Env `i` as a live viewer draws it: the fields of a scene message
    /// (docs/web.md), the road too when `road`.
    pub fn view(&self, i: usize, road: bool) -> serde_json::Map<String, serde_json::Value> {
        let mut view = serde_json::Map::new();
        let mut put = |k: &str, v: serde_json::Value| {
            view.insert(k.to_string(), v);
        };
        match self {
            Self::Pendulum(p) => {
                let [theta, theta_dot] = p.state(i);
                put("task", "pendulum".into());
                put("angle", ts2c_sim::pendulum::angle_normalize(theta).into());
                put("angular_velocity", theta_dot.into());
            }
            Self::Driving(env, _) => {
                let scene = env.scene(i);
                let info = env.last_info(i);
                let poses = ts2c_sim::driving::PosesView::of(
                    scene,
                    info.crash_vehicle || info.crash_object,
                );
                put("task", "driving".into());
                let road = road.then(|| ts2c_sim::driving::RoadView::of(&scene.map));
                put("road", serde_json::to_value(road).unwrap_or_default());
                put("ego", serde_json::to_value(&poses.ego).unwrap_or_default());
                put(
                    "bodies",
                    serde_json::to_value(&poses.bodies).unwrap_or_default(),
                );
            }
        }
        view
    }

    /// Env `i` began a new episode: its rule teacher starts afresh.
    pub fn episode_started(&mut self, i: usize) {
        if let Self::Driving(_, teachers) = self
            && let Some(t) = teachers.get_mut(i)
        {
            t.reset();
        }
    }
}

/// The run's env steps by what decided them: warmup, the branch of the rule
/// that fired after warmup, or a person who took over. Every step is in
/// exactly one of them but `fallback`, which counts, among the takeovers,
/// those where the fallback drove for a late or absent external teacher.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DecisionCounts {
    /// Decided in warmup (the teacher drove, with noise).
    pub warmup: u64,
    /// After warmup, the student kept control.
    pub student: u64,
    /// TS2C: the mean value gap exceeded eps1.
    pub value_gap: u64,
    /// TS2C: the ensemble variance of the student's value exceeded eps2.
    pub uncertainty: u64,
    /// Action rule: the student's action was unlikely under the teacher.
    pub action_unlikely: u64,
    /// Importance Advising: the range of Q over teacher actions exceeded eps.
    pub value_range: u64,
    /// The `always` rule.
    pub always: u64,
    /// Takeovers where the fallback drove.
    pub fallback: u64,
    /// After warmup, a person at the teacher's controls took over (a held key).
    #[serde(default)]
    pub human: u64,
}

impl DecisionCounts {
    /// Every count with its name, in `metrics.csv`'s order.
    pub fn named(&self) -> [(&'static str, u64); 9] {
        [
            ("warmup", self.warmup),
            ("student", self.student),
            ("value_gap", self.value_gap),
            ("uncertainty", self.uncertainty),
            ("action_unlikely", self.action_unlikely),
            ("value_range", self.value_range),
            ("always", self.always),
            ("fallback", self.fallback),
            ("human", self.human),
        ]
    }

    /// The names of the counts in metrics and `metrics.csv`: `decided_<branch>`,
    /// in [`DecisionCounts::named`]'s order.
    pub fn value_names() -> [String; 9] {
        Self::default()
            .named()
            .map(|(name, _)| format!("decided_{name}"))
    }

    /// The counts from [`DecisionCounts::named`]'s values, in its order.
    pub fn from_values(v: [u64; 9]) -> Self {
        let [
            warmup,
            student,
            value_gap,
            uncertainty,
            action_unlikely,
            value_range,
            always,
            fallback,
            human,
        ] = v;
        Self {
            warmup,
            student,
            value_gap,
            uncertainty,
            action_unlikely,
            value_range,
            always,
            fallback,
            human,
        }
    }

    /// Counts one step's decisions.
    pub fn add(&mut self, decisions: &[ArbiterDecision]) {
        for d in decisions {
            self.count(d.decided_by());
        }
    }

    /// Counts one action by what decided it.
    pub fn count(&mut self, by: DecidedBy) {
        self.fallback += u64::from(by.fallback);
        let count = if by.warmup {
            &mut self.warmup
        } else {
            match by.branch {
                Branch::Student => &mut self.student,
                Branch::ValueGap => &mut self.value_gap,
                Branch::Uncertainty => &mut self.uncertainty,
                Branch::ActionUnlikely => &mut self.action_unlikely,
                Branch::ValueRange => &mut self.value_range,
                Branch::Always => &mut self.always,
                Branch::Human => &mut self.human,
            }
        };
        *count += 1;
    }

    /// Env steps counted (every step is in one of the seven deciders).
    pub fn steps(&self) -> u64 {
        self.warmup + self.student + self.interventions()
    }

    /// Takeovers after warmup (every branch but `student`: the rule's and a person's).
    pub fn interventions(&self) -> u64 {
        self.value_gap
            + self.uncertainty
            + self.action_unlikely
            + self.value_range
            + self.always
            + self.human
    }

    /// The sum with `other` (counts of several workers).
    pub fn plus(self, other: Self) -> Self {
        let (a, b) = (self.named(), other.named());
        Self::from_values(std::array::from_fn(|i| a[i].1 + b[i].1))
    }
}

/// What a worker did, as it reports it in its metrics (kind "worker").
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct WorkerCounters {
    /// Env steps.
    pub steps: u64,
    /// Env steps decided after warmup.
    pub steps_after_warmup: u64,
    /// Teacher takeovers after warmup.
    pub takeovers_after_warmup: u64,
    /// Env steps by what decided them.
    pub decisions: DecisionCounts,
    /// Training cost summed over the steps decided in warmup.
    pub cost_warmup: f64,
    /// Training cost summed over the steps decided after warmup.
    pub cost_after_warmup: f64,
    /// The arbiter's ensemble updates, as of the last decision.
    pub ensemble_updates: u64,
    /// The TS2C thresholds of the last decision (0 for other rules).
    pub eps1: f64,
    /// See `eps1`.
    pub eps2: f64,
    /// Policy version the worker acts with.
    pub policy_version: u64,
    /// Transition batches re-published after a missing ack.
    pub resent: u64,
    /// The worker has run its share and every batch is acknowledged.
    pub done: bool,
}

impl WorkerCounters {
    /// Takes note of a batch of the arbiter's decisions: what decided each, and
    /// the arbiter's ensemble and thresholds as of them.
    pub fn note_decisions(
        &mut self,
        decisions: &[ArbiterDecision],
        ensemble_updates: u64,
        thresholds: Option<(f64, f64)>,
    ) {
        self.decisions.add(decisions);
        self.ensemble_updates = ensemble_updates;
        (self.eps1, self.eps2) = thresholds.unwrap_or_default();
    }

    /// Takes note of env steps taken.
    pub fn note_steps(&mut self, t: &StepTally) {
        self.steps += t.warmup + t.after_warmup;
        self.steps_after_warmup += t.after_warmup;
        self.takeovers_after_warmup += t.takeovers_after_warmup;
        self.cost_warmup += t.cost_warmup;
        self.cost_after_warmup += t.cost_after_warmup;
    }
}

/// Env steps by whether the action applied was decided in warmup, with
/// their cost and takeovers: the run's training cost and takeover rate.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepTally {
    /// Steps whose action was decided in warmup.
    pub warmup: u64,
    /// Steps whose action was decided after warmup.
    pub after_warmup: u64,
    /// Of those, the teacher's.
    pub takeovers_after_warmup: u64,
    /// Summed cost of the warmup steps.
    pub cost_warmup: f64,
    /// Summed cost of the steps after warmup.
    pub cost_after_warmup: f64,
}

impl StepTally {
    /// Takes note of one env step: the decision its action came from, and its cost.
    pub fn add(&mut self, decision: &ArbiterDecision, cost: f32) {
        if decision.warmup {
            self.warmup += 1;
            self.cost_warmup += f64::from(cost);
        } else {
            self.after_warmup += 1;
            self.cost_after_warmup += f64::from(cost);
            self.takeovers_after_warmup += u64::from(decision.decision.takeover);
        }
    }
}

/// What one worker step produced.
#[derive(Debug, Default)]
pub struct StepOutput {
    /// Transitions completed this step (takeover(s') known), ready to publish.
    pub transitions: Vec<OwnedTransition>,
    /// Episodes that ended this step.
    pub episodes: Vec<EpisodeStats>,
    /// The envs whose episodes those were, in the same order.
    pub ended: Vec<usize>,
    /// The step's env steps, split for the counters.
    pub steps: StepTally,
}

/// A batch of envs with the student's local policy.
pub struct Worker {
    env: WorkerEnv,
    policy: SquashedGaussian<f32>,
    policy_version: u64,
    cache: PolicyCache<f32>,
    rng: ChaCha8Rng,
    obs: Vec<f32>,
    out: StepBatch,
    teacher: Vec<f32>,
    streams: TransitionStreams,
    student_samples: usize,
}

impl Worker {
    /// A worker over `env`, starting from the learner's policy `actor` (version
    /// `version`), its episodes seeded from `seed`.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when `actor` does not fit `env`'s spaces.
    pub fn new(
        worker_id: &str,
        mut env: WorkerEnv,
        actor: SquashedGaussian<f32>,
        version: u64,
        seed: u64,
    ) -> Result<Self> {
        let e = env.env();
        let n = e.num_envs();
        let (od, ad) = (e.observation_space().dim(), e.action_space().dim());
        if (actor.obs_dim(), actor.act_dim()) != (od, ad) {
            return Err(ServiceError::InvalidArgument(format!(
                "policy for obs {} / act {}, envs have {od} / {ad}",
                actor.obs_dim(),
                actor.act_dim()
            )));
        }
        let mut obs = vec![0.0; n * od];
        e.reset(seed, &mut obs);
        for i in 0..n {
            env.episode_started(i);
        }
        Ok(Self {
            streams: TransitionStreams::new(worker_id, n, ad),
            env,
            policy: actor,
            policy_version: version,
            cache: PolicyCache::default(),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x0bad_cafe),
            obs,
            out: StepBatch::default(),
            teacher: Vec::new(),
            student_samples: 0,
        })
    }

    /// Sends `k` draws of the student's policy per state with each query, for
    /// a rule that estimates `E_{a ~ pi_s}` from K samples (0: none).
    #[must_use]
    pub fn with_student_samples(mut self, k: usize) -> Self {
        self.student_samples = k;
        self
    }

    /// This worker's id (tags its transitions).
    pub fn worker_id(&self) -> &str {
        self.streams.worker_id()
    }

    /// Envs in the batch.
    pub fn num_envs(&self) -> usize {
        self.streams.num_envs()
    }

    /// Env `i` as a live viewer draws it (see [`WorkerEnv::view`]).
    pub fn env_view(&self, i: usize, road: bool) -> serde_json::Map<String, serde_json::Value> {
        self.env.view(i, road)
    }

    /// Version of the local policy.
    pub fn policy_version(&self) -> u64 {
        self.policy_version
    }

    /// Replaces the local policy with `actor`, a newer one (`version`) from the learner.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when `actor` is of another shape.
    pub fn set_policy(&mut self, actor: SquashedGaussian<f32>, version: u64) -> Result<()> {
        if version <= self.policy_version {
            return Ok(());
        }
        if actor.net.shape() != self.policy.net.shape() {
            return Err(ServiceError::InvalidArgument(
                "policy of another shape".into(),
            ));
        }
        self.policy = actor;
        self.policy_version = version;
        Ok(())
    }

    /// The query for the current states: the student's sampled proposals (and
    /// K more draws when asked for) and, where the teacher runs with the envs,
    /// its actions.
    pub fn propose(&mut self) -> DecideQuery {
        let n = self.num_envs();
        self.policy
            .sample(&self.obs, n, &mut self.cache, &mut self.rng);
        let student_action = self.cache.action().to_vec();
        let student_samples = (self.student_samples > 0).then(|| {
            let mut out = Vec::new();
            let k = self.student_samples;
            self.policy
                .sample_k(&self.obs, n, k, &mut self.cache, &mut self.rng, &mut out);
            out
        });
        let with_teacher = self.env.teacher_actions(&mut self.teacher);
        DecideQuery {
            batch: n,
            obs: self.obs.clone(),
            student_action,
            student_samples,
            episode_step: self.streams.episode_steps(),
            teacher_action: with_teacher.then(|| self.teacher.clone()),
            env_steps: true,
            ..DecideQuery::default()
        }
    }

    /// Ends the run: completes the transitions still waiting for `takeover(s')`
    /// with the arbiter's decisions on the current states, without stepping.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when the decisions do not match the batch.
    pub fn finish(&mut self, decisions: &[ArbiterDecision]) -> Result<Vec<OwnedTransition>> {
        let mut done = Vec::new();
        self.streams.complete_all(decisions, &mut done)?;
        Ok(done)
    }

    /// Applies the arbiter's decisions on `query` (from [`Worker::propose`]):
    /// completes last step's transitions with `takeover(s')`, steps every env and
    /// starts this step's transitions.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when the decisions do not match the batch or an env refuses the actions.
    pub fn apply(
        &mut self,
        query: &DecideQuery,
        decisions: &[ArbiterDecision],
    ) -> Result<StepOutput> {
        let mut output = StepOutput::default();
        self.streams
            .complete_all(decisions, &mut output.transitions)?;
        self.step_envs(decisions)?;
        let (od, ad) = (self.obs.len() / self.num_envs(), self.policy.act_dim());
        for (i, d) in decisions.iter().enumerate() {
            output.steps.add(d, self.out.cost[i]);
            let outcome = EnvOutcome {
                next_obs: &self.out.next_obs[i * od..(i + 1) * od],
                reward: self.out.reward[i],
                cost: self.out.cost[i],
                terminated: self.out.terminated[i],
                truncated: self.out.truncated[i],
            };
            let ended = self.streams.record(
                i,
                &query.obs[i * od..(i + 1) * od],
                &query.student_action[i * ad..(i + 1) * ad],
                d,
                outcome,
                &mut output.transitions,
            );
            if let Some(episode) = ended {
                output.episodes.push(episode);
                output.ended.push(i);
                self.env.episode_started(i);
            }
        }
        self.obs.copy_from_slice(&self.out.obs);
        Ok(output)
    }

    /// Steps every env with the decided behaviour actions (scaled from [-1, 1]).
    fn step_envs(&mut self, decisions: &[ArbiterDecision]) -> Result<()> {
        let space = self.env.env_ref().action_space().clone();
        let unit: Vec<f32> = decisions
            .iter()
            .flat_map(|d| d.action.iter().copied())
            .collect();
        let mut env_actions = vec![0.0; unit.len()];
        space.from_unit(&unit, &mut env_actions);
        self.env
            .env()
            .step(&env_actions, &mut self.out)
            .map_err(|e| ServiceError::InvalidArgument(e.to_string()))
    }
}
