//! The arbiter's domain logic: the teacher, its Q-ensemble and the intervention
//! rule, deciding a whole batch of states per call.
//!
//! During warmup (the run's first `warmup_steps` environment steps) the teacher drives
//! alone with clipped Gaussian noise and the ensemble trains on the
//! transitions it is fed; afterwards the rule decides. Where the teacher runs
//! with the environment (a rule-based driver reading the scene), its action
//! arrives in the query; otherwise the arbiter's hosted policy answers.

use std::borrow::Cow;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use ts2c_core::intervention::gaussian_samples;
use ts2c_core::{
    Batch, Checkpoint, Decision, DecisionQuery, EnsembleConfig, InterventionRule, NextAction,
    PolicyCache, QEnsemble, ReplayStore, RuleConfig, TeacherGaussian, Transition,
};

use crate::error::{Result, ServiceError};
use crate::roles::calibration::{Calibrated, CalibrationConfig, CalibrationStates};
use crate::roles::checkpoint::{self, RoleCheckpoint};
use crate::roles::task::HostedTeacher;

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
    /// TS2C's thresholds calibrated at the end of warmup. Default off.
    pub calibration: CalibrationConfig,
    /// The run's environment steps decided by the teacher alone before the rule
    /// takes over. Default 50,000 (paper).
    pub warmup_steps: u64,
    /// Std of the Gaussian noise on the teacher's warmup actions. Default 0.5 (paper).
    pub warmup_noise_std: f64,
    /// Keep training the ensemble after warmup. Default false (the paper trains it in warmup only).
    pub train_after_warmup: bool,
    /// Transitions the ensemble's replay store holds. Default 200,000.
    pub replay_capacity: usize,
    /// Largest batch one query may carry. Default 1024.
    pub max_batch: usize,
    /// Importance Advising with a deterministic teacher: the std of the
    /// Gaussian around its action that stands in for its distribution (the
    /// range of Q over one action is 0). Default 0.2.
    pub sample_std: f64,
    /// The teacher whose actions arrive with the transitions is a person: its
    /// recorded action at `s'` enters the ensemble's TD target as given, where a
    /// programmatic teacher's gets the target noise of Eq. 8. Default false.
    pub human_teacher: bool,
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
            calibration: CalibrationConfig::default(),
            warmup_steps: 50_000,
            warmup_noise_std: 0.5,
            train_after_warmup: false,
            replay_capacity: 200_000,
            max_batch: 1024,
            sample_std: 0.2,
            human_teacher: false,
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
    /// Per state, its episode's step (the wire carries it; no rule uses it).
    pub episode_step: Vec<u64>,
    /// `[batch, act_dim]` when the teacher runs with the environment.
    pub teacher_action: Option<Vec<f32>>,
    /// `[batch, K, act_dim]` student samples, when given.
    pub student_samples: Option<Vec<f32>>,
    /// `[batch, K, act_dim]` teacher samples, when given.
    pub teacher_samples: Option<Vec<f32>>,
    /// The teacher's actions come from the fallback (the external teacher was
    /// late or gone): where the teacher drives, the fallback does.
    pub fallback: bool,
    /// These are states of the run's own environments about to be stepped with
    /// the answers: they advance the run's schedule (warmup). Queries from
    /// outside (a client probing what the arbiter would do) leave it false.
    pub env_steps: bool,
    /// Who asks (a worker or env session id); empty when unknown.
    pub source: String,
    /// Per state, its env within `source` (empty when unknown).
    pub env_ids: Vec<u32>,
    /// Empty, or per state: its teacher action in `teacher_action` is given;
    /// the others are the hosted teacher's (an external teacher that answered
    /// for some states only).
    pub teacher_given: Vec<bool>,
    /// Empty, or per state: its teacher action is a person's (the web page),
    /// which drives warmup as given, without the exploration noise.
    pub human: Vec<bool>,
    /// Empty, or per state: the teacher takes it over whatever the rule says
    /// (a person's held takeover key); after warmup the branch is `human`.
    pub forced: Vec<bool>,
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
    /// The teacher's action came from the fallback.
    pub fallback: bool,
    /// The teacher's action is a person's.
    pub human: bool,
}

impl DecideQuery {
    /// State `i`'s teacher action is a person's.
    fn is_human(&self, i: usize) -> bool {
        self.human.get(i).copied().unwrap_or(false)
    }
}

/// Copies the rows of `src` (`width` values each) over those of `dst` where
/// `mask` is set: one teacher's actions standing in for another's per state.
pub(crate) fn copy_rows_where(dst: &mut [f32], src: &[f32], width: usize, mask: &[bool]) {
    for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
        dst[i * width..(i + 1) * width].copy_from_slice(&src[i * width..(i + 1) * width]);
    }
}

impl ArbiterDecision {
    /// What decided the action, as the transition it drives carries it.
    pub fn decided_by(&self) -> crate::roles::transition::DecidedBy {
        crate::roles::transition::DecidedBy {
            warmup: self.warmup,
            branch: self.decision.branch,
            fallback: self.fallback_drove(),
        }
    }

    /// The fallback drove: the teacher's action was used, and it came from the fallback.
    pub fn fallback_drove(&self) -> bool {
        self.fallback && self.decision.takeover
    }

    /// An intervention of the rule after warmup: what the penalty `-lambda T(s')`
    /// of the student's critic target charges (Eq. 10). The teacher drives in
    /// warmup too, but by the schedule, not because the rule intervened.
    pub fn intervened(&self) -> bool {
        self.decision.takeover && !self.warmup
    }
}

/// Counters a service reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ArbiterCounters {
    /// States decided.
    pub decided: u64,
    /// States decided for the run's own environment steps ([`DecideQuery::env_steps`]):
    /// the clock of the warmup schedule.
    pub env_steps: u64,
    /// States the teacher took over (warmup included).
    pub takeovers: u64,
    /// Transitions the ensemble trained on.
    pub transitions: u64,
    /// Ensemble updates.
    pub ensemble_updates: u64,
    /// States where the fallback drove for a late or absent external teacher.
    pub fallbacks: u64,
}

/// `[batch, K, act_dim]` samples of a K-sample rule: the query's, or drawn here.
type Samples<'q> = Cow<'q, [f32]>;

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
    calibration: Option<CalibrationStates>,
    calibrated: Option<Calibrated>,
}

/// What an arbiter checkpoint keeps besides its nets (JSON).
#[derive(serde::Serialize, serde::Deserialize)]
struct SavedState {
    #[serde(flatten)]
    counters: ArbiterCounters,
    #[serde(default)]
    calibrated: Option<Calibrated>,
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
        if let Some((od, ad)) = teacher.as_ref().map(HostedTeacher::dims)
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
        if config.rule.needs_teacher_gaussian()
            && !matches!(teacher, Some(HostedTeacher::Policy { .. }))
        {
            return Err(ServiceError::InvalidArgument(
                "the egpo rule judges the student's action under the teacher's own policy \
                 distribution: the teacher must be a policy file (for example \
                 teacher = \"teachers/driving-medium.safetensors\")"
                    .into(),
            ));
        }
        config.calibration.validate()?;
        let calibrates = matches!(config.rule, RuleConfig::Ts2c { .. })
            && config.calibration.takeover_rate > 0.0
            && config.warmup_steps > 0;
        let calibration = calibrates.then(|| {
            CalibrationStates::new(config.obs_dim, config.act_dim, config.calibration.states)
        });
        let k = config.rule.samples();
        if k > 0 && !matches!(teacher, Some(HostedTeacher::Policy { .. })) {
            let stand_in = matches!(config.rule, RuleConfig::Importance { .. });
            tracing::info!(
                samples = k,
                stand_in_std = stand_in.then_some(config.sample_std),
                "the teacher is deterministic (a rule, or actions given with each query): \
                 its expectation is its action and no teacher samples are drawn{}",
                if stand_in {
                    "; Importance Advising draws N(a_t, sample_std^2) instead"
                } else {
                    ""
                }
            );
        }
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
            calibration,
            calibrated: None,
        })
    }

    /// The thresholds calibrated at the end of warmup, once they are.
    pub fn calibrated(&self) -> Option<Calibrated> {
        self.calibrated
    }

    /// The TS2C thresholds the rule decides with now (configured or
    /// calibrated); `None` for other rules.
    pub fn thresholds(&self) -> Option<(f64, f64)> {
        match self.config.rule {
            RuleConfig::Ts2c { eps1, eps2, .. } => Some((eps1, eps2)),
            _ => None,
        }
    }

    /// Sets TS2C's thresholds from the kept warmup states (once, when warmup
    /// has ended). With no state kept (an arbiter restarted after warmup from
    /// a checkpoint without a calibration) the configured thresholds stay.
    ///
    /// # Errors
    /// Ensemble errors (the states stay, so the next decision tries again).
    fn calibrate(&mut self) -> Result<()> {
        let Some(states) = &self.calibration else {
            return Ok(());
        };
        if states.is_empty() {
            tracing::warn!("no warmup state kept to calibrate on: the configured eps1/eps2 stay");
            self.calibration = None;
            return Ok(());
        }
        let c = states.calibrate(&mut self.ensemble, &self.config.calibration)?;
        tracing::info!(
            eps1 = c.eps1,
            eps2 = c.eps2,
            states = c.states,
            rate = c.rate,
            gap_median = c.gap_p50,
            var_median = c.var_p50,
            "TS2C thresholds calibrated at the end of warmup"
        );
        self.set_thresholds(c)
    }

    /// Decides with calibrated thresholds from now on.
    ///
    /// # Errors
    /// [`ServiceError::Core`] for thresholds that are not finite (an ensemble gone NaN).
    fn set_thresholds(&mut self, c: Calibrated) -> Result<()> {
        if let RuleConfig::Ts2c { samples, .. } = self.config.rule {
            let rule = RuleConfig::Ts2c {
                eps1: c.eps1,
                eps2: c.eps2,
                samples,
            };
            self.rule = rule.build()?;
            self.config.rule = rule;
        }
        self.calibration = None;
        self.calibrated = Some(c);
        Ok(())
    }

    /// The settings.
    pub fn config(&self) -> &ArbiterConfig {
        &self.config
    }

    /// Counters so far.
    pub fn counters(&self) -> ArbiterCounters {
        self.counters
    }

    /// Whether a teacher of its own answers queries that carry no teacher action.
    pub fn hosts_teacher(&self) -> bool {
        self.teacher.is_some()
    }

    /// Still in warmup: fewer of the run's own environment steps decided than
    /// `warmup_steps` (decisions for outside callers do not count).
    pub fn in_warmup(&self) -> bool {
        self.counters.env_steps < self.config.warmup_steps
    }

    /// Whether the next transition fed trains the ensemble: one of the first
    /// `warmup_steps` fed (the warmup's, which may arrive after the warmup's
    /// decisions are done), or any with `train_after_warmup`.
    pub fn ensemble_learning(&self) -> bool {
        self.counters.transitions < self.config.warmup_steps || self.config.train_after_warmup
    }

    /// The ensemble (for checkpoints and inspection).
    pub fn ensemble(&self) -> &QEnsemble<f32> {
        &self.ensemble
    }

    /// Decides every state of `q` in one pass (Algorithm 1 of the paper: the
    /// teacher alone with noise during warmup, then the intervention rule).
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when no teacher action is given and no
    /// teacher is hosted, or the query does not fit the run's dimensions.
    pub fn decide(&mut self, q: &DecideQuery) -> Result<Vec<ArbiterDecision>> {
        let teacher = self.teacher_actions(q)?;
        let out = if self.in_warmup() {
            if q.env_steps
                && let Some(states) = &mut self.calibration
            {
                states.keep(&q.obs, &q.student_action, &teacher, q.batch);
            }
            self.warmup_decisions(q, &teacher)
        } else {
            self.calibrate()?;
            self.rule_decisions(q, &teacher)?
        };
        self.counters.decided += q.batch as u64;
        if q.env_steps {
            self.counters.env_steps += q.batch as u64;
        }
        for d in &out {
            self.counters.takeovers += u64::from(d.decision.takeover);
            self.counters.fallbacks += u64::from(d.fallback_drove());
        }
        Ok(out)
    }

    /// `a_t` for every state: given in the query, or from the hosted teacher.
    fn teacher_actions(&mut self, q: &DecideQuery) -> Result<Vec<f32>> {
        if let Some(t) = &q.teacher_action
            && (q.teacher_given.is_empty() || self.teacher.is_none())
        {
            return Ok(t.clone());
        }
        let Some(policy) = &self.teacher else {
            return Err(ServiceError::InvalidArgument(
                "no teacher_action given and this arbiter hosts no teacher".into(),
            ));
        };
        let mut out = vec![0.0; q.batch * self.config.act_dim];
        policy.act(
            &q.obs,
            q.batch,
            &mut self.teacher_cache,
            &mut self.rng,
            &mut out,
        );
        // Where an external teacher answered, its action stands.
        if let Some(given) = &q.teacher_action {
            copy_rows_where(&mut out, given, self.config.act_dim, &q.teacher_given);
        }
        Ok(out)
    }

    /// Warmup: the teacher drives alone, `clip(a_t + N(0, sigma^2))`.
    fn warmup_decisions(&mut self, q: &DecideQuery, teacher: &[f32]) -> Vec<ArbiterDecision> {
        teacher
            .chunks(self.config.act_dim)
            .enumerate()
            .map(|(i, t)| {
                // A person's action drives as given; a program's gets the noise.
                let std = if q.is_human(i) {
                    0.0
                } else {
                    self.config.warmup_noise_std
                };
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
                    decision: Decision::plain(true, ts2c_core::Branch::Always),
                    warmup: true,
                    fallback: q.fallback,
                    human: q.is_human(i),
                }
            })
            .collect()
    }

    /// After warmup: the rule decides each state from the ensemble; the
    /// behaviour action is `a_t` on takeover, else `a_s`.
    fn rule_decisions(&mut self, q: &DecideQuery, teacher: &[f32]) -> Result<Vec<ArbiterDecision>> {
        let samples = self.samples(q, teacher);
        let gaussian = self.teacher_gaussian(q)?;
        let query = DecisionQuery {
            batch: q.batch,
            obs: &q.obs,
            student_action: &q.student_action,
            teacher_action: teacher,
            student_samples: samples.as_ref().map(|(s, _)| &**s),
            teacher_samples: samples.as_ref().map(|(_, t)| &**t),
            teacher_gaussian: gaussian
                .as_ref()
                .map(|(mean, std)| TeacherGaussian { mean, std }),
        };
        self.rule
            .decide(&mut self.ensemble, &query, &mut self.decisions)?;
        // A person's takeover key overrules the rule (its diagnostics stay).
        for (d, _) in self
            .decisions
            .iter_mut()
            .zip(&q.forced)
            .filter(|(_, f)| **f)
        {
            d.takeover = true;
            d.branch = ts2c_core::Branch::Human;
        }
        let ad = self.config.act_dim;
        Ok(self
            .decisions
            .iter()
            .zip(teacher.chunks(ad).zip(q.student_action.chunks(ad)))
            .enumerate()
            .map(|(i, (d, (t, s)))| ArbiterDecision {
                action: if d.takeover { t.to_vec() } else { s.to_vec() },
                teacher_action: t.to_vec(),
                decision: *d,
                warmup: false,
                fallback: q.fallback,
                human: q.is_human(i),
            })
            .collect())
    }

    /// The hosted policy teacher's pre-squash Gaussian at the query's states,
    /// when the rule judges it (EGPO).
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when the query brings its own teacher
    /// action: the distribution judged would not be that teacher's.
    fn teacher_gaussian(&mut self, q: &DecideQuery) -> Result<Option<(Vec<f32>, Vec<f32>)>> {
        if !self.config.rule.needs_teacher_gaussian() {
            return Ok(None);
        }
        if q.teacher_action.is_some() {
            return Err(ServiceError::InvalidArgument(
                "the egpo rule judges the hosted teacher's policy; leave teacher_action empty"
                    .into(),
            ));
        }
        let (mut mean, mut std) = (Vec::new(), Vec::new());
        let hosted = self.teacher.as_ref().is_some_and(|t| {
            t.gaussian(
                &q.obs,
                q.batch,
                &mut self.teacher_cache,
                &mut mean,
                &mut std,
            )
        });
        Ok(hosted.then_some((mean, std)))
    }

    /// The student's and the teacher's samples of a K-sample rule (the
    /// expectations of Eq. 9): given in the query (borrowed), else drawn from
    /// the hosted teacher's policy. Without student samples the proposal is
    /// the one draw from `pi_s`; a deterministic teacher's expectation is its
    /// action (nothing is drawn), except for Importance Advising, whose range
    /// over one action would be 0: there `N(a_t, sample_std^2)` stands in for
    /// the teacher's distribution.
    fn samples<'q>(
        &mut self,
        q: &'q DecideQuery,
        teacher: &[f32],
    ) -> Option<(Samples<'q>, Samples<'q>)> {
        let k = self.config.rule.samples();
        if k == 0 {
            return None;
        }
        let student = Cow::Borrowed(
            q.student_samples
                .as_deref()
                .unwrap_or(q.student_action.as_slice()),
        );
        if let Some(given) = &q.teacher_samples {
            return Some((student, Cow::Borrowed(given.as_slice())));
        }
        let mut drawn = Vec::new();
        let hosted_answered = q.teacher_action.is_none();
        if let Some(policy) = self.teacher.as_ref().filter(|_| hosted_answered)
            && policy.sample_k(
                &q.obs,
                q.batch,
                k,
                &mut self.teacher_cache,
                &mut self.rng,
                &mut drawn,
            )
        {
            return Some((student, Cow::Owned(drawn)));
        }
        if matches!(self.config.rule, RuleConfig::Importance { .. }) {
            let (ad, std) = (self.config.act_dim, self.config.sample_std);
            gaussian_samples(teacher, ad, std, k, &mut self.rng, &mut drawn);
            return Some((student, Cow::Owned(drawn)));
        }
        Some((student, Cow::Owned(teacher.to_vec())))
    }

    /// Feeds one transition to the ensemble's store and, while the ensemble
    /// trains, runs one update (once a batch is available). It trains on the
    /// first `warmup_steps` transitions fed, the warmup's (Algorithm 1), however
    /// late they arrive after the decisions (the warmup may be decided before its
    /// transitions are stored), and on every one with `train_after_warmup`. The target's next
    /// action is the hosted teacher's at `s'`, or the recorded teacher action
    /// when no teacher is hosted, plus the target noise (a human's recorded
    /// action is used as given).
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] on a malformed transition (nothing is stored).
    pub fn observe(&mut self, t: &Transition<'_, f32>) -> Result<()> {
        let training = self.ensemble_learning();
        self.store
            .push(t)
            .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
        self.counters.transitions += 1;
        if !training || self.store.len() < self.config.ensemble.batch_size {
            return Ok(());
        }
        self.store.sample(&mut self.rng, &mut self.batch)?;
        match &self.teacher {
            Some(policy) => {
                // Eq. 8: a' ~ pi_t(.|s'), to which the ensemble adds its noise.
                let (cache, rng) = (&mut self.teacher_cache, &mut self.rng);
                let mut ask =
                    |obs: &[f32], n: usize, out: &mut [f32]| policy.act(obs, n, cache, rng, out);
                self.ensemble
                    .update(&self.batch, NextAction::Teacher(&mut ask))?;
            }
            None => {
                // No queryable teacher here: a' is the teacher's action recorded at s'.
                let recorded = self.batch.next_teacher_action.clone();
                let next = if self.config.human_teacher {
                    NextAction::Recorded(&recorded)
                } else {
                    NextAction::RecordedTeacher(&recorded)
                };
                self.ensemble.update(&self.batch, next)?;
            }
        }
        self.counters.ensemble_updates += 1;
        Ok(())
    }
}

impl RoleCheckpoint for Arbiter {
    const STATE_FILE: &'static str = "arbiter.safetensors";
    const STORE_FILE: &'static str = "ensemble_replay.safetensors";

    /// Writes the ensemble (members, targets, optimisers), counters (so warmup
    /// is not run again), the noise RNG and the ensemble's transition store.
    fn save(&self, dir: &Path) -> Result<()> {
        let mut ck = Checkpoint::default();
        self.ensemble.save_into(&mut ck, "ensemble");
        ck.put_rng("arbiter.rng", &self.rng);
        checkpoint::write(
            dir,
            Self::STATE_FILE,
            Self::STORE_FILE,
            ck,
            &SavedState {
                counters: self.counters,
                calibrated: self.calibrated,
            },
            &self.store,
        )
    }

    fn restore(&mut self, dir: &Path) -> Result<()> {
        let (ck, saved, store): (_, SavedState, _) = checkpoint::read(
            dir,
            Self::STATE_FILE,
            Self::STORE_FILE,
            self.config.replay_capacity,
        )?;
        self.ensemble.restore_from(&ck, "ensemble")?;
        self.rng = ck.get_rng("arbiter.rng")?;
        self.counters = saved.counters;
        self.store = store;
        if let Some(c) = saved.calibrated {
            self.set_thresholds(c)?;
        }
        Ok(())
    }
}
