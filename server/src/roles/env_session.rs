//! A remote client's envs as the server sees them: the client steps its own
//! envs (gymnasium, MuJoCo, a robot) and sends, per tick, each env's reset or
//! the outcome of the action it was given; the session checks the tick, turns
//! the outcomes into transitions (with seqs and `takeover(s')`, as a sim
//! worker's) and says which states need a decision. The service around it
//! proposes the student's actions, asks the arbiter and sends the answer back.
//!
//! A tick is applied whole or not at all ([`EnvSession::plan`] changes
//! nothing; [`EnvSession::apply`] everything), and the last answer is kept:
//! a client that reconnects and sends its last tick again gets the same
//! answer, and nothing is stored twice.

use std::collections::HashSet;

use crate::error::{Result, ServiceError};
use crate::roles::arbiter::ArbiterDecision;
use crate::roles::streams::{EnvOutcome, EpisodeStats, TransitionStreams};
use crate::roles::transition::OwnedTransition;
use crate::roles::worker::StepTally;

/// What a session's episodes are for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum EnvMode {
    /// The teacher guards the student; transitions are stored.
    #[default]
    Train,
    /// The student's deterministic action, no teacher, nothing stored: test
    /// episodes, whose scores the run reports.
    Test,
    /// The teacher's deterministic action, nothing stored: the teacher's test
    /// episodes, the reference the student's scores are read against.
    Teacher,
}

impl EnvMode {
    /// Whether the session's transitions are stored (and a teacher guards it).
    pub fn trains(self) -> bool {
        self == Self::Train
    }
}

/// What one env of a tick reports.
#[derive(Clone, Debug, PartialEq)]
pub enum EnvReport {
    /// The env was reset: `obs` is its first observation.
    Reset {
        /// The first observation.
        obs: Vec<f32>,
    },
    /// The env applied the action it was given.
    Step {
        /// `s'`.
        next_obs: Vec<f32>,
        /// `r`.
        reward: f32,
        /// Safety cost.
        cost: f32,
        /// `s'` is terminal.
        terminated: bool,
        /// The episode was cut (time limit).
        truncated: bool,
        /// The episode ended and the client reset the env at once (vectorised
        /// envs): its first observation, to be answered in the same tick.
        reset_obs: Option<Vec<f32>>,
    },
}

/// One env's part of a tick.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvItem {
    /// Env index within the session.
    pub env_id: u32,
    /// Its reset or step.
    pub report: EnvReport,
    /// The client's own teacher's action at the env's new state, when the
    /// client brings the teacher (in `[-1, 1]`).
    pub teacher_action: Option<Vec<f32>>,
}

/// One message of the client: ticks count 1, 2, 3, ... per session.
#[derive(Clone, Debug, PartialEq)]
pub struct Tick {
    /// The tick's number.
    pub tick: u64,
    /// Some or all of the session's envs.
    pub items: Vec<EnvItem>,
}

/// The answer for one env of a tick.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvAnswer {
    /// Env index within the session.
    pub env_id: u32,
    /// The student's proposal at the env's new state (empty when it needs no action).
    pub student_action: Vec<f32>,
    /// The decision there; `None` when the env's episode ended and the env was
    /// not reset (it waits for its reset).
    pub decision: Option<ArbiterDecision>,
}

/// The answer to a tick, one entry per item in the tick's order.
#[derive(Clone, Debug, PartialEq)]
pub struct TickAnswer {
    /// The tick answered.
    pub tick: u64,
    /// Per item.
    pub envs: Vec<EnvAnswer>,
}

/// A checked tick and the states it needs decided.
#[derive(Debug)]
pub struct TickPlan {
    tick: Tick,
    /// Per item, the index of its state in the decide batch (`None`: no action needed).
    slots: Vec<Option<usize>>,
    /// The env of each state to decide.
    envs: Vec<u32>,
    /// `[batch, obs_dim]`: the states to decide.
    pub obs: Vec<f32>,
    /// `[batch, act_dim]` when the client sent its teacher's actions.
    pub teacher_action: Option<Vec<f32>>,
    /// Per state, its episode's step.
    pub episode_step: Vec<u64>,
}

impl TickPlan {
    /// States to decide (rows of `obs`).
    pub fn batch(&self) -> usize {
        self.envs.len()
    }

    /// The tick's number.
    pub fn tick(&self) -> u64 {
        self.tick.tick
    }
}

/// What [`EnvSession::plan`] found.
#[derive(Debug)]
pub enum Planned {
    /// The session's last tick again (a client that reconnected): its answer, unchanged.
    Repeat(TickAnswer),
    /// A new tick to decide.
    New(TickPlan),
}

/// What an applied tick produced.
#[derive(Debug, Default)]
pub struct TickOutput {
    /// Transitions completed by the tick (none in test mode), ready for the learner.
    pub transitions: Vec<OwnedTransition>,
    /// Episodes that ended (or were cut by a reset) in the tick.
    pub episodes: Vec<EpisodeStats>,
    /// The steps the tick reported, split as a sim worker's counters are.
    pub steps: StepTally,
}

/// A state the env is in, with the action it was given there.
#[derive(Clone, Debug)]
struct Acting {
    obs: Vec<f32>,
    student_action: Vec<f32>,
    decision: ArbiterDecision,
}

/// One remote client's envs: their transitions, the action each was given,
/// and the session's last tick with its answer.
pub struct EnvSession {
    mode: EnvMode,
    obs_dim: usize,
    act_dim: usize,
    streams: TransitionStreams,
    acting: Vec<Option<Acting>>,
    last_tick: u64,
    last_answer: Option<TickAnswer>,
}

impl EnvSession {
    /// A session of `num_envs` envs with observations of `obs_dim` and actions of
    /// `act_dim` values, whose transitions are tagged `worker_id`.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for no envs or empty spaces.
    pub fn new(
        worker_id: &str,
        num_envs: usize,
        obs_dim: usize,
        act_dim: usize,
        mode: EnvMode,
    ) -> Result<Self> {
        if num_envs == 0 || obs_dim == 0 || act_dim == 0 {
            return Err(ServiceError::InvalidArgument(format!(
                "a session needs envs, observations and actions (num_envs {num_envs}, obs_dim {obs_dim}, act_dim {act_dim})"
            )));
        }
        Ok(Self {
            mode,
            obs_dim,
            act_dim,
            streams: TransitionStreams::new(worker_id, num_envs, act_dim),
            acting: vec![None; num_envs],
            last_tick: 0,
            last_answer: None,
        })
    }

    /// Train or test.
    pub fn mode(&self) -> EnvMode {
        self.mode
    }

    /// Envs in the session.
    pub fn num_envs(&self) -> usize {
        self.acting.len()
    }

    /// The last tick applied (0 before the first).
    pub fn last_tick(&self) -> u64 {
        self.last_tick
    }

    /// Transitions the session has produced so far, every env together.
    pub fn steps(&self) -> u64 {
        self.streams.seqs().iter().sum()
    }

    /// The sender id of the session's transitions.
    pub fn worker_id(&self) -> &str {
        self.streams.worker_id()
    }

    /// Checks `tick` against the session and lists the states to decide;
    /// changes nothing (a refused tick leaves the session as it was).
    ///
    /// # Errors
    /// [`ServiceError::OutOfOrder`] for a tick that is neither the next nor the
    /// last one; [`ServiceError::InvalidArgument`] for an unknown or repeated
    /// env, wrong lengths, NaN or infinite values, a teacher action out of
    /// `[-1, 1]`, or teacher actions for some states of the tick only;
    /// [`ServiceError::FailedPrecondition`] for a step of an env that was
    /// given no action (before its reset, or after its episode ended).
    pub fn plan(&self, tick: Tick) -> Result<Planned> {
        if tick.tick == self.last_tick
            && let Some(answer) = &self.last_answer
        {
            return Ok(Planned::Repeat(answer.clone()));
        }
        if tick.tick != self.last_tick + 1 {
            return Err(ServiceError::OutOfOrder(format!(
                "tick {} after tick {}: send tick {}",
                tick.tick,
                self.last_tick,
                self.last_tick + 1
            )));
        }
        if tick.items.is_empty() {
            return Err(ServiceError::InvalidArgument(format!(
                "tick {} has no envs",
                tick.tick
            )));
        }
        let mut seen = HashSet::new();
        let mut plan = TickPlan {
            slots: Vec::with_capacity(tick.items.len()),
            envs: Vec::new(),
            obs: Vec::new(),
            teacher_action: None,
            episode_step: Vec::new(),
            tick: Tick {
                tick: tick.tick,
                items: Vec::new(),
            },
        };
        let steps = self.streams.episode_steps();
        let mut teacher = Vec::new();
        let mut with_teacher = 0;
        for item in &tick.items {
            let i = self.check_item(item, &mut seen)?;
            let next = match &item.report {
                EnvReport::Reset { obs } => Some((obs, 0)),
                EnvReport::Step {
                    reset_obs: Some(obs),
                    ..
                } => Some((obs, 0)),
                EnvReport::Step {
                    terminated: false,
                    truncated: false,
                    next_obs,
                    ..
                } => Some((next_obs, steps[i] + 1)),
                EnvReport::Step { .. } => None,
            };
            let Some((obs, step)) = next else {
                plan.slots.push(None);
                continue;
            };
            plan.slots.push(Some(plan.envs.len()));
            plan.envs.push(item.env_id);
            plan.obs.extend_from_slice(obs);
            plan.episode_step.push(step);
            if let Some(a) = &item.teacher_action {
                with_teacher += 1;
                teacher.extend_from_slice(a);
            }
        }
        if with_teacher > 0 && with_teacher != plan.envs.len() {
            return Err(ServiceError::InvalidArgument(format!(
                "tick {}: teacher actions for {with_teacher} of the {} states to decide; send one for each or none",
                tick.tick,
                plan.envs.len()
            )));
        }
        plan.teacher_action = (with_teacher > 0).then_some(teacher);
        plan.tick = tick;
        Ok(Planned::New(plan))
    }

    /// Checks one item; returns its env index.
    fn check_item(&self, item: &EnvItem, seen: &mut HashSet<u32>) -> Result<usize> {
        let i = item.env_id as usize;
        let bad = |m: String| ServiceError::InvalidArgument(format!("env {}: {m}", item.env_id));
        if i >= self.num_envs() {
            return Err(ServiceError::NotFound(format!(
                "env {} of a session of {} envs",
                item.env_id,
                self.num_envs()
            )));
        }
        if !seen.insert(item.env_id) {
            return Err(bad("twice in one tick".into()));
        }
        let check_obs = |what: &str, obs: &[f32]| -> Result<()> {
            if obs.len() != self.obs_dim {
                return Err(bad(format!(
                    "{what} has {} values, expected {}",
                    obs.len(),
                    self.obs_dim
                )));
            }
            if let Some(k) = obs.iter().position(|v| !v.is_finite()) {
                return Err(bad(format!("{what}[{k}] is {}", obs[k])));
            }
            Ok(())
        };
        match &item.report {
            EnvReport::Reset { obs } => check_obs("obs", obs)?,
            EnvReport::Step {
                next_obs,
                reward,
                cost,
                terminated,
                truncated,
                reset_obs,
            } => {
                if self.acting[i].is_none() {
                    return Err(ServiceError::FailedPrecondition(format!(
                        "env {}: a step with no action given; reset the env first",
                        item.env_id
                    )));
                }
                check_obs("next obs", next_obs)?;
                if !reward.is_finite() || !cost.is_finite() {
                    return Err(bad(format!(
                        "reward {reward} and cost {cost} must be finite"
                    )));
                }
                if let Some(obs) = reset_obs {
                    if !(*terminated || *truncated) {
                        return Err(bad("reset obs of an episode that did not end".into()));
                    }
                    check_obs("reset obs", obs)?;
                }
            }
        }
        if let Some(a) = &item.teacher_action {
            if a.len() != self.act_dim {
                return Err(bad(format!(
                    "teacher action has {} values, expected {}",
                    a.len(),
                    self.act_dim
                )));
            }
            if let Some(k) = a.iter().position(|v| !(-1.0..=1.0).contains(v)) {
                return Err(bad(format!(
                    "teacher action[{k}] = {} is outside [-1, 1]",
                    a[k]
                )));
            }
        }
        Ok(i)
    }

    /// Applies a planned tick with the student's proposals (`[batch, act_dim]`)
    /// and the decisions on its states: records each step's transition,
    /// completes the transitions waiting for `takeover(s')`, and keeps the
    /// answer for a repeat of the tick.
    ///
    /// # Errors
    /// [`ServiceError::Internal`] when the proposals or decisions do not fit
    /// the plan (a bug of the caller; nothing applied).
    pub fn apply(
        &mut self,
        plan: TickPlan,
        student_action: &[f32],
        decisions: &[ArbiterDecision],
    ) -> Result<(TickAnswer, TickOutput)> {
        let (n, ad) = (plan.batch(), self.act_dim);
        if plan.tick() != self.last_tick + 1 {
            return Err(ServiceError::Internal(format!(
                "tick {} planned, the session is at tick {}",
                plan.tick(),
                self.last_tick
            )));
        }
        // Test episodes have no teacher: their decisions carry none.
        let teacher = if self.mode.trains() { ad } else { 0 };
        let fits = |d: &ArbiterDecision| d.action.len() == ad && d.teacher_action.len() == teacher;
        if decisions.len() != n || student_action.len() != n * ad || !decisions.iter().all(fits) {
            return Err(ServiceError::Internal(format!(
                "{} decisions and {} proposal values for {n} states of {ad} actions",
                decisions.len(),
                student_action.len()
            )));
        }
        let mut out = TickOutput::default();
        for item in &plan.tick.items {
            let i = item.env_id as usize;
            match &item.report {
                EnvReport::Reset { .. } => {
                    // An action given and never applied has no outcome to store.
                    self.acting[i] = None;
                    let cut = self.streams.cut(i, &mut out.transitions);
                    // A test episode cut short is no score (a client restarted in an
                    // evaluation resets its env mid-episode): only whole ones count.
                    if self.mode.trains() {
                        out.episodes.extend(cut);
                    }
                }
                EnvReport::Step {
                    next_obs,
                    reward,
                    cost,
                    terminated,
                    truncated,
                    ..
                } => {
                    let Some(acting) = self.acting[i].take() else {
                        return Err(ServiceError::Internal(format!("env {i} stepped unplanned")));
                    };
                    out.steps.add(&acting.decision, *cost);
                    let outcome = EnvOutcome {
                        next_obs,
                        reward: *reward,
                        cost: *cost,
                        terminated: *terminated,
                        truncated: *truncated,
                    };
                    out.episodes.extend(self.streams.record(
                        i,
                        &acting.obs,
                        &acting.student_action,
                        &acting.decision,
                        outcome,
                        &mut out.transitions,
                    ));
                }
            }
        }
        let mut envs = Vec::with_capacity(plan.tick.items.len());
        let od = self.obs_dim;
        for (item, slot) in plan.tick.items.iter().zip(&plan.slots) {
            let i = item.env_id as usize;
            let Some(k) = *slot else {
                envs.push(EnvAnswer {
                    env_id: item.env_id,
                    student_action: Vec::new(),
                    decision: None,
                });
                continue;
            };
            let decision = &decisions[k];
            self.streams.complete(i, decision, &mut out.transitions);
            let proposal = student_action[k * ad..(k + 1) * ad].to_vec();
            self.acting[i] = Some(Acting {
                obs: plan.obs[k * od..(k + 1) * od].to_vec(),
                student_action: proposal.clone(),
                decision: decision.clone(),
            });
            envs.push(EnvAnswer {
                env_id: item.env_id,
                student_action: proposal,
                decision: Some(decision.clone()),
            });
        }
        if !self.mode.trains() {
            out.transitions.clear();
        }
        let answer = TickAnswer {
            tick: plan.tick.tick,
            envs,
        };
        self.last_tick = answer.tick;
        self.last_answer = Some(answer.clone());
        Ok((answer, out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ts2c_core::{Branch, Decision};

    /// The arbiter's stand-in: takes over where the state's first value is negative.
    fn decide(plan: &TickPlan) -> (Vec<f32>, Vec<ArbiterDecision>) {
        let decisions = (0..plan.batch())
            .map(|k| {
                let takeover = plan.obs[k * 2] < 0.0;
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
                    warmup: false,
                    fallback: false,
                    human: false,
                }
            })
            .collect();
        (vec![-0.5; plan.batch()], decisions)
    }

    fn run(session: &mut EnvSession, tick: Tick) -> Result<(TickAnswer, TickOutput)> {
        match session.plan(tick)? {
            Planned::Repeat(answer) => Ok((answer, TickOutput::default())),
            Planned::New(plan) => {
                let (proposals, mut decisions) = decide(&plan);
                if !session.mode().trains() {
                    // Test episodes have no teacher.
                    decisions.iter_mut().for_each(|d| d.teacher_action.clear());
                }
                session.apply(plan, &proposals, &decisions)
            }
        }
    }

    fn reset(env_id: u32, obs: &[f32]) -> EnvItem {
        EnvItem {
            env_id,
            report: EnvReport::Reset { obs: obs.to_vec() },
            teacher_action: None,
        }
    }

    fn step(env_id: u32, next_obs: [f32; 2], end: bool) -> EnvItem {
        EnvItem {
            env_id,
            report: EnvReport::Step {
                next_obs: next_obs.to_vec(),
                reward: 1.0,
                cost: 0.0,
                terminated: end,
                truncated: false,
                reset_obs: None,
            },
            teacher_action: None,
        }
    }

    fn tick(tick: u64, items: Vec<EnvItem>) -> Tick {
        Tick { tick, items }
    }

    fn session(n: usize) -> EnvSession {
        EnvSession::new("py-1", n, 2, 1, EnvMode::Train).unwrap()
    }

    #[test]
    fn an_episode_becomes_contiguous_transitions_with_takeover_of_the_next_state() {
        let mut s = session(1);
        let (a, out) = run(&mut s, tick(1, vec![reset(0, &[1.0, 0.0])])).unwrap();
        assert!(out.transitions.is_empty());
        assert_eq!(a.envs[0].decision.as_ref().unwrap().action, vec![-0.5]);
        // s' = (-1, 0): the teacher takes over there, so the first transition carries takeover(s').
        let (a, out) = run(&mut s, tick(2, vec![step(0, [-1.0, 0.0], false)])).unwrap();
        assert!(a.envs[0].decision.as_ref().unwrap().decision.takeover);
        assert_eq!(out.transitions.len(), 1);
        let t = &out.transitions[0];
        assert_eq!(
            (t.seq, t.obs.clone(), t.next_obs.clone()),
            (0, vec![1.0, 0.0], vec![-1.0, 0.0])
        );
        assert!(!t.takeover && t.takeover_next);
        let (a, out) = run(&mut s, tick(3, vec![step(0, [2.0, 0.0], true)])).unwrap();
        assert!(
            a.envs[0].decision.is_none(),
            "an ended episode waits for its reset"
        );
        assert_eq!(out.transitions.len(), 1);
        assert!(out.transitions[0].takeover && out.transitions[0].terminated);
        assert_eq!(out.transitions[0].seq, 1);
        assert_eq!(out.episodes.len(), 1);
        assert_eq!(
            (out.episodes[0].length, out.episodes[0].takeover_rate),
            (2, 0.5)
        );
        assert_eq!(s.worker_id(), "py-1");
    }

    #[test]
    fn a_repeated_tick_gets_the_same_answer_and_stores_nothing_twice() {
        let mut s = session(1);
        run(&mut s, tick(1, vec![reset(0, &[1.0, 0.0])])).unwrap();
        let first = run(&mut s, tick(2, vec![step(0, [1.0, 1.0], false)])).unwrap();
        let again = run(&mut s, tick(2, vec![step(0, [1.0, 1.0], false)])).unwrap();
        assert_eq!(again.0, first.0);
        assert!(again.1.transitions.is_empty());
        let err = run(&mut s, tick(4, vec![step(0, [1.0, 1.0], false)])).unwrap_err();
        assert!(matches!(err, ServiceError::OutOfOrder(_)));
        assert!(
            err.to_string().contains("tick 4 after tick 2: send tick 3"),
            "{err}"
        );
    }

    #[test]
    fn a_refused_tick_changes_nothing_and_the_session_goes_on() {
        let mut s = session(2);
        run(&mut s, tick(1, vec![reset(0, &[1.0, 0.0])])).unwrap();
        let cases = [
            (
                vec![step(1, [1.0, 0.0], false)],
                "env 1: a step with no action given",
            ),
            (
                vec![step(0, [1.0, f32::NAN], false)],
                "env 0: next obs[1] is NaN",
            ),
            (
                vec![reset(0, &[1.0, 0.0, 3.0])],
                "env 0: obs has 3 values, expected 2",
            ),
            (
                vec![reset(0, &[1.0, 0.0]), reset(0, &[1.0, 0.0])],
                "env 0: twice in one tick",
            ),
            (vec![reset(5, &[1.0, 0.0])], "env 5 of a session of 2 envs"),
            (vec![], "tick 2 has no envs"),
        ];
        for (items, message) in cases {
            let err = run(&mut s, tick(2, items)).unwrap_err();
            assert!(err.to_string().contains(message), "{err} / {message}");
        }
        let err = run(&mut s, tick(2, vec![step(1, [1.0, 0.0], false)])).unwrap_err();
        assert!(matches!(err, ServiceError::FailedPrecondition(_)));
        let mut teacher = step(0, [1.0, 0.0], false);
        teacher.teacher_action = Some(vec![1.5]);
        let err = run(&mut s, tick(2, vec![teacher])).unwrap_err();
        assert!(
            err.to_string()
                .contains("teacher action[0] = 1.5 is outside [-1, 1]"),
            "{err}"
        );
        assert_eq!(s.last_tick(), 1);
        let (_, out) = run(&mut s, tick(2, vec![step(0, [1.0, 0.0], false)])).unwrap();
        assert_eq!(
            out.transitions[0].seq, 0,
            "the refused ticks stored nothing"
        );
    }

    #[test]
    fn teacher_actions_come_for_every_state_of_a_tick_or_none() {
        let s = session(2);
        let mut with = reset(0, &[1.0, 0.0]);
        with.teacher_action = Some(vec![0.25]);
        let err = s
            .plan(tick(1, vec![with.clone(), reset(1, &[1.0, 0.0])]))
            .unwrap_err();
        assert!(
            err.to_string()
                .contains("teacher actions for 1 of the 2 states"),
            "{err}"
        );
        let mut other = reset(1, &[1.0, 0.0]);
        other.teacher_action = Some(vec![-0.25]);
        let Planned::New(plan) = s.plan(tick(1, vec![with, other])).unwrap() else {
            panic!("a new tick")
        };
        assert_eq!(plan.teacher_action, Some(vec![0.25, -0.25]));
        assert_eq!(plan.episode_step, vec![0, 0]);
    }

    #[test]
    fn vectorised_envs_reset_in_the_step_that_ends_and_a_reset_cuts_an_episode() {
        let mut s = session(2);
        run(
            &mut s,
            tick(1, vec![reset(0, &[1.0, 0.0]), reset(1, &[1.0, 0.0])]),
        )
        .unwrap();
        let mut ended = step(0, [3.0, 0.0], true);
        if let EnvReport::Step { reset_obs, .. } = &mut ended.report {
            *reset_obs = Some(vec![-1.0, 0.0]);
        }
        let (a, out) = run(&mut s, tick(2, vec![ended, step(1, [1.0, 1.0], false)])).unwrap();
        assert!(
            a.envs[0].decision.as_ref().unwrap().decision.takeover,
            "decided on the reset obs"
        );
        assert_eq!(out.episodes.len(), 1);
        // Both steps are complete: env 0's ended, env 1's s' was decided in this tick.
        let seqs: Vec<_> = out.transitions.iter().map(|t| (t.env_id, t.seq)).collect();
        assert_eq!(seqs, vec![(0, 0), (1, 0)]);
        // Env 1 is reset mid-episode: its action at (1, 1) was never applied (no outcome to
        // store); its episode so far is reported.
        let (_, out) = run(&mut s, tick(3, vec![reset(1, &[1.0, 0.0])])).unwrap();
        assert!(out.transitions.is_empty());
        assert_eq!(out.episodes[0].length, 1);
        let (_, out) = run(
            &mut s,
            tick(
                4,
                vec![step(1, [1.0, 0.0], false), step(0, [1.0, 0.0], false)],
            ),
        )
        .unwrap();
        let seqs: Vec<_> = out.transitions.iter().map(|t| (t.env_id, t.seq)).collect();
        assert_eq!(
            seqs,
            vec![(1, 1), (0, 1)],
            "seqs go on across episodes and cuts"
        );
    }

    #[test]
    fn test_sessions_score_episodes_and_store_nothing() {
        let mut s = EnvSession::new("py-eval", 1, 2, 1, EnvMode::Test).unwrap();
        let Planned::New(plan) = s.plan(tick(1, vec![reset(0, &[1.0, 0.0])])).unwrap() else {
            panic!("a new tick")
        };
        let (proposals, decisions) = decide(&plan);
        let err = s.apply(plan, &proposals, &decisions).unwrap_err();
        assert!(
            matches!(err, ServiceError::Internal(_)),
            "a teacher in a test session: {err}"
        );
        run(&mut s, tick(1, vec![reset(0, &[1.0, 0.0])])).unwrap();
        run(&mut s, tick(2, vec![step(0, [1.0, 0.0], false)])).unwrap();
        let (_, out) = run(&mut s, tick(3, vec![step(0, [1.0, 0.0], true)])).unwrap();
        assert!(out.transitions.is_empty());
        assert_eq!((out.episodes[0].length, out.episodes[0].reward), (2, 2.0));
        // An episode cut by a reset (a client restarted mid-evaluation) is no score.
        run(&mut s, tick(4, vec![reset(0, &[1.0, 0.0])])).unwrap();
        run(&mut s, tick(5, vec![step(0, [1.0, 0.0], false)])).unwrap();
        let (_, out) = run(&mut s, tick(6, vec![reset(0, &[1.0, 0.0])])).unwrap();
        assert!(out.episodes.is_empty(), "{:?}", out.episodes);
    }
}
