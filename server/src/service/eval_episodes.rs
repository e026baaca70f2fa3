//! Which episodes of a remote task's due evaluation the test and teacher
//! sessions' envs run. The recorder counts the first episodes to end while
//! the evaluation is due; clients that evaluated side by side from the same
//! first seed would run the same seeds, and those seeds would count twice.
//! Here each (session, env) is given an episode number of its own (the client
//! seeds the episode with its first eval seed plus it), and a session reopened
//! by a restarted client keeps the unfinished one, which it runs again (the
//! dead client's part of it was cut by the reset and not scored).
//!
//! What holds for one process's sessions: clients of one run that reach it
//! through several server processes are numbered apart per process.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use super::{EvalDue, SessionOpen};
use crate::roles::env_session::EnvMode;

/// How long an env that holds an episode may go without a step before that
/// episode no longer keeps another from being given out (its client seems
/// gone). Should the client come back, its episode is one more, not one twice.
pub(crate) const HOLD_STALE: Duration = Duration::from_secs(30);

/// The episode a session's env runs, and when it last stepped.
#[derive(Clone, Copy, Debug)]
struct Hold {
    kind: Kind,
    episode: u32,
    stepped: Instant,
}

/// Whose test episodes: the student's or the teacher's (an evaluation waits for both).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Student = 0,
    Teacher = 1,
}

/// The episodes given out for the due evaluation.
#[derive(Debug, Default)]
pub(crate) struct EvalEpisodes {
    /// The evaluation they are for (its step): another one starts them afresh.
    step: u64,
    /// Per kind: the next episode not given out yet.
    next: [u32; 2],
    /// Per kind: the given-out episodes that ended.
    ended: [u32; 2],
    /// The episode each (session, env) runs.
    held: HashMap<(String, u32), Hold>,
}

impl EvalEpisodes {
    /// The episodes the envs of the session `open` names run next for `due`,
    /// after a tick in which the envs `stepped` took a step and those in
    /// `ended` ended their episode (both empty for an open or a repeated
    /// tick); -1 where none is left for an env. Empty for a training session.
    pub(crate) fn assign(
        &mut self,
        due: &EvalDue,
        open: &SessionOpen,
        stepped: &[u32],
        ended: &[u32],
        now: Instant,
    ) -> Vec<i64> {
        let (session, num_envs) = (open.name.as_str(), open.num_envs);
        let kind = match open.mode {
            EnvMode::Train => return Vec::new(),
            EnvMode::Test => Kind::Student,
            EnvMode::Teacher => Kind::Teacher,
        };
        if due.step != 0 && due.step < self.step {
            // Read before a newer evaluation was set (a slow tick): not a new start.
            return vec![-1; num_envs];
        }
        if due.step != self.step {
            *self = Self {
                step: due.step,
                ..Self::default()
            };
        }
        if due.step == 0 {
            return vec![-1; num_envs];
        }
        let (wanted, counted) = match kind {
            Kind::Student => (due.episodes, due.episodes_in),
            Kind::Teacher => (due.teacher_episodes, due.teacher_episodes_in),
        };
        let k = kind as usize;
        // Episodes the recorder has counted before these were given out (this
        // process restarted in the middle of the evaluation) are not given again.
        self.next[k] = self.next[k].max(counted);
        let key = |env: u32| (session.to_owned(), env);
        for &env in ended {
            if self.held.remove(&key(env)).is_some() {
                self.ended[k] += 1;
            }
        }
        for &env in stepped {
            if let Some(hold) = self.held.get_mut(&key(env)) {
                hold.stepped = now;
            }
        }
        let done = counted.max(self.ended[k]) as usize;
        (0..num_envs)
            .map(|env| {
                let env = u32::try_from(env).unwrap_or(u32::MAX);
                if let Some(hold) = self.held.get(&key(env)) {
                    return i64::from(hold.episode);
                }
                let under_way = self
                    .held
                    .values()
                    .filter(|h| h.kind == kind && now.duration_since(h.stepped) < HOLD_STALE)
                    .count();
                if done + under_way >= wanted as usize {
                    return -1;
                }
                let episode = self.next[k];
                self.next[k] += 1;
                self.held.insert(
                    key(env),
                    Hold {
                        kind,
                        episode,
                        stepped: now,
                    },
                );
                i64::from(episode)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(name: &str, mode: EnvMode, num_envs: usize) -> SessionOpen {
        SessionOpen {
            name: name.into(),
            num_envs,
            mode,
        }
    }

    fn due(step: u64, episodes: u32, episodes_in: u32) -> EvalDue {
        EvalDue {
            step,
            episodes,
            teacher_episodes: 1,
            episodes_in,
            ..EvalDue::default()
        }
    }

    #[test]
    fn clients_evaluating_side_by_side_run_different_episodes_and_stop_at_the_count() {
        let (mut e, t0) = (EvalEpisodes::default(), Instant::now());
        let d = due(1000, 3, 0);
        let test = EnvMode::Test;
        assert_eq!(e.assign(&d, &at("a-test", test, 1), &[], &[], t0), [0]);
        assert_eq!(e.assign(&d, &at("b-test", test, 1), &[], &[], t0), [1]);
        // Reopening (or a repeated tick) changes nothing.
        assert_eq!(e.assign(&d, &at("a-test", test, 1), &[], &[], t0), [0]);
        // a ends episode 0 and gets 2; b ends 1 and gets none: 3 ended or under way.
        assert_eq!(e.assign(&d, &at("a-test", test, 1), &[0], &[0], t0), [2]);
        assert_eq!(e.assign(&d, &at("b-test", test, 1), &[0], &[0], t0), [-1]);
        assert_eq!(e.assign(&d, &at("a-test", test, 1), &[0], &[0], t0), [-1]);
        // The teacher's episodes are numbered on their own.
        let teacher = EnvMode::Teacher;
        assert_eq!(
            e.assign(&d, &at("a-teacher", teacher, 1), &[], &[], t0),
            [0]
        );
        assert_eq!(
            e.assign(&d, &at("b-teacher", teacher, 1), &[], &[], t0),
            [-1]
        );
        // Training sessions get none; the next evaluation starts from 0 again.
        assert!(
            e.assign(&d, &at("a", EnvMode::Train, 1), &[], &[], t0)
                .is_empty()
        );
        let next = due(2000, 2, 0);
        assert_eq!(
            e.assign(&next, &at("b-test", test, 2), &[], &[], t0),
            [0, 1]
        );
        // A tick that read the older evaluation before this one was set changes nothing.
        assert_eq!(e.assign(&d, &at("a-test", test, 1), &[], &[], t0), [-1]);
        assert_eq!(e.assign(&next, &at("a-test", test, 1), &[], &[], t0), [-1]);
        assert_eq!(
            e.assign(&due(0, 0, 0), &at("b-test", test, 2), &[], &[], t0),
            [-1, -1]
        );
    }

    #[test]
    fn an_episode_whose_client_went_quiet_is_given_to_no_one_else_until_it_is_stale() {
        let (mut e, t0) = (EvalEpisodes::default(), Instant::now());
        let d = due(1000, 2, 0);
        let test = EnvMode::Test;
        assert_eq!(e.assign(&d, &at("a-test", test, 1), &[], &[], t0), [0]);
        assert_eq!(e.assign(&d, &at("b-test", test, 1), &[], &[], t0), [1]);
        let later = t0 + Duration::from_secs(5);
        assert_eq!(
            e.assign(&d, &at("b-test", test, 1), &[0], &[0], later),
            [-1]
        );
        // a has not stepped for longer than HOLD_STALE: b runs a further episode.
        let stale = t0 + HOLD_STALE + Duration::from_secs(1);
        assert_eq!(e.assign(&d, &at("b-test", test, 1), &[], &[], stale), [2]);
        // a's client comes back: it still runs its own episode, not b's.
        assert_eq!(e.assign(&d, &at("a-test", test, 1), &[0], &[], stale), [0]);
    }

    #[test]
    fn episodes_the_recorder_counted_before_a_restart_are_not_given_again() {
        let (mut e, t0) = (EvalEpisodes::default(), Instant::now());
        let d = due(1000, 3, 2);
        assert_eq!(
            e.assign(&d, &at("a-test", EnvMode::Test, 2), &[], &[], t0),
            [2, -1]
        );
    }
}
