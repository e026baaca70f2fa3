//! A remote environment pushes transitions to an in-process learner over gRPC.

use tonic::Code;
use ts2c_core::{Checkpoint, SacConfig, SquashedGaussian};
use ts2c_proto::v1 as pb;
use ts2c_proto::v1::learner_client::LearnerClient;
use ts2c_server::roles::learner::LearnerConfig;
use ts2c_tests::{channel, start_learner};

fn config(learning_starts: u64, max_ahead: u64) -> LearnerConfig {
    LearnerConfig {
        run_id: "lt".into(),
        obs_dim: 3,
        act_dim: 1,
        sac: SacConfig {
            hidden: vec![32, 32],
            batch_size: 32,
            ..SacConfig::default()
        },
        replay_capacity: 10_000,
        learning_starts,
        max_ahead,
        sync_every: 10,
        max_push: 1000,
        ..LearnerConfig::default()
    }
}

fn transition(env: u32, seq: u64) -> pb::Transition {
    let x = seq as f32 * 0.01;
    pb::Transition {
        worker_id: "w0".into(),
        env_id: env,
        seq,
        obs: vec![x.cos(), x.sin(), 0.1],
        next_obs: vec![(x + 0.01).cos(), (x + 0.01).sin(), 0.1],
        behavior_action: vec![0.2],
        student_action: vec![0.2],
        teacher_action: vec![-0.1],
        reward: -x,
        cost: 0.0,
        takeover_next: seq.is_multiple_of(7),
        ..Default::default()
    }
}

fn push(seqs: std::ops::Range<u64>) -> pb::PushTransitionsRequest {
    pb::PushTransitionsRequest {
        run_id: "lt".into(),
        transitions: seqs.map(|s| transition(0, s)).collect(),
        ..Default::default()
    }
}

fn stats_req() -> pb::StatsRequest {
    pb::StatsRequest {
        run_id: "lt".into(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pushes_train_the_student_and_duplicates_are_dropped() {
    let (addr, _handle, _stop) = start_learner(config(50, 1000)).await;
    let mut client = LearnerClient::new(channel(addr).await);
    let ack = client
        .push_transitions(push(0..200))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((ack.accepted, ack.duplicates), (200, 0));
    let again = client
        .push_transitions(push(150..250))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (again.accepted, again.duplicates),
        (50, 50),
        "seq 150..200 were seen"
    );
    // A gap (seq 250..260 lost in transit) refuses the whole batch: the sender must
    // send the missing ones first, and nothing of it is stored meanwhile.
    let gap = client
        .push_transitions(push(255..270))
        .await
        .expect_err("a gap is refused");
    assert_eq!(gap.code(), Code::Aborted, "{gap:?}");
    assert!(
        gap.message().contains("seq 255 arrived before seq 250"),
        "{gap:?}"
    );
    let mut wrong_id = push(250..251);
    wrong_id.transitions[0].worker_id = "w/*".into();
    let refused = client.push_transitions(wrong_id).await.expect_err("bad id");
    assert_eq!(refused.code(), Code::InvalidArgument, "{refused:?}");
    // Training catches up to one update per transition after learning_starts.
    let mut stats = client.stats(stats_req()).await.unwrap().into_inner();
    for _ in 0..100 {
        if stats.updates >= 200 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        stats = client.stats(stats_req()).await.unwrap().into_inner();
    }
    assert_eq!((stats.env_steps, stats.replay_len), (250, 250));
    assert_eq!(stats.updates, 200, "ratio 1 after 50 starting transitions");
    assert!(stats.critic_loss.is_finite() && stats.alpha > 0.0);
    let policy = client
        .get_policy(pb::GetPolicyRequest {
            run_id: "lt".into(),
            newer_than: 0,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(policy.version, 20, "every 10 updates");
    let actor: SquashedGaussian<f32> =
        SquashedGaussian::from_checkpoint(&Checkpoint::from_bytes(&policy.safetensors).unwrap())
            .unwrap();
    assert_eq!((actor.obs_dim(), actor.act_dim()), (3, 1));
    let same = client
        .get_policy(pb::GetPolicyRequest {
            run_id: "lt".into(),
            newer_than: 20,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(
        same.safetensors.is_empty(),
        "no bytes when nothing is newer"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acknowledgements_wait_while_workers_are_too_far_ahead() {
    let (addr, _handle, _stop) = start_learner(config(10, 20)).await;
    let mut client = LearnerClient::new(channel(addr).await);
    client.push_transitions(push(0..300)).await.unwrap();
    let stats = client.stats(stats_req()).await.unwrap().into_inner();
    assert!(
        stats.updates + 10 + 20 >= 300,
        "acked with only {} updates for 300 steps",
        stats.updates
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_pushes_are_refused_and_never_stored() {
    let (addr, handle, _stop) = start_learner(config(1000, 1000)).await;
    let mut client = LearnerClient::new(channel(addr).await);
    client.push_transitions(push(0..5)).await.unwrap();
    let bad = |f: fn(&mut pb::PushTransitionsRequest)| {
        let mut r = push(10..13);
        f(&mut r);
        r
    };
    let cases: Vec<(pb::PushTransitionsRequest, Code, &str)> = vec![
        (
            bad(|r| {
                r.transitions[1].obs.pop();
            }),
            Code::InvalidArgument,
            "item 1: obs has 2 values, expected 3",
        ),
        (
            bad(|r| r.transitions[2].reward = f32::NAN),
            Code::InvalidArgument,
            "reward is NaN",
        ),
        (
            bad(|r| r.transitions[0].next_obs[1] = f32::NEG_INFINITY),
            Code::InvalidArgument,
            "must be finite",
        ),
        (
            bad(|r| r.transitions[0].behavior_action[0] = 2.0),
            Code::InvalidArgument,
            "outside [-1, 1]",
        ),
        (
            bad(|r| r.transitions[0].worker_id.clear()),
            Code::InvalidArgument,
            "worker_id is empty",
        ),
        (
            bad(|r| r.transitions.clear()),
            Code::InvalidArgument,
            "empty push",
        ),
        (
            bad(|r| r.run_id = "nope".into()),
            Code::NotFound,
            "run \"nope\"",
        ),
        (
            push(100..1101),
            Code::ResourceExhausted,
            "exceeds the limit of 1000",
        ),
        (
            bad(|r| r.transitions[0].obs = vec![0.0; 2 << 20]),
            Code::ResourceExhausted,
            "bytes exceeds the limit",
        ),
    ];
    for (req, code, text) in cases {
        let status = client.push_transitions(req).await.expect_err("refused");
        assert_eq!(status.code(), code, "{status:?}");
        assert!(
            status.message().contains(text),
            "{:?} should say {text:?}",
            status.message()
        );
    }
    let stats = client.stats(stats_req()).await.unwrap().into_inner();
    assert_eq!(stats.replay_len, 5, "the replay store stays clean");
    assert_eq!(stats.rejected, 9);
    assert_eq!(handle.refusals().total(), 9);
    assert_eq!(
        client
            .push_transitions(push(5..8))
            .await
            .unwrap()
            .into_inner()
            .accepted,
        3,
        "still serving"
    );
}
