//! Intervention rules: given states, the student's and the teacher's actions,
//! decide per state whether the teacher takes over.
//!
//! All rules sit behind [`InterventionRule`], return a [`Decision`] per state
//! with the branch that fired and the statistics behind it, and query the
//! teacher Q-ensemble at most once per call (all pairs in one batched pass).

use rand::Rng;
use rand_distr::StandardNormal;

use crate::ensemble::{EnsembleValues, QEnsemble};
use crate::error::{Error, Result};
use crate::real::Real;

/// Which rule, with its thresholds.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum RuleConfig {
    /// TS2C value-based rule (Xue et al., ICLR 2023, Eq. 9).
    Ts2c {
        /// Threshold on the mean value gap. Default 1.2 (paper).
        #[serde(default = "defaults::eps1")]
        eps1: f64,
        /// Threshold on the ensemble variance of the student's value. Default 2.5 (paper).
        #[serde(default = "defaults::eps2")]
        eps2: f64,
        /// K samples from each policy to estimate the expectations of Eq. 9; 0
        /// uses the proposed actions (one draw each). A deterministic teacher's
        /// expectation is its action: nothing is sampled for it. Default 0.
        #[serde(default)]
        samples: usize,
    },
    /// EGPO (Peng et al., CoRL 2021): the teacher takes over when the
    /// student's action is unlikely under the teacher's own policy, its density
    /// below `1 - free_level` (EGPO's released code). The density is that of the
    /// Gaussian the teacher samples from, before its tanh squash, at
    /// `atanh(a_s)`; the teacher must be a policy (its mean and std are needed).
    Egpo {
        /// Default 0.95 (EGPO's training script).
        #[serde(default = "defaults::free_level")]
        free_level: f64,
    },
    /// The paper's ablation "action-based rule inside TS2C": the student's action
    /// is unlikely under a Gaussian around the teacher's action.
    Action {
        /// Takeover when the teacher's density of the student's action is below `1 - free_level`. Default 0.95.
        #[serde(default = "defaults::free_level")]
        free_level: f64,
        /// Std used for a deterministic teacher. Default 0.2.
        #[serde(default = "defaults::teacher_std")]
        teacher_std: f64,
    },
    /// Importance Advising: range of Q over sampled teacher actions.
    Importance {
        /// Threshold on `max - min` of Q. Default 2.8 (paper).
        #[serde(default = "defaults::importance_eps")]
        eps: f64,
        /// Teacher actions sampled per state. Default 10.
        #[serde(default = "defaults::importance_samples")]
        samples: usize,
    },
    /// Plain SAC: the teacher never takes over.
    None,
    /// The teacher always drives.
    Always,
}

/// Field defaults of [`RuleConfig`], so a config may name a rule by its `kind` alone.
mod defaults {
    pub(super) fn eps1() -> f64 {
        1.2
    }
    pub(super) fn eps2() -> f64 {
        2.5
    }
    pub(super) fn free_level() -> f64 {
        0.95
    }
    pub(super) fn teacher_std() -> f64 {
        0.2
    }
    pub(super) fn importance_eps() -> f64 {
        2.8
    }
    pub(super) fn importance_samples() -> usize {
        10
    }
}

impl RuleConfig {
    /// The TS2C rule with the paper's thresholds.
    pub fn ts2c() -> Self {
        Self::Ts2c {
            eps1: defaults::eps1(),
            eps2: defaults::eps2(),
            samples: 0,
        }
    }

    /// EGPO's rule with its free level.
    pub fn egpo() -> Self {
        Self::Egpo {
            free_level: defaults::free_level(),
        }
    }

    /// Whether the rule judges the teacher's policy distribution
    /// ([`DecisionQuery::teacher_gaussian`] must be given).
    pub fn needs_teacher_gaussian(&self) -> bool {
        matches!(self, Self::Egpo { .. })
    }

    /// Whether the rule decides with the teacher's Q-ensemble (value-based: TS2C,
    /// Importance Advising), which must be trained first.
    pub fn needs_ensemble(&self) -> bool {
        matches!(self, Self::Ts2c { .. } | Self::Importance { .. })
    }

    /// The action rule with EGPO's free level.
    pub fn action() -> Self {
        Self::Action {
            free_level: defaults::free_level(),
            teacher_std: defaults::teacher_std(),
        }
    }

    /// Importance Advising with the paper's threshold.
    pub fn importance() -> Self {
        Self::Importance {
            eps: defaults::importance_eps(),
            samples: defaults::importance_samples(),
        }
    }

    /// Teacher actions per state the rule estimates its expectations from
    /// ([`DecisionQuery::teacher_samples`]); 0 means none.
    pub fn samples(&self) -> usize {
        match self {
            Self::Ts2c { samples, .. } | Self::Importance { samples, .. } => *samples,
            _ => 0,
        }
    }

    /// Student actions per state the rule estimates `E_{a ~ pi_s}` from
    /// ([`DecisionQuery::student_samples`], TS2C only); 0 means none.
    pub fn student_samples(&self) -> usize {
        match self {
            Self::Ts2c { samples, .. } => *samples,
            _ => 0,
        }
    }

    /// Builds the rule.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] on a negative or non-finite threshold.
    pub fn build<T: Real>(&self) -> Result<Box<dyn InterventionRule<T>>> {
        let finite = |x: f64, name: &str| {
            if x.is_finite() {
                Ok(())
            } else {
                Err(Error::InvalidConfig(format!("{name} must be finite")))
            }
        };
        Ok(match *self {
            Self::Ts2c {
                eps1,
                eps2,
                samples,
            } => {
                finite(eps1, "eps1")?;
                finite(eps2, "eps2")?;
                Box::new(Ts2cRule {
                    eps1,
                    eps2,
                    samples,
                    values: EnsembleValues::default(),
                    pairs: Pairs::default(),
                })
            }
            Self::Action {
                free_level,
                teacher_std,
            } => {
                if !(0.0..1.0).contains(&free_level) || teacher_std.is_nan() || teacher_std <= 0.0 {
                    return Err(Error::InvalidConfig(
                        "action rule: free_level in [0, 1), teacher_std > 0".into(),
                    ));
                }
                Box::new(ActionRule {
                    free_level,
                    teacher_std,
                })
            }
            Self::Egpo { free_level } => {
                if !(0.0..1.0).contains(&free_level) {
                    return Err(Error::InvalidConfig(
                        "egpo rule: free_level in [0, 1)".into(),
                    ));
                }
                Box::new(EgpoRule { free_level })
            }
            Self::Importance { eps, samples } => {
                finite(eps, "eps")?;
                if samples < 2 {
                    return Err(Error::InvalidConfig(
                        "importance rule needs at least 2 samples".into(),
                    ));
                }
                Box::new(ImportanceRule {
                    eps,
                    samples,
                    values: EnsembleValues::default(),
                    pairs: Pairs::default(),
                })
            }
            Self::None => Box::new(ConstantRule { takeover: false }),
            Self::Always => Box::new(ConstantRule { takeover: true }),
        })
    }
}

/// One batch of states to decide on. Row-major: `[batch, obs_dim]`, `[batch, act_dim]`,
/// samples `[batch, K, act_dim]`.
#[derive(Clone, Copy, Debug)]
pub struct DecisionQuery<'a, T> {
    /// States in the batch.
    pub batch: usize,
    /// Observations.
    pub obs: &'a [T],
    /// The student's proposed actions.
    pub student_action: &'a [T],
    /// The teacher's proposed actions.
    pub teacher_action: &'a [T],
    /// K samples from the student's policy per state, when the rule uses them.
    pub student_samples: Option<&'a [T]>,
    /// K samples from the teacher's policy per state, when the rule uses them.
    pub teacher_samples: Option<&'a [T]>,
    /// The teacher's policy distribution at each state, when the teacher is a policy.
    pub teacher_gaussian: Option<TeacherGaussian<'a, T>>,
}

/// A stochastic teacher's policy at a batch of states: the Gaussian it samples
/// from before its tanh squash, `[batch, act_dim]` each.
#[derive(Clone, Copy, Debug)]
pub struct TeacherGaussian<'a, T> {
    /// Means.
    pub mean: &'a [T],
    /// Standard deviations.
    pub std: &'a [T],
}

/// Which test decided a state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Branch {
    /// The student kept control.
    Student,
    /// TS2C: the mean value gap exceeded eps1.
    ValueGap,
    /// TS2C: the ensemble variance of the student's value exceeded eps2.
    Uncertainty,
    /// Action and EGPO rules: the student's action is unlikely under the teacher.
    ActionUnlikely,
    /// Importance Advising: the range of Q over teacher actions exceeded eps.
    ValueRange,
    /// The `always` rule.
    Always,
    /// A person at the teacher's controls took over (a held key, as in HACO),
    /// beside the rule: no rule decides this branch, the arbiter sets it.
    Human,
}

/// A takeover flag with the diagnostics behind it; fields a rule does not compute are `None`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Decision {
    /// Whether the teacher takes over.
    pub takeover: bool,
    /// The branch that decided.
    pub branch: Branch,
    /// `mean_i[Q_i(s, a_t) - Q_i(s, a_s)]`.
    pub mean_dq: Option<f64>,
    /// `mean_i Q_i(s, a_t)`.
    pub q_teacher_mean: Option<f64>,
    /// `mean_i Q_i(s, a_s)`.
    pub q_student_mean: Option<f64>,
    /// `var_i Q_i(s, a_s)`.
    pub q_student_var: Option<f64>,
    /// `max - min` of the ensemble-mean Q over sampled teacher actions.
    pub q_range: Option<f64>,
    /// Teacher's density of the student's action.
    pub action_density: Option<f64>,
}

impl Decision {
    /// A decision with no diagnostics (rules that evaluate nothing, warmup).
    pub fn plain(takeover: bool, branch: Branch) -> Self {
        Self {
            takeover,
            branch,
            mean_dq: None,
            q_teacher_mean: None,
            q_student_mean: None,
            q_student_var: None,
            q_range: None,
            action_density: None,
        }
    }
}

/// An intervention function `T(s)`.
pub trait InterventionRule<T: Real>: Send {
    /// Short name (`ts2c`, `action`, `importance`, `none`, `always`).
    fn name(&self) -> &'static str;

    /// Decides every state of `query`, replacing the contents of `out`.
    ///
    /// # Errors
    /// [`Error::Shape`] when the query's slices do not match its batch and the
    /// ensemble's dimensions, or samples the rule needs are missing.
    fn decide(
        &mut self,
        ensemble: &mut QEnsemble<T>,
        query: &DecisionQuery<'_, T>,
        out: &mut Vec<Decision>,
    ) -> Result<()>;
}

fn check_query<T: Real>(q: &DecisionQuery<'_, T>, obs_dim: usize, act_dim: usize) -> Result<()> {
    let expect = |name: &str, got: usize, want: usize| {
        if got == want {
            Ok(())
        } else {
            Err(Error::Shape(format!(
                "{name}: {got} values, expected {want}"
            )))
        }
    };
    expect("obs", q.obs.len(), q.batch * obs_dim)?;
    expect("student_action", q.student_action.len(), q.batch * act_dim)?;
    expect("teacher_action", q.teacher_action.len(), q.batch * act_dim)?;
    if let Some(g) = q.teacher_gaussian {
        expect("teacher mean", g.mean.len(), q.batch * act_dim)?;
        expect("teacher std", g.std.len(), q.batch * act_dim)?;
    }
    Ok(())
}

/// How many samples per state a sample buffer holds.
fn samples_per_state<T>(buf: &[T], batch: usize, act_dim: usize, name: &str) -> Result<usize> {
    let per_state = batch * act_dim;
    if per_state == 0 || buf.is_empty() || !buf.len().is_multiple_of(per_state) {
        return Err(Error::Shape(format!(
            "{name}: {} values is not a whole number of samples for {batch} states",
            buf.len()
        )));
    }
    Ok(buf.len() / per_state)
}

/// (s, a) pairs assembled for one batched ensemble pass.
#[derive(Clone, Debug, Default)]
struct Pairs<T> {
    /// The state (row of the query's observations) of each pair.
    state: Vec<usize>,
    act: Vec<T>,
}

impl<T: Real> Pairs<T> {
    fn clear(&mut self) {
        self.state.clear();
        self.act.clear();
    }

    /// The ensemble's values of every pair, over the query's `states` observations.
    fn evaluate(
        &self,
        ens: &mut QEnsemble<T>,
        obs: &[T],
        states: usize,
        out: &mut EnsembleValues,
    ) -> Result<()> {
        ens.evaluate_shared_obs(obs, states, &self.act, &self.state, out)
    }

    /// Appends `k` pairs (s_b, actions[b, j]) for every state b.
    fn push_group(&mut self, actions: &[T], act_dim: usize, batch: usize, k: usize) {
        for b in 0..batch {
            for j in 0..k {
                self.state.push(b);
                let a = (b * k + j) * act_dim;
                self.act.extend_from_slice(&actions[a..a + act_dim]);
            }
        }
    }
}

/// Per-member mean over the `k` pairs of state `b` in the group starting at `offset`.
fn member_expectation(v: &EnsembleValues, member: usize, offset: usize, b: usize, k: usize) -> f64 {
    let row = v.member(member);
    row[offset + b * k..offset + (b + 1) * k]
        .iter()
        .sum::<f64>()
        / k as f64
}

/// TS2C: `mean_i[E_t Q_i - E_s Q_i] > eps1` or `var_i[E_s Q_i] > eps2` (Xue et al., ICLR 2023, Eq. 9).
struct Ts2cRule<T> {
    eps1: f64,
    eps2: f64,
    samples: usize,
    values: EnsembleValues,
    pairs: Pairs<T>,
}

/// The TS2C decision from per-member expected values of the teacher's and the student's actions.
pub fn ts2c_takeover(q_teacher: &[f64], q_student: &[f64], eps1: f64, eps2: f64) -> Decision {
    let n = q_teacher.len() as f64;
    let mean_t = q_teacher.iter().sum::<f64>() / n;
    let mean_s = q_student.iter().sum::<f64>() / n;
    let mean_dq = q_teacher
        .iter()
        .zip(q_student)
        .map(|(t, s)| t - s)
        .sum::<f64>()
        / n;
    let var_s = q_student.iter().map(|s| (s - mean_s).powi(2)).sum::<f64>() / n;
    let branch = if mean_dq > eps1 {
        Branch::ValueGap
    } else if var_s > eps2 {
        Branch::Uncertainty
    } else {
        Branch::Student
    };
    Decision {
        takeover: branch != Branch::Student,
        branch,
        mean_dq: Some(mean_dq),
        q_teacher_mean: Some(mean_t),
        q_student_mean: Some(mean_s),
        q_student_var: Some(var_s),
        q_range: None,
        action_density: None,
    }
}

impl<T: Real> InterventionRule<T> for Ts2cRule<T> {
    fn name(&self) -> &'static str {
        "ts2c"
    }

    fn decide(
        &mut self,
        ens: &mut QEnsemble<T>,
        q: &DecisionQuery<'_, T>,
        out: &mut Vec<Decision>,
    ) -> Result<()> {
        let (od, ad) = (ens.obs_dim(), ens.act_dim());
        check_query(q, od, ad)?;
        let (teacher, kt) = match (self.samples, q.teacher_samples) {
            (0, _) => (q.teacher_action, 1),
            (_, Some(s)) => (s, samples_per_state(s, q.batch, ad, "teacher_samples")?),
            (k, None) => {
                return Err(Error::Shape(format!(
                    "ts2c rule with samples = {k} needs teacher_samples"
                )));
            }
        };
        let (student, ks) = match (self.samples, q.student_samples) {
            (0, _) => (q.student_action, 1),
            (_, Some(s)) => (s, samples_per_state(s, q.batch, ad, "student_samples")?),
            (k, None) => {
                return Err(Error::Shape(format!(
                    "ts2c rule with samples = {k} needs student_samples"
                )));
            }
        };
        self.pairs.clear();
        self.pairs.push_group(teacher, ad, q.batch, kt);
        self.pairs.push_group(student, ad, q.batch, ks);
        self.pairs.evaluate(ens, q.obs, q.batch, &mut self.values)?;
        let n = self.values.members;
        let student_offset = q.batch * kt;
        out.clear();
        let (mut qt, mut qs) = (vec![0.0; n], vec![0.0; n]);
        for b in 0..q.batch {
            for i in 0..n {
                qt[i] = member_expectation(&self.values, i, 0, b, kt);
                qs[i] = member_expectation(&self.values, i, student_offset, b, ks);
            }
            out.push(ts2c_takeover(&qt, &qs, self.eps1, self.eps2));
        }
        Ok(())
    }
}

/// EGPO-like: takeover when `prod_j N(a_s_j; a_t_j, std_j) < 1 - free_level`.
struct ActionRule {
    free_level: f64,
    teacher_std: f64,
}

impl<T: Real> InterventionRule<T> for ActionRule {
    fn name(&self) -> &'static str {
        "action"
    }

    fn decide(
        &mut self,
        ens: &mut QEnsemble<T>,
        q: &DecisionQuery<'_, T>,
        out: &mut Vec<Decision>,
    ) -> Result<()> {
        let ad = ens.act_dim();
        check_query(q, ens.obs_dim(), ad)?;
        out.clear();
        for b in 0..q.batch {
            let density = gaussian_density((b * ad..(b + 1) * ad).map(|i| {
                let std = q
                    .teacher_gaussian
                    .map_or(self.teacher_std, |g| g.std[i].to_f64_lossy());
                (
                    q.student_action[i].to_f64_lossy(),
                    q.teacher_action[i].to_f64_lossy(),
                    std,
                )
            }));
            out.push(unlikely_action(density, self.free_level));
        }
        Ok(())
    }
}

/// `prod_j N(x_j; mean_j, std_j^2)` over `(x, mean, std)` per dimension.
fn gaussian_density(dims: impl Iterator<Item = (f64, f64, f64)>) -> f64 {
    let norm = (2.0 * std::f64::consts::PI).sqrt();
    dims.map(|(x, mean, std)| {
        let z = (x - mean) / std;
        (-0.5 * z * z).exp() / (std * norm)
    })
    .product()
}

/// The density of a Gaussian with per-dimension `std` at its own mean,
/// `prod_j 1 / (std_j sqrt(2 pi))`: the most any action can have under it.
pub fn peak_density(std: &[f64]) -> f64 {
    let norm = (2.0 * std::f64::consts::PI).sqrt();
    std.iter().map(|s| 1.0 / (s * norm)).product()
}

/// How far EGPO's switch lets the student stray from the teacher: the largest
/// offset `d`, the same in every pre-tanh action dimension, at which the
/// teacher's Gaussian (per-dimension `std`) still has density `1 - free_level`,
/// from `prod_j N(m_j + d; m_j, std_j^2) = 1 - free_level`. `None` when even the
/// teacher's own mean has less: EGPO then takes over whatever the student does.
/// A teacher's spread, not its skill, sets how often EGPO intervenes.
pub fn egpo_margin(std: &[f64], free_level: f64) -> Option<f64> {
    let log_peak = peak_density(std).ln();
    let log_threshold = (1.0 - free_level).ln();
    let precision: f64 = std.iter().map(|s| 1.0 / (s * s)).sum();
    (log_peak >= log_threshold).then(|| (2.0 * (log_peak - log_threshold) / precision).sqrt())
}

/// The action-based decision: takeover when the density is below `1 - free_level`.
fn unlikely_action(density: f64, free_level: f64) -> Decision {
    let takeover = density < 1.0 - free_level;
    let branch = if takeover {
        Branch::ActionUnlikely
    } else {
        Branch::Student
    };
    let mut d = Decision::plain(takeover, branch);
    d.action_density = Some(density);
    d
}

/// EGPO: takeover when `prod_j N(atanh(a_s,j); mean_t,j, std_t,j) < 1 - free_level`.
struct EgpoRule {
    free_level: f64,
}

/// Largest `|a|` whose `atanh` is taken: a saturated action stays finite.
const ATANH_LIMIT: f64 = 1.0 - 1e-6;

impl<T: Real> InterventionRule<T> for EgpoRule {
    fn name(&self) -> &'static str {
        "egpo"
    }

    fn decide(
        &mut self,
        ens: &mut QEnsemble<T>,
        q: &DecisionQuery<'_, T>,
        out: &mut Vec<Decision>,
    ) -> Result<()> {
        let ad = ens.act_dim();
        check_query(q, ens.obs_dim(), ad)?;
        let Some(g) = q.teacher_gaussian else {
            return Err(Error::InvalidConfig(
                "the egpo rule needs the teacher's policy distribution: a policy teacher".into(),
            ));
        };
        out.clear();
        for b in 0..q.batch {
            let density = gaussian_density((b * ad..(b + 1) * ad).map(|i| {
                let u = q.student_action[i]
                    .to_f64_lossy()
                    .clamp(-ATANH_LIMIT, ATANH_LIMIT)
                    .atanh();
                (u, g.mean[i].to_f64_lossy(), g.std[i].to_f64_lossy())
            }));
            out.push(unlikely_action(density, self.free_level));
        }
        Ok(())
    }
}

/// Importance Advising: takeover when `max_k Q(s, a_k) - min_k Q(s, a_k) > eps`, a_k ~ teacher.
struct ImportanceRule<T> {
    eps: f64,
    samples: usize,
    values: EnsembleValues,
    pairs: Pairs<T>,
}

impl<T: Real> InterventionRule<T> for ImportanceRule<T> {
    fn name(&self) -> &'static str {
        "importance"
    }

    fn decide(
        &mut self,
        ens: &mut QEnsemble<T>,
        q: &DecisionQuery<'_, T>,
        out: &mut Vec<Decision>,
    ) -> Result<()> {
        let (od, ad) = (ens.obs_dim(), ens.act_dim());
        check_query(q, od, ad)?;
        let Some(samples) = q.teacher_samples else {
            return Err(Error::Shape(format!(
                "importance rule needs {} teacher_samples per state",
                self.samples
            )));
        };
        let k = samples_per_state(samples, q.batch, ad, "teacher_samples")?;
        self.pairs.clear();
        self.pairs.push_group(samples, ad, q.batch, k);
        self.pairs.evaluate(ens, q.obs, q.batch, &mut self.values)?;
        out.clear();
        for b in 0..q.batch {
            let qs = &self.values.mean[b * k..(b + 1) * k];
            let max = qs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let min = qs.iter().copied().fold(f64::INFINITY, f64::min);
            let takeover = max - min > self.eps;
            let mut d = Decision::plain(
                takeover,
                if takeover {
                    Branch::ValueRange
                } else {
                    Branch::Student
                },
            );
            d.q_range = Some(max - min);
            out.push(d);
        }
        Ok(())
    }
}

/// A rule with a fixed answer: `none` (plain SAC) and `always` (the teacher drives).
struct ConstantRule {
    takeover: bool,
}

impl<T: Real> InterventionRule<T> for ConstantRule {
    fn name(&self) -> &'static str {
        if self.takeover { "always" } else { "none" }
    }

    fn decide(
        &mut self,
        ens: &mut QEnsemble<T>,
        q: &DecisionQuery<'_, T>,
        out: &mut Vec<Decision>,
    ) -> Result<()> {
        check_query(q, ens.obs_dim(), ens.act_dim())?;
        let branch = if self.takeover {
            Branch::Always
        } else {
            Branch::Student
        };
        out.clear();
        out.extend((0..q.batch).map(|_| Decision::plain(self.takeover, branch)));
        Ok(())
    }
}

/// Writes `k` samples `clip(center + N(0, std), -1, 1)` per row of `center` into `out`
/// (`[rows, k, act_dim]`): teacher/student samples for the K-sample estimates.
pub fn gaussian_samples<T: Real>(
    center: &[T],
    act_dim: usize,
    std: f64,
    k: usize,
    rng: &mut impl Rng,
    out: &mut Vec<T>,
) {
    out.clear();
    for row in center.chunks_exact(act_dim) {
        for _ in 0..k {
            for &c in row {
                let noise: f64 = rng.sample(StandardNormal);
                out.push((c + T::of(std * noise)).max(-T::one()).min(T::one()));
            }
        }
    }
}
