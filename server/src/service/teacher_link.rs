//! The slot an external teacher answers through: a process that dials in
//! (over gRPC `Teacher.Connect`, so it works from behind NAT) receives states
//! and answers actions within a deadline. When it is late, answers badly or is
//! gone, the arbiter falls back and this link counts it.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{mpsc, oneshot};

/// Queries that may wait for one teacher's stream.
pub(crate) const QUERY_DEPTH: usize = 16;

/// One question to the connected teacher: actions for `batch` observations.
#[derive(Clone, Debug, PartialEq)]
pub struct TeacherAsk {
    /// Names the answer.
    pub query_id: u64,
    /// `[batch, obs_dim]`.
    pub obs: Vec<f32>,
    /// States in the query.
    pub batch: usize,
    /// The answer must arrive within this.
    pub deadline: Duration,
    /// The worker (or env session) whose states these are.
    pub worker_id: String,
    /// Per state, its env within that worker.
    pub env_ids: Vec<u32>,
}

/// A teacher's answer: an action per state, or none where it abstains.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TeacherAnswer {
    /// `[batch, act_dim]`; where it abstains, any finite values.
    pub action: Vec<f32>,
    /// Empty (it answers every state), or per state whether it abstains.
    pub abstain: Vec<bool>,
    /// The actions are a person's (they drive warmup without noise).
    pub human: bool,
    /// Empty, or per state: the teacher takes it over whatever the rule says.
    pub takeover: Vec<bool>,
}

impl TeacherAnswer {
    /// The answer a `Teacher.Connect` reply carries.
    pub fn from_reply(reply: ts2c_proto::v1::TeacherReply) -> Self {
        Self {
            action: reply.action,
            abstain: reply.abstain,
            human: reply.human,
            takeover: reply.takeover,
        }
    }

    /// Whether it answers state `i`.
    pub fn answers(&self, i: usize) -> bool {
        !self.abstain.get(i).copied().unwrap_or(false)
    }
}

/// What the external teacher did, as counted so far.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct TeacherCounters {
    /// Queries answered in time.
    pub answered: u64,
    /// Queries not answered within the deadline.
    pub late: u64,
    /// Queries asked while no teacher was connected (or its queue was full).
    pub absent: u64,
    /// Answers of the wrong size or with non-finite or out-of-range values.
    pub invalid: u64,
    /// Connections accepted.
    pub connections: u64,
}

/// The live counters behind [`TeacherCounters`].
#[derive(Debug, Default)]
struct Tally {
    /// Queries answered in time.
    pub answered: AtomicU64,
    /// Queries not answered within the deadline.
    pub late: AtomicU64,
    /// Queries asked while no teacher was connected (or its queue was full).
    pub absent: AtomicU64,
    /// Answers of the wrong size or with non-finite or out-of-range values.
    pub invalid: AtomicU64,
    /// Connections accepted.
    pub connections: AtomicU64,
}

struct Connection {
    id: u64,
    queries: mpsc::Sender<TeacherAsk>,
    pending: HashMap<u64, oneshot::Sender<TeacherAnswer>>,
}

/// The slot an external teacher connects into; shared by the gRPC service and the arbiter.
#[derive(Clone, Default)]
pub struct TeacherLink {
    current: Arc<Mutex<Option<Connection>>>,
    next_id: Arc<AtomicU64>,
    tally: Arc<Tally>,
}

impl TeacherLink {
    /// The counters so far.
    pub fn counters(&self) -> TeacherCounters {
        let t = &self.tally;
        let load = |c: &AtomicU64| c.load(Ordering::Relaxed);
        TeacherCounters {
            answered: load(&t.answered),
            late: load(&t.late),
            absent: load(&t.absent),
            invalid: load(&t.invalid),
            connections: load(&t.connections),
        }
    }

    /// Whether a teacher is connected now.
    pub fn connected(&self) -> bool {
        self.current.lock().map(|c| c.is_some()).unwrap_or(false)
    }

    /// Asks the connected teacher for `[batch, act_dim]` actions for the
    /// states of `ask` (its id and deadline are set here); `None` when it is
    /// absent, late or answers badly.
    ///
    /// # Cancel safety
    /// Cancelling abandons the query; a late answer is discarded.
    pub async fn ask(&self, mut ask: TeacherAsk, act_dim: usize) -> Option<TeacherAnswer> {
        let query_id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let (batch, deadline) = (ask.batch, ask.deadline);
        ask.query_id = query_id;
        let Some(rx) = self.send(ask) else {
            self.tally.absent.fetch_add(1, Ordering::Relaxed);
            return None;
        };
        match tokio::time::timeout(deadline, rx).await {
            Ok(Ok(answer)) => {
                if valid_answer(&answer, batch, act_dim) {
                    self.tally.answered.fetch_add(1, Ordering::Relaxed);
                    Some(answer)
                } else {
                    self.tally.invalid.fetch_add(1, Ordering::Relaxed);
                    None
                }
            }
            Ok(Err(_)) => {
                // The connection went away with the query pending.
                self.tally.absent.fetch_add(1, Ordering::Relaxed);
                None
            }
            Err(_) => {
                self.tally.late.fetch_add(1, Ordering::Relaxed);
                if let Ok(mut guard) = self.current.lock()
                    && let Some(conn) = guard.as_mut()
                {
                    conn.pending.remove(&query_id);
                }
                None
            }
        }
    }

    /// Queues `ask` on the connected teacher's stream; the receiver gets its
    /// answer. `None` when no teacher is connected or its queue is full.
    fn send(&self, ask: TeacherAsk) -> Option<oneshot::Receiver<TeacherAnswer>> {
        let mut guard = self.current.lock().ok()?;
        let conn = guard.as_mut()?;
        let (tx, rx) = oneshot::channel();
        let query_id = ask.query_id;
        conn.queries.try_send(ask).ok()?;
        conn.pending.insert(query_id, tx);
        Some(rx)
    }

    /// Makes the teacher behind `queries` the connected one (it replaces any
    /// other, whose pending queries fall back); returns its connection id.
    pub fn attach(&self, queries: mpsc::Sender<TeacherAsk>) -> u64 {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut guard) = self.current.lock() {
            // A new teacher replaces the old one; the old stream's pending queries fall back.
            *guard = Some(Connection {
                id,
                queries,
                pending: HashMap::new(),
            });
        }
        self.tally.connections.fetch_add(1, Ordering::Relaxed);
        id
    }

    /// Hands connection `conn_id`'s answer to query `query_id` to whoever waits for it.
    pub fn deliver(&self, conn_id: u64, query_id: u64, answer: TeacherAnswer) {
        if let Ok(mut guard) = self.current.lock()
            && let Some(conn) = guard.as_mut().filter(|c| c.id == conn_id)
            && let Some(waiter) = conn.pending.remove(&query_id)
        {
            let _ = waiter.send(answer);
        }
    }

    /// Forgets connection `conn_id` (its stream ended); later queries fall back.
    pub fn detach(&self, conn_id: u64) {
        if let Ok(mut guard) = self.current.lock()
            && guard.as_ref().is_some_and(|c| c.id == conn_id)
        {
            *guard = None;
        }
    }
}

/// Whether a teacher's answer can drive: `batch * act_dim` actions, finite
/// and in [-1, 1] where it answers, and an abstention per state or none.
pub(crate) fn valid_answer(answer: &TeacherAnswer, batch: usize, act_dim: usize) -> bool {
    let shaped = answer.action.len() == batch * act_dim
        && (answer.abstain.is_empty() || answer.abstain.len() == batch)
        && (answer.takeover.is_empty() || answer.takeover.len() == batch);
    shaped
        && answer
            .action
            .chunks(act_dim.max(1))
            .enumerate()
            .filter(|(i, _)| answer.answers(*i))
            .all(|(_, a)| a.iter().all(|x| x.is_finite() && x.abs() <= 1.0))
}
