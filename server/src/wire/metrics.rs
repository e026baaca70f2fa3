//! The payloads of `ts2c/<run>/metrics`: one `Metrics` message per finished
//! training episode (kind [`KIND_EPISODE`]), per worker report ([`KIND_WORKER`]),
//! per evaluation of the student ([`KIND_EVAL`]) and per test episode a remote
//! env session ran ([`KIND_TEST_EPISODE`]); the value names of each kind are
//! written and read only here.

use std::collections::HashMap;

use ts2c_proto::v1 as pb;

use crate::roles::task::Score;
use crate::roles::worker::{DecisionCounts, EpisodeStats, WorkerCounters};

/// A finished training episode.
pub const KIND_EPISODE: &str = "episode";
/// A worker's running counters.
pub const KIND_WORKER: &str = "worker";
/// A test of the student on held-out episodes.
pub const KIND_EVAL: &str = "eval";
/// A test episode of a remote env session (the student's or the teacher's),
/// for the evaluation its step names.
pub const KIND_TEST_EPISODE: &str = "test_episode";

fn metrics(kind: &str, run: &str, source: &str, step: u64, values: &[(&str, f64)]) -> pb::Metrics {
    pb::Metrics {
        run_id: run.into(),
        source: source.into(),
        step,
        values: values.iter().map(|(k, v)| ((*k).into(), *v)).collect(),
        kind: kind.into(),
    }
}

/// Reads value `name` (0 when absent).
fn value(values: &HashMap<String, f64>, name: &str) -> f64 {
    values.get(name).copied().unwrap_or(0.0)
}

/// The metrics of a finished episode at `step` (the worker's env steps).
pub fn episode(run: &str, source: &str, step: u64, e: &EpisodeStats) -> pb::Metrics {
    let values = [
        ("reward", e.reward),
        ("cost", e.cost),
        ("length", e.length as f64),
        ("takeover_rate", e.takeover_rate),
    ];
    metrics(KIND_EPISODE, run, source, step, &values)
}

/// Reads an episode back from [`episode`]'s message.
pub fn episode_stats(m: &pb::Metrics) -> EpisodeStats {
    let v = |k| value(&m.values, k);
    EpisodeStats {
        reward: v("reward"),
        cost: v("cost"),
        length: v("length") as u64,
        takeover_rate: v("takeover_rate"),
    }
}

/// A worker's counters.
pub fn worker(run: &str, source: &str, c: &WorkerCounters) -> pb::Metrics {
    let values = [
        ("steps", c.steps as f64),
        ("steps_after_warmup", c.steps_after_warmup as f64),
        ("takeovers_after_warmup", c.takeovers_after_warmup as f64),
        ("cost_warmup", c.cost_warmup),
        ("cost_after_warmup", c.cost_after_warmup),
        ("ensemble_updates", c.ensemble_updates as f64),
        ("eps1", c.eps1),
        ("eps2", c.eps2),
        ("policy_version", c.policy_version as f64),
        ("resent", c.resent as f64),
        ("done", f64::from(u8::from(c.done))),
    ];
    let mut m = metrics(KIND_WORKER, run, source, c.steps, &values);
    let names = DecisionCounts::value_names();
    for (name, (_, n)) in names.into_iter().zip(c.decisions.named()) {
        m.values.insert(name, n as f64);
    }
    m
}

/// Reads counters back from [`worker`]'s message.
pub fn worker_counters(m: &pb::Metrics) -> WorkerCounters {
    let v = |k| value(&m.values, k) as u64;
    let names = DecisionCounts::value_names();
    WorkerCounters {
        steps: v("steps"),
        steps_after_warmup: v("steps_after_warmup"),
        takeovers_after_warmup: v("takeovers_after_warmup"),
        decisions: DecisionCounts::from_values(names.map(|name| value(&m.values, &name) as u64)),
        cost_warmup: value(&m.values, "cost_warmup"),
        cost_after_warmup: value(&m.values, "cost_after_warmup"),
        ensemble_updates: v("ensemble_updates"),
        eps1: value(&m.values, "eps1"),
        eps2: value(&m.values, "eps2"),
        policy_version: v("policy_version"),
        resent: v("resent"),
        done: v("done") == 1,
    }
}

/// A test of the student at `step` stored env steps.
pub fn evaluation(run: &str, source: &str, step: u64, s: &Score) -> pb::Metrics {
    let values = [
        ("test_reward", s.reward),
        ("test_success", s.success),
        ("test_cost", s.cost),
    ];
    metrics(KIND_EVAL, run, source, step, &values)
}

/// Reads a score back from [`evaluation`]'s message.
pub fn evaluation_score(m: &pb::Metrics) -> Score {
    let v = |k| value(&m.values, k);
    Score {
        reward: v("test_reward"),
        success: v("test_success"),
        cost: v("test_cost"),
    }
}

/// A remote session's test episode for the evaluation at `eval_step`, of the
/// teacher when `teacher` (else of the student).
pub fn test_episode(
    run: &str,
    source: &str,
    eval_step: u64,
    teacher: bool,
    e: &EpisodeStats,
) -> pb::Metrics {
    let values = [
        ("reward", e.reward),
        ("cost", e.cost),
        ("length", e.length as f64),
        ("teacher", f64::from(u8::from(teacher))),
    ];
    metrics(KIND_TEST_EPISODE, run, source, eval_step, &values)
}

/// Reads [`test_episode`]'s message back: the episode and whether the teacher drove it.
pub fn test_episode_stats(m: &pb::Metrics) -> (EpisodeStats, bool) {
    let v = |k| value(&m.values, k);
    let e = EpisodeStats {
        reward: v("reward"),
        cost: v("cost"),
        length: v("length") as u64,
        takeover_rate: 0.0,
    };
    (e, v("teacher") == 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_reads_back_what_was_written() {
        let e = EpisodeStats {
            reward: 1.5,
            cost: 2.0,
            length: 7,
            takeover_rate: 0.25,
        };
        assert_eq!(episode_stats(&episode("r", "w", 3, &e)), e);
        let c = WorkerCounters {
            steps: 9,
            steps_after_warmup: 4,
            takeovers_after_warmup: 1,
            decisions: DecisionCounts::from_values([5, 3, 1, 0, 0, 0, 0, 1, 2]),
            cost_warmup: 0.5,
            cost_after_warmup: 1.25,
            ensemble_updates: 5,
            eps1: 0.5,
            eps2: 2.5,
            policy_version: 2,
            resent: 1,
            done: true,
        };
        assert_eq!(worker_counters(&worker("r", "w", &c)), c);
        let s = Score {
            reward: 3.0,
            success: 0.5,
            cost: 0.1,
        };
        let m = evaluation("r", "recorder", 10, &s);
        assert_eq!((m.kind.as_str(), evaluation_score(&m)), (KIND_EVAL, s));
        let t = EpisodeStats {
            takeover_rate: 0.0,
            ..e
        };
        for teacher in [false, true] {
            let m = test_episode("r", "py-test", 2000, teacher, &t);
            assert_eq!((m.kind.as_str(), m.step), (KIND_TEST_EPISODE, 2000));
            assert_eq!(test_episode_stats(&m), (t, teacher));
        }
    }
}
