//! One stop signal for every task of a process: the roles' loops, gRPC servers
//! and background tasks wait on clones of [`Stop`]; one [`StopTrigger`] fires it.

use tokio::sync::watch;

/// Fires the stop signal.
pub struct StopTrigger(watch::Sender<bool>);

/// A clone per waiting task; resolves once the trigger fires (or is dropped).
#[derive(Clone)]
pub struct Stop(watch::Receiver<bool>);

/// A fresh signal, not yet fired.
pub fn stop_signal() -> (StopTrigger, Stop) {
    let (tx, rx) = watch::channel(false);
    (StopTrigger(tx), Stop(rx))
}

impl StopTrigger {
    /// Tells every waiting task to stop.
    pub fn stop(&self) {
        let _ = self.0.send(true);
    }
}

impl Stop {
    /// Resolves when the signal fires or its trigger is gone.
    pub async fn wait(mut self) {
        let _ = self.0.wait_for(|stop| *stop).await;
    }
}
