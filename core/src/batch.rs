//! A minibatch of transitions in the column layout every update reads.

use crate::error::{Error, Result};
use crate::real::Real;

/// `size` transitions, row-major per column; flags are stored as 0/1 scalars so
/// the target formulas read them directly.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch<T> {
    /// Rows in the batch.
    pub size: usize,
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Observations `s`, `[size, obs_dim]`.
    pub obs: Vec<T>,
    /// Behaviour actions `a_b` actually applied, `[size, act_dim]`.
    pub action: Vec<T>,
    /// The teacher's action recorded at `s'`, `[size, act_dim]` (the ensemble's
    /// target action when the teacher cannot be queried).
    pub next_teacher_action: Vec<T>,
    /// Rewards `r`, `[size]`.
    pub reward: Vec<T>,
    /// Safety costs, `[size]`.
    pub cost: Vec<T>,
    /// Next observations `s'`, `[size, obs_dim]`.
    pub next_obs: Vec<T>,
    /// 1 where `s'` is terminal (not merely truncated), `[size]`.
    pub terminated: Vec<T>,
    /// 1 where the teacher took over at `s'`, `[size]`: the intervention penalty's indicator.
    pub takeover_next: Vec<T>,
    /// The student's proposals `a_s` at `s`, `[size, act_dim]` (EGPO's conservative term).
    pub student_action: Vec<T>,
    /// 1 where the teacher took over at `s`, `[size]`.
    pub takeover: Vec<T>,
    /// 1 where a takeover began at `s` (taken over at `s`, not the step before),
    /// `[size]`: EGPO's intervention cost.
    pub takeover_start: Vec<T>,
}

impl<T: Real> Batch<T> {
    /// An all-zero batch of `size` rows, e.g. a reusable sampling buffer.
    pub fn zeros(size: usize, obs_dim: usize, act_dim: usize) -> Self {
        Self {
            size,
            obs_dim,
            act_dim,
            obs: vec![T::zero(); size * obs_dim],
            action: vec![T::zero(); size * act_dim],
            next_teacher_action: vec![T::zero(); size * act_dim],
            reward: vec![T::zero(); size],
            cost: vec![T::zero(); size],
            next_obs: vec![T::zero(); size * obs_dim],
            terminated: vec![T::zero(); size],
            takeover_next: vec![T::zero(); size],
            student_action: vec![T::zero(); size * act_dim],
            takeover: vec![T::zero(); size],
            takeover_start: vec![T::zero(); size],
        }
    }

    /// Checks that every column has the length its dimensions imply.
    ///
    /// # Errors
    /// [`Error::Shape`] naming the first column that does not.
    pub fn validate(&self) -> Result<()> {
        let cols: [(&str, usize, usize); 11] = [
            ("obs", self.obs.len(), self.size * self.obs_dim),
            ("action", self.action.len(), self.size * self.act_dim),
            (
                "next_teacher_action",
                self.next_teacher_action.len(),
                self.size * self.act_dim,
            ),
            ("reward", self.reward.len(), self.size),
            ("cost", self.cost.len(), self.size),
            ("next_obs", self.next_obs.len(), self.size * self.obs_dim),
            ("terminated", self.terminated.len(), self.size),
            ("takeover_next", self.takeover_next.len(), self.size),
            (
                "student_action",
                self.student_action.len(),
                self.size * self.act_dim,
            ),
            ("takeover", self.takeover.len(), self.size),
            ("takeover_start", self.takeover_start.len(), self.size),
        ];
        for (name, got, want) in cols {
            if got != want {
                return Err(Error::Shape(format!(
                    "batch column {name} has {got} values, expected {want}"
                )));
            }
        }
        if self.size == 0 {
            return Err(Error::Shape("empty batch".into()));
        }
        Ok(())
    }
}

/// Writes rows `[a_row, b_row]` for `batch` rows into `dst` (`[batch, a_dim + b_dim]`):
/// the critic input `concat(obs, action)`.
pub(crate) fn concat_rows<T: Real>(
    dst: &mut [T],
    a: &[T],
    a_dim: usize,
    b: &[T],
    b_dim: usize,
    batch: usize,
) {
    let w = a_dim + b_dim;
    for r in 0..batch {
        dst[r * w..r * w + a_dim].copy_from_slice(&a[r * a_dim..(r + 1) * a_dim]);
        dst[r * w + a_dim..(r + 1) * w].copy_from_slice(&b[r * b_dim..(r + 1) * b_dim]);
    }
}
