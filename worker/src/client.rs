//! The coordinator's HTTP API as the worker calls it: bearer auth, retries with backoff while
//! the coordinator is unreachable (re-reading the rendezvous, which moves on a restart), and
//! status codes mapped to [`CallError`]s (401 unauthorized, 409 stale lease).

use crate::{Endpoint, WorkerConfig};
use reqwest::StatusCode;
use serde::Serialize;
use serde::de::DeserializeOwned;
use std::time::{Duration, Instant};
use x0_protocol::rundir::RunDir;
use x0_protocol::wire::API;

#[derive(Debug, thiserror::Error)]
pub(crate) enum CallError {
    #[error("unauthorized: the coordinator refused the token")]
    Unauthorized,
    #[error("stale lease")]
    Stale,
    #[error("coordinator answered {0}: {1}")]
    Status(StatusCode, String),
    #[error("coordinator unreachable: {0}")]
    Unreachable(String),
}

pub(crate) struct Client {
    /// The HTTP client (90 s timeout per call).
    pub(crate) http: reqwest::Client,
    /// Where the coordinator is and how long to keep trying to reach it.
    pub(crate) cfg: WorkerConfig,
    /// The coordinator's URL and token, re-read from the run folder when it moves.
    pub(crate) url: tokio::sync::RwLock<(String, String)>,
}

impl Client {
    pub(crate) async fn locate(cfg: &WorkerConfig) -> Result<(String, String), String> {
        match &cfg.endpoint {
            Endpoint::Url { url, token } => Ok((url.clone(), token.clone())),
            Endpoint::RunDir => {
                let run = RunDir::new(&cfg.run_dir);
                let token = run.read_token().map_err(|e| e.to_string())?;
                let r = run.read_rendezvous().map_err(|e| e.to_string())?;
                Ok((r.url, token))
            }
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
            let (url, token) = self.url.read().await.clone();
            let req = match body {
                Some(b) => self.http.post(format!("{url}{API}{path}")).json(b),
                None => self.http.get(format!("{url}{API}{path}")),
            };
            match req.bearer_auth(&token).send().await {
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
                    if start.elapsed() > self.cfg.connect_timeout {
                        return Err(CallError::Unreachable(e.to_string()));
                    }
                    tokio::time::sleep(backoff.next_delay()).await;
                    // The coordinator may have restarted elsewhere: read the rendezvous again.
                    if let Ok(loc) = Self::locate(&self.cfg).await {
                        *self.url.write().await = loc;
                    }
                }
            }
        }
    }
}
