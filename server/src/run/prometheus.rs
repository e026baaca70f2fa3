//! The operators' view of a role: Prometheus text at `GET /metrics` on the
//! address of `metrics` in the config (or a role's `--metrics`). Each scrape
//! reads the counters of the role's own handles (arbiter, learner) and the
//! latest counters of every worker of the run (remote env sessions among
//! them, under their worker ids), which this process hears on
//! `ts2c/<run>/metrics` like the recorder does; names in docs/operations.md.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};

use axum::response::IntoResponse;
use prometheus::{Encoder, IntCounterVec, IntGaugeVec, Opts, Registry, TextEncoder};
use ts2c_proto::v1 as pb;

use super::assembly::RoleTask;
use crate::error::{Result, ServiceError};
use crate::roles::worker::WorkerCounters;
use crate::service::{ArbiterHandle, LearnerHandle};
use crate::stop::Stop;
use crate::wire;
use crate::zenoh::Keys;

/// What one process's `/metrics` reports on.
#[derive(Clone)]
pub struct MetricsSources {
    /// The run's name (the `run` label, and the key workers report on).
    pub run: String,
    /// This process's arbiter, if it runs one.
    pub arbiter: Option<ArbiterHandle>,
    /// This process's learner, if it runs one.
    pub learner: Option<LearnerHandle>,
}

/// Latest counters of each worker (by source), as heard on zenoh.
type Workers = Arc<Mutex<BTreeMap<String, WorkerCounters>>>;

/// One metric of a scrape: name, help, kind, labels and value.
struct Sample {
    name: &'static str,
    help: &'static str,
    counter: bool,
    labels: Vec<(&'static str, String)>,
    value: u64,
}

fn counter(name: &'static str, help: &'static str, value: u64) -> Sample {
    Sample {
        name,
        help,
        counter: true,
        labels: Vec::new(),
        value,
    }
}

fn gauge(name: &'static str, help: &'static str, value: u64) -> Sample {
    Sample {
        counter: false,
        ..counter(name, help, value)
    }
}

impl Sample {
    fn with(mut self, label: &'static str, value: impl Into<String>) -> Self {
        self.labels.push((label, value.into()));
        self
    }
}

/// Every sample the sources give now.
async fn samples(sources: &MetricsSources, workers: &Workers) -> Vec<Sample> {
    let mut out = Vec::new();
    if let Some(arbiter) = &sources.arbiter
        && let Ok(s) = arbiter.status().await
    {
        let c = s.counters;
        out.extend([
            counter(
                "ts2c_arbiter_decided_total",
                "States the arbiter decided.",
                c.decided,
            ),
            counter(
                "ts2c_arbiter_env_steps_total",
                "States decided for the run's own env steps (the warmup clock).",
                c.env_steps,
            ),
            counter(
                "ts2c_arbiter_takeovers_total",
                "States the teacher took over (warmup included).",
                c.takeovers,
            ),
            counter(
                "ts2c_arbiter_ensemble_updates_total",
                "Updates of the teacher's Q-ensemble.",
                c.ensemble_updates,
            ),
            counter(
                "ts2c_arbiter_fallbacks_total",
                "States where the fallback drove for a late or absent external teacher.",
                c.fallbacks,
            ),
            gauge(
                "ts2c_queue_depth",
                "Requests waiting in a role's queue.",
                arbiter.queue_depth() as u64,
            )
            .with("role", "arbiter"),
        ]);
        for (code, n) in [
            ("INVALID_ARGUMENT", s.refused_invalid_argument),
            ("RESOURCE_EXHAUSTED", s.refused_resource_exhausted),
            ("NOT_FOUND", s.refused_not_found),
        ] {
            out.push(
                counter(
                    "ts2c_refusals_total",
                    "Requests refused as bad input, by status.",
                    n,
                )
                .with("role", "arbiter")
                .with("code", code),
            );
        }
        let t = s.teacher;
        for (outcome, n) in [
            ("answered", t.answered),
            ("late", t.late),
            ("absent", t.absent),
            ("invalid", t.invalid),
        ] {
            out.push(
                counter(
                    "ts2c_teacher_queries_total",
                    "Queries to the external teacher, by outcome (late: past the deadline).",
                    n,
                )
                .with("outcome", outcome),
            );
        }
        out.push(counter(
            "ts2c_teacher_connections_total",
            "External teacher connections accepted.",
            t.connections,
        ));
    }
    if let Some(learner) = &sources.learner
        && let Ok(s) = learner.status().await
    {
        let c = s.counters;
        out.extend([
            counter(
                "ts2c_learner_stored_total",
                "Transitions stored.",
                c.accepted,
            ),
            counter(
                "ts2c_learner_duplicates_total",
                "Transitions dropped as already stored (resends).",
                c.duplicates,
            ),
            counter(
                "ts2c_learner_updates_total",
                "Student updates made.",
                c.updates,
            ),
            gauge(
                "ts2c_learner_updates_owed",
                "Updates owed to keep the update-to-data ratio.",
                s.updates_owed,
            ),
            gauge(
                "ts2c_learner_replay_transitions",
                "Transitions held in the replay store.",
                s.replay_len,
            ),
            gauge(
                "ts2c_learner_policy_version",
                "The student's policy version.",
                c.policy_version,
            ),
            counter(
                "ts2c_learner_episodes_total",
                "Training episodes that ended in the stored transitions.",
                c.episodes,
            ),
            counter(
                "ts2c_learner_penalised_total",
                "Stored transitions with takeover(s') set (the penalty applies).",
                c.takeover_next,
            ),
            counter(
                "ts2c_refusals_total",
                "Requests refused as bad input, by status.",
                s.refused,
            )
            .with("role", "learner")
            .with("code", "any"),
            gauge(
                "ts2c_queue_depth",
                "Requests waiting in a role's queue.",
                learner.queue_depth() as u64,
            )
            .with("role", "learner"),
        ]);
    }
    let workers = workers.lock().map(|w| w.clone()).unwrap_or_default();
    for (source, c) in workers {
        out.extend([
            counter(
                "ts2c_worker_steps_total",
                "Env steps a worker took.",
                c.steps,
            )
            .with("worker", source.clone()),
            counter(
                "ts2c_worker_takeovers_after_warmup_total",
                "Steps after warmup where the teacher took over.",
                c.takeovers_after_warmup,
            )
            .with("worker", source.clone()),
            counter(
                "ts2c_worker_resent_total",
                "Batches a worker published again for want of an ack.",
                c.resent,
            )
            .with("worker", source.clone()),
            gauge(
                "ts2c_worker_policy_version",
                "The policy version a worker acts with.",
                c.policy_version,
            )
            .with("worker", source.clone()),
        ]);
        for (branch, n) in c.decisions.named() {
            out.push(
                counter(
                    "ts2c_worker_decisions_total",
                    "A worker's decisions, by the branch that decided.",
                    n,
                )
                .with("worker", source.clone())
                .with("branch", branch),
            );
        }
    }
    out
}

/// The Prometheus text of `samples`: one family per name, labelled with the run.
fn render(run: &str, samples: Vec<Sample>) -> Result<String> {
    let bad = |e: prometheus::Error| ServiceError::Internal(format!("metrics: {e}"));
    let registry = Registry::new_custom(None, Some([("run".to_string(), run.to_string())].into()))
        .map_err(bad)?;
    let mut counters: BTreeMap<&str, IntCounterVec> = BTreeMap::new();
    let mut gauges: BTreeMap<&str, IntGaugeVec> = BTreeMap::new();
    for s in samples {
        let names: Vec<&str> = s.labels.iter().map(|(k, _)| *k).collect();
        let values: Vec<&str> = s.labels.iter().map(|(_, v)| v.as_str()).collect();
        if s.counter {
            if !counters.contains_key(s.name) {
                let family = IntCounterVec::new(Opts::new(s.name, s.help), &names).map_err(bad)?;
                registry.register(Box::new(family.clone())).map_err(bad)?;
                counters.insert(s.name, family);
            }
            counters[s.name]
                .get_metric_with_label_values(&values)
                .map_err(bad)?
                .inc_by(s.value);
        } else {
            if !gauges.contains_key(s.name) {
                let family = IntGaugeVec::new(Opts::new(s.name, s.help), &names).map_err(bad)?;
                registry.register(Box::new(family.clone())).map_err(bad)?;
                gauges.insert(s.name, family);
            }
            gauges[s.name]
                .get_metric_with_label_values(&values)
                .map_err(bad)?
                .set(i64::try_from(s.value).unwrap_or(i64::MAX));
        }
    }
    let mut text = Vec::new();
    TextEncoder::new()
        .encode(&registry.gather(), &mut text)
        .map_err(bad)?;
    String::from_utf8(text).map_err(|e| ServiceError::Internal(format!("metrics text: {e}")))
}

/// Serves `/metrics` on `addr` until `stop`, listening to the run's worker
/// counters on `session`; returns the bound address.
///
/// # Errors
/// [`ServiceError::Transport`] when `addr` cannot be bound or the subscription fails.
pub async fn start_metrics(
    addr: SocketAddr,
    session: &zenoh::Session,
    sources: MetricsSources,
    stop: &Stop,
) -> Result<(SocketAddr, RoleTask)> {
    let workers: Workers = Arc::default();
    let subscriber = session
        .declare_subscriber(Keys::new(&sources.run).metrics())
        .await
        .map_err(|e| ServiceError::Transport(format!("subscribing to worker counters: {e}")))?;
    let heard = workers.clone();
    tokio::spawn(async move {
        while let Ok(sample) = subscriber.recv_async().await {
            let Ok(m) = <pb::Metrics as prost::Message>::decode(&*sample.payload().to_bytes())
            else {
                continue;
            };
            if m.kind == wire::metrics::KIND_WORKER
                && let Ok(mut w) = heard.lock()
            {
                w.insert(m.source.clone(), wire::metrics::worker_counters(&m));
            }
        }
    });
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| ServiceError::Transport(format!("binding the metrics address {addr}: {e}")))?;
    let local = listener
        .local_addr()
        .map_err(|e| ServiceError::Transport(e.to_string()))?;
    let scrape = move || {
        let (sources, workers) = (sources.clone(), workers.clone());
        async move {
            let span = tracing::debug_span!("scrape");
            let _enter = span.enter();
            match render(&sources.run, samples(&sources, &workers).await) {
                Ok(text) => ([("content-type", "text/plain; version=0.0.4")], text).into_response(),
                Err(e) => {
                    (axum::http::StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response()
                }
            }
        }
    };
    let app = axum::Router::new().route("/metrics", axum::routing::get(scrape));
    let stop = stop.clone();
    let task = tokio::spawn(async move {
        axum::serve(listener, app)
            .with_graceful_shutdown(stop.wait())
            .await
            .map_err(|e| ServiceError::Transport(format!("metrics server: {e}")))
    });
    Ok((local, task))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn families_are_rendered_once_each_with_the_run_label() {
        let text = render(
            "r1",
            vec![
                counter("ts2c_worker_decisions_total", "by branch", 3)
                    .with("worker", "w-0")
                    .with("branch", "student"),
                counter("ts2c_worker_decisions_total", "by branch", 2)
                    .with("worker", "w-0")
                    .with("branch", "value_gap"),
                gauge("ts2c_learner_policy_version", "version", 7),
            ],
        )
        .unwrap();
        assert_eq!(
            text.matches("# TYPE ts2c_worker_decisions_total counter")
                .count(),
            1
        );
        assert!(
            text.contains(
                r#"ts2c_worker_decisions_total{branch="value_gap",worker="w-0",run="r1"} 2"#
            ),
            "{text}"
        );
        assert!(
            text.contains(r#"ts2c_learner_policy_version{run="r1"} 7"#),
            "{text}"
        );
    }
}
