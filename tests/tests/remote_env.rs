//! `Env.Run` from outside, as a remote client uses it: native Pendulum envs
//! stepped by the client through a session of a run's arbiter and learner
//! (in process, over gRPC on loopback). Every step the client sends becomes
//! exactly one stored transition, under the session's worker id; a client
//! that reconnects and resends its last tick stores nothing twice; bad input
//! ends the stream with a clear status and the session goes on when reopened;
//! the operators' `/metrics` counts the session's steps as a worker's.

use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use ts2c_core::{EnsembleConfig, SacConfig};
use ts2c_proto::v1 as pb;
use ts2c_proto::v1::env_client::EnvClient;
use ts2c_proto::v1::learner_client::LearnerClient;
use ts2c_server::grpc::Services;
use ts2c_server::roles::worker::DecisionCounts;
use ts2c_server::run::prometheus::MetricsSources;
use ts2c_server::run::{Task, TrainConfig, assembly, remote_envs};
use ts2c_sim::{BatchedEnv, Pendulum, StepBatch};
use ts2c_tests::{EnvStream, channel, metric_value, scrape_metrics};

const RUN: &str = "remote-env";
const ENVS: usize = 2;

/// The reports of every env after applying `reply`'s actions.
fn step_envs(env: &mut Pendulum, reply: &pb::EnvReply, out: &mut StepBatch) -> Vec<pb::EnvReport> {
    let unit: Vec<f32> = reply.envs.iter().flat_map(|e| e.action.clone()).collect();
    let mut actions = vec![0.0; unit.len()];
    env.action_space().from_unit(&unit, &mut actions);
    env.step(&actions, out).unwrap();
    (0..ENVS)
        .map(|i| {
            let ended = out.terminated[i] || out.truncated[i];
            pb::EnvReport {
                env_id: i as u32,
                obs: out.next_obs[i * 3..(i + 1) * 3].to_vec(),
                reward: out.reward[i],
                cost: out.cost[i],
                terminated: out.terminated[i],
                truncated: out.truncated[i],
                // The env reset itself: the next episode is answered in the same tick.
                reset_obs: if ended {
                    out.obs[i * 3..(i + 1) * 3].to_vec()
                } else {
                    Vec::new()
                },
                ..Default::default()
            }
        })
        .collect()
}

/// The learner's stored count for `worker_id` once it reaches `want`, or after 20 s.
async fn stored_waiting_for(
    learner: &mut LearnerClient<tonic::transport::Channel>,
    worker_id: &str,
    want: u64,
) -> u64 {
    let start = std::time::Instant::now();
    loop {
        let n = stored(learner, worker_id).await;
        if n >= want || start.elapsed() > Duration::from_secs(20) {
            return n;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn stored(learner: &mut LearnerClient<tonic::transport::Channel>, worker_id: &str) -> u64 {
    let stats = learner
        .stats(pb::StatsRequest { run_id: RUN.into() })
        .await
        .unwrap()
        .into_inner();
    stats.stored_by_worker.get(worker_id).copied().unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_remote_clients_steps_are_stored_once_each_across_reconnects_and_refusals() {
    let runs = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        name: RUN.into(),
        runs_dir: runs.path().to_path_buf(),
        task: Task::Pendulum,
        teacher: "pendulum-mediocre".into(),
        total_steps: 100_000,
        num_envs: 2,
        warmup_steps: 100,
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
        grpc: "127.0.0.1:0".into(),
        ..TrainConfig::default()
    };
    let session = ts2c_server::zenoh::open_session(&[], &[]).await.unwrap();
    let (stop_all, stop) = ts2c_server::stop::stop_signal();
    let arbiter = assembly::start_arbiter(&session, &cfg, false, &stop, &mut |_| {}).unwrap();
    let learner = assembly::start_learner(&session, &cfg, false, &stop, &mut |_| {}).unwrap();
    let env_sessions = remote_envs::start(&session, &cfg, arbiter.handle.clone(), &stop)
        .await
        .unwrap();
    let services = Services {
        learner: Some(learner.handle.clone()),
        env: Some(env_sessions),
        ..Services::arbiter(arbiter.handle.clone())
    };
    let (addr, _grpc) = assembly::start_grpc(([127, 0, 0, 1], 0).into(), services, &cfg, &stop)
        .await
        .unwrap();
    // The operators' endpoint of this process: it hears the session's counters
    // on zenoh as it hears a sim worker's.
    let sources = MetricsSources {
        run: RUN.into(),
        arbiter: Some(arbiter.handle.clone()),
        learner: Some(learner.handle.clone()),
    };
    let (metrics, _metrics_task) = assembly::start_metrics("127.0.0.1:0", &session, sources, &stop)
        .await
        .unwrap();
    let ch = channel(addr).await;
    let mut learner_client = LearnerClient::new(ch.clone());

    let (mut stream, opened) = EnvStream::open(ch.clone(), RUN, "gym-client", ENVS).await;
    assert_eq!(opened.tick, 0, "a new session");
    let worker_id = opened.worker_id.clone();
    assert!(worker_id.starts_with("gym-client-"), "{worker_id}");
    let mut env = Pendulum::new(ENVS).unwrap();
    let mut obs = vec![0.0; ENVS * 3];
    env.reset(7, &mut obs);
    let resets = (0..ENVS)
        .map(|i| pb::EnvReport {
            env_id: i as u32,
            reset: true,
            obs: obs[i * 3..(i + 1) * 3].to_vec(),
            ..Default::default()
        })
        .collect();
    let mut reply = stream.tick(1, resets).await.unwrap();
    assert!(reply.warmup, "the teacher drives in warmup");
    let mut out = StepBatch::default();
    let mut tick = 1;
    // 250 steps per env: through warmup, past the first episodes' ends (200 steps).
    for _ in 0..250 {
        tick += 1;
        let reports = step_envs(&mut env, &reply, &mut out);
        reply = stream.tick(tick, reports).await.unwrap();
        assert_eq!(reply.envs.len(), ENVS);
        assert!(reply.envs.iter().all(|e| e.action.len() == 1));
    }
    assert!(!reply.warmup);
    // Each step is complete once its s' is decided, in the tick that reports it.
    let expected = 250 * ENVS as u64;
    assert_eq!(
        stored_waiting_for(&mut learner_client, &worker_id, expected).await,
        expected
    );

    // The client loses its stream after sending a tick; it reopens and resends it.
    tick += 1;
    let reports = step_envs(&mut env, &reply, &mut out);
    let first = stream.tick(tick, reports.clone()).await.unwrap();
    drop(stream);
    let (mut stream, reopened) = EnvStream::open(ch.clone(), RUN, "gym-client", ENVS).await;
    assert_eq!(
        (reopened.tick, reopened.worker_id.as_str()),
        (tick, worker_id.as_str())
    );
    let again = stream.tick(tick, reports).await.unwrap();
    assert_eq!(again, first, "the same answer");
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(
        stored(&mut learner_client, &worker_id).await,
        expected + ENVS as u64,
        "stored once"
    );

    // Bad input ends the stream with its status; reopened, the session goes on.
    let mut bad = step_envs(&mut env, &first, &mut out);
    let good = bad.clone();
    bad[1].obs[2] = f32::NAN;
    let status = stream.tick(tick + 1, bad).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status}");
    assert!(
        status.message().contains("env 1: next obs[2] is NaN"),
        "{status}"
    );
    let (mut stream, _) = EnvStream::open(ch.clone(), RUN, "gym-client", ENVS).await;
    let status = stream.tick(tick + 5, good.clone()).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::Aborted, "{status}");
    assert!(status.message().contains("send tick"), "{status}");
    let (mut stream, _) = EnvStream::open(ch.clone(), RUN, "gym-client", ENVS).await;
    // Past the session's report interval (1 s), the next tick reports its counters.
    tokio::time::sleep(Duration::from_millis(1100)).await;
    stream.tick(tick + 1, good).await.unwrap();

    // On `/metrics` the session is a worker: every step it took once, as stored.
    let steps = format!("ts2c_worker_steps_total{{worker=\"{worker_id}\",run=\"{RUN}\"}}");
    let all_steps = expected + 2 * ENVS as u64;
    let start = std::time::Instant::now();
    let text = loop {
        let port = metrics.port();
        let text = tokio::task::spawn_blocking(move || scrape_metrics(port))
            .await
            .unwrap()
            .expect("the metrics endpoint serves");
        if text.lines().any(|l| l.starts_with(&steps))
            && metric_value(&text, &steps) == all_steps as f64
        {
            break text;
        }
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "the session's {all_steps} steps not on /metrics:\n{text}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(
        stored_waiting_for(&mut learner_client, &worker_id, all_steps).await,
        all_steps
    );
    let branch = |b: &str| {
        format!(
            "ts2c_worker_decisions_total{{branch=\"{b}\",worker=\"{worker_id}\",run=\"{RUN}\"}}"
        )
    };
    assert!(metric_value(&text, &branch("warmup")) > 0.0, "{text}");
    let decided: f64 = DecisionCounts::default()
        .named()
        .iter()
        .map(|(b, _)| metric_value(&text, &branch(b)))
        .sum();
    assert!(
        decided >= all_steps as f64,
        "{decided} decisions for {all_steps} steps:\n{text}"
    );

    // A session name that cannot name a worker is refused at the open.
    let (tx, requests) = mpsc::channel(1);
    tx.send(pb::EnvRequest {
        body: Some(pb::env_request::Body::Open(pb::EnvOpen {
            run_id: RUN.into(),
            session: "gym/client".into(),
            num_envs: 1,
            mode: pb::EnvMode::Train as i32,
        })),
    })
    .await
    .unwrap();
    let mut rx = EnvClient::new(ch)
        .run(ReceiverStream::new(requests))
        .await
        .unwrap()
        .into_inner();
    let status = rx.message().await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status}");
    assert!(status.message().contains("session name"), "{status}");
    stop_all.stop();
    let _ = session.close().await;
}

/// A remote task's arbiter serves the last evaluation while its learner is
/// heard, and takes a learner unheard for the silence for gone (it exited
/// before its report): two peer sessions on loopback.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learner_unheard_for_the_silence_is_taken_for_gone() {
    const SILENCE: Duration = Duration::from_secs(2);
    let (arbiter, learner) = ts2c_server::zenoh::open_loopback_pair().await.unwrap();
    let gone = remote_envs::learner_silent(&arbiter, RUN, SILENCE)
        .await
        .unwrap();
    tokio::pin!(gone);
    let key = ts2c_server::zenoh::Keys::new(RUN).learner_status();
    // Heard every 100 ms, as a learner publishes: for three silences, not gone.
    for _ in 0..60 {
        ts2c_server::zenoh::pubsub::publish(&learner, &key, &pb::LearnerStats::default())
            .await
            .unwrap();
        assert!(
            tokio::time::timeout(Duration::from_millis(100), &mut gone)
                .await
                .is_err(),
            "taken for gone while heard"
        );
    }
    // Unheard: gone after the silence (a far bound, so that a hang fails).
    tokio::time::timeout(Duration::from_secs(30), &mut gone)
        .await
        .expect("a silent learner is taken for gone");
}
