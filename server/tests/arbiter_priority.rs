//! The run's own decisions go before outside ones, and outside traffic has a
//! bounded share: with the arbiter thread busy, [`OUTSIDE_SHARE`] outside calls
//! wait, the next ones are refused with RESOURCE_EXHAUSTED at once, and a
//! decision of the run's own envs sent after the waiting outside calls is
//! answered before any of them.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::Mutex;
use ts2c_core::{EnsembleConfig, RuleConfig};
use ts2c_proto::v1 as pb;
use ts2c_server::error::ServiceError;
use ts2c_server::roles::arbiter::{Arbiter, ArbiterConfig};
use ts2c_server::service::{ArbiterHandle, OUTSIDE_SHARE};

const OBS: usize = 259;

fn query(handle: &ArbiterHandle, batch: usize) -> ts2c_server::roles::arbiter::DecideQuery {
    let req = pb::DecideRequest {
        run_id: "prio".into(),
        worker_id: "w".into(),
        items: (0..batch)
            .map(|i| pb::DecideItem {
                env_id: i as u32,
                obs: (0..OBS)
                    .map(|j| ((i * OBS + j) as f32 * 0.01).sin())
                    .collect(),
                student_action: vec![0.1, -0.2],
                teacher_action: vec![0.3, 0.0],
                ..Default::default()
            })
            .collect(),
        env_steps: false,
    };
    ts2c_server::wire::decide::query(&req, "prio", handle.limits()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_runs_own_decisions_go_first_and_outside_ones_have_a_bounded_share() {
    let handle = ArbiterHandle::spawn(
        Arbiter::new(
            ArbiterConfig {
                run_id: "prio".into(),
                obs_dim: OBS,
                act_dim: 2,
                rule: RuleConfig::ts2c(),
                ensemble: EnsembleConfig::default(),
                warmup_steps: 0,
                replay_capacity: 1,
                ..ArbiterConfig::default()
            },
            None,
        )
        .unwrap(),
        Duration::from_secs(30),
    )
    .unwrap();
    // Keep the arbiter thread busy: the largest batch, several times over.
    let busy: Vec<_> = (0..4)
        .map(|_| {
            let (h, q) = (handle.clone(), query(&handle, 1024));
            tokio::spawn(async move { h.decide(q).await.map(|_| Instant::now()) })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(20)).await;
    let order = Arc::new(Mutex::new(Vec::new()));
    let outside: Vec<_> = (0..OUTSIDE_SHARE + 4)
        .map(|i| {
            let (h, q, order) = (handle.clone(), query(&handle, 1), order.clone());
            tokio::spawn(async move {
                let t = Instant::now();
                let r = h.decide_outside(q).await;
                if r.is_ok() {
                    order.lock().await.push(format!("outside-{i}"));
                }
                (r.map(|_| ()), t.elapsed())
            })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(20)).await;
    let own = {
        let (h, q, order) = (handle.clone(), query(&handle, 1), order.clone());
        tokio::spawn(async move {
            h.decide(q).await.unwrap();
            order.lock().await.push("run".to_string());
        })
    };
    let mut refused = 0;
    for t in outside {
        match t.await.unwrap() {
            (Ok(()), _) => {}
            (Err(ServiceError::ResourceExhausted(m)), waited) => {
                assert!(m.contains("outside"), "{m}");
                assert!(
                    waited < Duration::from_millis(50),
                    "refused at once, not after {waited:?}"
                );
                refused += 1;
            }
            (Err(e), _) => panic!("{e}"),
        }
    }
    own.await.unwrap();
    for b in busy {
        b.await.unwrap().unwrap();
    }
    assert_eq!(refused, 4, "the share is {OUTSIDE_SHARE}");
    let order = order.lock().await.clone();
    assert_eq!(
        order.first().map(String::as_str),
        Some("run"),
        "the run's decision, sent last, is answered first: {order:?}"
    );
    assert_eq!(order.len(), OUTSIDE_SHARE + 1);
}
