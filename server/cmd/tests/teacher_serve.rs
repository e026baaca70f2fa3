//! `ts2c teacher serve` as a separate process answering an in-process arbiter on loopback.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ts2c_core::{EnsembleConfig, RuleConfig};
use ts2c_proto::v1 as pb;
use ts2c_server::roles::arbiter::{Arbiter, ArbiterConfig};
use ts2c_server::service::TeacherLink;
use ts2c_server::service::{ArbiterHandle, ExternalTeacherConfig};
use ts2c_sim::pendulum_teacher::PendulumTeacher;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn teacher_process_answers_then_the_fallback_takes_over_when_it_is_killed() {
    let config = ArbiterConfig {
        run_id: "p".into(),
        obs_dim: 3,
        act_dim: 1,
        rule: RuleConfig::Always,
        ensemble: EnsembleConfig {
            members: 2,
            hidden: vec![8],
            ..EnsembleConfig::default()
        },
        warmup_steps: 0,
        replay_capacity: 10,
        ..ArbiterConfig::default()
    };
    let link = TeacherLink::default();
    let handle = ArbiterHandle::spawn(Arbiter::new(config, None).unwrap(), Duration::from_secs(5))
        .unwrap()
        .with_external_teacher(
            link.clone(),
            ExternalTeacherConfig {
                deadline: Duration::from_millis(500),
                fallback: Some(vec![-1.0]),
            },
        )
        .unwrap();
    let (listener, addr) = ts2c_server::grpc::bind(([127, 0, 0, 1], 0).into())
        .await
        .unwrap();
    tokio::spawn(ts2c_server::grpc::serve(
        ts2c_server::grpc::Services::arbiter(handle.clone()),
        listener,
        std::future::pending(),
    ));
    let mut child = Command::new(env!("CARGO_BIN_EXE_ts2c"))
        .args([
            "teacher",
            "serve",
            "--teacher",
            "pendulum-rule",
            "--arbiter",
            &format!("http://{addr}"),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn ts2c teacher serve");
    let start = Instant::now();
    while !link.connected() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "the teacher process never connected"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let obs = vec![0.6f32, 0.8, -0.5];
    let req = pb::DecideRequest {
        run_id: "p".into(),
        worker_id: "w".into(),
        items: vec![pb::DecideItem {
            obs: obs.clone(),
            student_action: vec![0.0],
            ..Default::default()
        }],
    };
    let query = ts2c_server::wire::decide::checked_query(&req, &handle).unwrap();
    let reply = handle.decide(query.clone()).await.unwrap();
    let mut want = [0.0f32];
    PendulumTeacher::default().act(&obs, 1, &mut want);
    assert_eq!(
        reply.decisions[0].teacher_action, want,
        "the process's rule teacher answered"
    );

    child.kill().unwrap();
    child.wait().unwrap();
    let start = Instant::now();
    while link.connected() {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "the arbiter never noticed the teacher left"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let reply = handle.decide(query).await.unwrap();
    assert_eq!(
        reply.decisions[0].teacher_action,
        vec![-1.0],
        "the fallback drives"
    );
}
