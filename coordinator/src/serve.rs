//! The coordinator's HTTP server, bounded: at most `max_connections` open connections (one
//! more is closed at once), and a connection that does not send a request's headers within
//! `header_timeout` is closed, so idle or half-sent sockets cannot pile up before auth (with
//! TLS, the handshake must end within that time too). On stop, every connection finishes its
//! request in flight and closes.

use axum::Router;
use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::sync::{Semaphore, watch};

/// What one coordinator accepts.
#[derive(Clone, Copy, Debug)]
pub struct ServerLimits {
    /// Open connections at once (workers keep one each for their long-polls).
    pub max_connections: usize,
    /// Time a client has to send a request's headers.
    pub header_timeout: Duration,
}

impl Default for ServerLimits {
    fn default() -> Self {
        ServerLimits {
            max_connections: 4096,
            header_timeout: Duration::from_secs(10),
        }
    }
}

/// Serve `app` on `listener` until `stop` turns true; over TLS when `tls` is given.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    mut stop: watch::Receiver<bool>,
    limits: ServerLimits,
    tls: Option<Arc<x0_tls::ServerConfig>>,
) {
    let acceptor = tls.map(x0_tls::acceptor);
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let mut conns = tokio::task::JoinSet::new();
    loop {
        let stream = tokio::select! {
            r = listener.accept() => match r {
                Ok((s, _)) => s,
                Err(e) => {
                    // Out of file descriptors and the like: wait, do not spin.
                    tracing::warn!("accept: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = async { let _ = stop.wait_for(|s| *s).await; } => break,
        };
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            tracing::warn!(
                max = limits.max_connections,
                "connection limit reached: closing a new connection"
            );
            continue;
        };
        let (app, stop, acceptor) = (app.clone(), stop.clone(), acceptor.clone());
        conns.spawn(async move {
            let _slot = slot;
            let Some(acceptor) = acceptor else {
                return connection(stream, app, stop, limits).await;
            };
            match tokio::time::timeout(limits.header_timeout, acceptor.accept(stream)).await {
                Ok(Ok(tls)) => connection(tls, app, stop, limits).await,
                Ok(Err(e)) => tracing::debug!("TLS handshake: {e}"),
                Err(_) => tracing::debug!("TLS handshake timed out"),
            }
        });
        // Reap the finished connections' tasks as we go.
        while conns.try_join_next().is_some() {}
    }
    while conns.join_next().await.is_some() {}
}

/// Serve HTTP/1.1 on one connection until the client closes it or the server stops.
async fn connection<S>(
    stream: S,
    app: Router,
    mut stop: watch::Receiver<bool>,
    limits: ServerLimits,
) where
    S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    let service = TowerToHyperService::new(app);
    let conn = http1::Builder::new()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout)
        .serve_connection(TokioIo::new(stream), service);
    tokio::pin!(conn);
    tokio::select! {
        _ = conn.as_mut() => {}
        _ = async { let _ = stop.wait_for(|s| *s).await; } => {
            conn.as_mut().graceful_shutdown();
            let _ = conn.await;
        }
    }
}
