//! Remote env sessions against a real arbiter thread: a client that brings its
//! own teacher drives two envs through ticks; the warmup's takeovers, seqs and
//! `takeover(s')` come out as a sim worker's would; a reconnect that repeats
//! the last tick gets the same answer, and a second stream under a session's
//! name takes it over; sessions are bounded; test sessions act
//! deterministically and store nothing; a finished run is served to its end
//! and no longer.

use std::sync::Arc;
use std::time::Duration;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::watch;
use ts2c_core::{EnsembleConfig, PolicyConfig, SquashedGaussian};
use ts2c_server::ServiceError;
use ts2c_server::roles::arbiter::{Arbiter, ArbiterConfig};
use ts2c_server::roles::env_session::{EnvItem, EnvMode, EnvReport, Tick};
use ts2c_server::service::{
    ArbiterHandle, EnvSessions, EnvSessionsConfig, EvalDue, SessionOpen, StudentPolicy,
};

fn sessions(max_sessions: usize) -> EnvSessions {
    sessions_and_policy(max_sessions).0
}

/// Sessions and the sender of the policies they propose with.
fn sessions_and_policy(max_sessions: usize) -> (EnvSessions, watch::Sender<Option<StudentPolicy>>) {
    let arbiter = Arbiter::new(
        ArbiterConfig {
            obs_dim: 3,
            act_dim: 1,
            ensemble: EnsembleConfig {
                members: 2,
                hidden: vec![8],
                batch_size: 4,
                ..EnsembleConfig::default()
            },
            warmup_steps: 4,
            warmup_noise_std: 0.0,
            replay_capacity: 64,
            ..ArbiterConfig::default()
        },
        None,
    )
    .unwrap();
    let arbiter = ArbiterHandle::spawn(arbiter, Duration::from_secs(5)).unwrap();
    let actor = SquashedGaussian::new(
        3,
        1,
        &[8],
        PolicyConfig::default(),
        &mut ChaCha8Rng::seed_from_u64(1),
    )
    .unwrap();
    let (tx, policy) = watch::channel(Some(StudentPolicy {
        version: 3,
        actor: Arc::new(actor),
    }));
    let sessions = EnvSessions::new(
        arbiter,
        policy,
        EnvSessionsConfig {
            obs_dim: 3,
            act_dim: 1,
            max_sessions,
            idle: Duration::from_secs(3600),
            ..EnvSessionsConfig::default()
        },
        None,
    )
    .unwrap();
    (sessions, tx)
}

fn open(name: &str, num_envs: usize, mode: EnvMode) -> SessionOpen {
    SessionOpen {
        name: name.into(),
        num_envs,
        mode,
    }
}

fn item(env_id: u32, report: EnvReport, teacher: Option<f32>) -> EnvItem {
    EnvItem {
        env_id,
        report,
        teacher_action: teacher.map(|a| vec![a]),
    }
}

fn step(x: f32, end: bool) -> EnvReport {
    EnvReport::Step {
        next_obs: vec![x, 0.0, 1.0],
        reward: 1.0,
        cost: 0.0,
        terminated: end,
        truncated: false,
        reset_obs: None,
    }
}

fn reset(x: f32) -> EnvReport {
    EnvReport::Reset {
        obs: vec![x, 0.0, 1.0],
    }
}

#[tokio::test]
async fn a_clients_envs_make_a_workers_transitions_under_the_arbiters_decisions() {
    let s = sessions(4);
    let o = open("gym-pendulum", 2, EnvMode::Train);
    let first = s
        .tick(
            &o,
            Tick {
                tick: 1,
                items: vec![
                    item(0, reset(0.0), Some(0.5)),
                    item(1, reset(1.0), Some(0.5)),
                ],
            },
        )
        .await
        .unwrap();
    // Warmup (4 env steps): the client's teacher drives, exactly (no noise).
    assert!(first.warmup);
    assert_eq!(first.policy_version, 3);
    for env in &first.answer.envs {
        let d = env.decision.as_ref().unwrap();
        assert!(d.decision.takeover && d.action == vec![0.5], "{d:?}");
        assert_eq!(env.student_action.len(), 1);
    }
    let mut stored = Vec::new();
    let mut ticks = 1;
    for k in 0..4 {
        ticks += 1;
        let end = k == 3;
        let r = s
            .tick(
                &o,
                Tick {
                    tick: ticks,
                    items: vec![
                        item(0, step(k as f32, end), (!end).then_some(0.5)),
                        item(1, step(k as f32, false), Some(0.5)),
                    ],
                },
            )
            .await
            .unwrap();
        stored.extend(r.output.transitions);
        assert_eq!(r.worker_id, first.worker_id);
    }
    let seqs: Vec<_> = stored.iter().map(|t| (t.env_id, t.seq)).collect();
    assert_eq!(
        seqs,
        vec![
            (0, 0),
            (1, 0),
            (0, 1),
            (1, 1),
            (0, 2),
            (1, 2),
            (0, 3),
            (1, 3)
        ]
    );
    assert!(
        stored
            .iter()
            .all(|t| t.worker_id.starts_with("gym-pendulum-"))
    );
    // In warmup the teacher drives by the schedule, not because the rule intervened.
    // (seq 0's s' was decided in warmup; seq 1 was taken in warmup, its s' after.)
    assert!(stored[..2].iter().all(|t| t.takeover && !t.takeover_next));
    assert!(stored[2..4].iter().all(|t| t.takeover));
    assert!(stored[6].terminated);

    // A reconnect sends the last tick again: the same answer, nothing stored twice.
    let again = s
        .tick(
            &o,
            Tick {
                tick: ticks,
                items: vec![
                    item(0, step(3.0, true), None),
                    item(1, step(3.0, false), Some(0.5)),
                ],
            },
        )
        .await
        .unwrap();
    assert!(again.output.transitions.is_empty());
    let err = s
        .tick(
            &o,
            Tick {
                tick: ticks + 1,
                items: vec![item(0, step(3.0, false), None)],
            },
        )
        .await
        .unwrap_err();
    assert!(matches!(err, ServiceError::FailedPrecondition(_)), "{err}");
    // The same name with another shape is refused; the session goes on.
    let err = s
        .tick(
            &open("gym-pendulum", 3, EnvMode::Train),
            Tick {
                tick: 1,
                items: vec![],
            },
        )
        .await
        .unwrap_err();
    assert!(
        err.to_string().contains("has 2 envs in Train mode, not 3"),
        "{err}"
    );
    let r = s
        .tick(
            &o,
            Tick {
                tick: ticks + 1,
                items: vec![item(0, reset(0.0), Some(0.5))],
            },
        )
        .await
        .unwrap();
    assert!(r.answer.envs[0].decision.is_some());
}

#[tokio::test]
async fn test_sessions_act_deterministically_and_sessions_are_bounded() {
    let s = sessions(1);
    let o = open("eval", 1, EnvMode::Test);
    let a = s
        .tick(
            &o,
            Tick {
                tick: 1,
                items: vec![item(0, reset(0.3), None)],
            },
        )
        .await
        .unwrap();
    let b = s
        .tick(
            &o,
            Tick {
                tick: 2,
                items: vec![item(0, step(0.3, false), None)],
            },
        )
        .await
        .unwrap();
    let (da, db) = (
        a.answer.envs[0].decision.as_ref().unwrap(),
        b.answer.envs[0].decision.as_ref().unwrap(),
    );
    assert_eq!(
        da.action, db.action,
        "the same state, the same deterministic action"
    );
    assert!(!da.decision.takeover && da.teacher_action.is_empty());
    let c = s
        .tick(
            &o,
            Tick {
                tick: 3,
                items: vec![item(0, step(0.3, true), None)],
            },
        )
        .await
        .unwrap();
    assert!(c.output.transitions.is_empty() && b.output.transitions.is_empty());
    assert_eq!(c.output.episodes.len(), 1);
    assert_eq!(c.output.episodes[0].length, 2);

    let err = s
        .tick(
            &open("other", 1, EnvMode::Train),
            Tick {
                tick: 1,
                items: vec![item(0, reset(0.0), Some(0.1))],
            },
        )
        .await
        .unwrap_err();
    assert!(matches!(err, ServiceError::ResourceExhausted(_)), "{err}");
    let err = s
        .tick(
            &open("bad/name", 1, EnvMode::Train),
            Tick {
                tick: 1,
                items: vec![],
            },
        )
        .await
        .unwrap_err();
    assert!(err.to_string().contains("session name"), "{err}");
    assert_eq!(s.len(), 1);
}

#[tokio::test]
async fn teacher_sessions_apply_the_teachers_action_and_every_answer_carries_the_due_evaluation() {
    let s = sessions(4);
    let due = EvalDue {
        step: 2000,
        episodes: 2,
        teacher_episodes: 2,
        final_eval: true,
        run_finished: false,
        episodes_in: 2,
        teacher_episodes_in: 1,
    };
    s.set_eval(due);
    let o = open("eval-teacher", 1, EnvMode::Teacher);
    // No policy teacher hosted here: the client must bring its own.
    let err = s
        .tick(
            &o,
            Tick {
                tick: 1,
                items: vec![item(0, reset(0.3), None)],
            },
        )
        .await
        .unwrap_err();
    assert!(
        matches!(err, ServiceError::FailedPrecondition(ref m) if m.contains("teacher_action")),
        "{err}"
    );
    let a = s
        .tick(
            &o,
            Tick {
                tick: 1,
                items: vec![item(0, reset(0.3), Some(-0.75))],
            },
        )
        .await
        .unwrap();
    assert_eq!(a.eval, due);
    let d = a.answer.envs[0].decision.as_ref().unwrap();
    assert_eq!(d.action, vec![-0.75], "the teacher's action, as given");
    assert!(d.decision.takeover && !d.warmup);
    let b = s
        .tick(
            &o,
            Tick {
                tick: 2,
                items: vec![item(0, step(0.3, true), None)],
            },
        )
        .await
        .unwrap();
    assert!(
        b.output.transitions.is_empty(),
        "a teacher session stores nothing"
    );
    assert_eq!(b.output.episodes.len(), 1);
    s.set_eval(EvalDue::default());
    let train = open("gym", 1, EnvMode::Train);
    let c = s
        .tick(
            &train,
            Tick {
                tick: 1,
                items: vec![item(0, reset(0.0), Some(0.5))],
            },
        )
        .await
        .unwrap();
    assert_eq!(c.eval, EvalDue::default());
}

#[tokio::test]
async fn a_repeated_tick_is_answered_as_it_was_even_after_a_new_policy() {
    let (s, policy) = sessions_and_policy(4);
    let o = open("gym", 1, EnvMode::Train);
    let tick = Tick {
        tick: 1,
        items: vec![item(0, reset(0.0), Some(0.5))],
    };
    let first = s.tick(&o, tick.clone()).await.unwrap();
    assert!(first.warmup);
    let newer = policy.borrow().clone().map(|p| StudentPolicy {
        version: 4,
        actor: p.actor,
    });
    policy.send_replace(newer);
    let again = s.tick(&o, tick).await.unwrap();
    assert_eq!(
        (again.answer, again.policy_version, again.warmup),
        (first.answer, 3, true),
        "the answer, its policy version and its warmup flag as first given"
    );
}

#[tokio::test]
async fn a_second_stream_under_a_sessions_name_takes_it_over_and_the_first_is_told_so() {
    let s = sessions(4);
    let o = open("gym", 1, EnvMode::Train);
    let tick = |n, report| Tick {
        tick: n,
        items: vec![item(0, report, Some(0.5))],
    };
    let first = s.open(&o).await.unwrap();
    s.tick_from(&o, first.stream, tick(1, reset(0.0)))
        .await
        .unwrap();
    // A reconnect (or a second client under the same name) opens it again.
    let second = s.open(&o).await.unwrap();
    assert_eq!(
        (second.worker_id.as_str(), second.last_tick),
        (first.worker_id.as_str(), 1),
        "the same session, where the first stream left it"
    );
    assert_ne!(second.stream, first.stream);
    let refused = s
        .tick_from(&o, first.stream, tick(2, step(0.1, false)))
        .await
        .unwrap_err();
    assert!(
        matches!(&refused, ServiceError::FailedPrecondition(m) if m.contains("opened again by another stream")),
        "{refused:?}"
    );
    // Nothing of the refused tick was applied: the new stream goes on from tick 1.
    let next = s
        .tick_from(&o, second.stream, tick(2, step(0.2, false)))
        .await
        .unwrap();
    assert_eq!(next.answer.tick, 2);
}

#[tokio::test]
async fn serving_to_the_end_waits_for_the_runs_word_or_for_its_learner_to_be_gone() {
    // A bound far above what either ending takes, so that a hang fails the test.
    const ENDS_WITHIN: Duration = Duration::from_secs(30);
    let s = sessions(4);
    let (gone, learner_gone) = tokio::sync::oneshot::channel::<()>();
    let serving = s.serve_to_the_end(async {
        let _ = learner_gone.await;
    });
    tokio::pin!(serving);
    // Neither the word nor the learner gone: the last evaluation may still come.
    assert!(
        tokio::time::timeout(Duration::from_millis(1500), &mut serving)
            .await
            .is_err()
    );
    // The learner gone without its report: nothing more will come.
    gone.send(()).unwrap();
    tokio::time::timeout(ENDS_WITHIN, &mut serving)
        .await
        .expect("serving ends once the learner is gone");
    // The word given before anyone waits for it (an arbiter that joins late).
    let s = sessions(4);
    s.set_eval(EvalDue {
        run_finished: true,
        ..EvalDue::default()
    });
    tokio::time::timeout(ENDS_WITHIN, s.serve_to_the_end(std::future::pending()))
        .await
        .expect("serving ends once the run is finished");
}
