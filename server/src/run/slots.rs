//! Worker slots for workers started without a number: the replicas of
//! `docker compose up --scale worker=N` run one command line, so none can be
//! told its `--index`. Each such worker asks the learner for a slot
//! (`ts2c/<run>/slots/claim`); the learner grants the lowest slot whose share
//! is not stored yet and that no running worker holds. Every worker, numbered
//! or not, holds a zenoh liveliness token for its slot while it runs, so a
//! slot frees itself when its worker dies and a spare (or the restarted
//! container) takes it up with the rest of its share.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use prost::Message;
use ts2c_proto::v1 as pb;

use super::config::{TrainConfig, stored_from_slot};
use crate::error::{Result, ServiceError};
use crate::zenoh::Keys;
use crate::zenoh::pubsub::{PEER_WAIT, decode, subscribe_latest, transport};

/// How long a granted slot waits for its worker's token before it is free again
/// (a worker that died between the grant and its token).
pub const GRANT_HOLD: Duration = Duration::from_secs(10);

/// How often a spare worker (every slot taken) asks again.
pub const SPARE_RETRY: Duration = Duration::from_secs(2);

/// The learner's view of the slots: who holds each (tokens seen) and what it
/// granted that has no token yet.
#[derive(Debug)]
pub struct SlotLedger {
    /// Per slot: the holders whose liveliness tokens are up.
    live: Vec<BTreeSet<String>>,
    /// Per slot: a grant not yet followed by its token.
    granted: Vec<Option<(String, Instant)>>,
}

impl SlotLedger {
    /// The ledger of a run with `workers` slots, none held.
    pub fn new(workers: usize) -> Self {
        Self {
            live: vec![BTreeSet::new(); workers],
            granted: vec![None; workers],
        }
    }

    /// Notes that `holder`'s token for slot `index` came up (`alive`) or went away.
    pub fn token(&mut self, index: usize, holder: &str, alive: bool) {
        let (Some(live), Some(granted)) = (self.live.get_mut(index), self.granted.get_mut(index))
        else {
            tracing::warn!(
                index,
                holder,
                "a worker token for a slot the run does not have"
            );
            return;
        };
        if alive {
            if !live.is_empty() && !live.contains(holder) {
                tracing::warn!(
                    index,
                    holder,
                    others = ?live,
                    "two workers run as one slot: its share is stepped twice"
                );
            }
            live.insert(holder.to_string());
            if granted.as_ref().is_some_and(|(h, _)| h == holder) {
                *granted = None;
            }
        } else {
            live.remove(holder);
        }
    }

    /// The slot for `holder`: the one it holds or was granted, else the lowest
    /// slot that is neither `done` nor held (grants older than [`GRANT_HOLD`]
    /// without a token lapse); `None` when every slot is taken or done.
    pub fn claim(
        &mut self,
        holder: &str,
        done: impl Fn(usize) -> bool,
        now: Instant,
    ) -> Option<usize> {
        let held = |i: usize| {
            self.live[i].contains(holder)
                || self.granted[i].as_ref().is_some_and(|(h, _)| h == holder)
        };
        if let Some(i) = (0..self.live.len()).find(|&i| held(i)) {
            return Some(i);
        }
        let free = (0..self.live.len()).find(|&i| {
            let granted = self.granted[i]
                .as_ref()
                .is_some_and(|(_, at)| now.duration_since(*at) < GRANT_HOLD);
            self.live[i].is_empty() && !granted && !done(i)
        })?;
        self.granted[free] = Some((holder.to_string(), now));
        Some(free)
    }
}

/// Answers one claim from the ledger and the slots' stored steps.
pub(crate) async fn answer_claim(
    ledger: &mut SlotLedger,
    query: &zenoh::query::Query,
    stored_by_worker: &BTreeMap<String, u64>,
    cfg: &TrainConfig,
) {
    let claim = query
        .payload()
        .ok_or_else(|| ServiceError::InvalidArgument("a slot claim without a payload".into()))
        .and_then(|p| {
            pb::ClaimWorkerSlot::decode(&*p.to_bytes()).map_err(|e| {
                ServiceError::InvalidArgument(format!("ClaimWorkerSlot does not decode: {e}"))
            })
        })
        .and_then(|c| {
            crate::wire::check_worker_id(&c.holder)?;
            Ok(c)
        });
    let share = cfg.worker_steps();
    let sent = match claim {
        Ok(claim) => {
            let done = |i: usize| stored_from_slot(stored_by_worker, i) >= share;
            match ledger.claim(&claim.holder, done, Instant::now()) {
                Some(index) => {
                    tracing::info!(index, holder = %claim.holder, "worker slot granted");
                    let slot = pb::WorkerSlot {
                        index: u32::try_from(index).unwrap_or(u32::MAX),
                    };
                    query
                        .reply(query.key_expr().clone(), slot.encode_to_vec())
                        .await
                }
                None => {
                    let why = ServiceError::ResourceExhausted(format!(
                        "all {} worker slots are running or done",
                        cfg.workers
                    ));
                    query.reply_err(why.to_reply()).await
                }
            }
        }
        Err(e) => query.reply_err(e.to_reply()).await,
    };
    if let Err(e) = sent {
        tracing::debug!(error = %e, "slot claim reply not delivered");
    }
}

/// Asks the learner for a worker slot until it grants one: `None` when the
/// run finishes first (a spare that was never needed). Retries while no
/// learner answers (100 ms doubling to 2 s, at most [`PEER_WAIT`]) and, as a
/// spare, every [`SPARE_RETRY`] while every slot is taken.
///
/// # Errors
/// [`ServiceError::Unavailable`] when no learner answers within [`PEER_WAIT`];
/// [`ServiceError::Transport`] when the query cannot be sent.
pub async fn claim_slot(session: &zenoh::Session, cfg: &TrainConfig) -> Result<Option<usize>> {
    let keys = Keys::new(&cfg.name);
    let status = subscribe_latest(session, &keys.learner_status()).await?;
    let holder = session.zid().to_string();
    let claim = pb::ClaimWorkerSlot {
        holder: holder.clone(),
    }
    .encode_to_vec();
    let mut deadline = Instant::now() + PEER_WAIT;
    let mut wait = Duration::from_millis(100);
    let mut spare_since: Option<Instant> = None;
    loop {
        if let Ok(Some(sample)) = status.try_recv()
            && decode::<pb::LearnerStats>(&sample, "LearnerStats").is_ok_and(|s| s.finished)
        {
            return Ok(None);
        }
        let replies = session
            .get(keys.slot_claims())
            .payload(claim.clone())
            .timeout(Duration::from_secs(2))
            .await
            .map_err(transport("asking for a worker slot"))?;
        match replies.recv_async().await {
            Ok(reply) => match reply.result() {
                Ok(sample) => {
                    let slot = pb::WorkerSlot::decode(&*sample.payload().to_bytes())
                        .map_err(|e| ServiceError::Transport(format!("WorkerSlot: {e}")))?;
                    return Ok(Some(slot.index as usize));
                }
                Err(refused) => {
                    let why = ServiceError::from_reply(&String::from_utf8_lossy(
                        &refused.payload().to_bytes(),
                    ));
                    if !matches!(why, ServiceError::ResourceExhausted(_)) {
                        return Err(why);
                    }
                    if spare_since.is_none() {
                        tracing::info!(%why, "every worker slot is taken: waiting as a spare");
                        spare_since = Some(Instant::now());
                    }
                    // A learner answered: wait as long as the run goes on.
                    deadline = Instant::now() + PEER_WAIT;
                    tokio::time::sleep(SPARE_RETRY).await;
                }
            },
            Err(_) if Instant::now() < deadline => {
                tracing::debug!(retry_in = ?wait, "no learner hands out worker slots yet");
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(Duration::from_secs(2));
            }
            Err(_) => {
                return Err(ServiceError::Unavailable(format!(
                    "no learner answered on {} within {PEER_WAIT:?}",
                    keys.slot_claims()
                )));
            }
        }
    }
}

/// Declares the liveliness token of this process running as slot `index`: the
/// learner sees the slot held until the token is dropped or the process dies.
///
/// # Errors
/// [`ServiceError::Transport`] when the token cannot be declared.
pub async fn hold_slot(
    session: &zenoh::Session,
    cfg: &TrainConfig,
    index: usize,
) -> Result<zenoh::liveliness::LivelinessToken> {
    let key = Keys::new(&cfg.name).slot_token(index, &session.zid().to_string());
    session
        .liveliness()
        .declare_token(key)
        .await
        .map_err(transport("declaring the worker's slot token"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn claims_get_the_lowest_free_slot_and_keep_it() {
        let mut ledger = SlotLedger::new(3);
        let now = Instant::now();
        assert_eq!(ledger.claim("a", |_| false, now), Some(0));
        assert_eq!(ledger.claim("b", |_| false, now), Some(1));
        // Asking again (a lost reply) gets the same slot.
        assert_eq!(ledger.claim("a", |_| false, now), Some(0));
        ledger.token(0, "a", true);
        ledger.token(1, "b", true);
        assert_eq!(ledger.claim("c", |i| i == 2, now), None);
        assert_eq!(ledger.claim("c", |_| false, now), Some(2));
        assert_eq!(ledger.claim("d", |_| false, now), None);
    }

    #[test]
    fn a_dead_workers_slot_goes_to_the_next_claim_unless_its_share_is_in() {
        let mut ledger = SlotLedger::new(2);
        let now = Instant::now();
        ledger.token(0, "a", true);
        ledger.token(1, "b", true);
        assert_eq!(ledger.claim("c", |_| false, now), None);
        ledger.token(1, "b", false);
        assert_eq!(ledger.claim("c", |_| false, now), Some(1));
        ledger.token(0, "a", false);
        assert_eq!(ledger.claim("d", |i| i == 0, now), None);
    }

    #[test]
    fn a_grant_without_its_token_lapses() {
        let mut ledger = SlotLedger::new(1);
        let now = Instant::now();
        assert_eq!(ledger.claim("a", |_| false, now), Some(0));
        assert_eq!(ledger.claim("b", |_| false, now + GRANT_HOLD / 2), None);
        assert_eq!(ledger.claim("b", |_| false, now + GRANT_HOLD), Some(0));
        // Tokens for slots the run does not have are ignored.
        ledger.token(7, "x", true);
    }
}
