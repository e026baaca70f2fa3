//! Decide queries over zenoh between two peer sessions on TCP loopback
//! (multicast scouting off, explicit endpoints).

use std::time::Duration;

use ts2c_core::{EnsembleConfig, RuleConfig};
use ts2c_proto::v1 as pb;
use ts2c_server::ServiceError;
use ts2c_server::roles::arbiter::{Arbiter, ArbiterConfig};
use ts2c_server::service::ArbiterHandle;
use ts2c_server::zenoh::{DecideClient, open_loopback_pair, serve_decide};

fn item(i: usize) -> pb::DecideItem {
    let x = i as f32 * 0.1;
    pb::DecideItem {
        env_id: i as u32,
        obs: vec![x.cos(), x.sin(), 0.5 - x],
        student_action: vec![(x - 0.3).clamp(-1.0, 1.0)],
        teacher_action: vec![0.25],
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn worker_batch_decided_over_zenoh_and_bad_input_refused() {
    let config = ArbiterConfig {
        run_id: "zt".into(),
        obs_dim: 3,
        act_dim: 1,
        rule: RuleConfig::ts2c(),
        ensemble: EnsembleConfig {
            members: 3,
            hidden: vec![8],
            ..EnsembleConfig::default()
        },
        warmup_steps: 0,
        replay_capacity: 100,
        ..ArbiterConfig::default()
    };
    let handle =
        ArbiterHandle::spawn(Arbiter::new(config, None).unwrap(), Duration::from_secs(5)).unwrap();
    let (arbiter_session, worker_session) = open_loopback_pair().await.unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let served = handle.clone();
    let server = tokio::spawn(async move {
        serve_decide(&arbiter_session, served, async {
            let _ = stopped.await;
        })
        .await
    });
    let client = DecideClient::new(worker_session, "zt", Duration::from_secs(2));
    let req = pb::DecideRequest {
        run_id: "zt".into(),
        worker_id: "w".into(),
        items: (0..16).map(item).collect(),
        env_steps: false,
    };
    let reply = client
        .decide_when_ready(&req, 100)
        .await
        .expect("arbiter answers over zenoh");
    assert_eq!(reply.decisions.len(), 16);

    let mut bad = req.clone();
    bad.items[3].obs.push(1.0);
    match client.decide(&bad).await {
        Err(ServiceError::InvalidArgument(msg)) => {
            assert!(msg.contains("item 3: obs has 4 values"), "{msg}")
        }
        other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
    }
    let mut unknown = req.clone();
    unknown.run_id = "elsewhere".into();
    assert!(matches!(
        client.decide(&unknown).await,
        Err(ServiceError::NotFound(_))
    ));
    assert_eq!(handle.refusals().total(), 2);
    assert_eq!(
        client.decide(&req).await.unwrap().decisions.len(),
        16,
        "still serving"
    );
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}
