//! The operators' `/metrics` endpoint on a running embedded Pendulum run:
//! scraped over HTTP while the run goes on, it reports the arbiter's, the
//! learner's and the worker's counters in Prometheus text, and they move.

use std::time::{Duration, Instant};

use ts2c_server::run::{TrainConfig, train};
use ts2c_tests::{metric_value, scrape_metrics};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_are_scraped_from_a_running_run() {
    let runs = tempfile::tempdir().unwrap();
    let port = ts2c_server::zenoh::free_loopback_port().unwrap();
    let cfg = TrainConfig {
        metrics: format!("127.0.0.1:{port}"),
        ..ts2c_tests::small_pendulum_run("scraped", runs.path())
    };
    let run = tokio::spawn(async move { train(&cfg, false, std::future::pending(), |_| {}).await });
    let start = Instant::now();
    // Past warmup: the worker's first report is in and the student trains.
    let first = loop {
        let text = tokio::task::spawn_blocking(move || scrape_metrics(port))
            .await
            .unwrap();
        if let Some(text) = text
            && text.contains("ts2c_worker_steps_total")
            && metric_value(&text, "ts2c_learner_updates_total") > 0.0
        {
            break text;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no worker counters"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    for name in [
        "ts2c_arbiter_decided_total",
        "ts2c_arbiter_takeovers_total",
        "ts2c_learner_stored_total",
        "ts2c_learner_replay_transitions",
        "ts2c_learner_policy_version",
        "ts2c_queue_depth{role=\"arbiter\"",
        "ts2c_refusals_total{code=\"INVALID_ARGUMENT\",role=\"arbiter\"",
        "ts2c_teacher_queries_total{outcome=\"late\"",
        "ts2c_worker_decisions_total{branch=\"warmup\"",
    ] {
        assert!(first.contains(name), "{name} missing:\n{first}");
    }
    assert!(first.contains("# TYPE ts2c_learner_stored_total counter"));
    assert!(first.contains("run=\"scraped\""));
    assert!(metric_value(&first, "ts2c_worker_decisions_total{branch=\"warmup\"") > 0.0);
    assert!(
        metric_value(&first, "ts2c_arbiter_decided_total")
            >= metric_value(&first, "ts2c_learner_stored_total")
    );
    let stored = metric_value(&first, "ts2c_learner_stored_total");
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let later = tokio::task::spawn_blocking(move || scrape_metrics(port))
        .await
        .unwrap()
        .expect("still served");
    assert!(
        metric_value(&later, "ts2c_learner_stored_total") > stored,
        "the counters move while the run goes on"
    );
    let report = run.await.unwrap().expect("run");
    assert_eq!(report.env_steps, 3000);
}
