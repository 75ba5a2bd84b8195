//! The coordinator's HTTP API as the worker calls it: bearer auth, retries with backoff while
//! the coordinator is unreachable (re-reading the rendezvous, which moves on a restart), and
//! status codes mapped to [`CallError`]s (401 unauthorized, 409 stale lease). An `https://`
//! coordinator is reached with its certificate pinned (`x0_tls`): `RUN/tls/cert.pem`, or the
//! file given with the URL.

use crate::{Endpoint, WorkerConfig, exit};
use reqwest::StatusCode;
use serde::Serialize;
use serde::de::DeserializeOwned;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use x0_protocol::rundir::RunDir;
use x0_protocol::wire::API;

#[derive(Debug, thiserror::Error)]
pub(crate) enum CallError {
    #[error("the coordinator refused the token: check RUN/token or --token-file")]
    Unauthorized,
    #[error("stale lease")]
    Stale,
    #[error("coordinator answered {0}: {1}")]
    Status(StatusCode, String),
    #[error("coordinator unreachable: {0}")]
    Unreachable(String),
    #[error("the coordinator has finished: the queue is drained")]
    Finished,
    #[error(
        "{0}; check --tls-cert (or RUN/tls/cert.pem): it must be the certificate this run's coordinator serves"
    )]
    Untrusted(String),
}

impl CallError {
    /// The worker's exit code when this error ends it (logged here, `what` naming the call):
    /// a refused token or an untrusted certificate (3), a coordinator that stayed unreachable
    /// (4), one that has finished (0). `None` for what ends only the call (stale, a status).
    pub(crate) fn end(&self, what: &str) -> Option<i32> {
        let code = match self {
            CallError::Unauthorized | CallError::Untrusted(_) => exit::CONFIG,
            CallError::Unreachable(_) => exit::TRANSIENT,
            CallError::Finished => exit::OK,
            CallError::Stale | CallError::Status(..) => return None,
        };
        if code == exit::OK {
            tracing::info!("{self}; exiting");
        } else {
            tracing::error!("{what}: {self}");
        }
        Some(code)
    }
}

/// Where the coordinator is, and how to trust it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Location {
    pub(crate) url: String,
    pub(crate) token: String,
    /// The certificate an `https://` coordinator must present.
    pub(crate) pin: Option<PathBuf>,
    /// The rendezvous says the coordinator finished with the queue drained.
    pub(crate) finished: bool,
}

impl Location {
    /// The coordinator as the configuration names it, or as the run folder says now.
    pub(crate) fn find(cfg: &WorkerConfig) -> Result<Location, String> {
        match &cfg.endpoint {
            Endpoint::Url {
                url,
                token,
                tls_cert,
            } => Ok(Location {
                url: url.clone(),
                token: token.clone(),
                pin: tls_cert.clone(),
                finished: false,
            }),
            Endpoint::RunDir => {
                let run = RunDir::new(&cfg.run_dir);
                let token = run.read_token().map_err(|e| e.to_string())?;
                let r = run.read_rendezvous().map_err(|e| e.to_string())?;
                Ok(Location {
                    url: r.url,
                    token,
                    pin: Some(x0_tls::Identity::in_dir(&run.tls_dir()).cert),
                    finished: r.finished,
                })
            }
        }
    }

    /// The HTTP client for this location (90 s timeout per call).
    pub(crate) fn connect(self) -> Result<Connection, x0_tls::TlsError> {
        let http = x0_tls::http_client(
            &self.url,
            self.pin.as_deref(),
            Some(Duration::from_secs(90)),
        )?;
        Ok(Connection { at: self, http })
    }
}

/// A location and the HTTP client that reaches it.
pub(crate) struct Connection {
    pub(crate) at: Location,
    pub(crate) http: reqwest::Client,
}

pub(crate) struct Client {
    /// Where the coordinator is and how long to keep trying to reach it.
    pub(crate) cfg: WorkerConfig,
    /// The coordinator as last found, re-read from the run folder when it moves.
    pub(crate) conn: tokio::sync::RwLock<Connection>,
}

impl Client {
    pub(crate) fn new(cfg: &WorkerConfig, at: Location) -> Result<Client, x0_tls::TlsError> {
        Ok(Client {
            cfg: cfg.clone(),
            conn: tokio::sync::RwLock::new(at.connect()?),
        })
    }

    /// Read the location again; a moved coordinator gets a new HTTP client.
    async fn relocate(&self) {
        let Ok(at) = Location::find(&self.cfg) else {
            return;
        };
        if at == self.conn.read().await.at {
            return;
        }
        match at.connect() {
            Ok(c) => *self.conn.write().await = c,
            Err(e) => tracing::warn!("the coordinator moved, but: {e}"),
        }
    }

    /// POST (or GET with `body = None`), retrying connection failures until `connect_timeout`.
    pub(crate) async fn call<B: Serialize, R: DeserializeOwned>(
        &self,
        path: &str,
        body: Option<&B>,
    ) -> Result<Option<R>, CallError> {
        let start = Instant::now();
        let mut backoff =
            crate::backoff::Backoff::new(Duration::from_millis(100), Duration::from_secs(2));
        loop {
            let req = {
                let c = self.conn.read().await;
                let url = format!("{}{API}{path}", c.at.url);
                let req = match body {
                    Some(b) => c.http.post(url).json(b),
                    None => c.http.get(url),
                };
                req.bearer_auth(&c.at.token)
            };
            match req.send().await {
                Ok(resp) => {
                    let code = resp.status();
                    if code == StatusCode::UNAUTHORIZED {
                        return Err(CallError::Unauthorized);
                    }
                    if code == StatusCode::CONFLICT {
                        return Err(CallError::Stale);
                    }
                    if code == StatusCode::NO_CONTENT {
                        return Ok(None);
                    }
                    if !code.is_success() {
                        let text = resp.text().await.unwrap_or_default();
                        return Err(CallError::Status(code, text));
                    }
                    return resp
                        .json::<R>()
                        .await
                        .map(Some)
                        .map_err(|e| CallError::Status(code, e.to_string()));
                }
                Err(e) => {
                    if x0_tls::is_untrusted(&e) {
                        return Err(CallError::Untrusted(x0_tls::chain(&e)));
                    }
                    if start.elapsed() > self.cfg.connect_timeout {
                        return Err(CallError::Unreachable(x0_tls::chain(&e)));
                    }
                    tokio::time::sleep(backoff.next_delay()).await;
                    // The coordinator may have restarted elsewhere (or finished): read the
                    // rendezvous again.
                    self.relocate().await;
                    if self.conn.read().await.at.finished {
                        return Err(CallError::Finished);
                    }
                }
            }
        }
    }
}
