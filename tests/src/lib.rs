//! Helpers for ts2c's integration tests: in-process servers on loopback ports.
//!
//! Everything here binds 127.0.0.1 with port 0, so tests run in parallel and
//! never reach another address.

use std::net::SocketAddr;
use std::time::Duration;

use tokio::sync::oneshot;
use ts2c_server::arbiter::{Arbiter, ArbiterConfig};
use ts2c_server::service::ArbiterHandle;

/// An arbiter served over gRPC in this process; dropping it shuts the server down.
pub struct ArbiterServerGuard {
    /// Where it listens.
    pub addr: SocketAddr,
    /// The service handle (for counters).
    pub handle: ArbiterHandle,
    stop: Option<oneshot::Sender<()>>,
}

impl Drop for ArbiterServerGuard {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

/// Starts an arbiter for `config` on 127.0.0.1 (any free port).
pub async fn start_arbiter(config: ArbiterConfig) -> ArbiterServerGuard {
    let arbiter = Arbiter::new(config, None).expect("arbiter config");
    let handle = ArbiterHandle::spawn(arbiter, Duration::from_secs(5));
    let (listener, addr) = ts2c_server::grpc::bind(([127, 0, 0, 1], 0).into())
        .await
        .expect("bind loopback");
    let (stop, stopped) = oneshot::channel::<()>();
    let served = handle.clone();
    tokio::spawn(async move {
        let _ = ts2c_server::grpc::serve_arbiter(served, listener, async {
            let _ = stopped.await;
        })
        .await;
    });
    ArbiterServerGuard {
        addr,
        handle,
        stop: Some(stop),
    }
}

/// A learner served over gRPC in this process.
pub async fn start_learner(
    config: ts2c_server::learner::LearnerConfig,
) -> (
    SocketAddr,
    ts2c_server::learner_service::LearnerHandle,
    oneshot::Sender<()>,
) {
    let learner = ts2c_server::learner::Learner::new(config).expect("learner config");
    let handle =
        ts2c_server::learner_service::LearnerHandle::spawn(learner, Duration::from_secs(30));
    let (listener, addr) = ts2c_server::grpc::bind(([127, 0, 0, 1], 0).into())
        .await
        .expect("bind loopback");
    let (stop, stopped) = oneshot::channel::<()>();
    let services = ts2c_server::grpc::Services {
        learner: Some(handle.clone()),
        ..Default::default()
    };
    tokio::spawn(async move {
        let _ = ts2c_server::grpc::serve(services, listener, async {
            let _ = stopped.await;
        })
        .await;
    });
    (addr, handle, stop)
}

/// A gRPC channel to `addr`.
pub async fn channel(addr: SocketAddr) -> tonic::transport::Channel {
    tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .expect("endpoint")
        .connect_timeout(Duration::from_secs(5))
        .connect()
        .await
        .expect("connect to in-process server")
}
