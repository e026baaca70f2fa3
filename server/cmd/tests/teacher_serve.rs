//! `ts2c teacher serve` as a separate process answering an in-process arbiter on loopback.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ts2c_proto::v1 as pb;
use ts2c_sim::pendulum_teacher::PendulumTeacher;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn teacher_process_answers_then_the_fallback_takes_over_when_it_is_killed() {
    let (link, handle, addr) =
        ts2c_tests::start_arbiter_with_teacher("p", Duration::from_millis(500), vec![-1.0]).await;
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
        env_steps: false,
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
