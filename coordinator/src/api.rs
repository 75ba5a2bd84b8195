//! The HTTP layer: routes, bearer-token auth, JSON errors, long-poll, Prometheus metrics.
//! State changes all go through [`crate::db::Db`].

use crate::db::{Db, DbError, LeaseOutcome, job_dir};
use axum::extract::rejection::JsonRejection;
use axum::extract::{Request, State};
use axum::http::{StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tokio::sync::Notify;
use x0_protocol::rundir::constant_time_eq;
use x0_protocol::wire::*;

const LATENCY_BUCKETS_MS: [f64; 10] =
    [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0];

/// Upper bounds (s) of the job-duration histogram: a compute job's milliseconds to an onboarding
/// of an hour and more.
const DURATION_BUCKETS_S: [f64; 12] = [
    0.1, 0.5, 1.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0,
];

/// One histogram: counts per bucket (not cumulative), the sum and the count.
#[derive(Default)]
struct Histogram {
    buckets: [u64; DURATION_BUCKETS_S.len()],
    sum: f64,
    count: u64,
}

impl Histogram {
    fn observe(&mut self, x: f64) {
        if let Some(i) = DURATION_BUCKETS_S.iter().position(|b| x <= *b) {
            self.buckets[i] += 1;
        }
        self.sum += x;
        self.count += 1;
    }

    /// Prometheus text lines of `name{labels,le=...}`.
    fn render(&self, name: &str, labels: &str, out: &mut String) {
        let mut cum = 0;
        for (b, n) in DURATION_BUCKETS_S.iter().zip(self.buckets) {
            cum += n;
            out.push_str(&format!("{name}_bucket{{{labels},le=\"{b}\"}} {cum}\n"));
        }
        out.push_str(&format!(
            "{name}_bucket{{{labels},le=\"+Inf\"}} {}\n",
            self.count
        ));
        out.push_str(&format!("{name}_sum{{{labels}}} {}\n", self.sum));
        out.push_str(&format!("{name}_count{{{labels}}} {}\n", self.count));
    }
}

#[derive(Default)]
pub struct Metrics {
    leases: AtomicU64,
    /// Lease queries run (one per `/lease` call, one more per wake-up of a long-poll).
    lease_queries: AtomicU64,
    lease_buckets: [AtomicU64; 10],
    lease_sum_us: AtomicU64,
    completions: AtomicU64,
    stale: AtomicU64,
    unauthorized: AtomicU64,
    /// Lease-to-completion time of done attempts, per job kind.
    durations: std::sync::Mutex<std::collections::BTreeMap<String, Histogram>>,
    /// Failed attempts reported by workers, per error class (in `ErrorClass::ALL`'s order).
    failures: [AtomicU64; x0_protocol::job::ErrorClass::ALL.len()],
}

pub struct AppState {
    pub db: Db,
    pub token: String,
    pub run_dir: PathBuf,
    /// Wakes one pending long-poll per job that became available (completion, failure,
    /// release, retry, expiry); a long-poll that gets a job wakes the next, so a burst of
    /// available jobs reaches as many waiters, and one job wakes one waiter, not all.
    pub notify: Notify,
    pub metrics: Metrics,
    pub heartbeat_ms: u64,
    /// job id → (kind, key, when leased) of leased jobs: the attempt's folder without a query,
    /// and the job-duration histogram.
    pub jobs: std::sync::Mutex<std::collections::HashMap<i64, (String, String, Instant)>>,
    /// A second, read-only bearer token that `/metrics` (and nothing else) accepts, for a
    /// Prometheus scrape that must not hold the run's token.
    pub metrics_token: Option<String>,
    /// Turns true when the coordinator stops: pending long-polls answer at once, so that the
    /// graceful shutdown (and its final snapshot) does not wait out their 60 s.
    pub stopping: tokio::sync::watch::Receiver<bool>,
}

pub type Shared = Arc<AppState>;

pub struct ApiError(StatusCode, String);

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (self.0, Json(ErrorBody { error: self.1 })).into_response()
    }
}

impl From<DbError> for ApiError {
    fn from(e: DbError) -> Self {
        let code = match &e {
            DbError::Stale { .. } | DbError::NotHolder { .. } => StatusCode::CONFLICT,
            DbError::UnknownWorker(_) => StatusCode::FORBIDDEN,
            DbError::NotFound(_) => StatusCode::NOT_FOUND,
            DbError::Invalid(_) => StatusCode::UNPROCESSABLE_ENTITY,
            _ => StatusCode::INTERNAL_SERVER_ERROR,
        };
        ApiError(code, e.to_string())
    }
}

fn body<T>(r: Result<Json<T>, JsonRejection>) -> Result<T, ApiError> {
    r.map(|Json(v)| v).map_err(|e| {
        ApiError(
            StatusCode::BAD_REQUEST,
            format!("malformed request body: {}", e.body_text()),
        )
    })
}

/// The request's bearer token, if it has one.
fn bearer(req: &Request) -> Option<&str> {
    req.headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::trim)
}

async fn auth(State(s): State<Shared>, req: Request, next: Next) -> Response {
    let ok = bearer(&req).is_some_and(|t| constant_time_eq(t.as_bytes(), s.token.as_bytes()));
    if !ok {
        s.metrics.unauthorized.fetch_add(1, Ordering::Relaxed);
        return ApiError(
            StatusCode::UNAUTHORIZED,
            "missing or wrong bearer token (see RUN/token)".into(),
        )
        .into_response();
    }
    next.run(req).await
}

/// `/metrics`: the run's token or the read-only metrics token.
async fn metrics_auth(State(s): State<Shared>, req: Request, next: Next) -> Response {
    let scrape = s.metrics_token.as_deref().is_some_and(|m| {
        bearer(&req).is_some_and(|t| constant_time_eq(t.as_bytes(), m.as_bytes()))
    });
    if scrape {
        return next.run(req).await;
    }
    auth(State(s), req, next).await
}

pub fn router(state: Shared) -> Router {
    let v1 = Router::new()
        .route("/register", post(register))
        .route("/lease", post(lease))
        .route("/heartbeat", post(heartbeat))
        .route("/complete", post(complete))
        .route("/fail", post(fail))
        .route("/release", post(release))
        .route("/retry", post(retry))
        .route("/status", get(status));
    let v1 = v1.route_layer(middleware::from_fn_with_state(state.clone(), auth));
    let scrape = Router::new()
        .route("/metrics", get(metrics))
        .route_layer(middleware::from_fn_with_state(state.clone(), metrics_auth));
    Router::new()
        .nest(API, v1)
        .merge(scrape)
        .route("/healthz", get(|| async { "ok" }))
        .with_state(state)
}

async fn register(
    State(s): State<Shared>,
    b: Result<Json<RegisterRequest>, JsonRejection>,
) -> Result<Json<RegisterResponse>, ApiError> {
    let req = body(b)?;
    let id = s.db.register_worker(&req).await?;
    tracing::info!(worker = %id, host = %req.host, "worker registered");
    Ok(Json(RegisterResponse {
        worker_id: id,
        lease_ttl_ms: s.db.cfg.lease_ttl_ms,
        heartbeat_ms: s.heartbeat_ms,
    }))
}

async fn lease(
    State(s): State<Shared>,
    b: Result<Json<LeaseRequest>, JsonRejection>,
) -> Result<Json<LeaseResponse>, ApiError> {
    let req = body(b)?;
    let deadline = Instant::now() + Duration::from_millis(req.wait_ms.min(60_000));
    let mut stopping = s.stopping.clone();
    let no_job = || {
        Json(LeaseResponse {
            job: None,
            drained: false,
        })
    };
    loop {
        if *stopping.borrow() {
            return Ok(no_job());
        }
        let notified = s.notify.notified();
        tokio::pin!(notified);
        notified.as_mut().enable();
        let t0 = Instant::now();
        s.metrics.lease_queries.fetch_add(1, Ordering::Relaxed);
        match s.db.lease(&req.worker_id).await? {
            LeaseOutcome::Job(job) => {
                // More may be runnable: pass the wake-up on to the next waiter.
                s.notify.notify_one();
                let us = t0.elapsed().as_micros() as u64;
                s.metrics.leases.fetch_add(1, Ordering::Relaxed);
                s.metrics.lease_sum_us.fetch_add(us, Ordering::Relaxed);
                for (i, b) in LATENCY_BUCKETS_MS.iter().enumerate() {
                    if us as f64 / 1000.0 <= *b {
                        s.metrics.lease_buckets[i].fetch_add(1, Ordering::Relaxed);
                    }
                }
                s.jobs.lock().expect("lock").insert(
                    job.job_id,
                    (job.kind.clone(), job.key.clone(), Instant::now()),
                );
                return Ok(Json(LeaseResponse {
                    job: Some(*job),
                    drained: false,
                }));
            }
            LeaseOutcome::Drained => {
                return Ok(Json(LeaseResponse {
                    job: None,
                    drained: true,
                }));
            }
            LeaseOutcome::Wait(next) => {
                let now = Instant::now();
                if now >= deadline {
                    return Ok(Json(LeaseResponse {
                        job: None,
                        drained: false,
                    }));
                }
                let mut until = deadline;
                if let Some(nb) = next {
                    let ms = (nb - crate::db::now_ms()).max(1) as u64;
                    until = until.min(now + Duration::from_millis(ms));
                }
                tokio::select! {
                    _ = tokio::time::timeout_at(until.into(), notified) => {}
                    _ = stopping.wait_for(|s| *s) => return Ok(no_job()),
                }
            }
        }
    }
}

async fn heartbeat(
    State(s): State<Shared>,
    b: Result<Json<HeartbeatRequest>, JsonRejection>,
) -> Result<StatusCode, ApiError> {
    let r = body(b)?;
    s.db.heartbeat(&r.lease, r.progress.as_ref())
        .await
        .inspect_err(|e| stale(&s, e))?;
    Ok(StatusCode::NO_CONTENT)
}

fn stale(s: &Shared, e: &DbError) {
    if matches!(e, DbError::Stale { .. }) {
        s.metrics.stale.fetch_add(1, Ordering::Relaxed);
    }
}

/// Refuse an attempt folder that is, or holds, anything but regular files and folders: a
/// symbolic link would have the coordinator checksum, promote and `x0 merge` read a file
/// outside the run. Nothing is followed, and nothing about a link's target is reported.
fn plain_tree(dir: &Path) -> Result<(), String> {
    let meta = match std::fs::symlink_metadata(dir) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(format!("{}: {e}", dir.display())),
    };
    let kind = meta.file_type();
    if kind.is_symlink() {
        return Err(format!(
            "{} is a symbolic link; an attempt folder may hold only regular files and folders",
            dir.display()
        ));
    }
    if !kind.is_dir() {
        return Err(format!("{} is not a folder", dir.display()));
    }
    let entries = std::fs::read_dir(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    for entry in entries {
        let entry = entry.map_err(|e| format!("{}: {e}", dir.display()))?;
        let kind = entry
            .file_type()
            .map_err(|e| format!("{}: {e}", entry.path().display()))?;
        if kind.is_dir() {
            plain_tree(&entry.path())?;
        } else if !kind.is_file() {
            return Err(format!(
                "{} is {}; an attempt folder may hold only regular files and folders",
                entry.path().display(),
                if kind.is_symlink() {
                    "a symbolic link"
                } else {
                    "not a regular file"
                }
            ));
        }
    }
    Ok(())
}

/// Check a manifest against the files in `dir`: exist, size and SHA-256 match, no escaping
/// path, and nothing in the folder that is not a regular file or folder ([`plain_tree`]).
fn verify_manifest(dir: &Path, arts: &[ArtifactEntry]) -> Result<(), String> {
    plain_tree(dir)?;
    for a in arts {
        let rel = Path::new(&a.path);
        if rel.is_absolute()
            || rel
                .components()
                .any(|c| matches!(c, std::path::Component::ParentDir))
        {
            return Err(format!(
                "artifact path {:?} must be relative to the job folder",
                a.path
            ));
        }
        let p = dir.join(rel);
        let meta =
            std::fs::symlink_metadata(&p).map_err(|e| format!("artifact {}: {e}", p.display()))?;
        if !meta.is_file() {
            return Err(format!("artifact {} is not a regular file", p.display()));
        }
        if meta.len() != a.size {
            return Err(format!(
                "artifact {}: size {} on disk, {} in the manifest",
                p.display(),
                meta.len(),
                a.size
            ));
        }
        let sha = x0_core::fsutil::sha256_file(&p)
            .map_err(|e| format!("artifact {}: {e}", p.display()))?;
        if sha != a.sha256 {
            return Err(format!(
                "artifact {}: SHA-256 {sha} on disk, {} in the manifest",
                p.display(),
                a.sha256
            ));
        }
    }
    Ok(())
}

async fn complete(
    State(s): State<Shared>,
    b: Result<Json<CompleteRequest>, JsonRejection>,
) -> Result<StatusCode, ApiError> {
    let req = body(b)?;
    // The attempt's folder is derived here, never taken from the worker.
    let cached = s.jobs.lock().expect("lock").get(&req.lease.job_id).cloned();
    let (kind, key) = match cached {
        Some((kind, key, _)) => (kind, key),
        None => s.db.job_kind_key(req.lease.job_id).await?,
    };
    let rel = job_dir(&kind, &key);
    let tmp = s.run_dir.join(x0_protocol::job::attempt_dir(
        &kind,
        &key,
        req.lease.attempt,
    ));
    let dest = s.run_dir.join(&rel);
    let arts = req.artifacts.clone();
    // Hash outside the transaction: the folder is private to this attempt.
    let check = {
        let tmp = tmp.clone();
        let arts = arts.clone();
        tokio::task::spawn_blocking(move || verify_manifest(&tmp, &arts))
            .await
            .map_err(|e| ApiError(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
    };
    if let Err(m) = check {
        // A stale attempt must not learn anything else; check the fence first.
        s.db.check_lease(req.lease.job_id, req.lease.attempt)
            .await
            .inspect_err(|e| stale(&s, e))?;
        return Err(ApiError(StatusCode::UNPROCESSABLE_ENTITY, m));
    }
    let result =
        s.db.complete(&req, |_, _| {
            if arts.is_empty() && !tmp.exists() {
                return Ok(vec![]);
            }
            if dest.exists() {
                // Only a promotion whose commit never happened leaves this behind.
                std::fs::remove_dir_all(&dest).map_err(|e| format!("{}: {e}", dest.display()))?;
            }
            if let Some(p) = dest.parent() {
                std::fs::create_dir_all(p).map_err(|e| format!("{}: {e}", p.display()))?;
            }
            if tmp.exists() {
                std::fs::rename(&tmp, &dest)
                    .map_err(|e| format!("promoting {}: {e}", tmp.display()))?;
                // Durable before the commit records the job done.
                x0_core::fsutil::sync_parent(&dest)
                    .map_err(|e| format!("promoting {}: {e}", dest.display()))?;
            } else if !arts.is_empty() {
                return Err(format!("{} does not exist", tmp.display()));
            }
            Ok(arts
                .iter()
                .map(|a| (format!("{rel}/{}", a.path), a.size, a.sha256.clone()))
                .collect())
        })
        .await;
    result.inspect_err(|e| stale(&s, e))?;
    if let Some((kind, _, since)) = s.jobs.lock().expect("lock").remove(&req.lease.job_id) {
        let mut d = s.metrics.durations.lock().expect("lock");
        d.entry(kind)
            .or_default()
            .observe(since.elapsed().as_secs_f64());
    }
    s.metrics.completions.fetch_add(1, Ordering::Relaxed);
    s.notify.notify_one();
    Ok(StatusCode::NO_CONTENT)
}

async fn fail(
    State(s): State<Shared>,
    b: Result<Json<FailRequest>, JsonRejection>,
) -> Result<StatusCode, ApiError> {
    let req = body(b)?;
    s.db.fail(&req).await.inspect_err(|e| stale(&s, e))?;
    s.jobs.lock().expect("lock").remove(&req.lease.job_id);
    s.metrics.failures[req.error_class.index()].fetch_add(1, Ordering::Relaxed);
    s.notify.notify_one();
    Ok(StatusCode::NO_CONTENT)
}

async fn release(
    State(s): State<Shared>,
    b: Result<Json<JobRef>, JsonRejection>,
) -> Result<StatusCode, ApiError> {
    let r = body(b)?;
    s.db.release(&r).await.inspect_err(|e| stale(&s, e))?;
    s.notify.notify_one();
    Ok(StatusCode::NO_CONTENT)
}

async fn retry(
    State(s): State<Shared>,
    b: Result<Json<RetryRequest>, JsonRejection>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let r = body(b)?;
    if r.force {
        let keys = s.db.invalidate(&r.key).await?;
        s.notify.notify_one();
        return Ok(Json(
            serde_json::json!({ "retried": keys.len(), "keys": keys }),
        ));
    }
    let n = s.db.retry(Some(&r.key)).await?;
    s.notify.notify_one();
    Ok(Json(serde_json::json!({ "retried": n })))
}

async fn status(State(s): State<Shared>) -> Result<Json<Status>, ApiError> {
    Ok(Json(s.db.status().await?))
}

/// A Prometheus label value: backslash, quote and newline escaped (a worker names its host).
fn label(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

async fn metrics(State(s): State<Shared>) -> Result<Response, ApiError> {
    let st = s.db.status().await?;
    let m = &s.metrics;
    let mut out = String::new();
    out.push_str("# HELP x0_jobs Jobs by state.\n# TYPE x0_jobs gauge\n");
    for (state, n) in &st.counts {
        out.push_str(&format!("x0_jobs{{state=\"{state}\"}} {n}\n"));
    }
    out.push_str(&format!(
        "# HELP x0_workers Registered workers.\n# TYPE x0_workers gauge\nx0_workers {}\n",
        st.workers.len()
    ));
    out.push_str(&format!("# HELP x0_leases_total Leases handed out.\n# TYPE x0_leases_total counter\nx0_leases_total {}\n", m.leases.load(Ordering::Relaxed)));
    out.push_str(&format!("# HELP x0_lease_queries_total Lease queries run (calls and long-poll wake-ups).\n# TYPE x0_lease_queries_total counter\nx0_lease_queries_total {}\n", m.lease_queries.load(Ordering::Relaxed)));
    out.push_str(&format!("# HELP x0_completions_total Completions accepted.\n# TYPE x0_completions_total counter\nx0_completions_total {}\n", m.completions.load(Ordering::Relaxed)));
    out.push_str(&format!("# HELP x0_stale_total Calls refused with 409 (stale lease).\n# TYPE x0_stale_total counter\nx0_stale_total {}\n", m.stale.load(Ordering::Relaxed)));
    out.push_str(&format!("# HELP x0_unauthorized_total Calls refused with 401.\n# TYPE x0_unauthorized_total counter\nx0_unauthorized_total {}\n", m.unauthorized.load(Ordering::Relaxed)));
    out.push_str("# HELP x0_lease_latency_seconds Time to hand out a lease (excluding long-poll waiting).\n# TYPE x0_lease_latency_seconds histogram\n");
    for (i, b) in LATENCY_BUCKETS_MS.iter().enumerate() {
        out.push_str(&format!(
            "x0_lease_latency_seconds_bucket{{le=\"{}\"}} {}\n",
            b / 1000.0,
            m.lease_buckets[i].load(Ordering::Relaxed)
        ));
    }
    let n = m.leases.load(Ordering::Relaxed);
    out.push_str(&format!(
        "x0_lease_latency_seconds_bucket{{le=\"+Inf\"}} {n}\n"
    ));
    out.push_str(&format!(
        "x0_lease_latency_seconds_sum {}\n",
        m.lease_sum_us.load(Ordering::Relaxed) as f64 / 1e6
    ));
    out.push_str(&format!("x0_lease_latency_seconds_count {n}\n"));
    out.push_str("# HELP x0_job_duration_seconds Lease to accepted completion, per job kind.\n# TYPE x0_job_duration_seconds histogram\n");
    for (kind, h) in m.durations.lock().expect("lock").iter() {
        h.render(
            "x0_job_duration_seconds",
            &format!("kind=\"{kind}\""),
            &mut out,
        );
    }
    out.push_str("# HELP x0_failures_total Failed attempts reported by workers, per error class.\n# TYPE x0_failures_total counter\n");
    for (class, n) in x0_protocol::job::ErrorClass::ALL.iter().zip(&m.failures) {
        let n = n.load(Ordering::Relaxed);
        out.push_str(&format!(
            "x0_failures_total{{class=\"{}\"}} {n}\n",
            class.as_str()
        ));
    }
    let ttl = s.db.cfg.lease_ttl_ms as i64;
    // Holding a lease (the reaper ends it when heartbeats stop), or heard from lately.
    let alive = st
        .workers
        .iter()
        .filter(|w| w.current_job.is_some() || w.last_heartbeat_ms_ago <= 3 * ttl)
        .count();
    out.push_str(&format!("# HELP x0_workers_alive Workers heard from within three lease lifetimes.\n# TYPE x0_workers_alive gauge\nx0_workers_alive {alive}\n"));
    out.push_str("# HELP x0_worker_last_seen_seconds Seconds since each worker was last heard from.\n# TYPE x0_worker_last_seen_seconds gauge\n");
    for w in &st.workers {
        out.push_str(&format!(
            "x0_worker_last_seen_seconds{{worker=\"{}\",host=\"{}\"}} {}\n",
            label(&w.worker_id),
            label(&w.host),
            w.last_heartbeat_ms_ago as f64 / 1000.0
        ));
    }
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(dir: &Path, path: &str) -> ArtifactEntry {
        let p = dir.join(path);
        ArtifactEntry {
            path: path.into(),
            size: std::fs::metadata(&p).unwrap().len(),
            sha256: x0_core::fsutil::sha256_file(&p).unwrap(),
        }
    }

    #[test]
    fn a_manifest_of_regular_files_passes_and_no_link_is_followed() {
        let run = tempfile::tempdir().unwrap();
        let outside = tempfile::tempdir().unwrap();
        let secret = outside.path().join("secret.txt");
        std::fs::write(&secret, "outside the run, 27 bytes.\n").unwrap();
        let attempt = run.path().join("a.attempt-1.tmp");
        std::fs::create_dir_all(attempt.join("sub")).unwrap();
        std::fs::write(attempt.join("sub/ok.txt"), "fine").unwrap();
        let ok = entry(&attempt, "sub/ok.txt");
        assert_eq!(verify_manifest(&attempt, std::slice::from_ref(&ok)), Ok(()));

        // A link listed in the manifest, with the target's true size and hash.
        std::os::unix::fs::symlink(&secret, attempt.join("link")).unwrap();
        let forged = entry(&attempt, "link");
        let e = verify_manifest(&attempt, &[ok.clone(), forged]).unwrap_err();
        assert!(e.contains("symbolic link"), "{e}");
        assert!(
            !e.contains("27") && !e.contains("secret"),
            "reports the target: {e}"
        );
        // An unlisted link is refused too: the whole folder is promoted and merged.
        let e = verify_manifest(&attempt, std::slice::from_ref(&ok)).unwrap_err();
        assert!(e.contains("symbolic link"), "{e}");
        std::fs::remove_file(attempt.join("link")).unwrap();
        std::os::unix::fs::symlink(outside.path(), attempt.join("sub/dir")).unwrap();
        assert!(verify_manifest(&attempt, std::slice::from_ref(&ok)).is_err());
        std::fs::remove_file(attempt.join("sub/dir")).unwrap();

        // An attempt folder that is itself a link to a folder outside the run.
        std::fs::write(outside.path().join("ok.txt"), "fine").unwrap();
        let linked = run.path().join("b.attempt-1.tmp");
        std::os::unix::fs::symlink(outside.path(), &linked).unwrap();
        let e = verify_manifest(&linked, &[entry(outside.path(), "ok.txt")]).unwrap_err();
        assert!(e.contains("symbolic link"), "{e}");
        assert_eq!(verify_manifest(&attempt, &[ok]), Ok(()));
    }
}
