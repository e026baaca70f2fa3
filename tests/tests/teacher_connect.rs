//! An external teacher dials in over Teacher.Connect, answers, then disconnects;
//! the fallback takes over within the deadline.

use std::time::{Duration, Instant};

use ts2c_client::{ExternalTeacher, RemoteEnv, connect};
use ts2c_proto::v1 as pb;
use ts2c_server::service::TeacherLink;
use ts2c_tests::start_arbiter_with_teacher;

const DEADLINE: Duration = Duration::from_millis(50);
const BRAKE: [f32; 1] = [-0.5];

fn items(n: usize) -> Vec<pb::DecideItem> {
    (0..n)
        .map(|i| pb::DecideItem {
            env_id: i as u32,
            obs: vec![0.1 * i as f32, 0.2, 0.3],
            student_action: vec![0.0],
            ..Default::default()
        })
        .collect()
}

async fn wait_until(what: &str, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "timed out waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// An arbiter for `run_id` whose teacher dials in on the returned link,
/// falling back to [`BRAKE`] after [`DEADLINE`], at the returned URL.
async fn start_arbiter(run_id: &str) -> (TeacherLink, String) {
    let (link, _, addr) = start_arbiter_with_teacher(run_id, DEADLINE, BRAKE.to_vec()).await;
    (link, format!("http://{addr}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn external_teacher_answers_then_the_fallback_takes_over() {
    let (link, url) = start_arbiter("ext").await;

    // Before any teacher connects, the fallback drives.
    let mut env = RemoteEnv::new(
        "ext",
        "remote-0",
        connect(&url, Duration::from_secs(5)).await.unwrap(),
        None,
    );
    let reply = env.decide(items(2)).await.unwrap();
    assert!(reply.decisions.iter().all(|d| d.teacher_action == BRAKE));

    // The teacher answers 0.7 for every state, seeing real observations.
    let (leave, left) = tokio::sync::oneshot::channel::<()>();
    let teacher_url = url.clone();
    let teacher = tokio::spawn(async move {
        let mut t = ExternalTeacher::new("steady", |obs: &[f32], batch: usize, obs_dim: usize| {
            assert_eq!(obs.len(), batch * obs_dim);
            vec![0.7; batch]
        });
        let channel = connect(&teacher_url, Duration::from_secs(5)).await.unwrap();
        t.serve_once(channel, async {
            let _ = left.await;
        })
        .await
        .unwrap();
    });
    wait_until("the teacher to connect", || link.connected()).await;
    let reply = env.decide(items(3)).await.unwrap();
    assert_eq!(reply.decisions.len(), 3);
    assert!(
        reply
            .decisions
            .iter()
            .all(|d| d.teacher_action == [0.7] && d.action == [0.7] && d.takeover)
    );

    // It disconnects: the next decision comes from the fallback within the deadline.
    let _ = leave.send(());
    teacher.await.unwrap();
    wait_until("the arbiter to notice", || !link.connected()).await;
    let start = Instant::now();
    let reply = env.decide(items(3)).await.unwrap();
    let took = start.elapsed();
    assert!(
        reply.decisions.iter().all(|d| d.teacher_action == BRAKE),
        "{:?}",
        reply.decisions
    );
    assert!(took < Duration::from_secs(1), "fallback took {took:?}");
    let c = link.counters();
    assert_eq!(c.answered, 1);
    assert!(c.absent >= 2, "fallbacks are counted");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_late_teacher_is_replaced_by_the_fallback_at_the_deadline() {
    let (link, url) = start_arbiter("slow").await;
    let teacher_url = url.clone();
    // The slow teacher gets its own thread and runtime, as it would be its own
    // process: its blocking answer must not stall the arbiter's runtime.
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let mut t = ExternalTeacher::new("sleepy", |_: &[f32], batch: usize, _: usize| {
                std::thread::sleep(Duration::from_millis(2000));
                vec![0.9; batch]
            });
            let channel = connect(&teacher_url, Duration::from_secs(5)).await.unwrap();
            let _ = t.serve_once(channel, std::future::pending::<()>()).await;
        });
    });
    wait_until("the teacher to connect", || link.connected()).await;
    let mut env = RemoteEnv::new(
        "slow",
        "remote-1",
        connect(&url, Duration::from_secs(5)).await.unwrap(),
        None,
    );
    let start = Instant::now();
    let reply = env.decide(items(1)).await.unwrap();
    assert_eq!(reply.decisions[0].teacher_action, BRAKE);
    assert!(
        start.elapsed() < Duration::from_millis(1500),
        "did not wait for the late answer (2 s); the bound is loose for loaded machines"
    );
    assert_eq!(link.counters().late, 1);
}
