//! The learner's domain logic: the shared replay store, the SAC student with
//! the intervention penalty, duplicate detection and the update-to-data ratio.
//!
//! Transitions are tagged `(worker, env, seq)`; one whose seq is not above the
//! last seen for its `(worker, env)` is a duplicate (a resend after a
//! reconnect) and is dropped. The learner owes `ratio` updates per stored
//! transition after `learning_starts`; a service holds a worker's
//! acknowledgement while it is more than `max_ahead` steps ahead of training.
//! Each (worker, env) stream arrives in episode order, so the learner also
//! marks where takeovers begin and counts them per episode: EGPO's cost and
//! the input of its PID multiplier.

use std::collections::HashMap;

use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ts2c_core::{Batch, Checkpoint, ReplayStore, Sac, SacConfig, SacStats, Transition};

use crate::error::{Result, ServiceError};
use crate::roles::checkpoint::{self, RoleCheckpoint};
use crate::roles::transition::OwnedTransition;
use crate::roles::worker::DecisionCounts;

/// Settings of a learner.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct LearnerConfig {
    /// Run id served.
    pub run_id: String,
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// The student's hyper-parameters.
    pub sac: SacConfig,
    /// Replay capacity. Default 1,000,000.
    pub replay_capacity: usize,
    /// Transitions stored before the first update. Default 1,000.
    pub learning_starts: u64,
    /// Updates per stored transition (the update-to-data ratio). Default 1.
    pub ratio: f64,
    /// Steps workers may run ahead of training before acknowledgements wait. Default 1,000.
    pub max_ahead: u64,
    /// A new policy version every this many updates. Default 100.
    pub sync_every: u64,
    /// Largest number of transitions in one push. Default 4096.
    pub max_push: usize,
    /// Seed of the student and of sampling. Default 0.
    pub seed: u64,
    /// The run's budget of env steps: the updates it calls for are the last,
    /// so that the policy stays the budget's while clients that go on stepping
    /// (remote ones, until their final evaluation) store more. `None` (the
    /// default): every stored step calls for its updates.
    pub budget_steps: Option<u64>,
}

impl LearnerConfig {
    /// Updates that `steps` stored transitions call for at the update-to-data
    /// ratio (none before `learning_starts`).
    pub fn updates_for(&self, steps: u64) -> u64 {
        if steps < self.learning_starts {
            return 0;
        }
        ((steps - self.learning_starts) as f64 * self.ratio).ceil() as u64
    }
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            run_id: "default".into(),
            obs_dim: 0,
            act_dim: 0,
            sac: SacConfig::default(),
            replay_capacity: ts2c_core::replay::DEFAULT_CAPACITY,
            learning_starts: 1_000,
            ratio: 1.0,
            max_ahead: 1_000,
            sync_every: 100,
            max_push: 4096,
            seed: 0,
            budget_steps: None,
        }
    }
}

/// Counters a learner reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LearnerCounters {
    /// Transitions stored.
    pub accepted: u64,
    /// Transitions dropped as duplicates.
    pub duplicates: u64,
    /// Gradient updates done.
    pub updates: u64,
    /// Policy version (bumped every `sync_every` updates).
    pub policy_version: u64,
    /// Stored transitions with `takeover(s')` set: the ones the penalty applies to.
    pub takeover_next: u64,
    /// Stored transitions where a takeover began (EGPO's intervention cost).
    #[serde(default)]
    pub takeover_starts: u64,
    /// Training episodes that ended in the stored transitions.
    #[serde(default)]
    pub episodes: u64,
    /// Stored transitions whose teacher action was a person's.
    #[serde(default)]
    pub human_actions: u64,
    /// Stored transitions a person took over with the takeover key.
    #[serde(default)]
    pub human_takeovers: u64,
    /// Stored transitions by what decided them: the run's decision counts,
    /// exact across restarts (workers' own counters start again at zero).
    #[serde(default)]
    pub decided: DecisionCounts,
    /// Training cost summed over the stored transitions decided in warmup.
    #[serde(default)]
    pub cost_warmup: f64,
    /// Training cost summed over the stored transitions decided after warmup.
    #[serde(default)]
    pub cost_after_warmup: f64,
}

/// Where one (worker, env) stream stands in its current episode.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
struct EpisodeSoFar {
    /// The last stored step was taken over.
    taken_over: bool,
    /// Takeovers begun in this episode so far.
    takeover_starts: u64,
}

/// What one push stored.
#[derive(Debug, Default)]
pub struct Pushed {
    /// The transitions stored, in order (the arbiter's ensemble learns from these).
    pub stored: Vec<OwnedTransition>,
    /// Transitions dropped as already stored.
    pub duplicates: u64,
}

/// Replay store and student.
pub struct Learner {
    config: LearnerConfig,
    sac: Sac<f32>,
    store: ReplayStore<f32>,
    last_seq: HashMap<(String, u32), u64>,
    episodes: HashMap<(String, u32), EpisodeSoFar>,
    batch: Batch<f32>,
    rng: ChaCha8Rng,
    counters: LearnerCounters,
    last_stats: SacStats,
    /// The policy as published under its version: the weights of the update
    /// that moved the version, so that one version always names one set of weights.
    published: (u64, Vec<u8>),
}

impl Learner {
    /// A fresh learner.
    ///
    /// # Errors
    /// [`ServiceError::Core`] on a bad SAC or replay configuration.
    pub fn new(config: LearnerConfig) -> Result<Self> {
        if !(config.ratio.is_finite() && config.ratio > 0.0) || config.sync_every == 0 {
            return Err(ServiceError::InvalidArgument(
                "learner ratio and sync_every must be positive".into(),
            ));
        }
        let sac = Sac::new(
            config.obs_dim,
            config.act_dim,
            config.sac.clone(),
            config.seed,
        )?;
        let store = ReplayStore::new(config.obs_dim, config.act_dim, config.replay_capacity)?;
        let published = (0, policy_bytes(&sac, 0)?);
        Ok(Self {
            published,
            batch: Batch::zeros(config.sac.batch_size, config.obs_dim, config.act_dim),
            rng: ChaCha8Rng::seed_from_u64(config.seed ^ 0x1ea5_0e55),
            sac,
            store,
            config,
            last_seq: HashMap::new(),
            episodes: HashMap::new(),
            counters: LearnerCounters::default(),
            last_stats: SacStats::default(),
        })
    }

    /// The settings.
    pub fn config(&self) -> &LearnerConfig {
        &self.config
    }

    /// Counters so far.
    pub fn counters(&self) -> LearnerCounters {
        self.counters
    }

    /// Transitions held.
    pub fn replay_len(&self) -> usize {
        self.store.len()
    }

    /// Transitions stored from each worker id (every env): seqs start at 0 and
    /// have no gaps, so a stream's last seq + 1 counts it. A restarted worker
    /// reads what its slot already contributed, so that a run's steps are taken once.
    pub fn stored_by_worker(&self) -> std::collections::BTreeMap<String, u64> {
        let mut stored = std::collections::BTreeMap::new();
        for ((worker, _), last) in &self.last_seq {
            *stored.entry(worker.clone()).or_insert(0) += last + 1;
        }
        stored
    }

    /// Statistics of the last update.
    pub fn last_stats(&self) -> SacStats {
        self.last_stats
    }

    /// The student.
    pub fn student(&self) -> &Sac<f32> {
        &self.sac
    }

    /// Stores a checked batch. Seqs of each (worker, env) start at 0 and go up
    /// by one: a seen seq is a duplicate (dropped), a gap means transitions were
    /// lost on the way and the batch is refused whole, so the sender publishes
    /// the missing ones first.
    ///
    /// # Errors
    /// [`ServiceError::OutOfOrder`] on a gap (nothing stored);
    /// [`ServiceError::InvalidArgument`] when the store refuses a transition
    /// (transitions before it in the batch stay stored and counted).
    pub fn push(&mut self, transitions: Vec<OwnedTransition>) -> Result<Pushed> {
        self.check_seqs(&transitions)?;
        let mut pushed = Pushed::default();
        for t in transitions {
            let key = (t.worker_id.clone(), t.env_id);
            if self.last_seq.get(&key).is_some_and(|&last| t.seq <= last) {
                pushed.duplicates += 1;
                self.counters.duplicates += 1;
                continue;
            }
            let episode = self.episodes.get(&key).copied().unwrap_or_default();
            let takeover_start = t.takeover && !episode.taken_over;
            self.store
                .push(&Transition {
                    takeover_start,
                    ..t.as_transition()
                })
                .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
            let episode = EpisodeSoFar {
                taken_over: t.takeover,
                takeover_starts: episode.takeover_starts + u64::from(takeover_start),
            };
            if t.terminated || t.truncated {
                self.episodes.remove(&key);
                self.counters.episodes += 1;
                if let Some(lambda) = self
                    .sac
                    .observe_episode_takeovers(episode.takeover_starts as f64)
                {
                    tracing::debug!(
                        takeovers = episode.takeover_starts,
                        lambda,
                        "egpo multiplier"
                    );
                }
            } else {
                self.episodes.insert(key.clone(), episode);
            }
            self.last_seq.insert(key, t.seq);
            self.counters.takeover_next += u64::from(t.takeover_next);
            self.counters.takeover_starts += u64::from(takeover_start);
            self.counters.human_actions += u64::from(t.human_action);
            self.counters.human_takeovers += u64::from(t.human_takeover);
            self.counters.decided.count(t.decided_by);
            let cost = f64::from(t.cost);
            if t.decided_by.warmup {
                self.counters.cost_warmup += cost;
            } else {
                self.counters.cost_after_warmup += cost;
            }
            self.counters.accepted += 1;
            pushed.stored.push(t);
        }
        Ok(pushed)
    }

    /// Refuses a batch whose seqs skip one of some (worker, env).
    fn check_seqs(&self, transitions: &[OwnedTransition]) -> Result<()> {
        let mut next: HashMap<(&str, u32), u64> = HashMap::new();
        for t in transitions {
            let key = (t.worker_id.as_str(), t.env_id);
            let expected = *next.entry(key).or_insert_with(|| {
                self.last_seq
                    .get(&(t.worker_id.clone(), t.env_id))
                    .map_or(0, |&last| last + 1)
            });
            if t.seq > expected {
                return Err(ServiceError::OutOfOrder(format!(
                    "worker {} env {}: seq {} arrived before seq {expected}",
                    t.worker_id, t.env_id, t.seq
                )));
            }
            if t.seq == expected {
                next.insert(key, expected + 1);
            }
        }
        Ok(())
    }

    /// Updates owed to keep the update-to-data ratio, up to those of the budget.
    pub fn updates_owed(&self) -> u64 {
        if self.store.is_empty() {
            return 0;
        }
        let steps = self
            .config
            .budget_steps
            .map_or(self.counters.accepted, |b| self.counters.accepted.min(b));
        self.config
            .updates_for(steps)
            .saturating_sub(self.counters.updates)
    }

    /// Whether workers are further ahead of training than `max_ahead` steps.
    pub fn too_far_ahead(&self) -> bool {
        (self.updates_owed() as f64 / self.config.ratio) as u64 > self.config.max_ahead
    }

    /// One gradient update on a uniform batch; returns true when the policy version moved.
    ///
    /// # Errors
    /// [`ServiceError::Core`] when the update fails (a bug, not input);
    /// [`ServiceError::Internal`] when a loss is not finite: training stops there,
    /// before the weights reach a policy version or a checkpoint.
    pub fn update(&mut self) -> Result<bool> {
        self.store.sample(&mut self.rng, &mut self.batch)?;
        let stats = self.sac.update(&self.batch)?;
        check_finite(&stats, self.counters.updates + 1)?;
        self.last_stats = stats;
        self.counters.updates += 1;
        if self.counters.updates.is_multiple_of(self.config.sync_every) {
            self.counters.policy_version += 1;
            self.publish()?;
            return Ok(true);
        }
        Ok(false)
    }

    /// Takes the current weights as the policy of the current version.
    fn publish(&mut self) -> Result<()> {
        let version = self.counters.policy_version;
        self.published = (version, policy_bytes(&self.sac, version)?);
        Ok(())
    }

    /// The policy of the current version as safetensors bytes, with the
    /// version: the weights as they were when the version moved (training
    /// goes on between versions; workers and clients act with these).
    ///
    /// # Errors
    /// None today (the bytes are made when the version moves); kept for the handle's signature.
    pub fn policy(&self) -> Result<(u64, Vec<u8>)> {
        Ok(self.published.clone())
    }
}

/// Refuses an update whose losses are not finite (NaN weights would reach the
/// workers' actions and the next checkpoint).
fn check_finite(stats: &SacStats, update: u64) -> Result<()> {
    let losses = [
        ("critic", stats.critic_loss),
        ("actor", stats.actor_loss),
        ("alpha", stats.alpha_loss),
        ("cost critic", stats.cost_critic_loss),
    ];
    match losses.iter().find(|(_, v)| !v.is_finite()) {
        Some((name, v)) => Err(ServiceError::Internal(format!(
            "update {update}: the {name} loss is {v}; training stops before these weights are \
             published or checkpointed"
        ))),
        None => Ok(()),
    }
}

/// The student's policy as safetensors bytes tagged with `version`.
fn policy_bytes(sac: &Sac<f32>, version: u64) -> Result<Vec<u8>> {
    let mut ck = sac.policy_checkpoint();
    ck.set_meta("version", version);
    Ok(ck.to_bytes()?)
}

/// What a learner checkpoint holds besides the nets: its counters and, per
/// (worker, env), the last stored seq (so re-sent transitions stay duplicates)
/// and the episode in progress.
#[derive(serde::Serialize, serde::Deserialize)]
struct LearnerState {
    counters: LearnerCounters,
    last_seq: Vec<(String, u32, u64)>,
    #[serde(default)]
    episodes: Vec<(String, u32, EpisodeSoFar)>,
}

impl RoleCheckpoint for Learner {
    const STATE_FILE: &'static str = "learner.safetensors";
    const STORE_FILE: &'static str = "replay.safetensors";

    /// Writes the student (nets, optimisers, alpha), counters, seqs and the replay store.
    fn save(&self, dir: &Path) -> Result<()> {
        let mut ck = Checkpoint::default();
        self.sac.save_into(&mut ck, "student");
        let state = LearnerState {
            counters: self.counters,
            last_seq: self
                .last_seq
                .iter()
                .map(|((w, e), s)| (w.clone(), *e, *s))
                .collect(),
            episodes: self
                .episodes
                .iter()
                .map(|((w, e), s)| (w.clone(), *e, *s))
                .collect(),
        };
        checkpoint::write(
            dir,
            Self::STATE_FILE,
            Self::STORE_FILE,
            ck,
            &state,
            &self.store,
        )
    }

    fn restore(&mut self, dir: &Path) -> Result<()> {
        let (ck, state, store): (_, LearnerState, _) = checkpoint::read(
            dir,
            Self::STATE_FILE,
            Self::STORE_FILE,
            self.config.replay_capacity,
        )?;
        self.sac.restore_from(&ck, "student")?;
        self.store = store;
        self.counters = LearnerCounters {
            updates: self.sac.updates,
            ..state.counters
        };
        self.last_seq = state
            .last_seq
            .into_iter()
            .map(|(w, e, s)| ((w, e), s))
            .collect();
        self.episodes = state
            .episodes
            .into_iter()
            .map(|(w, e, s)| ((w, e), s))
            .collect();
        // The restored weights are the version's from here on.
        self.publish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_runs_updates_are_those_its_steps_call_for_past_learning_starts() {
        let cfg = LearnerConfig {
            learning_starts: 1_000,
            ratio: 0.5,
            ..LearnerConfig::default()
        };
        assert_eq!(cfg.updates_for(999), 0);
        assert_eq!(cfg.updates_for(1_000), 0);
        assert_eq!(cfg.updates_for(1_003), 2, "rounded up");
        assert_eq!(cfg.updates_for(3_000), 1_000);
    }

    /// A learner over obs 2, act 1 with tiny nets, updating from `learning_starts`.
    fn small_learner(learning_starts: u64, sync_every: u64) -> Learner {
        Learner::new(LearnerConfig {
            obs_dim: 2,
            act_dim: 1,
            sac: SacConfig {
                hidden: vec![8],
                batch_size: 4,
                ..SacConfig::default()
            },
            replay_capacity: 64,
            learning_starts,
            sync_every,
            ..LearnerConfig::default()
        })
        .unwrap()
    }

    /// Step `seq` of worker `w`'s env 0, with nothing marked.
    fn one_step(seq: u64) -> OwnedTransition {
        OwnedTransition {
            worker_id: "w".into(),
            seq,
            obs: vec![0.1, 1.0],
            next_obs: vec![0.2, 1.0],
            behavior_action: vec![0.5],
            student_action: vec![0.5],
            teacher_action: vec![0.5],
            ..OwnedTransition::default()
        }
    }

    #[test]
    fn steps_stored_past_the_budget_call_for_no_updates() {
        let mut learner = Learner::new(LearnerConfig {
            budget_steps: Some(10),
            ..small_learner(4, 100).config().clone()
        })
        .unwrap();
        learner.push((0..8).map(one_step).collect()).unwrap();
        assert_eq!(
            learner.updates_owed(),
            4,
            "8 stored, 4 past learning_starts"
        );
        learner.push((8..16).map(one_step).collect()).unwrap();
        while learner.updates_owed() > 0 {
            learner.update().unwrap();
        }
        let c = learner.counters();
        assert_eq!(
            (c.accepted, c.updates),
            (16, 6),
            "stored, but updates stop at the budget's 10 - 4"
        );
        assert!(!learner.too_far_ahead(), "acks flow past the budget");
    }

    #[test]
    fn stored_transitions_count_a_persons_actions_and_takeovers() {
        let mut learner = small_learner(1_000, LearnerConfig::default().sync_every);
        let marks = [(false, false), (true, false), (true, true), (false, false)];
        let transitions = marks
            .iter()
            .enumerate()
            .map(|(seq, &(human_action, human_takeover))| OwnedTransition {
                takeover: human_action,
                human_action,
                human_takeover,
                ..one_step(seq as u64)
            })
            .collect();
        learner.push(transitions).unwrap();
        let c = learner.counters();
        assert_eq!((c.accepted, c.human_actions, c.human_takeovers), (4, 2, 1));
        let stored: Vec<bool> = (0..4)
            .map(|i| learner.store.get(i).unwrap().human_takeover)
            .collect();
        assert_eq!(
            stored,
            [false, false, true, false],
            "the mark is kept in the replay"
        );
    }

    #[test]
    fn stored_transitions_are_counted_by_what_decided_them_once_and_across_a_restore() {
        use crate::roles::transition::DecidedBy;
        use ts2c_core::Branch;
        let by = |warmup, branch, fallback| DecidedBy {
            warmup,
            branch,
            fallback,
        };
        let decided = [
            (by(true, Branch::Student, false), 1.0),
            (by(true, Branch::Student, false), 0.5),
            (by(false, Branch::Student, false), 0.25),
            (by(false, Branch::ValueGap, false), 0.0),
            (by(false, Branch::Uncertainty, true), 2.0),
        ];
        let transitions: Vec<OwnedTransition> = decided
            .iter()
            .enumerate()
            .map(|(seq, &(decided_by, cost))| OwnedTransition {
                cost,
                decided_by,
                ..one_step(seq as u64)
            })
            .collect();
        let mut learner = small_learner(1_000, LearnerConfig::default().sync_every);
        learner.push(transitions[..3].to_vec()).unwrap();
        // Re-sent after a lost ack: the duplicates are not counted again.
        learner.push(transitions.clone()).unwrap();
        let c = learner.counters();
        let expected = DecisionCounts {
            warmup: 2,
            student: 1,
            value_gap: 1,
            uncertainty: 1,
            fallback: 1,
            ..DecisionCounts::default()
        };
        assert_eq!((c.accepted, c.duplicates, c.decided), (5, 3, expected));
        assert_eq!((c.cost_warmup, c.cost_after_warmup), (1.5, 2.25));
        let dir = tempfile::tempdir().unwrap();
        learner.save(dir.path()).unwrap();
        let mut restarted = small_learner(1_000, LearnerConfig::default().sync_every);
        restarted.restore(dir.path()).unwrap();
        assert_eq!(
            restarted.counters(),
            c,
            "a restart counts on from the checkpoint"
        );
    }

    #[test]
    fn one_policy_version_names_one_set_of_weights() {
        let mut learner = small_learner(0, 3);
        let transitions = (0..16)
            .map(|seq| OwnedTransition {
                worker_id: "w".into(),
                seq,
                obs: vec![seq as f32 * 0.1, 1.0],
                next_obs: vec![seq as f32 * 0.1 + 0.1, 1.0],
                behavior_action: vec![0.5],
                student_action: vec![0.5],
                teacher_action: vec![0.5],
                reward: 1.0,
                ..OwnedTransition::default()
            })
            .collect();
        learner.push(transitions).unwrap();
        // The weights a policy's bytes carry, seen through its actions on fixed states.
        let acts = |bytes: &[u8]| {
            let ck = Checkpoint::from_bytes(bytes).unwrap();
            let policy = ts2c_core::SquashedGaussian::<f32>::from_checkpoint(&ck).unwrap();
            let mut out = vec![0.0; 3];
            let obs = [0.1, 1.0, -0.5, 0.3, 2.0, -1.0];
            policy.deterministic(&obs, 3, &mut ts2c_core::PolicyCache::default(), &mut out);
            out
        };
        let v0 = learner.policy().unwrap();
        assert!(!learner.update().unwrap() && !learner.update().unwrap());
        let now = policy_bytes(&learner.sac, 0).unwrap();
        assert_ne!(acts(&now), acts(&v0.1), "the updates changed the weights");
        let served = learner.policy().unwrap();
        assert_eq!(
            (served.0, acts(&served.1)),
            (0, acts(&v0.1)),
            "version 0 serves its own weights"
        );
        assert!(learner.update().unwrap());
        let v1 = learner.policy().unwrap();
        assert_eq!(v1.0, 1);
        assert_eq!(acts(&v1.1), acts(&policy_bytes(&learner.sac, 1).unwrap()));
    }
}
