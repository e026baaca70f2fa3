//! All of a run's zenoh keys, in one place (payloads are `ts2c.v1` messages):
//!
//! | key | who puts / answers | payload |
//! |---|---|---|
//! | `ts2c/<run>/decide` | arbiter (queryable) | `DecideRequest` -> `DecideResponse` |
//! | `ts2c/<run>/transitions` | workers, remote env sessions | `PushTransitionsRequest` (named, numbered batches) |
//! | `ts2c/<run>/acks/<worker>` | learner | `TransitionsAck` |
//! | `ts2c/<run>/stored` | learner: what it stored, from any path; the arbiter's ensemble learns from it | `PushTransitionsRequest` |
//! | `ts2c/<run>/policy` | learner (put on each new version, and queryable) | `Policy` |
//! | `ts2c/<run>/metrics` | workers, remote env sessions, recorder | `Metrics` |
//! | `ts2c/<run>/status/learner` | learner, every 100 ms | `LearnerStats` |
//! | `ts2c/<run>/eval` | recorder of a remote task: the evaluation it waits for | `EvalDue` |
//! | `ts2c/<run>/slots/claim` | learner (queryable): a free worker slot | `ClaimWorkerSlot` -> `WorkerSlot` |
//! | `ts2c/<run>/slots/live/<index>/<holder>` | each worker (liveliness token) while it runs as slot `index` | none |
//! | `ts2c/<run>/watch/<index>/<env>/<viewer>` | a live viewer (liveliness token) while it watches that env | none |
//! | `ts2c/<run>/scene/<index>/<env>` | worker `index`, each step, only while watched | JSON scene (docs/web.md) |

/// The zenoh keys of one run.
#[derive(Clone, Debug)]
pub struct Keys {
    run: String,
}

impl Keys {
    /// The keys of run `run`.
    pub fn new(run: &str) -> Self {
        Self { run: run.into() }
    }
    /// The run these keys belong to.
    pub fn run(&self) -> &str {
        &self.run
    }
    /// The arbiter's decide queryable.
    pub fn decide(&self) -> String {
        format!("ts2c/{}/decide", self.run)
    }
    /// Transitions published by workers.
    pub fn transitions(&self) -> String {
        format!("ts2c/{}/transitions", self.run)
    }
    /// The learner's acks to `worker`.
    pub fn acks(&self, worker: &str) -> String {
        format!("ts2c/{}/acks/{worker}", self.run)
    }
    /// Transitions the learner stored (from workers or gRPC), for the arbiter's ensemble.
    pub fn stored(&self) -> String {
        format!("ts2c/{}/stored", self.run)
    }
    /// Policy versions (put) and the current policy (queryable).
    pub fn policy(&self) -> String {
        format!("ts2c/{}/policy", self.run)
    }
    /// Episodes, worker counters and evaluations.
    pub fn metrics(&self) -> String {
        format!("ts2c/{}/metrics", self.run)
    }
    /// The learner's status.
    pub fn learner_status(&self) -> String {
        format!("ts2c/{}/status/learner", self.run)
    }
    /// The evaluation a remote task's recorder waits for from the env sessions.
    pub fn eval(&self) -> String {
        format!("ts2c/{}/eval", self.run)
    }
    /// The learner's queryable handing out worker slots.
    pub fn slot_claims(&self) -> String {
        format!("ts2c/{}/slots/claim", self.run)
    }
    /// Every worker's liveliness token.
    pub fn slot_tokens(&self) -> String {
        format!("ts2c/{}/slots/live/**", self.run)
    }
    /// The liveliness token of `holder` running as worker slot `index`.
    pub fn slot_token(&self, index: usize, holder: &str) -> String {
        format!("ts2c/{}/slots/live/{index}/{holder}", self.run)
    }
    /// The viewers' tokens on worker `index`'s envs.
    pub fn watch_tokens(&self, index: usize) -> String {
        format!("ts2c/{}/watch/{index}/**", self.run)
    }
    /// The token of `viewer` watching env `env` of worker `index`.
    pub fn watch_token(&self, index: usize, env: usize, viewer: &str) -> String {
        format!("ts2c/{}/watch/{index}/{env}/{viewer}", self.run)
    }
    /// Worker, env and viewer of a [`Keys::watch_token`] key, if it is one of this run's.
    pub fn parse_watch_token(&self, key: &str) -> Option<(usize, usize, String)> {
        let rest = key.strip_prefix(&format!("ts2c/{}/watch/", self.run))?;
        let mut parts = rest.splitn(3, '/');
        let index = parts.next()?.parse().ok()?;
        let env = parts.next()?.parse().ok()?;
        Some((index, env, parts.next()?.to_string()))
    }
    /// The scenes of env `env` of worker `index`, for its viewers.
    pub fn scene(&self, index: usize, env: usize) -> String {
        format!("ts2c/{}/scene/{index}/{env}", self.run)
    }
    /// The slot index and holder of a [`Keys::slot_token`] key, if it is one of this run's.
    pub fn parse_slot_token(&self, key: &str) -> Option<(usize, String)> {
        let rest = key.strip_prefix(&format!("ts2c/{}/slots/live/", self.run))?;
        let (index, holder) = rest.split_once('/')?;
        Some((index.parse().ok()?, holder.to_string()))
    }
}
