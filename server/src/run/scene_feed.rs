//! Scenes for live viewers (`ts2c web`): after each step a worker publishes
//! env `e`'s scene and the arbiter's decision for it on
//! `ts2c/<run>/scene/<index>/<e>`, but only while a viewer holds a liveliness
//! token on `ts2c/<run>/watch/<index>/<e>/<viewer>`: unwatched, nothing is
//! built or sent. The road goes with the first message to a new viewer and
//! with the first of each episode. Payload: one JSON object (docs/web.md).

use std::collections::{BTreeMap, BTreeSet};

use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::{Sample, SampleKind};

use crate::error::Result;
use crate::roles::arbiter::{ArbiterDecision, DecideQuery};
use crate::roles::worker::Worker;
use crate::wire;
use crate::zenoh::Keys;
use crate::zenoh::pubsub::{put_bytes, transport};

/// One worker's feed of scenes to whoever watches its envs.
pub struct SceneFeed {
    keys: Keys,
    index: usize,
    tokens: Subscriber<FifoChannelHandler<Sample>>,
    /// Per env: the viewers watching it.
    watchers: BTreeMap<usize, BTreeSet<String>>,
    /// Per env: the next message carries the road.
    road_due: Vec<bool>,
    /// Per env: episodes begun, and steps into the current one.
    episodes: Vec<u64>,
    steps: Vec<u64>,
}

impl SceneFeed {
    /// Watches the viewers' tokens for worker `index`'s `num_envs` envs.
    ///
    /// # Errors
    /// [`crate::ServiceError::Transport`] when the subscriber cannot be declared.
    pub async fn start(
        session: &zenoh::Session,
        keys: &Keys,
        index: usize,
        num_envs: usize,
    ) -> Result<Self> {
        let tokens = session
            .liveliness()
            .declare_subscriber(keys.watch_tokens(index))
            .history(true)
            .await
            .map_err(transport("watching the scene viewers' tokens"))?;
        Ok(Self {
            keys: keys.clone(),
            index,
            tokens,
            watchers: BTreeMap::new(),
            road_due: vec![true; num_envs],
            episodes: vec![0; num_envs],
            steps: vec![0; num_envs],
        })
    }

    /// Takes in the viewers that came and went.
    fn poll_tokens(&mut self) {
        while let Ok(Some(token)) = self.tokens.try_recv() {
            let Some((index, env, viewer)) = self.keys.parse_watch_token(token.key_expr().as_str())
            else {
                continue;
            };
            if index != self.index || env >= self.road_due.len() {
                continue;
            }
            let viewers = self.watchers.entry(env).or_default();
            if token.kind() == SampleKind::Put {
                viewers.insert(viewer);
                self.road_due[env] = true;
            } else {
                viewers.remove(&viewer);
            }
        }
    }

    /// After a step: counts it, and publishes the watched envs' scenes with
    /// the decisions that drove them there. `ended` are the envs whose episode
    /// ended this step (they show the next one's first state).
    ///
    /// # Errors
    /// [`crate::ServiceError::Transport`] when a put is refused.
    pub async fn publish(
        &mut self,
        session: &zenoh::Session,
        worker: &Worker,
        query: &DecideQuery,
        decisions: &[ArbiterDecision],
        thresholds: Option<(f64, f64)>,
        ended: &[usize],
    ) -> Result<()> {
        self.poll_tokens();
        for (e, steps) in self.steps.iter_mut().enumerate() {
            *steps += 1;
            if ended.contains(&e) {
                *steps = 0;
                self.episodes[e] += 1;
                self.road_due[e] = true;
            }
        }
        let ad = query.student_action.len() / query.batch.max(1);
        let watched: Vec<usize> = self
            .watchers
            .iter()
            .filter(|(_, v)| !v.is_empty())
            .map(|(e, _)| *e)
            .collect();
        for e in watched {
            let Some(d) = decisions.get(e) else { continue };
            let mut m = worker.env_view(e, self.road_due[e]);
            self.road_due[e] = false;
            m.insert("type".into(), "scene".into());
            m.insert("worker".into(), self.index.into());
            m.insert("env".into(), e.into());
            m.insert("step".into(), self.steps[e].into());
            m.insert("episode".into(), self.episodes[e].into());
            m.insert(
                "decision".into(),
                serde_json::json!({
                    "takeover": d.decision.takeover,
                    "branch": wire::decide::reason(d),
                    "gap": d.decision.mean_dq,
                    "eps1": thresholds.map(|t| t.0),
                    "variance": d.decision.q_student_var,
                    "eps2": thresholds.map(|t| t.1),
                    "student_action": query.student_action.get(e * ad..(e + 1) * ad),
                    "teacher_action": d.teacher_action,
                    "human": d.human,
                    "action": d.action,
                }),
            );
            let bytes = serde_json::to_vec(&m).unwrap_or_default();
            put_bytes(session, &self.keys.scene(self.index, e), bytes.into()).await?;
        }
        Ok(())
    }
}
