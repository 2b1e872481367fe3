//! The shutdown signal: SIGINT or SIGTERM starts a graceful shutdown; a second one exits the process at once.
//! Handlers are installed before anything else starts, so a signal during start-up is never the default
//! "terminate now".

use tokio::signal::unix::{Signal, SignalKind, signal};

/// SIGINT and SIGTERM handlers.
pub struct Signals {
    interrupt: Signal,
    terminate: Signal,
}

impl Signals {
    /// Installs the handlers.
    pub fn install() -> std::io::Result<Self> {
        Ok(Self { interrupt: signal(SignalKind::interrupt())?, terminate: signal(SignalKind::terminate())? })
    }

    async fn recv(&mut self) {
        tokio::select! { _ = self.interrupt.recv() => {}, _ = self.terminate.recv() => {} }
    }

    /// Waits for the next signal (used while starting up, before [`Signals::first`] takes over).
    pub async fn next(&mut self) {
        self.recv().await;
    }

    /// Waits for the first signal, then leaves a task that exits at once (status 130) on the next one.
    pub async fn first(mut self) {
        self.recv().await;
        tracing::info!("shutdown signal received; a second signal exits at once");
        tokio::spawn(async move {
            self.recv().await;
            tracing::warn!("second signal: exiting now");
            std::process::exit(130);
        });
    }
}
