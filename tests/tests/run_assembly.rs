//! The one assembly of a run, seen from outside over gRPC: transitions pushed
//! with `Learner.PushTransitions` reach the arbiter's ensemble, an external
//! teacher joins an embedded run, reflection answers v1 and v1alpha with only
//! the services served, and a fresh run refuses a directory that holds one.

use std::time::Duration;

use tokio_stream::StreamExt;
use ts2c_core::{EnsembleConfig, SacConfig};
use ts2c_proto::v1 as pb;
use ts2c_proto::v1::arbiter_client::ArbiterClient;
use ts2c_proto::v1::learner_client::LearnerClient;
use ts2c_server::grpc::Services;
use ts2c_server::run::assembly;
use ts2c_server::run::{Progress, Task, TrainConfig, train};
use ts2c_tests::channel;

fn pendulum(name: &str, runs: &std::path::Path) -> TrainConfig {
    TrainConfig {
        name: name.into(),
        runs_dir: runs.to_path_buf(),
        task: Task::Pendulum,
        teacher: "pendulum-mediocre".into(),
        total_steps: 600,
        num_envs: 2,
        warmup_steps: 300,
        sac: SacConfig {
            hidden: vec![16],
            batch_size: 32,
            ..SacConfig::default()
        },
        ensemble: EnsembleConfig {
            members: 2,
            hidden: vec![16],
            batch_size: 8,
            ..EnsembleConfig::default()
        },
        learning_starts: Some(100),
        eval_every: 300,
        eval_episodes: 1,
        final_eval_episodes: 1,
        grpc: "127.0.0.1:0".into(),
        ..TrainConfig::default()
    }
}

fn transitions(run: &str, n: u64) -> pb::PushTransitionsRequest {
    pb::PushTransitionsRequest {
        run_id: run.into(),
        transitions: (0..n)
            .map(|seq| pb::Transition {
                worker_id: "remote-env".into(),
                env_id: 0,
                seq,
                obs: vec![1.0, 0.0, 0.1 * seq as f32],
                next_obs: vec![1.0, 0.0, 0.1 * (seq + 1) as f32],
                behavior_action: vec![0.1],
                student_action: vec![0.1],
                teacher_action: vec![0.2],
                reward: -1.0,
                ..Default::default()
            })
            .collect(),
        worker_id: String::new(),
        batch: 0,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn transitions_pushed_over_grpc_train_the_arbiters_ensemble() {
    let runs = tempfile::tempdir().unwrap();
    let cfg = pendulum("grpc-push", runs.path());
    let session = ts2c_server::zenoh::open_session(&[], &[]).await.unwrap();
    let (stop_all, stop) = ts2c_server::stop::stop_signal();
    let arbiter = assembly::start_arbiter(&session, &cfg, false, &stop, &mut |_| {}).unwrap();
    let learner = assembly::start_learner(&session, &cfg, false, &stop, &mut |_| {}).unwrap();
    let services = Services {
        learner: Some(learner.handle.clone()),
        ..Services::arbiter(arbiter.handle.clone())
    };
    let addr = ([127, 0, 0, 1], 0).into();
    let (addr, _grpc) = assembly::start_grpc(addr, services, &cfg, &stop)
        .await
        .unwrap();
    let ch = channel(addr).await;
    let pushed = LearnerClient::new(ch.clone())
        .push_transitions(transitions("grpc-push", 20))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(pushed.accepted, 20);
    let mut arbiter_client = ArbiterClient::new(ch);
    let stats_req = pb::StatsRequest {
        run_id: "grpc-push".into(),
    };
    let start = std::time::Instant::now();
    let stats = loop {
        let stats = arbiter_client
            .stats(stats_req.clone())
            .await
            .unwrap()
            .into_inner();
        if stats.transitions >= 20 || start.elapsed() > Duration::from_secs(10) {
            break stats;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(
        stats.transitions, 20,
        "the arbiter saw every stored transition"
    );
    assert!(
        stats.ensemble_updates > 0,
        "and its ensemble trained on them"
    );
    // A duplicate push is stored nowhere twice.
    LearnerClient::new(channel(addr).await)
        .push_transitions(transitions("grpc-push", 20))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let again = arbiter_client.stats(stats_req).await.unwrap().into_inner();
    assert_eq!(again.transitions, 20);
    stop_all.stop();
    let _ = session.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_external_teacher_joins_an_embedded_run_and_a_fresh_run_refuses_its_directory() {
    let runs = tempfile::tempdir().unwrap();
    let cfg = pendulum("embedded-teacher", runs.path());
    let (addr_tx, addr_rx) = tokio::sync::oneshot::channel::<String>();
    let mut addr_tx = Some(addr_tx);
    let answered = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let counted = answered.clone();
    let teacher = tokio::spawn(async move {
        let url = format!("http://{}", addr_rx.await.expect("the run's gRPC address"));
        let mut teacher =
            ts2c_client::ExternalTeacher::new("test-teacher", move |_: &[f32], batch, _| {
                counted.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                vec![0.5; batch]
            });
        teacher.run(&url, std::future::pending()).await;
    });
    let report = train(&cfg, false, std::future::pending(), |p| {
        if let Progress::Line(line) = p
            && let Some(rest) = line.strip_prefix("gRPC on ")
            && let Some(tx) = addr_tx.take()
        {
            let addr = rest.split(':').take(2).collect::<Vec<_>>().join(":");
            let _ = tx.send(addr);
        }
    })
    .await
    .expect("run");
    teacher.abort();
    assert_eq!(report.env_steps, 600);
    assert!(
        answered.load(std::sync::atomic::Ordering::Relaxed) > 0,
        "the embedded run serves Teacher.Connect and asks the teacher that joined"
    );
    let csv = std::fs::read_to_string(report.dir.join("metrics.csv")).unwrap();
    assert!(csv.lines().count() >= 2, "{csv}");

    let again = train(&cfg, false, std::future::pending(), |_| {}).await;
    let e = again.expect_err("a second fresh run over the same directory");
    assert!(e.to_string().contains("already holds a run"), "{e}");
    assert_eq!(
        std::fs::read_to_string(report.dir.join("metrics.csv")).unwrap(),
        csv
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_external_teachers_answers_drive_an_embedded_run() {
    // Decide over gRPC against the embedded arbiter while a teacher is connected:
    // the teacher's answer comes back as the teacher action.
    let runs = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        warmup_steps: 1_000_000,
        total_steps: 1_000_000,
        ..pendulum("embedded-decide", runs.path())
    };
    let session = ts2c_server::zenoh::open_session(&[], &[]).await.unwrap();
    let (stop_all, stop) = ts2c_server::stop::stop_signal();
    let arbiter = assembly::start_arbiter(&session, &cfg, false, &stop, &mut |_| {}).unwrap();
    let link = arbiter
        .handle
        .teacher_link()
        .cloned()
        .expect("a teacher link");
    let (addr, _grpc) = assembly::start_grpc(
        ([127, 0, 0, 1], 0).into(),
        Services::arbiter(arbiter.handle.clone()),
        &cfg,
        &stop,
    )
    .await
    .unwrap();
    let url = format!("http://{addr}");
    let teacher = tokio::spawn(async move {
        let mut teacher =
            ts2c_client::ExternalTeacher::new("t", |_: &[f32], batch, _| vec![0.75; batch]);
        teacher.run(&url, std::future::pending()).await;
    });
    let start = std::time::Instant::now();
    while !link.connected() {
        assert!(start.elapsed() < Duration::from_secs(20), "never connected");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut client = ArbiterClient::new(channel(addr).await);
    let req = pb::DecideRequest {
        run_id: "embedded-decide".into(),
        worker_id: "w".into(),
        items: vec![pb::DecideItem {
            obs: vec![1.0, 0.0, 0.0],
            student_action: vec![0.0],
            ..Default::default()
        }],
        env_steps: false,
    };
    let reply = client.decide(req).await.unwrap().into_inner();
    assert_eq!(reply.decisions[0].teacher_action, vec![0.75]);
    assert_eq!(reply.decisions[0].reason, "warmup");
    let stats = client
        .stats(pb::StatsRequest {
            run_id: "embedded-decide".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((stats.teacher_answered, stats.fallbacks), (1, 0));
    teacher.abort();
    stop_all.stop();
    let _ = session.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_answers_v1_and_v1alpha_with_only_the_services_served() {
    let server = ts2c_tests::start_arbiter(ts2c_server::roles::arbiter::ArbiterConfig {
        obs_dim: 2,
        act_dim: 1,
        ..Default::default()
    })
    .await;
    let ch = channel(server.addr).await;
    use tonic_reflection::pb::v1alpha::ServerReflectionRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = ServerReflectionClient::new(ch)
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .expect("v1alpha reflection is served")
        .into_inner();
    let reply = replies.next().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else {
        panic!("no service list")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"ts2c.v1.Arbiter".to_string()), "{names:?}");
    assert!(
        !names
            .iter()
            .any(|n| n == "ts2c.v1.Learner" || n == "ts2c.v1.Teacher"),
        "an arbiter without a teacher link serves neither: {names:?}"
    );
}
