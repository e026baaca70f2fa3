//! A transition as the roles pass it around: owned, checked, tagged with
//! `(worker, env, seq)` so the learner can drop duplicates after a reconnect.

use ts2c_core::Branch;
use ts2c_core::Transition;

/// What decided a transition's action: what the learner counts the run's
/// decisions by, from the transitions it stores once each.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DecidedBy {
    /// Decided in warmup (the teacher drove, with noise).
    pub warmup: bool,
    /// The rule's branch after warmup (or a person's takeover key).
    pub branch: Branch,
    /// The fallback drove a takeover for a late or absent teacher.
    pub fallback: bool,
}

impl Default for DecidedBy {
    fn default() -> Self {
        Self {
            warmup: false,
            branch: Branch::Student,
            fallback: false,
        }
    }
}

/// One transition in owned form, already checked.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OwnedTransition {
    /// Sending worker.
    pub worker_id: String,
    /// Env within the worker.
    pub env_id: u32,
    /// Sequence number within that env.
    pub seq: u64,
    /// `s`.
    pub obs: Vec<f32>,
    /// `s'`.
    pub next_obs: Vec<f32>,
    /// `a_b`.
    pub behavior_action: Vec<f32>,
    /// `a_s`.
    pub student_action: Vec<f32>,
    /// `a_t`.
    pub teacher_action: Vec<f32>,
    /// `a_t` at `s'` (empty when unknown; stored as `a_t`).
    pub next_teacher_action: Vec<f32>,
    /// `r`.
    pub reward: f32,
    /// Safety cost.
    pub cost: f32,
    /// `s'` is terminal.
    pub terminated: bool,
    /// Cut by the horizon.
    pub truncated: bool,
    /// Teacher took over at `s`.
    pub takeover: bool,
    /// Teacher took over at `s'`.
    pub takeover_next: bool,
    /// The teacher's action at `s` is a person's.
    pub human_action: bool,
    /// A person took `s` over with the takeover key.
    pub human_takeover: bool,
    /// What decided `a_b`.
    pub decided_by: DecidedBy,
}

impl OwnedTransition {
    /// The borrowed form the replay store takes (`next_teacher_action` falls back
    /// to `teacher_action`; `takeover_start` is false here: only the learner, which
    /// sees each episode in order, knows whether the step before was taken over).
    pub fn as_transition(&self) -> Transition<'_, f32> {
        let next_teacher = if self.next_teacher_action.is_empty() {
            &self.teacher_action
        } else {
            &self.next_teacher_action
        };
        Transition {
            obs: &self.obs,
            next_obs: &self.next_obs,
            behavior_action: &self.behavior_action,
            student_action: &self.student_action,
            teacher_action: &self.teacher_action,
            next_teacher_action: next_teacher,
            reward: self.reward,
            cost: self.cost,
            terminated: self.terminated,
            truncated: self.truncated,
            takeover: self.takeover,
            takeover_next: self.takeover_next,
            takeover_start: false,
            human_action: self.human_action,
            human_takeover: self.human_takeover,
        }
    }
}
