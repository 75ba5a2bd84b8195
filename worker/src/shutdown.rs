//! The drain signal, as one value passed down to whatever must stop: a [`Shutdown`] is
//! triggered once (by the future given to [`crate::run`], typically the process's signals) and
//! every clone sees it, both by polling ([`Shutdown::is_requested`]) and by waiting
//! ([`Shutdown::requested`]).

use std::future::Future;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use tokio::sync::Notify;

/// A drain request shared by the worker loop, the running attempt and its job.
#[derive(Clone, Debug, Default)]
pub struct Shutdown {
    /// Set once a drain is requested; never cleared.
    requested: Arc<AtomicBool>,
    /// Wakes the tasks waiting in [`Shutdown::requested`].
    notify: Arc<Notify>,
}

impl Shutdown {
    pub fn new() -> Self {
        Self::default()
    }

    /// Request the drain (idempotent).
    pub fn trigger(&self) {
        self.requested.store(true, Ordering::SeqCst);
        self.notify.notify_waiters();
    }

    pub fn is_requested(&self) -> bool {
        self.requested.load(Ordering::SeqCst)
    }

    /// Resolves once the drain is requested (at once if it already was).
    pub async fn requested(&self) {
        loop {
            let notified = self.notify.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            if self.is_requested() {
                return;
            }
            notified.await;
        }
    }

    /// Trigger when `signal` resolves (a task on the current runtime).
    pub fn trigger_on(&self, signal: impl Future<Output = ()> + Send + 'static) {
        let me = self.clone();
        tokio::spawn(async move {
            signal.await;
            me.trigger();
        });
    }
}

/// Resolves at the first SIGTERM, SIGINT or SIGUSR1 (Slurm's warning before the time limit).
/// The handlers are installed when this is called, so call it inside the runtime before the
/// worker starts; a signal that cannot be watched is logged, and the others still are.
pub fn drain_signals() -> impl Future<Output = ()> + Send + 'static {
    use tokio::signal::unix::{Signal, SignalKind, signal};
    let install = |kind: SignalKind| match signal(kind) {
        Ok(s) => Some(s),
        Err(e) => {
            tracing::error!("cannot install a signal handler: {e}");
            None
        }
    };
    let mut term = install(SignalKind::terminate());
    let mut int = install(SignalKind::interrupt());
    let mut usr1 = install(SignalKind::user_defined1());
    async fn recv(s: &mut Option<Signal>) {
        match s {
            Some(s) => {
                s.recv().await;
            }
            None => std::future::pending().await,
        }
    }
    async move {
        tokio::select! {
            _ = recv(&mut term) => {}
            _ = recv(&mut int) => {}
            _ = recv(&mut usr1) => {}
        }
        tracing::warn!("drain requested by signal");
    }
}
