//! The arbiter's domain logic: the teacher, its Q-ensemble and the intervention
//! rule, deciding a whole batch of states per call.
//!
//! During warmup (the first `warmup_steps` decided states) the teacher drives
//! alone with clipped Gaussian noise and the ensemble trains on the
//! transitions it is fed; afterwards the rule decides. Where the teacher runs
//! with the environment (a rule-based driver reading the scene), its action
//! arrives in the query; otherwise the arbiter's hosted policy answers.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use ts2c_core::intervention::gaussian_samples;
use ts2c_core::{
    Batch, Decision, DecisionQuery, EnsembleConfig, InterventionRule, NextAction, PolicyCache,
    QEnsemble, ReplayStore, RuleConfig, SquashedGaussian, Transition,
};

use crate::error::{Result, ServiceError};

/// Settings of an arbiter.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ArbiterConfig {
    /// Run id this arbiter answers for.
    pub run_id: String,
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// The intervention rule. Default TS2C with the paper's thresholds.
    pub rule: RuleConfig,
    /// The teacher Q-ensemble.
    pub ensemble: EnsembleConfig,
    /// States decided by the teacher alone before the rule takes over. Default 50,000 (paper).
    pub warmup_steps: u64,
    /// Std of the Gaussian noise on the teacher's warmup actions. Default 0.5 (paper).
    pub warmup_noise_std: f64,
    /// Keep training the ensemble after warmup. Default false (the paper trains it in warmup only).
    pub train_after_warmup: bool,
    /// Transitions the ensemble's replay store holds. Default 200,000.
    pub replay_capacity: usize,
    /// Largest batch one query may carry. Default 1024.
    pub max_batch: usize,
    /// Std around a deterministic teacher's or student's action for K-sample rules. Default 0.2.
    pub sample_std: f64,
    /// Seed of the ensemble init and all noise. Default 0.
    pub seed: u64,
}

impl Default for ArbiterConfig {
    fn default() -> Self {
        Self {
            run_id: "default".into(),
            obs_dim: 0,
            act_dim: 0,
            rule: RuleConfig::ts2c(),
            ensemble: EnsembleConfig::default(),
            warmup_steps: 50_000,
            warmup_noise_std: 0.5,
            train_after_warmup: false,
            replay_capacity: 200_000,
            max_batch: 1024,
            sample_std: 0.2,
            seed: 0,
        }
    }
}

/// One batch of states to decide, already checked for shape and finiteness.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DecideQuery {
    /// States in the batch.
    pub batch: usize,
    /// `[batch, obs_dim]`.
    pub obs: Vec<f32>,
    /// `[batch, act_dim]`.
    pub student_action: Vec<f32>,
    /// `[batch, act_dim]` when the teacher runs with the environment.
    pub teacher_action: Option<Vec<f32>>,
    /// `[batch, K, act_dim]` student samples, when given.
    pub student_samples: Option<Vec<f32>>,
    /// `[batch, K, act_dim]` teacher samples, when given.
    pub teacher_samples: Option<Vec<f32>>,
}

/// The answer for one state.
#[derive(Clone, Debug, PartialEq)]
pub struct ArbiterDecision {
    /// Behaviour action.
    pub action: Vec<f32>,
    /// The teacher's action.
    pub teacher_action: Vec<f32>,
    /// The rule's decision (warmup: takeover with branch `Always`).
    pub decision: Decision,
    /// Decided during warmup.
    pub warmup: bool,
}

/// Counters a service reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ArbiterCounters {
    /// States decided.
    pub decided: u64,
    /// States the teacher took over (warmup included).
    pub takeovers: u64,
    /// Transitions the ensemble trained on.
    pub transitions: u64,
    /// Ensemble updates.
    pub ensemble_updates: u64,
}

/// A teacher the arbiter can run itself, from observations alone.
pub enum HostedTeacher {
    /// A policy checkpoint, driven deterministically (`tanh(mean)`).
    Policy(SquashedGaussian<f32>),
    /// The rule-based Pendulum controller.
    Pendulum(ts2c_sim::pendulum_teacher::PendulumTeacher),
}

impl HostedTeacher {
    fn dims(&self) -> Option<(usize, usize)> {
        match self {
            Self::Policy(p) => Some((p.obs_dim(), p.act_dim())),
            Self::Pendulum(_) => Some((3, 1)),
        }
    }

    /// Writes `[batch, act_dim]` actions for `[batch, obs_dim]` observations.
    pub fn act(&self, obs: &[f32], batch: usize, cache: &mut PolicyCache<f32>, out: &mut [f32]) {
        match self {
            Self::Policy(p) => p.deterministic(obs, batch, cache, out),
            Self::Pendulum(t) => t.act(obs, batch, out),
        }
    }
}

/// Teacher, ensemble and rule.
pub struct Arbiter {
    config: ArbiterConfig,
    ensemble: QEnsemble<f32>,
    rule: Box<dyn InterventionRule<f32>>,
    teacher: Option<HostedTeacher>,
    teacher_cache: PolicyCache<f32>,
    store: ReplayStore<f32>,
    batch: Batch<f32>,
    rng: ChaCha8Rng,
    counters: ArbiterCounters,
    decisions: Vec<Decision>,
    teacher_buf: Vec<f32>,
    samples: (Vec<f32>, Vec<f32>),
}

impl Arbiter {
    /// An arbiter with an optional hosted teacher policy (deterministic `tanh(mean)`).
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] on zero dimensions or a teacher of other dimensions.
    pub fn new(config: ArbiterConfig, teacher: Option<HostedTeacher>) -> Result<Self> {
        if config.obs_dim == 0 || config.act_dim == 0 || config.max_batch == 0 {
            return Err(ServiceError::InvalidArgument(
                "arbiter needs positive obs_dim, act_dim and max_batch".into(),
            ));
        }
        if let Some((od, ad)) = teacher.as_ref().and_then(HostedTeacher::dims)
            && (od, ad) != (config.obs_dim, config.act_dim)
        {
            return Err(ServiceError::InvalidArgument(format!(
                "teacher is obs {od} / act {ad}, the run is obs {} / act {}",
                config.obs_dim, config.act_dim
            )));
        }
        let ensemble = QEnsemble::new(
            config.obs_dim,
            config.act_dim,
            config.ensemble.clone(),
            config.seed,
        )?;
        let rule = config.rule.build()?;
        let store = ReplayStore::new(
            config.obs_dim,
            config.act_dim,
            config.replay_capacity.max(1),
        )?;
        Ok(Self {
            batch: Batch::zeros(config.ensemble.batch_size, config.obs_dim, config.act_dim),
            rng: ChaCha8Rng::seed_from_u64(config.seed ^ 0xa7b1_7e75),
            config,
            ensemble,
            rule,
            teacher,
            teacher_cache: PolicyCache::default(),
            store,
            counters: ArbiterCounters::default(),
            decisions: Vec::new(),
            teacher_buf: Vec::new(),
            samples: (Vec::new(), Vec::new()),
        })
    }

    /// The settings.
    pub fn config(&self) -> &ArbiterConfig {
        &self.config
    }

    /// Counters so far.
    pub fn counters(&self) -> ArbiterCounters {
        self.counters
    }

    /// Still in warmup.
    pub fn in_warmup(&self) -> bool {
        self.counters.decided < self.config.warmup_steps
    }

    /// The ensemble (for checkpoints and inspection).
    pub fn ensemble(&self) -> &QEnsemble<f32> {
        &self.ensemble
    }

    /// Decides every state of `q` in one pass.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when no teacher action is given and no
    /// teacher is hosted, or the query does not fit the run's dimensions.
    pub fn decide(&mut self, q: &DecideQuery) -> Result<Vec<ArbiterDecision>> {
        let ad = self.config.act_dim;
        let teacher: &[f32] = match (&q.teacher_action, &self.teacher) {
            (Some(t), _) => t,
            (None, Some(policy)) => {
                self.teacher_buf.resize(q.batch * ad, 0.0);
                policy.act(
                    &q.obs,
                    q.batch,
                    &mut self.teacher_cache,
                    &mut self.teacher_buf,
                );
                &self.teacher_buf
            }
            (None, None) => {
                return Err(ServiceError::InvalidArgument(
                    "no teacher_action given and this arbiter hosts no teacher".into(),
                ));
            }
        };
        let teacher = teacher.to_vec();
        let warmup = self.in_warmup();
        if warmup {
            let std = self.config.warmup_noise_std;
            let out = (0..q.batch)
                .map(|b| {
                    let t = &teacher[b * ad..(b + 1) * ad];
                    let action = t
                        .iter()
                        .map(|a| {
                            (a + (std * self.rng.sample::<f64, _>(StandardNormal)) as f32)
                                .clamp(-1.0, 1.0)
                        })
                        .collect();
                    ArbiterDecision {
                        action,
                        teacher_action: t.to_vec(),
                        decision: warmup_decision(),
                        warmup: true,
                    }
                })
                .collect();
            self.count(q.batch, q.batch);
            return Ok(out);
        }
        let k = self.config.rule.samples();
        let (ss, ts) = &mut self.samples;
        let (student_samples, teacher_samples) = if k > 0 {
            let student = match &q.student_samples {
                Some(s) => s.as_slice(),
                None => {
                    gaussian_samples(
                        &q.student_action,
                        ad,
                        self.config.sample_std,
                        k,
                        &mut self.rng,
                        ss,
                    );
                    ss.as_slice()
                }
            };
            let teacher_s = match &q.teacher_samples {
                Some(s) => s.as_slice(),
                None => {
                    gaussian_samples(&teacher, ad, self.config.sample_std, k, &mut self.rng, ts);
                    ts.as_slice()
                }
            };
            (Some(student), Some(teacher_s))
        } else {
            (None, None)
        };
        let query = DecisionQuery {
            batch: q.batch,
            obs: &q.obs,
            student_action: &q.student_action,
            teacher_action: &teacher,
            student_samples,
            teacher_samples,
            teacher_std: None,
        };
        self.rule
            .decide(&mut self.ensemble, &query, &mut self.decisions)?;
        let out: Vec<ArbiterDecision> = self
            .decisions
            .iter()
            .enumerate()
            .map(|(b, d)| {
                let t = &teacher[b * ad..(b + 1) * ad];
                let s = &q.student_action[b * ad..(b + 1) * ad];
                ArbiterDecision {
                    action: if d.takeover { t.to_vec() } else { s.to_vec() },
                    teacher_action: t.to_vec(),
                    decision: *d,
                    warmup: false,
                }
            })
            .collect();
        let takeovers = out.iter().filter(|d| d.decision.takeover).count();
        self.count(q.batch, takeovers);
        Ok(out)
    }

    fn count(&mut self, decided: usize, takeovers: usize) {
        self.counters.decided += decided as u64;
        self.counters.takeovers += takeovers as u64;
    }

    /// Writes the arbiter's state into `dir`: the ensemble (members, targets,
    /// optimisers), counters (so warmup is not run again), the noise RNG and the
    /// ensemble's transition store.
    ///
    /// # Errors
    /// [`ServiceError::Core`] when a file cannot be written.
    pub fn save(&self, dir: &std::path::Path) -> Result<()> {
        std::fs::create_dir_all(dir)
            .map_err(|e| ServiceError::Transport(format!("{}: {e}", dir.display())))?;
        let mut ck = ts2c_core::Checkpoint::default();
        self.ensemble.save_into(&mut ck, "ensemble");
        ck.put_rng("arbiter.rng", &self.rng);
        let c = self.counters;
        ck.set_meta("arbiter.decided", c.decided);
        ck.set_meta("arbiter.takeovers", c.takeovers);
        ck.set_meta("arbiter.transitions", c.transitions);
        ck.set_meta("arbiter.ensemble_updates", c.ensemble_updates);
        ck.save(&dir.join("arbiter.safetensors"))?;
        self.store.save(&dir.join("ensemble_replay.safetensors"))?;
        Ok(())
    }

    /// Restores from `dir` when [`Arbiter::save`] wrote there; returns whether it did.
    ///
    /// # Errors
    /// As [`Arbiter::restore`], when a checkpoint is there but cannot be read.
    pub fn restore_if_present(&mut self, dir: &std::path::Path) -> Result<bool> {
        if !dir.join("arbiter.safetensors").exists() {
            return Ok(false);
        }
        self.restore(dir).map(|()| true)
    }

    /// Restores what [`Arbiter::save`] wrote into an arbiter of the same config.
    ///
    /// # Errors
    /// [`ServiceError::Core`] when the files are missing or from another shape.
    pub fn restore(&mut self, dir: &std::path::Path) -> Result<()> {
        let ck = ts2c_core::Checkpoint::load(&dir.join("arbiter.safetensors"))?;
        self.ensemble.restore_from(&ck, "ensemble")?;
        self.rng = ck.get_rng("arbiter.rng")?;
        self.counters = ArbiterCounters {
            decided: ck.meta("arbiter.decided")?,
            takeovers: ck.meta("arbiter.takeovers")?,
            transitions: ck.meta("arbiter.transitions")?,
            ensemble_updates: ck.meta("arbiter.ensemble_updates")?,
        };
        self.store = ReplayStore::load(
            &dir.join("ensemble_replay.safetensors"),
            self.config.replay_capacity,
        )?;
        Ok(())
    }

    /// Feeds one transition to the ensemble's store and, while the ensemble
    /// trains, runs one update (once a batch is available). The target's next
    /// action is the hosted teacher's at `s'` plus noise, or the recorded
    /// teacher action when no teacher is hosted.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] on a malformed transition (nothing is stored).
    pub fn observe(&mut self, t: &Transition<'_, f32>) -> Result<()> {
        self.store
            .push(t)
            .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
        self.counters.transitions += 1;
        let training = self.in_warmup() || self.config.train_after_warmup;
        if !training || self.store.len() < self.config.ensemble.batch_size {
            return Ok(());
        }
        self.store.sample(&mut self.rng, &mut self.batch)?;
        match &self.teacher {
            Some(policy) => {
                let cache = &mut self.teacher_cache;
                let mut ask =
                    |obs: &[f32], n: usize, out: &mut [f32]| policy.act(obs, n, cache, out);
                self.ensemble
                    .update(&self.batch, NextAction::Teacher(&mut ask))?;
            }
            None => {
                // No queryable teacher here: a' is the teacher's action recorded at s'.
                let recorded = self.batch.next_teacher_action.clone();
                self.ensemble
                    .update(&self.batch, NextAction::Recorded(&recorded))?;
            }
        }
        self.counters.ensemble_updates += 1;
        Ok(())
    }
}

fn warmup_decision() -> Decision {
    Decision::plain(true, ts2c_core::Branch::Always)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> ArbiterConfig {
        ArbiterConfig {
            obs_dim: 2,
            act_dim: 1,
            ensemble: EnsembleConfig {
                members: 2,
                hidden: vec![4],
                batch_size: 4,
                ..EnsembleConfig::default()
            },
            warmup_steps: 100,
            replay_capacity: 50,
            ..ArbiterConfig::default()
        }
    }

    fn feed(arbiter: &mut Arbiter, n: usize) {
        for i in 0..n {
            let x = i as f32 * 0.1;
            arbiter
                .observe(&Transition {
                    obs: &[x, -x],
                    next_obs: &[x + 0.1, -x],
                    behavior_action: &[0.1],
                    student_action: &[0.1],
                    teacher_action: &[0.2],
                    next_teacher_action: &[0.3],
                    reward: 1.0,
                    cost: 0.0,
                    terminated: false,
                    truncated: false,
                    takeover: true,
                    takeover_next: true,
                })
                .unwrap();
        }
    }

    #[test]
    fn warmup_transitions_train_the_ensemble_with_and_without_a_hosted_teacher() {
        // Without a hosted teacher the target uses the recorded next teacher action.
        let mut recorded = Arbiter::new(config(), None).unwrap();
        feed(&mut recorded, 10);
        assert_eq!(recorded.counters().transitions, 10);
        assert_eq!(
            recorded.counters().ensemble_updates,
            7,
            "one update per transition once a batch is stored"
        );
        let policy = SquashedGaussian::new(
            2,
            1,
            &[4],
            ts2c_core::PolicyConfig::default(),
            &mut ChaCha8Rng::seed_from_u64(0),
        )
        .unwrap();
        let mut hosted = Arbiter::new(config(), Some(HostedTeacher::Policy(policy))).unwrap();
        feed(&mut hosted, 10);
        assert_eq!(hosted.counters().ensemble_updates, 7);
    }
}
