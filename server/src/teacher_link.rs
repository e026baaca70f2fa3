//! External teachers: a process that dials in over `Teacher.Connect` (so it
//! works from behind NAT), receives states and answers actions within a
//! deadline. When it is late, answers badly or is gone, the arbiter falls back
//! and counts it.

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{mpsc, oneshot};
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use ts2c_proto::v1 as pb;

/// Queries that may wait for one teacher's stream.
const QUERY_DEPTH: usize = 16;

/// Counters of the external teacher.
#[derive(Debug, Default)]
pub struct TeacherCounters {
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
    queries: mpsc::Sender<Result<pb::TeacherQuery, Status>>,
    pending: HashMap<u64, oneshot::Sender<Vec<f32>>>,
}

/// The slot an external teacher connects into; shared by the gRPC service and the arbiter.
#[derive(Clone, Default)]
pub struct TeacherLink {
    current: Arc<Mutex<Option<Connection>>>,
    next_id: Arc<AtomicU64>,
    /// Counters.
    pub counters: Arc<TeacherCounters>,
}

impl TeacherLink {
    /// Whether a teacher is connected now.
    pub fn connected(&self) -> bool {
        self.current.lock().map(|c| c.is_some()).unwrap_or(false)
    }

    /// Asks the connected teacher for `[batch, act_dim]` actions for `[batch, obs_dim]`
    /// observations; `None` when it is absent, late or answers badly.
    ///
    /// # Cancel safety
    /// Cancelling abandons the query; a late answer is discarded.
    pub async fn ask(
        &self,
        obs: &[f32],
        batch: usize,
        act_dim: usize,
        deadline: Duration,
    ) -> Option<Vec<f32>> {
        let query_id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let (tx, rx) = oneshot::channel();
        let sent = {
            let Ok(mut guard) = self.current.lock() else {
                return None;
            };
            match guard.as_mut() {
                Some(conn) => {
                    let q = pb::TeacherQuery {
                        query_id,
                        obs: obs.to_vec(),
                        batch: batch as u32,
                        obs_dim: (obs.len() / batch.max(1)) as u32,
                        deadline_ms: deadline.as_millis() as u32,
                    };
                    let ok = conn.queries.try_send(Ok(q)).is_ok();
                    if ok {
                        conn.pending.insert(query_id, tx);
                    }
                    ok
                }
                None => false,
            }
        };
        if !sent {
            self.counters.absent.fetch_add(1, Ordering::Relaxed);
            return None;
        }
        match tokio::time::timeout(deadline, rx).await {
            Ok(Ok(action)) => {
                let valid = action.len() == batch * act_dim
                    && action.iter().all(|a| a.is_finite() && a.abs() <= 1.0);
                if valid {
                    self.counters.answered.fetch_add(1, Ordering::Relaxed);
                    Some(action)
                } else {
                    self.counters.invalid.fetch_add(1, Ordering::Relaxed);
                    None
                }
            }
            Ok(Err(_)) => {
                // The connection went away with the query pending.
                self.counters.absent.fetch_add(1, Ordering::Relaxed);
                None
            }
            Err(_) => {
                self.counters.late.fetch_add(1, Ordering::Relaxed);
                if let Ok(mut guard) = self.current.lock()
                    && let Some(conn) = guard.as_mut()
                {
                    conn.pending.remove(&query_id);
                }
                None
            }
        }
    }

    fn attach(&self, queries: mpsc::Sender<Result<pb::TeacherQuery, Status>>) -> u64 {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut guard) = self.current.lock() {
            // A new teacher replaces the old one; the old stream's pending queries fall back.
            *guard = Some(Connection {
                id,
                queries,
                pending: HashMap::new(),
            });
        }
        self.counters.connections.fetch_add(1, Ordering::Relaxed);
        id
    }

    fn deliver(&self, conn_id: u64, reply: pb::TeacherReply) {
        if let Ok(mut guard) = self.current.lock()
            && let Some(conn) = guard.as_mut().filter(|c| c.id == conn_id)
            && let Some(waiter) = conn.pending.remove(&reply.query_id)
        {
            let _ = waiter.send(reply.action);
        }
    }

    fn detach(&self, conn_id: u64) {
        if let Ok(mut guard) = self.current.lock()
            && guard.as_ref().is_some_and(|c| c.id == conn_id)
        {
            *guard = None;
        }
    }
}

/// The `ts2c.v1.Teacher` service.
pub struct TeacherGrpc {
    link: TeacherLink,
}

impl TeacherGrpc {
    /// The service over `link`.
    pub fn new(link: TeacherLink) -> Self {
        Self { link }
    }
}

type QueryStream = Pin<Box<dyn Stream<Item = Result<pb::TeacherQuery, Status>> + Send>>;

#[tonic::async_trait]
impl ts2c_proto::v1::teacher_server::Teacher for TeacherGrpc {
    type ConnectStream = QueryStream;

    async fn connect(
        &self,
        request: Request<Streaming<pb::TeacherReply>>,
    ) -> Result<Response<QueryStream>, Status> {
        let mut replies = request.into_inner();
        let (tx, rx) = mpsc::channel(QUERY_DEPTH);
        let link = self.link.clone();
        let conn_id = link.attach(tx);
        tracing::info!(conn_id, "external teacher connected");
        tokio::spawn(async move {
            while let Some(reply) = replies.next().await {
                match reply {
                    Ok(reply) if !reply.name.is_empty() && reply.action.is_empty() => {
                        tracing::info!(conn_id, name = %reply.name, "external teacher introduced itself");
                    }
                    Ok(reply) => link.deliver(conn_id, reply),
                    Err(status) => {
                        tracing::info!(conn_id, %status, "external teacher stream failed");
                        break;
                    }
                }
            }
            link.detach(conn_id);
            tracing::info!(conn_id, "external teacher gone; the fallback drives");
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }
}
