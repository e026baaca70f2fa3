//! The simulator worker: a batch of environments, the student's local policy,
//! one decide query per step for the whole batch, and transitions published
//! once `takeover(s')` is known (one step later).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ts2c_core::{Checkpoint, PolicyCache, SquashedGaussian};
use ts2c_proto::v1 as pb;
use ts2c_sim::driving::{DrivingConfig, DrivingEnv, RuleTeacher, Teacher};
use ts2c_sim::{BatchedEnv, Pendulum, StepBatch};

use crate::error::{Result, ServiceError};
use crate::learner::OwnedTransition;

/// The environments a worker can drive.
pub enum WorkerEnv {
    /// Pendulum; its teacher runs in the arbiter (from observations).
    Pendulum(Pendulum),
    /// Driving scenes, with one rule teacher per env reading its scene (boxed: the env is large).
    Driving(Box<DrivingEnv>, Vec<RuleTeacher>),
}

impl WorkerEnv {
    /// `n` driving envs over `cfg` with the rule teacher `teacher`.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a bad config or unknown teacher.
    pub fn driving(n: usize, cfg: DrivingConfig, teacher: &str) -> Result<Self> {
        let env =
            DrivingEnv::new(n, cfg).map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
        let teachers = (0..n)
            .map(|_| RuleTeacher::named(teacher))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
        Ok(Self::Driving(Box::new(env), teachers))
    }

    fn env(&mut self) -> &mut dyn BatchedEnv {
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

    /// Teacher actions for every env, when the teacher runs with the envs.
    fn teacher_actions(&mut self, out: &mut Vec<f32>) -> bool {
        match self {
            Self::Pendulum(_) => false,
            Self::Driving(env, teachers) => {
                out.resize(teachers.len() * 2, 0.0);
                for (i, t) in teachers.iter_mut().enumerate() {
                    t.act(env.scene(i), &mut out[2 * i..2 * i + 2]);
                }
                true
            }
        }
    }

    fn episode_started(&mut self, i: usize) {
        if let Self::Driving(_, teachers) = self {
            teachers[i].reset();
        }
    }
}

/// A finished episode.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct EpisodeStats {
    /// Undiscounted return.
    pub reward: f64,
    /// Summed cost.
    pub cost: f64,
    /// Steps.
    pub length: u64,
    /// Share of steps the teacher took over.
    pub takeover_rate: f64,
}

/// What one worker step produced.
#[derive(Debug, Default)]
pub struct StepOutput {
    /// Transitions completed this step (takeover(s') known), ready to publish.
    pub transitions: Vec<OwnedTransition>,
    /// Episodes that ended this step.
    pub episodes: Vec<EpisodeStats>,
    /// Teacher takeovers among this step's decisions.
    pub takeovers: usize,
    /// This step was decided in warmup.
    pub warmup: bool,
}

/// A batch of envs with the student's local policy.
pub struct Worker {
    worker_id: String,
    run_id: String,
    env: WorkerEnv,
    policy: SquashedGaussian<f32>,
    policy_version: u64,
    cache: PolicyCache<f32>,
    rng: ChaCha8Rng,
    obs: Vec<f32>,
    out: StepBatch,
    teacher: Vec<f32>,
    pending: Vec<Option<OwnedTransition>>,
    seq: Vec<u64>,
    episode: Vec<(f64, f64, u64, u64)>,
}

impl Worker {
    /// A worker over `env`, starting from the learner's `policy`, its episodes seeded from `seed`.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when `policy` holds no policy for `env`'s spaces.
    pub fn new(
        worker_id: &str,
        run_id: &str,
        mut env: WorkerEnv,
        policy: &pb::Policy,
        seed: u64,
    ) -> Result<Self> {
        let actor = decode_policy(policy)?;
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
            worker_id: worker_id.into(),
            run_id: run_id.into(),
            env,
            policy: actor,
            policy_version: policy.version,
            cache: PolicyCache::default(),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x0bad_cafe),
            obs,
            out: StepBatch::default(),
            teacher: Vec::new(),
            pending: (0..n).map(|_| None).collect(),
            seq: vec![0; n],
            episode: vec![(0.0, 0.0, 0, 0); n],
        })
    }

    /// This worker's id (tags its transitions).
    pub fn worker_id(&self) -> &str {
        &self.worker_id
    }

    /// Envs in the batch.
    pub fn num_envs(&self) -> usize {
        self.pending.len()
    }

    /// Version of the local policy.
    pub fn policy_version(&self) -> u64 {
        self.policy_version
    }

    /// Replaces the local policy with a newer one from the learner.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when the bytes hold no policy of this worker's shape.
    pub fn set_policy(&mut self, policy: &pb::Policy) -> Result<()> {
        if policy.version <= self.policy_version || policy.safetensors.is_empty() {
            return Ok(());
        }
        let actor = decode_policy(policy)?;
        if actor.net.shape() != self.policy.net.shape() {
            return Err(ServiceError::InvalidArgument(
                "policy of another shape".into(),
            ));
        }
        self.policy = actor;
        self.policy_version = policy.version;
        Ok(())
    }

    /// The decide request for the current states: student samples and, where the
    /// teacher runs with the envs, its actions.
    pub fn propose(&mut self) -> pb::DecideRequest {
        let n = self.num_envs();
        let od = self.obs.len() / n;
        self.policy
            .sample(&self.obs, n, &mut self.cache, &mut self.rng);
        let ad = self.policy.act_dim();
        let with_teacher = self.env.teacher_actions(&mut self.teacher);
        let items = (0..n)
            .map(|i| pb::DecideItem {
                env_id: i as u32,
                step: self.episode[i].2,
                obs: self.obs[i * od..(i + 1) * od].to_vec(),
                student_action: self.cache.action()[i * ad..(i + 1) * ad].to_vec(),
                teacher_action: if with_teacher {
                    self.teacher[i * ad..(i + 1) * ad].to_vec()
                } else {
                    Vec::new()
                },
                ..Default::default()
            })
            .collect();
        pb::DecideRequest {
            run_id: self.run_id.clone(),
            worker_id: self.worker_id.clone(),
            items,
        }
    }

    /// Ends the run: completes the transitions still waiting for `takeover(s')`
    /// with the arbiter's decisions on the current states, without stepping.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when the response does not match the batch.
    pub fn finish(&mut self, resp: &pb::DecideResponse) -> Result<Vec<OwnedTransition>> {
        let mut done = Vec::new();
        self.complete_pending(resp, &mut done)?;
        Ok(done)
    }

    /// Completes last step's transitions with the decisions on their `s'`
    /// (`takeover(s')` and the teacher's action there), appending them to `out`.
    fn complete_pending(
        &mut self,
        resp: &pb::DecideResponse,
        out: &mut Vec<OwnedTransition>,
    ) -> Result<()> {
        if resp.decisions.len() != self.num_envs() {
            return Err(ServiceError::InvalidArgument(format!(
                "{} decisions for {} envs",
                resp.decisions.len(),
                self.num_envs()
            )));
        }
        for (d, pending) in resp.decisions.iter().zip(&mut self.pending) {
            if let Some(mut t) = pending.take() {
                t.takeover_next = d.takeover;
                t.next_teacher_action = d.teacher_action.clone();
                out.push(t);
            }
        }
        Ok(())
    }

    /// Applies the arbiter's decisions to the request from [`Worker::propose`]:
    /// completes last step's transitions with `takeover(s')`, steps every env and
    /// starts this step's transitions.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when the response does not match the batch or an env refuses the actions.
    pub fn apply(
        &mut self,
        req: &pb::DecideRequest,
        resp: &pb::DecideResponse,
    ) -> Result<StepOutput> {
        let n = self.num_envs();
        let space = self.env.env_ref().action_space().clone();
        let ad = space.dim();
        if let Some((i, d)) = resp
            .decisions
            .iter()
            .enumerate()
            .find(|(_, d)| d.action.len() != ad)
        {
            return Err(ServiceError::InvalidArgument(format!(
                "decision {i} has {} action values",
                d.action.len()
            )));
        }
        let mut output = StepOutput {
            warmup: resp.warmup,
            ..StepOutput::default()
        };
        self.complete_pending(resp, &mut output.transitions)?;
        let mut unit = Vec::with_capacity(n * ad);
        for d in &resp.decisions {
            unit.extend_from_slice(&d.action);
            output.takeovers += usize::from(d.takeover);
        }
        let mut env_actions = vec![0.0; n * ad];
        space.from_unit(&unit, &mut env_actions);
        self.env
            .env()
            .step(&env_actions, &mut self.out)
            .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
        let od = self.obs.len() / n;
        for (i, d) in resp.decisions.iter().enumerate() {
            let t = OwnedTransition {
                worker_id: self.worker_id.clone(),
                env_id: i as u32,
                seq: self.seq[i],
                obs: req.items[i].obs.clone(),
                next_obs: self.out.next_obs[i * od..(i + 1) * od].to_vec(),
                behavior_action: d.action.clone(),
                student_action: req.items[i].student_action.clone(),
                teacher_action: d.teacher_action.clone(),
                next_teacher_action: Vec::new(),
                reward: self.out.reward[i],
                cost: self.out.cost[i],
                terminated: self.out.terminated[i],
                truncated: self.out.truncated[i],
                takeover: d.takeover,
                takeover_next: false,
            };
            self.seq[i] += 1;
            let ep = &mut self.episode[i];
            ep.0 += f64::from(t.reward);
            ep.1 += f64::from(t.cost);
            ep.2 += 1;
            ep.3 += u64::from(d.takeover);
            if t.terminated || t.truncated {
                // s' ends the episode: no decision follows it, so takeover(s') is false.
                output.transitions.push(t);
                output.episodes.push(EpisodeStats {
                    reward: ep.0,
                    cost: ep.1,
                    length: ep.2,
                    takeover_rate: ep.3 as f64 / ep.2.max(1) as f64,
                });
                *ep = (0.0, 0.0, 0, 0);
                self.env.episode_started(i);
            } else {
                self.pending[i] = Some(t);
            }
        }
        self.obs.copy_from_slice(&self.out.obs);
        Ok(output)
    }
}

/// The policy in a learner's `Policy` message.
///
/// # Errors
/// [`ServiceError::Core`] when the bytes hold no policy.
pub(crate) fn decode_policy(policy: &pb::Policy) -> Result<SquashedGaussian<f32>> {
    let ck = Checkpoint::from_bytes(&policy.safetensors)?;
    Ok(SquashedGaussian::from_checkpoint(&ck)?)
}
