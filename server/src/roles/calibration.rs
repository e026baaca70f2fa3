//! TS2C's thresholds calibrated at the end of warmup. The paper picks eps1 and
//! eps2 "to ensure the average intervention rate to be less than 5%" (its
//! appendix); the values that do so depend on the scale of the task's values
//! (Pendulum's are in the hundreds below zero, driving's tens above), so the
//! arbiter measures them: it keeps the run's last warmup states with the
//! student's proposals and the teacher's actions, evaluates them with the
//! trained ensemble once warmup ends, and sets eps2 and eps1 to quantiles of
//! the variance and of the value gap there, so that the rule would have
//! intervened on `takeover_rate` of those states.

use ts2c_core::{Decision, DecisionQuery, QEnsemble, RuleConfig};

use crate::error::{Result, ServiceError};

/// How the thresholds are calibrated.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct CalibrationConfig {
    /// Share of the last warmup states the TS2C rule should intervene on with
    /// the calibrated thresholds; 0 keeps `rule.eps1` and `rule.eps2` as
    /// configured. Default 0 (off); 0.05 is the paper's "below 5%".
    pub takeover_rate: f64,
    /// Share of that rate left to the uncertainty branch (eps2); the rest goes
    /// to the value gap (eps1). Default 0.2.
    pub uncertainty_share: f64,
    /// The run's last warmup states kept to calibrate on. Default 4096.
    pub states: usize,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Self {
            takeover_rate: 0.0,
            uncertainty_share: 0.2,
            states: 4096,
        }
    }
}

impl CalibrationConfig {
    /// Calibration to the paper's 5% intervention rate.
    pub fn paper_rate() -> Self {
        Self {
            takeover_rate: 0.05,
            ..Self::default()
        }
    }

    /// Checks the shares.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] naming the bad field.
    pub fn validate(&self) -> Result<()> {
        let share = |x: f64| (0.0..=1.0).contains(&x);
        if !share(self.takeover_rate) || !share(self.uncertainty_share) {
            return Err(ServiceError::InvalidArgument(format!(
                "calibration: takeover_rate {} and uncertainty_share {} must lie in [0, 1]",
                self.takeover_rate, self.uncertainty_share
            )));
        }
        if self.takeover_rate > 0.0 && self.states == 0 {
            return Err(ServiceError::InvalidArgument(
                "calibration: states must be at least 1".into(),
            ));
        }
        Ok(())
    }
}

/// What a calibration found, reported with the run.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calibrated {
    /// The value-gap threshold the rule decides with from now on.
    pub eps1: f64,
    /// The variance threshold the rule decides with from now on.
    pub eps2: f64,
    /// Warmup states it was measured on.
    pub states: usize,
    /// Share of those states the new thresholds intervene on.
    pub rate: f64,
    /// Median of the mean value gap `mean_i[Q_i(s, a_t) - Q_i(s, a_s)]` there.
    pub gap_p50: f64,
    /// Median of the variance `var_i Q_i(s, a_s)` there.
    pub var_p50: f64,
}

/// The `p`-quantile (0..=1) of `sorted` values, by nearest rank.
///
/// # Panics
/// When `sorted` is empty.
pub fn quantile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p.clamp(0.0, 1.0)).round() as usize]
}

/// A threshold that `share` of the `sorted` values exceed: halfway between
/// the two order statistics around it, so that values recomputed a rounding
/// error away (another batch size) fall on the same side.
fn threshold_above(sorted: &[f64], share: f64) -> f64 {
    let n = sorted.len();
    let above = ((share * n as f64).round() as usize).min(n);
    let top = sorted[n - 1];
    if above == 0 {
        return top + top.abs().max(1.0) * 1e-3;
    }
    let first_above = n - above;
    if first_above == 0 {
        return sorted[0] - sorted[0].abs().max(1.0) * 1e-3;
    }
    0.5 * (sorted[first_above - 1] + sorted[first_above])
}

/// The last warmup states: observations, the student's proposals and the
/// teacher's actions, in a ring of fixed capacity.
#[derive(Clone, Debug)]
pub struct CalibrationStates {
    dims: (usize, usize),
    capacity: usize,
    next: usize,
    len: usize,
    obs: Vec<f32>,
    student: Vec<f32>,
    teacher: Vec<f32>,
}

impl CalibrationStates {
    /// A ring of `capacity` states of `obs_dim` / `act_dim`.
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        Self {
            dims: (obs_dim, act_dim),
            capacity,
            next: 0,
            len: 0,
            obs: vec![0.0; capacity * obs_dim],
            student: vec![0.0; capacity * act_dim],
            teacher: vec![0.0; capacity * act_dim],
        }
    }

    /// States kept.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether none is kept.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Keeps `batch` states, replacing the oldest once full.
    pub fn keep(&mut self, obs: &[f32], student: &[f32], teacher: &[f32], batch: usize) {
        let (od, ad) = self.dims;
        if self.capacity == 0 {
            return;
        }
        for b in 0..batch {
            let i = self.next;
            self.obs[i * od..(i + 1) * od].copy_from_slice(&obs[b * od..(b + 1) * od]);
            self.student[i * ad..(i + 1) * ad].copy_from_slice(&student[b * ad..(b + 1) * ad]);
            self.teacher[i * ad..(i + 1) * ad].copy_from_slice(&teacher[b * ad..(b + 1) * ad]);
            self.next = (i + 1) % self.capacity;
            self.len = (self.len + 1).min(self.capacity);
        }
    }

    /// Evaluates the kept states with `ensemble` and picks the thresholds
    /// under which TS2C intervenes on `cfg.takeover_rate` of them.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when no state is kept; ensemble errors.
    pub fn calibrate(
        &self,
        ensemble: &mut QEnsemble<f32>,
        cfg: &CalibrationConfig,
    ) -> Result<Calibrated> {
        if self.is_empty() {
            return Err(ServiceError::InvalidArgument(
                "calibration: no warmup state was kept".into(),
            ));
        }
        let (od, ad) = self.dims;
        let n = self.len;
        // Thresholds no value reaches: the rule only measures.
        let measuring = RuleConfig::Ts2c {
            eps1: f64::MAX,
            eps2: f64::MAX,
            samples: 0,
        };
        let mut rule = measuring.build::<f32>()?;
        let mut decisions: Vec<Decision> = Vec::new();
        let query = DecisionQuery {
            batch: n,
            obs: &self.obs[..n * od],
            student_action: &self.student[..n * ad],
            teacher_action: &self.teacher[..n * ad],
            student_samples: None,
            teacher_samples: None,
            teacher_gaussian: None,
        };
        rule.decide(ensemble, &query, &mut decisions)?;
        let values = |f: fn(&Decision) -> Option<f64>| {
            let mut v: Vec<f64> = decisions.iter().filter_map(f).collect();
            v.sort_by(f64::total_cmp);
            v
        };
        let (gaps, vars) = (values(|d| d.mean_dq), values(|d| d.q_student_var));
        if gaps.len() != n || vars.len() != n {
            return Err(ServiceError::Internal(
                "calibration: the TS2C rule gave no values".into(),
            ));
        }
        let to_uncertainty = cfg.takeover_rate * cfg.uncertainty_share;
        let eps2 = threshold_above(&vars, to_uncertainty);
        let eps1 = threshold_above(&gaps, cfg.takeover_rate - to_uncertainty);
        let intervened = decisions
            .iter()
            .filter(|d| {
                d.mean_dq.is_some_and(|g| g > eps1) || d.q_student_var.is_some_and(|v| v > eps2)
            })
            .count();
        Ok(Calibrated {
            eps1,
            eps2,
            states: n,
            rate: intervened as f64 / n as f64,
            gap_p50: quantile(&gaps, 0.5),
            var_p50: quantile(&vars, 0.5),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ts2c_core::EnsembleConfig;

    #[test]
    fn quantiles_by_nearest_rank() {
        let v: Vec<f64> = (0..101).map(f64::from).collect();
        assert_eq!(
            (quantile(&v, 0.0), quantile(&v, 0.95), quantile(&v, 1.0)),
            (0.0, 95.0, 100.0)
        );
    }

    #[test]
    fn the_thresholds_intervene_on_the_chosen_share_of_the_kept_states() {
        let mut ensemble = QEnsemble::new(
            2,
            1,
            EnsembleConfig {
                members: 4,
                hidden: vec![8],
                ..EnsembleConfig::default()
            },
            3,
        )
        .unwrap();
        let mut states = CalibrationStates::new(2, 1, 1000);
        for i in 0..1500 {
            let x = (i as f32 * 0.37).sin();
            let a = (i as f32 * 0.11).cos();
            states.keep(&[x, -x], &[a], &[-a], 1);
        }
        assert_eq!(states.len(), 1000, "a ring of the last 1000");
        let cfg = CalibrationConfig::paper_rate();
        let c = states.calibrate(&mut ensemble, &cfg).unwrap();
        assert_eq!(c.states, 1000);
        assert!(
            (0.04..=0.05).contains(&c.rate),
            "union of the two branches at most the target: {c:?}"
        );
        assert!(c.eps1 > c.gap_p50 && c.eps2 > c.var_p50, "{c:?}");
    }

    #[test]
    fn thresholds_fall_between_the_order_statistics() {
        let v: Vec<f64> = (0..100).map(f64::from).collect();
        assert_eq!(threshold_above(&v, 0.05), 94.5, "95..99 are above");
        assert!(threshold_above(&v, 0.0) > 99.0);
        assert!(threshold_above(&v, 1.0) < 0.0);
    }

    #[test]
    fn bad_shares_are_refused() {
        let bad = CalibrationConfig {
            takeover_rate: 1.5,
            ..CalibrationConfig::default()
        };
        assert!(bad.validate().is_err());
        assert!(CalibrationConfig::paper_rate().validate().is_ok());
    }
}
