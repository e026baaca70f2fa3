//! The dashboard's curves: the rows of the run's `metrics.csv` when this host
//! has it, then what the run publishes: evaluations (`metrics`, kind `eval`),
//! the workers' counters and the learner's status, sampled once a second.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prost::Message;
use serde_json::json;
use ts2c_proto::v1 as pb;

use crate::error::Result;
use crate::roles::worker::{DecisionCounts, WorkerCounters};
use crate::run::TrainConfig;
use crate::run::report::{Row, read_rows};
use crate::stop::Stop;
use crate::wire;
use crate::zenoh::Keys;
use crate::zenoh::pubsub::{decode, subscribe_latest, transport};

/// Points a curve keeps; past it every other one is dropped (the curve thins evenly).
const MAX_POINTS: usize = 4000;

/// How often the live counters become a point.
const SAMPLE_PERIOD: Duration = Duration::from_secs(1);

/// One evaluation of the student.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
struct EvalPoint {
    step: u64,
    test_reward: f64,
    test_cost: f64,
    test_success: f64,
}

/// The training counters at one step.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
struct TrainPoint {
    step: u64,
    /// Takeovers after warmup over the steps after warmup, so far.
    takeover_rate: f64,
    value_gap_rate: f64,
    uncertainty_rate: f64,
    /// A person's takeovers (the held key) over the steps after warmup.
    human_rate: f64,
    /// Training cost so far (all workers, warmup included).
    train_cost: f64,
    alpha: f64,
    critic_loss: f64,
    actor_loss: f64,
}

impl TrainPoint {
    fn new(step: u64, decisions: &DecisionCounts, cost: f64, learner: (f64, f64, f64)) -> Self {
        let after = (decisions.student + decisions.interventions()).max(1) as f64;
        let takeovers = after - decisions.student as f64;
        Self {
            step,
            takeover_rate: if after > 1.0 { takeovers / after } else { 0.0 },
            value_gap_rate: decisions.value_gap as f64 / after,
            uncertainty_rate: decisions.uncertainty as f64 / after,
            human_rate: decisions.human as f64 / after,
            train_cost: cost,
            alpha: learner.0,
            critic_loss: learner.1,
            actor_loss: learner.2,
        }
    }
}

/// What the page's dashboard draws.
#[derive(Debug, Default)]
pub struct Dashboard {
    evals: Vec<EvalPoint>,
    train: Vec<TrainPoint>,
    learner: Option<pb::LearnerStats>,
    workers: BTreeMap<String, WorkerCounters>,
    teacher_reward: Option<f64>,
}

impl Dashboard {
    /// The history in `dir/metrics.csv` (none when this host does not have it).
    pub fn from_run_dir(dir: &Path) -> Self {
        let rows = read_rows(&dir.join("metrics.csv")).unwrap_or_else(|e| {
            tracing::warn!(error = %e, "the dashboard starts without the run's history");
            Vec::new()
        });
        let mut d = Self::default();
        for row in &rows {
            d.add_row(row);
        }
        d
    }

    fn add_row(&mut self, row: &Row) {
        if row.test.reward.is_finite() {
            push(
                &mut self.evals,
                EvalPoint {
                    step: row.step,
                    test_reward: row.test.reward,
                    test_cost: row.test.cost,
                    test_success: row.test.success,
                },
            );
        }
        push(
            &mut self.train,
            TrainPoint::new(
                row.step,
                &row.decisions,
                row.cost_warmup + row.cost_after_warmup,
                (row.alpha, row.critic_loss, row.actor_loss),
            ),
        );
    }

    /// Takes in one `metrics` message of the run.
    fn heard(&mut self, m: &pb::Metrics) {
        match m.kind.as_str() {
            wire::metrics::KIND_EVAL => {
                let s = wire::metrics::evaluation_score(m);
                if self.evals.last().is_none_or(|e| e.step < m.step) {
                    push(
                        &mut self.evals,
                        EvalPoint {
                            step: m.step,
                            test_reward: s.reward,
                            test_cost: s.cost,
                            test_success: s.success,
                        },
                    );
                }
            }
            wire::metrics::KIND_WORKER => {
                self.workers
                    .insert(m.source.clone(), wire::metrics::worker_counters(m));
            }
            _ => {}
        }
    }

    /// A point from the learner's counts now (those of `metrics.csv`, exact
    /// across restarts), when it has stored more since the last.
    fn sample(&mut self) {
        let Some(l) = &self.learner else { return };
        if self.train.last().is_some_and(|p| p.step >= l.env_steps) {
            return;
        }
        let point = TrainPoint::new(
            l.env_steps,
            &wire::status::learner_decisions(l),
            l.cost_warmup + l.cost_after_warmup,
            (l.alpha, l.critic_loss, l.actor_loss),
        );
        push(&mut self.train, point);
    }

    /// The JSON the page reads (docs/web.md).
    pub fn to_json(&self) -> serde_json::Value {
        let learner = self.learner.as_ref().map(|l| {
            json!({
                "updates": l.updates,
                "env_steps": l.env_steps,
                "replay_len": l.replay_len,
                "policy_version": l.policy_version,
                "alpha": l.alpha,
                "critic_loss": l.critic_loss,
                "actor_loss": l.actor_loss,
                "finished": l.finished,
                "human_actions": l.human_actions,
                "human_takeovers": l.human_takeovers,
            })
        });
        let workers: serde_json::Map<String, serde_json::Value> = self
            .workers
            .iter()
            .map(|(id, w)| {
                let takeovers = w.decisions.warmup + w.takeovers_after_warmup;
                (
                    id.clone(),
                    json!({
                        "steps": w.steps,
                        "takeovers": takeovers,
                        "human_takeovers": w.decisions.human,
                        "policy_version": w.policy_version,
                        "done": w.done,
                    }),
                )
            })
            .collect();
        json!({
            "evals": self.evals,
            "train": self.train,
            "teacher_reward": self.teacher_reward,
            "learner": learner,
            "workers": workers,
            "finished": self.learner.as_ref().is_some_and(|l| l.finished),
        })
    }
}

fn push<T>(points: &mut Vec<T>, point: T) {
    points.push(point);
    if points.len() > MAX_POINTS {
        let mut k = 0;
        points.retain(|_| {
            k += 1;
            k % 2 == 1
        });
    }
}

/// Follows the run's `metrics` and learner status into `dashboard` until `stop`.
///
/// # Errors
/// [`crate::ServiceError::Transport`] when a subscriber cannot be declared.
pub(super) async fn follow(
    session: &zenoh::Session,
    keys: &Keys,
    dashboard: Arc<Mutex<Dashboard>>,
    stop: Stop,
) -> Result<tokio::task::JoinHandle<()>> {
    let metrics = session
        .declare_subscriber(keys.metrics())
        .await
        .map_err(transport("subscribing to the run's metrics"))?;
    let status = subscribe_latest(session, &keys.learner_status()).await?;
    Ok(tokio::spawn(async move {
        let mut tick = tokio::time::interval(SAMPLE_PERIOD);
        let stopped = stop.wait();
        tokio::pin!(stopped);
        loop {
            tokio::select! {
                () = &mut stopped => return,
                sample = metrics.recv_async() => {
                    let Ok(sample) = sample else { return };
                    if let Ok(m) = pb::Metrics::decode(&*sample.payload().to_bytes())
                        && let Ok(mut d) = dashboard.lock()
                    {
                        d.heard(&m);
                    }
                }
                sample = status.recv_async() => {
                    let Ok(sample) = sample else { return };
                    if let Ok(s) = decode::<pb::LearnerStats>(&sample, "LearnerStats")
                        && let Ok(mut d) = dashboard.lock()
                    {
                        d.learner = Some(s);
                    }
                }
                _ = tick.tick() => {
                    if let Ok(mut d) = dashboard.lock() {
                        d.sample();
                    }
                }
            }
        }
    }))
}

/// Scores the run's teacher on a blocking thread (as the report does) for the
/// dashed line of the test-reward chart; a remote task's teacher lives with
/// its clients and gets none.
pub(super) fn score_teacher(cfg: &TrainConfig, dashboard: Arc<Mutex<Dashboard>>) {
    if cfg.task == crate::run::Task::Remote {
        return;
    }
    let cfg = cfg.clone();
    tokio::task::spawn_blocking(move || match crate::run::recorder::evaluate_teacher(&cfg) {
        Ok(score) => {
            if let Ok(mut d) = dashboard.lock() {
                d.teacher_reward = Some(score.reward);
            }
        }
        Err(e) => tracing::warn!(error = %e, "the teacher's score is not on the dashboard"),
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_and_points_come_from_the_counters() {
        let decisions = DecisionCounts {
            warmup: 100,
            student: 60,
            value_gap: 30,
            uncertainty: 10,
            ..DecisionCounts::default()
        };
        let p = TrainPoint::new(200, &decisions, 3.0, (0.1, 2.0, -1.0));
        assert!((p.takeover_rate - 0.4).abs() < 1e-12);
        assert!((p.value_gap_rate - 0.3).abs() < 1e-12);
        assert!((p.uncertainty_rate - 0.1).abs() < 1e-12);
        let mut d = Dashboard::default();
        let eval = wire::metrics::evaluation(
            "r",
            "recorder",
            400,
            &crate::roles::task::Score {
                reward: -150.0,
                success: 0.0,
                cost: 0.0,
            },
        );
        d.heard(&eval);
        d.heard(&eval);
        assert_eq!(d.evals.len(), 1, "an evaluation heard twice counts once");
        // A worker's own counters (here: restarted, counting from zero) do not make
        // the curve; the learner's counts of what it stored do.
        d.heard(&wire::metrics::worker(
            "r",
            "w-0",
            &WorkerCounters::default(),
        ));
        d.learner = Some(pb::LearnerStats {
            env_steps: 200,
            alpha: 0.1,
            critic_loss: 2.0,
            actor_loss: -1.0,
            cost_warmup: 1.0,
            cost_after_warmup: 2.0,
            decided: wire::status::decided_map(&decisions),
            ..Default::default()
        });
        d.sample();
        d.sample();
        assert_eq!(d.train.len(), 1, "no new point without new steps");
        assert_eq!(d.train[0], p, "the point of the learner's counts");
        let json = d.to_json();
        assert_eq!(json["evals"][0]["test_reward"], -150.0);
        assert_eq!(json["train"][0]["alpha"], 0.1);
    }

    #[test]
    fn long_curves_thin_evenly() {
        let mut points = Vec::new();
        for k in 0..=MAX_POINTS {
            push(&mut points, k);
        }
        assert_eq!(points.len(), MAX_POINTS / 2 + 1);
        assert_eq!(points[..3], [0, 2, 4]);
    }
}
