//! How well a run's teacher Q-ensemble knows its teacher, and what the TS2C
//! rule makes of it: the measurement behind `ts2c teacher values`, for the
//! analysis of a takeover rate that misses the paper's (Xue et al., ICLR 2023,
//! Eq. 8 for the ensemble's target, Eq. 9 for the rule).
//!
//! Two kinds of held-out driving episodes:
//! - **the teacher drives** (its action as in training): the ensemble's mean
//!   `Q(s, a_t)` against the discounted return that followed, `G_t`, which is
//!   what Eq. 8 regresses to; the ensemble's variance at the teacher's own
//!   action and at the student's proposal there; the value gap between them;
//! - **the student drives under the run's rule** (shared control, the student's
//!   proposal sampled as in training): which branch hands over how many steps,
//!   and where in the episode (by phase of 100 steps, and by tenth of the
//!   route done) takeovers and costs fall.
//!
//! And, from the run's own replay, where its training takeovers fell: with the
//! ego stopped or moving, and by episode step ([`TrainingTakeovers`]): a
//! takeover rate of training is paid on the states training reached, which
//! held-out episodes need not reach.
//!
//! The teacher's episodes run past the test horizon by the `B` steps after
//! which `gamma^B` is below 1%, so the rewards left out of a `G_t` within the
//! horizon weigh at most 1% of the largest discounted return, `max|r| / (1 -
//! gamma)` (a truncated episode's value is bootstrapped in training: the
//! ensemble's `Q` includes rewards beyond the cut). The rule decides as in
//! training: on the student's sampled proposal (and its K draws when the
//! rule takes an expectation), with the run's (calibrated) thresholds.

use std::collections::BTreeMap;
use std::ops::Range;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ts2c_core::intervention::Branch;
use ts2c_core::{
    EnsembleValues, PolicyCache, QEnsemble, ReplayStore, SquashedGaussian, Transition,
};
use ts2c_sim::driving::{DrivingConfig, DrivingEnv, OBS_DIM, RuleTeacher, Teacher};
use ts2c_sim::{BatchedEnv, StepBatch};

use crate::error::Result;
use crate::roles::arbiter::{Arbiter, DecideQuery};
use crate::roles::task::{Score, Task, is_policy_file};
use crate::run::TrainConfig;
use crate::run::evaluate::{bad, driving_test_config, percentiles};
use crate::wire::decide::branch_name;

/// Steps per phase of an episode in [`SharedControl::phases`].
pub const PHASE_STEPS: u32 = 100;

/// Bins of route completion in [`SharedControl::route`] (tenths).
pub const ROUTE_BINS: usize = 10;

/// The ensemble's values against the returns, on the teacher's own path.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TeacherDrives {
    /// Steps within the test horizon.
    pub steps: usize,
    /// The teacher's score over them (reward and cost within the horizon).
    pub score: Score,
    /// Steps whose `G_t` is known (all within the horizon, the episode run on
    /// past it): those compared below.
    pub compared: usize,
    /// `mean(Q(s, a_t) - G_t)`: positive when the ensemble overestimates.
    pub q_bias: f64,
    /// `sqrt(mean((Q(s, a_t) - G_t)^2))`.
    pub q_rmse: f64,
    /// Pearson correlation of `Q(s, a_t)` and `G_t` over the steps.
    pub q_corr: f64,
    /// Std of `G_t` over the steps (the scale `q_rmse` compares with).
    pub return_std: f64,
    /// `G_t` at the 5th, 50th and 95th percentile of the steps.
    pub return_quantiles: [f64; 3],
    /// `Q(s, a_t)`, same percentiles.
    pub q_quantiles: [f64; 3],
    /// The ensemble's variance at the teacher's own action, same percentiles.
    pub teacher_var_quantiles: [f64; 3],
    /// Share of the steps where that variance exceeds eps2: the uncertainty
    /// branch would take over even a student that copied the teacher.
    pub teacher_var_above_eps2: f64,
    /// The variance at the student's proposal on these states, same percentiles.
    pub student_var_quantiles: [f64; 3],
    /// Share of the steps where the student's variance exceeds eps2.
    pub student_var_above_eps2: f64,
    /// `Q(s, a_t) - Q(s, a_s)` for the student's proposal, same percentiles.
    pub gap_quantiles: [f64; 3],
    /// Share of the steps where the gap exceeds eps1.
    pub gap_above_eps1: f64,
    /// What the run's rule decided for the student's proposals on these states, by branch.
    pub rule_decisions: BTreeMap<String, u64>,
    /// The share of its route the teacher completed by the horizon, at the 5th,
    /// 50th and 95th percentile of its episodes: how far its states (and the
    /// warmup's, which it drove) reach.
    pub route_completion_quantiles: [f64; 3],
}

/// One bin of the shared-control steps: by episode step ([`SharedControl::phases`])
/// or by route completion ([`SharedControl::route`]).
#[derive(Clone, Debug, serde::Serialize)]
pub struct Phase {
    /// The bin's lower bound (episode step, or share of the route done).
    pub from: f64,
    /// Its upper bound, excluded.
    pub to: f64,
    /// Steps driven in the bin (all episodes).
    pub steps: u64,
    /// Share of them the teacher took over.
    pub takeover: f64,
    /// Share taken over by the value-gap branch.
    pub value_gap: f64,
    /// Share taken over by the uncertainty branch.
    pub uncertainty: f64,
    /// The ensemble's variance at the student's proposals there, median.
    pub student_var_median: f64,
    /// Safety cost paid in the bin (all episodes).
    pub cost: f64,
}

/// What one bin has gathered.
#[derive(Clone, Default)]
struct Tally {
    steps: u64,
    takeovers: u64,
    value_gap: u64,
    uncertainty: u64,
    var: Vec<f64>,
    cost: f64,
}

impl Tally {
    fn add(&mut self, a: &Answer, cost: f64) {
        self.steps += 1;
        self.takeovers += u64::from(a.takeover);
        self.value_gap += u64::from(a.takeover && a.branch == Branch::ValueGap);
        self.uncertainty += u64::from(a.takeover && a.branch == Branch::Uncertainty);
        self.var.push(a.var_student);
        self.cost += cost;
    }

    /// The non-empty bins, bin `i` spanning `[i * width, (i + 1) * width)` cut at `end`.
    fn phases(bins: &[Tally], width: f64, end: f64) -> Vec<Phase> {
        let rate = |k: u64, of: u64| k as f64 / of.max(1) as f64;
        bins.iter()
            .enumerate()
            .filter(|(_, t)| t.steps > 0)
            .map(|(i, t)| Phase {
                from: i as f64 * width,
                to: ((i + 1) as f64 * width).min(end),
                steps: t.steps,
                takeover: rate(t.takeovers, t.steps),
                value_gap: rate(t.value_gap, t.steps),
                uncertainty: rate(t.uncertainty, t.steps),
                student_var_median: percentiles(&t.var)[1],
                cost: t.cost,
            })
            .collect()
    }
}

/// The student under the run's rule on held-out episodes.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SharedControl {
    /// Steps driven.
    pub steps: usize,
    /// The shared-control episodes' score.
    pub score: Score,
    /// Decisions by branch.
    pub decisions: BTreeMap<String, u64>,
    /// Share of the steps the teacher took over.
    pub takeover: f64,
    /// The ensemble's variance at the student's proposals, 5th / 50th / 95th percentile.
    pub student_var_quantiles: [f64; 3],
    /// `Q(s, a_t) - Q(s, a_s)`, same percentiles.
    pub gap_quantiles: [f64; 3],
    /// By phase of [`PHASE_STEPS`] episode steps.
    pub phases: Vec<Phase>,
    /// By tenth of the route completed at the step (where the student drives
    /// beyond the teacher's reach, see [`TeacherDrives::route_completion_quantiles`]).
    pub route: Vec<Phase>,
}

/// What `ts2c teacher values` reports.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ValueCheck {
    /// The run's teacher.
    pub teacher: String,
    /// Held-out seeds, one episode of each kind per seed.
    pub seeds: Range<u64>,
    /// The ensemble's discount.
    pub gamma: f64,
    /// TS2C's eps1 and eps2 as the arbiter decides with them (calibrated or configured).
    pub eps1: f64,
    /// See `eps1`.
    pub eps2: f64,
    /// Ensemble members.
    pub members: usize,
    /// The teacher's episodes.
    pub teacher_drives: TeacherDrives,
    /// The shared-control episodes.
    pub shared_control: SharedControl,
    /// The run's own transitions after warmup, when its replay is at hand.
    pub training: Option<TrainingTakeovers>,
}

/// Forward speed, over the top speed, below which the ego counts as stopped:
/// standing at the start, held up in traffic, or stuck against something.
pub const STOPPED_SPEED: f32 = 0.02;

/// Where a run's takeovers after warmup fell, from its replay: the same
/// decisions its `takeover_rate_after_warmup` counts.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TrainingTakeovers {
    /// Transitions after warmup in the replay.
    pub transitions: usize,
    /// Share of them the teacher took over.
    pub takeover: f64,
    /// Share of them with the ego stopped ([`STOPPED_SPEED`]).
    pub stopped: f64,
    /// Takeover share on the stopped ones.
    pub takeover_stopped: f64,
    /// Takeover share on the others.
    pub takeover_moving: f64,
    /// By phase of [`PHASE_STEPS`] episode steps (an episode followed from its
    /// first state through each transition's `s'`).
    pub phases: Vec<TrainingPhase>,
}

/// One phase of [`TrainingTakeovers::phases`].
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TrainingPhase {
    /// First episode step of the phase.
    pub from: u64,
    /// Its end, excluded.
    pub to: u64,
    /// Transitions after warmup in it.
    pub transitions: u64,
    /// Share of them the teacher took over.
    pub takeover: f64,
    /// Share of them with the ego stopped.
    pub stopped: f64,
    /// Safety cost paid in it.
    pub cost: f64,
}

/// What a span of training transitions has gathered: the whole run, or one
/// phase of [`TrainingTakeovers::phases`].
#[derive(Clone, Default)]
struct StepTally {
    transitions: usize,
    takeovers: usize,
    stopped: usize,
    takeovers_stopped: usize,
    cost: f64,
}

impl StepTally {
    /// Counts one transition, taken over or not, with the ego stopped or not.
    fn add(&mut self, takeover: bool, stopped: bool, cost: f32) {
        self.transitions += 1;
        self.takeovers += usize::from(takeover);
        self.stopped += usize::from(stopped);
        self.takeovers_stopped += usize::from(takeover && stopped);
        self.cost += f64::from(cost);
    }
}

/// Where the takeovers after the first `warmup_steps` transitions of `replay`
/// fell; `speed_index` is the observation's forward speed over the top speed.
///
/// Each transition's episode step is found by following `s'` to the transition
/// that starts from it (the stores keep no step: a worker's envs interleave),
/// so a transition whose `s` no stored `s'` leads to begins an episode.
///
/// # Errors
/// [`crate::error::ServiceError::InvalidArgument`] when `speed_index` is not
/// within the observation.
pub fn training_takeovers(
    replay: &ReplayStore<f32>,
    warmup_steps: u64,
    speed_index: usize,
) -> Result<TrainingTakeovers> {
    if speed_index >= replay.obs_dim() {
        return Err(bad(format!(
            "speed index {speed_index} is outside the replay's {}-value observation",
            replay.obs_dim()
        )));
    }
    let n = replay.len();
    let all: Vec<Transition<'_, f32>> = (0..n).filter_map(|i| replay.get(i)).collect();
    let key = |obs: &[f32]| {
        let mut h = std::collections::hash_map::DefaultHasher::new();
        for v in obs {
            std::hash::Hash::hash(&v.to_bits(), &mut h);
        }
        std::hash::Hasher::finish(&h)
    };
    let mut starting_from: std::collections::HashMap<u64, Vec<usize>> = Default::default();
    for (i, t) in all.iter().enumerate() {
        starting_from.entry(key(t.obs)).or_default().push(i);
    }
    let mut next = vec![None; n];
    let mut has_pred = vec![false; n];
    for (i, t) in all.iter().enumerate() {
        if t.terminated || t.truncated {
            continue;
        }
        // The next transition is stored after this one: the first later one
        // from `s'` not yet taken (a car standing still repeats its state).
        let found = starting_from.get(&key(t.next_obs)).and_then(|c| {
            c.iter()
                .copied()
                .find(|&j| j > i && !has_pred[j] && all[j].obs == t.next_obs)
        });
        if let Some(j) = found {
            next[i] = Some(j);
            has_pred[j] = true;
        }
    }
    let mut step = vec![0u64; n];
    for start in (0..n).filter(|&i| !has_pred[i]) {
        let (mut at, mut k) = (Some(start), 0u64);
        while let Some(i) = at {
            step[i] = k;
            k += 1;
            at = next[i];
        }
    }
    // The store's oldest transition is the `pushed - len`-th pushed.
    let first = replay.pushed().saturating_sub(n as u64);
    let mut run = StepTally::default();
    let mut bins: Vec<StepTally> = Vec::new();
    for (i, t) in all.iter().enumerate() {
        if first + (i as u64) < warmup_steps {
            continue;
        }
        let is_stopped = t.obs[speed_index] < STOPPED_SPEED;
        run.add(t.takeover, is_stopped, t.cost);
        let b = (step[i] / u64::from(PHASE_STEPS)) as usize;
        if bins.len() <= b {
            bins.resize(b + 1, StepTally::default());
        }
        bins[b].add(t.takeover, is_stopped, t.cost);
    }
    let rate = |k: usize, of: usize| k as f64 / of.max(1) as f64;
    let width = u64::from(PHASE_STEPS);
    Ok(TrainingTakeovers {
        transitions: run.transitions,
        takeover: rate(run.takeovers, run.transitions),
        stopped: rate(run.stopped, run.transitions),
        takeover_stopped: rate(run.takeovers_stopped, run.stopped),
        takeover_moving: rate(
            run.takeovers - run.takeovers_stopped,
            run.transitions - run.stopped,
        ),
        phases: bins
            .iter()
            .enumerate()
            .filter(|(_, b)| b.transitions > 0)
            .map(|(i, b)| TrainingPhase {
                from: i as u64 * width,
                to: (i as u64 + 1) * width,
                transitions: b.transitions as u64,
                takeover: rate(b.takeovers, b.transitions),
                stopped: rate(b.stopped, b.transitions),
                cost: b.cost,
            })
            .collect(),
    })
}

/// `G_t = r_t + gamma G_{t+1}`, with 0 after the last step.
pub fn returns_to_go(rewards: &[f64], gamma: f64) -> Vec<f64> {
    let mut out = vec![0.0; rewards.len()];
    let mut g = 0.0;
    for (t, r) in rewards.iter().enumerate().rev() {
        g = r + gamma * g;
        out[t] = g;
    }
    out
}

/// Steps after which `gamma^k` is below `tolerance`: how far past a step an
/// episode must go for its return to be known to that share.
pub fn steps_to_tolerance(gamma: f64, tolerance: f64) -> u32 {
    if gamma <= 0.0 {
        return 1;
    }
    (tolerance.ln() / gamma.ln()).ceil().max(1.0) as u32
}

/// Bias, RMSE and Pearson correlation of `estimates` against `truth`.
pub fn fit(estimates: &[f64], truth: &[f64]) -> (f64, f64, f64) {
    let n = estimates.len().min(truth.len());
    if n == 0 {
        return (0.0, 0.0, 0.0);
    }
    let k = n as f64;
    let (mut bias, mut sq) = (0.0, 0.0);
    for (q, g) in estimates.iter().zip(truth) {
        bias += q - g;
        sq += (q - g).powi(2);
    }
    let mq = estimates[..n].iter().sum::<f64>() / k;
    let mg = truth[..n].iter().sum::<f64>() / k;
    let (mut cov, mut vq, mut vg) = (0.0, 0.0, 0.0);
    for (q, g) in estimates.iter().zip(truth) {
        cov += (q - mq) * (g - mg);
        vq += (q - mq).powi(2);
        vg += (g - mg).powi(2);
    }
    let corr = if vq > 0.0 && vg > 0.0 {
        cov / (vq * vg).sqrt()
    } else {
        0.0
    };
    (bias / k, (sq / k).sqrt(), corr)
}

/// Summed reward, arrivals and cost over `episodes` as a per-episode score.
fn per_episode(reward: f64, arrived: usize, cost: f64, episodes: usize) -> Score {
    let n = episodes.max(1) as f64;
    Score {
        reward: reward / n,
        success: arrived as f64 / n,
        cost: cost / n,
    }
}

fn share(values: &[f64], above: f64) -> f64 {
    values.iter().filter(|v| **v > above).count() as f64 / values.len().max(1) as f64
}

/// Who proposes and who answers at each step, shared by both kinds of episode.
struct Players<'a> {
    arbiter: &'a mut Arbiter,
    ensemble: QEnsemble<f32>,
    student: &'a SquashedGaussian<f32>,
    rule_teacher: Option<RuleTeacher>,
    cache: PolicyCache<f32>,
    rng: ChaCha8Rng,
    values: EnsembleValues,
    /// K student draws per state the rule averages over (0: the proposal alone).
    student_samples: usize,
}

/// One step's answers: the rule's decision on the student's proposal, and the
/// ensemble at the teacher's action and at the proposal.
struct Answer {
    takeover: bool,
    branch: Branch,
    behaviour: Vec<f32>,
    teacher_action: Vec<f32>,
    q_teacher: f64,
    var_teacher: f64,
    var_student: f64,
    /// `Q(s, a_t) - Q(s, a_s)` (means over members).
    gap: f64,
}

impl Players<'_> {
    fn answer(&mut self, env: &DrivingEnv, obs: &[f32], step: u32) -> Result<Answer> {
        self.student.sample(obs, 1, &mut self.cache, &mut self.rng);
        let proposal = self.cache.action().to_vec();
        let teacher_action = self.rule_teacher.as_mut().map(|t| {
            let mut a = vec![0.0f32; proposal.len()];
            t.act(env.scene(0), &mut a);
            a
        });
        // K more draws when the rule takes an expectation, as a worker sends them.
        let k = self.student_samples;
        let student_samples = (k > 0).then(|| {
            let mut out = Vec::new();
            self.student
                .sample_k(obs, 1, k, &mut self.cache, &mut self.rng, &mut out);
            out
        });
        let q = DecideQuery {
            batch: 1,
            obs: obs.to_vec(),
            student_action: proposal,
            student_samples,
            episode_step: vec![u64::from(step)],
            teacher_action,
            env_steps: false,
            ..DecideQuery::default()
        };
        let d = self
            .arbiter
            .decide(&q)?
            .pop()
            .ok_or_else(|| bad("the arbiter answered no decision"))?;
        // The student's side is the rule's own; the teacher's action is asked of the
        // ensemble apart (the rule compares it with the student's, not with G).
        let (Some(gap), Some(var_student)) = (d.decision.mean_dq, d.decision.q_student_var) else {
            return Err(bad("the rule's decision carries no value gap / variance"));
        };
        self.ensemble
            .evaluate(obs, &d.teacher_action, 1, &mut self.values)
            .map_err(bad)?;
        Ok(Answer {
            takeover: d.decision.takeover,
            branch: d.decision.branch,
            behaviour: d.action,
            teacher_action: d.teacher_action,
            q_teacher: self.values.mean[0],
            var_teacher: self.values.var[0],
            var_student,
            gap,
        })
    }

    fn reset(&mut self) {
        if let Some(t) = &mut self.rule_teacher {
            t.reset();
        }
    }
}

/// Drives `seeds` of the driving test scenes twice each (the teacher, then
/// the student under the rule) with `arbiter` (restored from a run past its
/// warmup) and `student`, to `horizon` (default the test horizon); `seed`
/// seeds the student's sampling.
///
/// # Errors
/// [`crate::error::ServiceError::InvalidArgument`] for a task other than driving, a rule
/// other than TS2C, an arbiter still in warmup, a policy of other dimensions,
/// or an env error.
pub fn check_values(
    cfg: &TrainConfig,
    arbiter: &mut Arbiter,
    student: &SquashedGaussian<f32>,
    seeds: Range<u64>,
    horizon: Option<u32>,
    seed: u64,
) -> Result<ValueCheck> {
    if cfg.task != Task::Driving {
        return Err(bad(format!(
            "values are checked on the driving scenes only ({} given): Pendulum's env \
             restarts at its 200-step horizon, so the returns beyond it are not observed",
            cfg.task
        )));
    }
    let Some((eps1, eps2)) = arbiter.thresholds() else {
        return Err(bad("the run's rule is not TS2C's: it has no eps1 / eps2"));
    };
    if arbiter.in_warmup() {
        return Err(bad(
            "the arbiter's checkpoint is still in warmup: its decisions are the warmup's",
        ));
    }
    crate::run::evaluate::check_policy(Task::Driving, student)?;
    let gamma = cfg.ensemble.gamma;
    if !(0.0..1.0).contains(&gamma) {
        return Err(bad(format!(
            "the ensemble's gamma {gamma} is not below 1: its returns have no finite tail"
        )));
    }
    let horizon = horizon.unwrap_or(DrivingConfig::test().horizon).max(1);
    let beyond = steps_to_tolerance(gamma, 0.01);
    let ensemble = arbiter.ensemble().clone();
    let members = ensemble.members.len();
    let rule_teacher = if is_policy_file(&cfg.teacher) {
        None
    } else {
        Some(RuleTeacher::named(&cfg.teacher).map_err(bad)?)
    };
    let mut players = Players {
        arbiter,
        ensemble,
        student,
        rule_teacher,
        cache: PolicyCache::default(),
        rng: ChaCha8Rng::seed_from_u64(seed),
        values: EnsembleValues::default(),
        student_samples: cfg.rule.student_samples(),
    };
    let teacher_drives = teacher_episodes(&mut players, seeds.clone(), horizon, beyond, gamma)?;
    let shared_control = shared_episodes(&mut players, seeds.clone(), horizon)?;
    Ok(ValueCheck {
        teacher: cfg.teacher.clone(),
        seeds,
        gamma,
        eps1,
        eps2,
        members,
        teacher_drives: summarise_teacher(teacher_drives, eps1, eps2),
        shared_control,
        training: None,
    })
}

/// A driving env of the test scenes over `seeds`, run to `horizon`.
fn test_env(seeds: &Range<u64>, horizon: u32) -> Result<DrivingEnv> {
    let cfg = DrivingConfig {
        seeds: seeds.clone(),
        ..driving_test_config(Some(horizon))
    };
    let mut env = DrivingEnv::new(1, cfg).map_err(bad)?;
    env.reset(seeds.start, &mut vec![0.0; OBS_DIM]);
    Ok(env)
}

/// The teacher's steps within the horizon, with the returns that followed them.
#[derive(Default)]
struct TeacherSteps {
    q: Vec<f64>,
    returns: Vec<f64>,
    var_teacher: Vec<f64>,
    var_student: Vec<f64>,
    gap: Vec<f64>,
    decisions: BTreeMap<String, u64>,
    reward: f64,
    cost: f64,
    arrived: usize,
    episodes: usize,
    completion: Vec<f64>,
}

fn teacher_episodes(
    p: &mut Players<'_>,
    seeds: Range<u64>,
    horizon: u32,
    beyond: u32,
    gamma: f64,
) -> Result<TeacherSteps> {
    let mut env = test_env(&seeds, horizon.saturating_add(beyond))?;
    let (mut obs, mut out) = (vec![0.0f32; OBS_DIM], StepBatch::default());
    let mut acc = TeacherSteps::default();
    for s in seeds {
        env.reset_scene(0, s, &mut obs).map_err(bad)?;
        p.reset();
        let (mut rewards, mut completion) = (Vec::new(), 0.0);
        let mut step = 0u32;
        loop {
            let a = p.answer(&env, &obs, step)?;
            env.step(&a.teacher_action, &mut out).map_err(bad)?;
            let info = *env.last_info(0);
            rewards.push(f64::from(info.reward));
            if step < horizon {
                acc.q.push(a.q_teacher);
                acc.var_teacher.push(a.var_teacher);
                acc.var_student.push(a.var_student);
                acc.gap.push(a.gap);
                *acc.decisions
                    .entry(branch_name(a.branch).to_string())
                    .or_default() += 1;
                acc.reward += f64::from(info.reward);
                acc.cost += f64::from(info.cost);
                acc.arrived += usize::from(info.arrive_dest);
                completion = f64::from(info.route_completion);
            }
            step += 1;
            if out.terminated[0] || out.truncated[0] {
                break;
            }
            obs.copy_from_slice(&out.obs);
        }
        let within = rewards.len().min(horizon as usize);
        acc.returns
            .extend_from_slice(&returns_to_go(&rewards, gamma)[..within]);
        acc.episodes += 1;
        acc.completion.push(completion);
    }
    Ok(acc)
}

fn summarise_teacher(t: TeacherSteps, eps1: f64, eps2: f64) -> TeacherDrives {
    let (q_bias, q_rmse, q_corr) = fit(&t.q, &t.returns);
    TeacherDrives {
        steps: t.q.len(),
        score: per_episode(t.reward, t.arrived, t.cost, t.episodes),
        compared: t.returns.len(),
        q_bias,
        q_rmse,
        q_corr,
        return_std: crate::experiment::summary::mean_std(&t.returns).std,
        return_quantiles: percentiles(&t.returns),
        q_quantiles: percentiles(&t.q),
        teacher_var_quantiles: percentiles(&t.var_teacher),
        teacher_var_above_eps2: share(&t.var_teacher, eps2),
        student_var_quantiles: percentiles(&t.var_student),
        student_var_above_eps2: share(&t.var_student, eps2),
        gap_quantiles: percentiles(&t.gap),
        gap_above_eps1: share(&t.gap, eps1),
        rule_decisions: t.decisions,
        route_completion_quantiles: percentiles(&t.completion),
    }
}

fn shared_episodes(p: &mut Players<'_>, seeds: Range<u64>, horizon: u32) -> Result<SharedControl> {
    let mut env = test_env(&seeds, horizon)?;
    let (mut obs, mut out) = (vec![0.0f32; OBS_DIM], StepBatch::default());
    let phases = horizon.div_ceil(PHASE_STEPS) as usize;
    let mut by_phase = vec![Tally::default(); phases];
    let mut by_route = vec![Tally::default(); ROUTE_BINS];
    let (mut decisions, mut var, mut gap) = (BTreeMap::new(), Vec::new(), Vec::new());
    let (mut reward, mut cost, mut arrived, mut episodes) = (0.0, 0.0, 0usize, 0usize);
    for s in seeds {
        env.reset_scene(0, s, &mut obs).map_err(bad)?;
        p.reset();
        let mut step = 0u32;
        loop {
            let a = p.answer(&env, &obs, step)?;
            env.step(&a.behaviour, &mut out).map_err(bad)?;
            let info = *env.last_info(0);
            var.push(a.var_student);
            gap.push(a.gap);
            *decisions
                .entry(branch_name(a.branch).to_string())
                .or_default() += 1;
            by_phase[((step / PHASE_STEPS) as usize).min(phases - 1)].add(&a, f64::from(info.cost));
            let done = f64::from(info.route_completion).clamp(0.0, 1.0);
            let bin = ((done * ROUTE_BINS as f64) as usize).min(ROUTE_BINS - 1);
            by_route[bin].add(&a, f64::from(info.cost));
            reward += f64::from(info.reward);
            cost += f64::from(info.cost);
            step += 1;
            if out.terminated[0] || out.truncated[0] {
                arrived += usize::from(info.arrive_dest);
                break;
            }
            obs.copy_from_slice(&out.obs);
        }
        episodes += 1;
    }
    let steps = var.len();
    let takeovers: u64 = by_phase.iter().map(|t| t.takeovers).sum();
    Ok(SharedControl {
        steps,
        score: per_episode(reward, arrived, cost, episodes),
        decisions,
        takeover: takeovers as f64 / steps.max(1) as f64,
        student_var_quantiles: percentiles(&var),
        gap_quantiles: percentiles(&gap),
        phases: Tally::phases(&by_phase, f64::from(PHASE_STEPS), f64::from(horizon)),
        route: Tally::phases(&by_route, 1.0 / ROUTE_BINS as f64, 1.0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two episodes of a worker's two envs, interleaved as they are stored: env
    /// A stops at its step 100 and stays (its state repeats) and is taken over there; env B never stops
    /// and is taken over on its even steps; the first 10 transitions are warmup.
    #[test]
    fn training_takeovers_follow_each_episode_through_its_next_states() {
        let (a_len, b_len) = (150u32, 120u32);
        // obs: [env, step, speed]; env B's speed is 0.5 throughout.
        // A stands still from step 100: the same state over and over, the state B
        // started from (a state a successor is not to be taken for).
        let state = |env: u32, step: u32| {
            if (env == 0 && step >= 100) || (env == 1 && step == 0) {
                [0.0, 100.0, 0.0]
            } else {
                [env as f32, step as f32, 0.5]
            }
        };
        let mut replay = ReplayStore::<f32>::new(3, 1, 1000).unwrap();
        let mut order = Vec::new();
        for step in 0..a_len.max(b_len) {
            for (env, len) in [(0, a_len), (1, b_len)] {
                if step < len {
                    order.push((env, step, len));
                }
            }
        }
        for &(env, step, len) in &order {
            let (obs, next) = (state(env, step), state(env, step + 1));
            let takeover = if env == 0 { step >= 100 } else { step % 2 == 0 };
            replay
                .push(&Transition {
                    obs: &obs,
                    next_obs: &next,
                    behavior_action: &[0.0],
                    student_action: &[0.0],
                    teacher_action: &[0.0],
                    next_teacher_action: &[0.0],
                    reward: 0.0,
                    cost: if env == 0 && step == 120 { 1.0 } else { 0.0 },
                    terminated: step + 1 == len,
                    truncated: false,
                    takeover,
                    takeover_next: false,
                    takeover_start: false,
                    human_action: false,
                    human_takeover: false,
                })
                .unwrap();
        }
        let t = training_takeovers(&replay, 10, 2).unwrap();
        assert_eq!(t.transitions, order.len() - 10);
        // Phase 0: steps 0-99 of both envs less the 10 warmup transitions (5 of
        // each env: steps 0-4, B's even steps 0, 2, 4 among them).
        let p0 = &t.phases[0];
        assert_eq!((p0.from, p0.to, p0.transitions), (0, 100, 190));
        assert!(
            (p0.takeover - 47.0 / 190.0).abs() < 1e-12,
            "{}",
            p0.takeover
        );
        assert_eq!(p0.stopped, 0.0);
        // Phase 1: A's steps 100-149 (stopped, taken over, one cost) and B's 100-119.
        let p1 = &t.phases[1];
        assert_eq!((p1.from, p1.transitions), (100, 70));
        assert!((p1.takeover - 60.0 / 70.0).abs() < 1e-12);
        assert!((p1.stopped - 50.0 / 70.0).abs() < 1e-12);
        assert_eq!(p1.cost, 1.0);
        assert_eq!(t.phases.len(), 2);
        assert_eq!(t.takeover_stopped, 1.0);
        assert!((t.takeover_moving - 57.0 / 210.0).abs() < 1e-12);
        assert!(training_takeovers(&replay, 10, 3).is_err());
    }

    #[test]
    fn returns_to_go_discount_each_later_reward_once() {
        let g = returns_to_go(&[1.0, 2.0, 4.0], 0.5);
        assert_eq!(g, vec![1.0 + 0.5 * 2.0 + 0.25 * 4.0, 2.0 + 0.5 * 4.0, 4.0]);
    }

    #[test]
    fn a_return_is_known_to_one_percent_after_459_steps_at_gamma_099() {
        assert_eq!(steps_to_tolerance(0.99, 0.01), 459);
        assert!(0.99f64.powi(459) < 0.01 && 0.99f64.powi(458) >= 0.01);
    }

    #[test]
    fn the_fit_of_known_values_matches_a_hand_computation() {
        // Errors +1, -1, +3: bias 1, rmse sqrt(11/3); q = 2g + 1 shifted: corr < 1.
        let (bias, rmse, corr) = fit(&[2.0, 1.0, 6.0], &[1.0, 2.0, 3.0]);
        assert!((bias - 1.0).abs() < 1e-12);
        assert!((rmse - (11.0f64 / 3.0).sqrt()).abs() < 1e-12);
        // cov = ((-1)(-1) + (-2)(0) + (3)(1)) / 3 = 4/3; var_q = 14/3, var_g = 2/3.
        let want = (4.0 / 3.0) / ((14.0f64 / 3.0) * (2.0 / 3.0)).sqrt();
        assert!((corr - want).abs() < 1e-12, "{corr} vs {want}");
        let (_, _, exact) = fit(&[3.0, 5.0, 7.0], &[1.0, 2.0, 3.0]);
        assert!((exact - 1.0).abs() < 1e-12);
    }
}
