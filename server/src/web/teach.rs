//! A person at the page as the run's external teacher for one env: the page
//! sends its keyboard or gamepad input as it changes (and every 100 ms), the
//! server keeps the newest and answers each of the arbiter's queries at once
//! with it for that env, abstaining for every other (the run's own teacher
//! answers those). An idle page (no input for [`IDLE`]) abstains everywhere;
//! a closed one lets go of the teacher slot, and the run falls back as with
//! any external teacher that leaves.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};

use crate::run::config::worker_slot;
use crate::service::{TeacherAnswer, TeacherAsk, TeacherLink};

/// Input older than this is not used: the page is idle or frozen.
pub const IDLE: Duration = Duration::from_secs(2);

/// Queries that may wait for the page's teacher (it answers at once).
const QUERIES: usize = 16;

/// The person's input as the page last sent it.
#[derive(Clone, Copy, Debug)]
pub struct HumanInput {
    /// Steering (or the pendulum's torque), in [-1, 1], positive to the left.
    pub steer: f32,
    /// Throttle (positive) or brake (negative), in [-1, 1].
    pub throttle: f32,
    /// The takeover key is held: the person takes control whatever the rule says.
    pub takeover: bool,
    /// When it arrived.
    pub at: Instant,
}

/// The newest input, shared between the socket and the teacher.
pub type SharedInput = Arc<Mutex<Option<HumanInput>>>;

/// What one query's answer is: the person's action for env `env` of worker
/// slot `slot` (when the input is fresh), abstentions elsewhere.
pub fn answer(
    ask: &TeacherAsk,
    slot: usize,
    env: usize,
    act_dim: usize,
    input: Option<HumanInput>,
    now: Instant,
) -> TeacherAnswer {
    let mut answer = TeacherAnswer {
        action: vec![0.0; ask.batch * act_dim],
        abstain: vec![true; ask.batch],
        human: true,
        takeover: vec![false; ask.batch],
    };
    let fresh = input.filter(|i| now.duration_since(i.at) < IDLE);
    let (Some(input), true) = (fresh, ask.worker_id.starts_with(&worker_slot(slot))) else {
        return answer;
    };
    let action = [
        input.steer.clamp(-1.0, 1.0),
        input.throttle.clamp(-1.0, 1.0),
    ];
    for (i, e) in ask.env_ids.iter().enumerate().take(ask.batch) {
        if *e as usize == env {
            answer.abstain[i] = false;
            answer.takeover[i] = input.takeover;
            for (k, a) in answer.action[i * act_dim..(i + 1) * act_dim]
                .iter_mut()
                .enumerate()
            {
                *a = action.get(k).copied().unwrap_or(0.0);
            }
        }
    }
    answer
}

/// Where the page's answers go: the arbiter's teacher slot in this process
/// (`ts2c train --set web=...`), or a remote arbiter's `Teacher.Connect`
/// (`ts2c web --arbiter URL`).
#[derive(Clone)]
pub enum TeacherSlot {
    /// The arbiter runs in this process.
    Local(TeacherLink),
    /// The arbiter serves gRPC at `url`.
    Remote {
        /// e.g. `http://127.0.0.1:50051`.
        url: String,
        /// TLS and token for it.
        security: ts2c_client::ClientSecurity,
    },
}

/// A teacher connection, opened: what [`teach`] answers through.
pub enum Connected {
    /// The arbiter's slot in this process.
    Local(TeacherLink),
    /// A channel to a remote arbiter.
    Remote(tonic::transport::Channel, ts2c_client::ClientSecurity),
}

impl TeacherSlot {
    /// Opens the connection (a remote arbiter must answer within 5 s).
    ///
    /// # Errors
    /// The connection's error, as text for the page.
    pub async fn open(&self) -> Result<Connected, String> {
        match self {
            Self::Local(link) => Ok(Connected::Local(link.clone())),
            Self::Remote { url, security } => {
                ts2c_client::connect_secured(url, Duration::from_secs(5), security)
                    .await
                    .map(|channel| Connected::Remote(channel, security.clone()))
                    .map_err(|e| format!("reaching the arbiter at {url}: {e}"))
            }
        }
    }
}

/// Holds the teacher slot of `connected` for env `env` of worker slot `slot`
/// until `stop` fires (or another teacher takes the slot), answering from `input`.
pub async fn teach(
    connected: Connected,
    slot: usize,
    env: usize,
    act_dim: usize,
    input: SharedInput,
    stop: oneshot::Receiver<()>,
) {
    tracing::info!(slot, env, "a person at the web page teaches");
    let newest = move || input.lock().ok().and_then(|i| *i);
    match connected {
        Connected::Local(link) => {
            let (tx, mut asks) = mpsc::channel(QUERIES);
            let conn = link.attach(tx);
            tokio::pin!(stop);
            loop {
                tokio::select! {
                    _ = &mut stop => break,
                    ask = asks.recv() => {
                        let Some(ask) = ask else { break };
                        let reply = answer(&ask, slot, env, act_dim, newest(), Instant::now());
                        link.deliver(conn, ask.query_id, reply);
                    }
                }
            }
            link.detach(conn);
        }
        Connected::Remote(channel, security) => {
            let reply = |q: &ts2c_proto::v1::TeacherQuery| {
                let ask = TeacherAsk {
                    query_id: q.query_id,
                    obs: Vec::new(),
                    batch: q.batch as usize,
                    deadline: Duration::from_millis(u64::from(q.deadline_ms)),
                    worker_id: q.worker_id.clone(),
                    env_ids: q.env_id.clone(),
                };
                let a = answer(&ask, slot, env, act_dim, newest(), Instant::now());
                ts2c_proto::v1::TeacherReply {
                    query_id: q.query_id,
                    action: a.action,
                    abstain: a.abstain,
                    human: a.human,
                    takeover: a.takeover,
                    name: String::new(),
                }
            };
            let stopped = async {
                let _ = stop.await;
            };
            if let Err(e) =
                ts2c_client::serve_teacher_stream(channel, &security, "web page", reply, stopped)
                    .await
            {
                tracing::warn!(error = %e, "the web page's teacher stream ended");
            }
        }
    }
    tracing::info!(slot, env, "the person at the web page stopped teaching");
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ask(worker: &str, envs: &[u32]) -> TeacherAsk {
        TeacherAsk {
            query_id: 1,
            obs: vec![0.0; envs.len() * 3],
            batch: envs.len(),
            deadline: Duration::from_millis(50),
            worker_id: worker.into(),
            env_ids: envs.to_vec(),
        }
    }

    #[test]
    fn the_person_answers_for_its_env_only_and_not_when_idle() {
        let now = Instant::now();
        let input = Some(HumanInput {
            steer: 0.5,
            throttle: -1.0,
            takeover: true,
            at: now,
        });
        let a = answer(&ask("worker-1-00aa", &[0, 1, 2]), 1, 1, 2, input, now);
        assert_eq!(a.abstain, [true, false, true]);
        assert_eq!(&a.action[2..4], &[0.5, -1.0]);
        assert_eq!(a.takeover, [false, true, false]);
        assert!(a.human);
        // Another worker's states, or an idle page: it abstains everywhere.
        let other = answer(&ask("worker-10-00aa", &[1]), 1, 1, 2, input, now);
        assert_eq!(other.abstain, [true]);
        let idle = answer(&ask("worker-1-00aa", &[1]), 1, 1, 2, input, now + IDLE);
        assert_eq!(idle.abstain, [true]);
        // The pendulum takes the steering as its torque.
        let torque = answer(&ask("worker-1-00aa", &[1]), 1, 1, 1, input, now);
        assert_eq!(torque.action, [0.5]);
        assert!(crate::service::teacher_link::valid_answer(&a, 3, 2));
    }
}
