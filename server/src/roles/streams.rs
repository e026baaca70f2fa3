//! The transitions of a batch of environments, whoever steps them (a sim
//! worker's own envs, or a remote client's): per env its seqs, the running
//! totals of its episode, and the transition that waits one decision for
//! `takeover(s')`.

use crate::error::{Result, ServiceError};
use crate::roles::arbiter::ArbiterDecision;
use crate::roles::transition::OwnedTransition;
use ts2c_core::Branch;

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

/// The running totals of one env's episode.
#[derive(Clone, Copy, Debug, Default)]
struct EpisodeTally {
    reward: f64,
    cost: f64,
    length: u64,
    takeovers: u64,
}

impl EpisodeTally {
    fn stats(&self) -> EpisodeStats {
        EpisodeStats {
            reward: self.reward,
            cost: self.cost,
            length: self.length,
            takeover_rate: self.takeovers as f64 / self.length.max(1) as f64,
        }
    }
}

/// What an env returned for the behaviour action of one step.
#[derive(Clone, Copy, Debug)]
pub struct EnvOutcome<'a> {
    /// `s'`.
    pub next_obs: &'a [f32],
    /// `r`.
    pub reward: f32,
    /// Safety cost.
    pub cost: f32,
    /// `s'` is terminal.
    pub terminated: bool,
    /// The episode was cut (horizon).
    pub truncated: bool,
}

/// Per env of a batch: the next seq, the episode so far and the transition
/// waiting for the decision on its `s'`. Seqs run 0, 1, 2, ... per env, as the
/// learner requires.
pub struct TransitionStreams {
    worker_id: String,
    act_dim: usize,
    pending: Vec<Option<OwnedTransition>>,
    seq: Vec<u64>,
    episode: Vec<EpisodeTally>,
}

impl TransitionStreams {
    /// `n` fresh envs whose transitions `worker_id` sends; actions of `act_dim` values.
    pub fn new(worker_id: &str, n: usize, act_dim: usize) -> Self {
        Self {
            worker_id: worker_id.into(),
            act_dim,
            pending: (0..n).map(|_| None).collect(),
            seq: vec![0; n],
            episode: vec![EpisodeTally::default(); n],
        }
    }

    /// The sender of these transitions.
    pub fn worker_id(&self) -> &str {
        &self.worker_id
    }

    /// Envs in the batch.
    pub fn num_envs(&self) -> usize {
        self.pending.len()
    }

    /// Per env, its episode's step (what a decide query carries).
    pub fn episode_steps(&self) -> Vec<u64> {
        self.episode.iter().map(|e| e.length).collect()
    }

    /// Transitions each env has produced so far (its next seq).
    pub fn seqs(&self) -> &[u64] {
        &self.seq
    }

    /// Checks that `decisions` answer every env of the batch with actions of the right size.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] naming what does not fit.
    pub fn check(&self, decisions: &[ArbiterDecision]) -> Result<()> {
        if decisions.len() != self.num_envs() {
            return Err(ServiceError::InvalidArgument(format!(
                "{} decisions for {} envs",
                decisions.len(),
                self.num_envs()
            )));
        }
        let ad = self.act_dim;
        match decisions
            .iter()
            .enumerate()
            .find(|(_, d)| d.action.len() != ad || d.teacher_action.len() != ad)
        {
            Some((i, d)) => Err(ServiceError::InvalidArgument(format!(
                "decision {i} has {} action and {} teacher action values, expected {ad}",
                d.action.len(),
                d.teacher_action.len()
            ))),
            None => Ok(()),
        }
    }

    /// Completes the transition env `i` left waiting with the decision on its
    /// `s'` (`takeover(s')` and the teacher's action there), appending it to `out`.
    pub fn complete(
        &mut self,
        i: usize,
        decision: &ArbiterDecision,
        out: &mut Vec<OwnedTransition>,
    ) {
        if let Some(mut t) = self.pending[i].take() {
            t.takeover_next = decision.intervened();
            t.next_teacher_action = decision.teacher_action.clone();
            out.push(t);
        }
    }

    /// Completes every env's waiting transition ([`TransitionStreams::complete`]).
    ///
    /// # Errors
    /// As [`TransitionStreams::check`] (nothing completed).
    pub fn complete_all(
        &mut self,
        decisions: &[ArbiterDecision],
        out: &mut Vec<OwnedTransition>,
    ) -> Result<()> {
        self.check(decisions)?;
        for (i, d) in decisions.iter().enumerate() {
            self.complete(i, d, out);
        }
        Ok(())
    }

    /// Records env `i`'s step from `obs` with `decision` (`student_action` the
    /// student's proposal there) into `outcome`. A step that ends the episode is
    /// complete at once (no decision follows its `s'`, so `takeover(s')` is
    /// false) and goes to `out` with the episode's totals returned; any other
    /// waits for the next decision.
    pub fn record(
        &mut self,
        i: usize,
        obs: &[f32],
        student_action: &[f32],
        decision: &ArbiterDecision,
        outcome: EnvOutcome<'_>,
        out: &mut Vec<OwnedTransition>,
    ) -> Option<EpisodeStats> {
        let t = OwnedTransition {
            worker_id: self.worker_id.clone(),
            env_id: i as u32,
            seq: self.seq[i],
            obs: obs.to_vec(),
            next_obs: outcome.next_obs.to_vec(),
            behavior_action: decision.action.clone(),
            student_action: student_action.to_vec(),
            teacher_action: decision.teacher_action.clone(),
            next_teacher_action: Vec::new(),
            reward: outcome.reward,
            cost: outcome.cost,
            terminated: outcome.terminated,
            truncated: outcome.truncated,
            takeover: decision.decision.takeover,
            takeover_next: false,
            human_action: decision.human,
            human_takeover: decision.decision.branch == Branch::Human,
            decided_by: decision.decided_by(),
        };
        self.seq[i] += 1;
        let ep = &mut self.episode[i];
        ep.reward += f64::from(t.reward);
        ep.cost += f64::from(t.cost);
        ep.length += 1;
        ep.takeovers += u64::from(decision.decision.takeover);
        if t.terminated || t.truncated {
            out.push(t);
            let stats = ep.stats();
            *ep = EpisodeTally::default();
            Some(stats)
        } else {
            self.pending[i] = Some(t);
            None
        }
    }

    /// Env `i`'s episode was cut where it stands (its env was reset before the
    /// episode ended): the waiting transition goes to `out` as truncated, so
    /// its step is stored and the learner bootstraps from its `s'`; the
    /// episode's totals come back when it had steps.
    pub fn cut(&mut self, i: usize, out: &mut Vec<OwnedTransition>) -> Option<EpisodeStats> {
        if let Some(mut t) = self.pending[i].take() {
            t.truncated = true;
            out.push(t);
        }
        let ep = std::mem::take(&mut self.episode[i]);
        (ep.length > 0).then(|| ep.stats())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ts2c_core::Decision;

    fn decision(takeover: bool, warmup: bool) -> ArbiterDecision {
        ArbiterDecision {
            action: vec![if takeover { 0.5 } else { -0.5 }],
            teacher_action: vec![0.5],
            decision: Decision::plain(
                takeover,
                if takeover {
                    Branch::ValueGap
                } else {
                    Branch::Student
                },
            ),
            warmup,
            fallback: false,
            human: false,
        }
    }

    fn outcome(next_obs: &[f32], end: bool) -> EnvOutcome<'_> {
        EnvOutcome {
            next_obs,
            reward: 1.0,
            cost: 0.5,
            terminated: end,
            truncated: false,
        }
    }

    #[test]
    fn a_step_waits_for_the_decision_on_its_next_state() {
        let mut s = TransitionStreams::new("w", 1, 1);
        let mut out = Vec::new();
        assert!(
            s.record(
                0,
                &[0.0],
                &[-0.5],
                &decision(false, false),
                outcome(&[1.0], false),
                &mut out
            )
            .is_none()
        );
        assert!(out.is_empty(), "takeover(s') is not known yet");
        s.complete_all(&[decision(true, false)], &mut out).unwrap();
        assert_eq!(out.len(), 1);
        assert!(out[0].takeover_next && !out[0].takeover);
        assert_eq!(
            (out[0].seq, out[0].next_teacher_action.clone()),
            (0, vec![0.5])
        );
        // In warmup the teacher drives by the schedule: no penalty on s'.
        s.record(
            0,
            &[1.0],
            &[-0.5],
            &decision(true, false),
            outcome(&[2.0], false),
            &mut out,
        );
        s.complete_all(&[decision(true, true)], &mut out).unwrap();
        assert!(!out[1].takeover_next && out[1].takeover && out[1].seq == 1);
    }

    #[test]
    fn a_persons_action_and_takeover_key_mark_the_transition() {
        let mut s = TransitionStreams::new("w", 1, 1);
        let mut out = Vec::new();
        let by_rule = ArbiterDecision {
            human: true,
            ..decision(true, false)
        };
        let by_key = ArbiterDecision {
            decision: Decision::plain(true, Branch::Human),
            ..by_rule.clone()
        };
        for (i, d) in [decision(true, false), by_rule, by_key].iter().enumerate() {
            let obs = [i as f32];
            s.record(0, &obs, &[-0.5], d, outcome(&[1.0], true), &mut out);
        }
        let marks: Vec<(bool, bool)> = out
            .iter()
            .map(|t| (t.human_action, t.human_takeover))
            .collect();
        assert_eq!(marks, [(false, false), (true, false), (true, true)]);
        // The marks travel in the wire form and come back in the store's form.
        let wire = crate::wire::transitions::to_wire(&out[2]);
        assert!(wire.human_action && wire.human_takeover);
        let stored = out[2].as_transition();
        assert!(stored.human_action && stored.human_takeover);
    }

    #[test]
    fn an_ending_step_is_complete_at_once_with_its_episode() {
        let mut s = TransitionStreams::new("w", 2, 1);
        let mut out = Vec::new();
        s.record(
            1,
            &[0.0],
            &[-0.5],
            &decision(true, false),
            outcome(&[1.0], false),
            &mut out,
        );
        s.complete(1, &decision(false, false), &mut out);
        let ep = s
            .record(
                1,
                &[1.0],
                &[-0.5],
                &decision(false, false),
                outcome(&[2.0], true),
                &mut out,
            )
            .unwrap();
        assert_eq!(out.len(), 2);
        assert!(out[1].terminated && !out[1].takeover_next);
        assert_eq!(
            (ep.length, ep.reward, ep.cost, ep.takeover_rate),
            (2, 2.0, 1.0, 0.5)
        );
        assert_eq!(s.seqs(), &[0, 2]);
        assert_eq!(s.episode_steps(), vec![0, 0]);
    }

    #[test]
    fn a_cut_episode_stores_its_waiting_step_as_truncated() {
        let mut s = TransitionStreams::new("w", 1, 1);
        let mut out = Vec::new();
        assert!(s.cut(0, &mut out).is_none(), "nothing to cut");
        s.record(
            0,
            &[0.0],
            &[-0.5],
            &decision(false, false),
            outcome(&[1.0], false),
            &mut out,
        );
        let ep = s.cut(0, &mut out).unwrap();
        assert_eq!(ep.length, 1);
        assert!(out[0].truncated && !out[0].terminated && out[0].seq == 0);
        assert_eq!(s.episode_steps(), vec![0]);
    }

    #[test]
    fn decisions_that_do_not_fit_the_batch_are_refused() {
        let mut s = TransitionStreams::new("w", 2, 1);
        let mut out = Vec::new();
        let err = s
            .complete_all(&[decision(false, false)], &mut out)
            .unwrap_err();
        assert!(err.to_string().contains("1 decisions for 2 envs"), "{err}");
        let mut wide = decision(false, false);
        wide.action.push(0.0);
        let err = s.check(&[decision(false, false), wide]).unwrap_err();
        assert!(err.to_string().contains("decision 1 has 2 action"), "{err}");
    }
}
