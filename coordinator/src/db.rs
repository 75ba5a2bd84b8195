//! The queue's state in SQLite, and the lease state machine (pending → leased → done | failed, with backoff and
//! cancellation of dependants). Only the
//! coordinator process opens this database, on local disk. One connection: every writer is
//! serialised in-process, and every writing transaction is `BEGIN IMMEDIATE`.

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{Row, Sqlite, Transaction};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;
use x0_protocol::job::{ErrorClass, Progress};
use x0_protocol::wire::*;

#[derive(Debug, thiserror::Error)]
pub enum DbError {
    #[error("database: {0}")]
    Sqlx(#[from] sqlx::Error),
    #[error("database migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The fencing token does not match the job's current lease: a late or duplicate call.
    #[error("stale lease: job {job_id} attempt {attempt} is not the current lease")]
    Stale { job_id: i64, attempt: i64 },
    /// The call names the current lease, but another worker holds it.
    #[error("job {job_id} is leased to another worker than {worker_id}")]
    NotHolder { job_id: i64, worker_id: String },
    /// A lease asked for by a worker id the coordinator never issued.
    #[error("worker {0} is not registered with this coordinator; register first")]
    UnknownWorker(String),
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, DbError>;

/// The longest failure message stored (characters); the log tail keeps the rest.
pub const MAX_ERROR_MESSAGE_CHARS: usize = 2000;

pub const STATES: [&str; 5] = ["pending", "leased", "done", "failed", "cancelled"];

/// Lease and retry timing.
#[derive(Clone, Debug)]
pub struct QueueConfig {
    pub lease_ttl_ms: u64,
    pub backoff_base_ms: u64,
    pub backoff_max_ms: u64,
}

impl Default for QueueConfig {
    fn default() -> Self {
        QueueConfig {
            lease_ttl_ms: 30_000,
            backoff_base_ms: 1_000,
            backoff_max_ms: 60_000,
        }
    }
}

/// A job to plan.
#[derive(Clone, Debug)]
pub struct NewJob {
    pub kind: String,
    pub key: String,
    pub params: serde_json::Value,
    pub max_attempts: i64,
    pub priority: i64,
    /// (kind, key) of jobs this one waits for.
    pub deps: Vec<(String, String)>,
}

pub enum LeaseOutcome {
    Job(Box<LeasedJob>),
    /// Nothing runnable now; the earliest `not_before` if a job waits for its backoff.
    Wait(Option<i64>),
    Drained,
}

pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// Where a job's artifacts live, relative to the run folder.
pub use x0_protocol::job::job_dir;

#[derive(Clone)]
pub struct Db {
    pool: SqlitePool,
    pub cfg: QueueConfig,
    /// The coordinator's start count ([`Db::with_epoch`]): part of every worker id issued, so
    /// that ids are never issued twice, even by a coordinator restored from an old snapshot.
    epoch: u64,
}

/// Fencing tokens (`jobs.attempt`) of a restored queue start above `epoch << EPOCH_SHIFT`,
/// above every token any earlier coordinator can have issued (fewer than 2^20 leases of one
/// job between two restores).
pub const EPOCH_SHIFT: u32 = 20;

async fn begin(pool: &SqlitePool) -> Result<Transaction<'static, Sqlite>> {
    Ok(pool.begin_with("BEGIN IMMEDIATE").await?)
}

impl Db {
    /// Open (and migrate) the queue database; `create` makes a new file.
    pub async fn open(path: &Path, create: bool, cfg: QueueConfig) -> Result<Db> {
        let opts = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(create)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .connect_with(opts)
            .await?;
        sqlx::migrate!("./migrations").run(&pool).await?;
        Ok(Db {
            pool,
            cfg,
            epoch: 0,
        })
    }

    /// This database as served by the coordinator's `epoch`-th start.
    pub fn with_epoch(mut self, epoch: u64) -> Db {
        self.epoch = epoch;
        self
    }

    /// After restoring this queue from a snapshot: a coordinator that died may have leased
    /// jobs after the snapshot was taken, and the restored counters would issue the same
    /// (job, attempt) again, to a second worker writing into the same attempt folder. Every
    /// fencing token jumps above `epoch << EPOCH_SHIFT`, so each call carrying a token from
    /// before the restore gets 409; the leases the snapshot holds are released (not counting
    /// as attempts), their holders fenced off like the rest. Work done in the lost window is
    /// run again, cleanly: its new attempt has a folder of its own.
    pub async fn fence_restored(&self, epoch: u64) -> Result<()> {
        let now = now_ms();
        let floor = (epoch as i64) << EPOCH_SHIFT;
        let mut tx = begin(&self.pool).await?;
        sqlx::query("UPDATE attempts SET ended_at = ?, outcome = 'released' WHERE ended_at IS NULL AND job_id IN (SELECT id FROM jobs WHERE state = 'leased')")
            .bind(now).execute(&mut *tx).await?;
        sqlx::query("UPDATE jobs SET state = 'pending', attempts_used = MAX(attempts_used - 1, 0), lease_owner = NULL, lease_expires = NULL, updated_at = ? WHERE state = 'leased'")
            .bind(now).execute(&mut *tx).await?;
        sqlx::query("UPDATE jobs SET attempt = MAX(attempt, ?)")
            .bind(floor)
            .execute(&mut *tx)
            .await?;
        sqlx::query("UPDATE workers SET current_job = NULL")
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }

    /// The connection pool, for read-only queries elsewhere in this crate (`records`).
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// The time of the queue's last job state change (ms; `None` without jobs): which of two
    /// copies of a queue is newer, by content.
    pub async fn last_change(&self) -> Result<Option<i64>> {
        Ok(sqlx::query_scalar("SELECT MAX(updated_at) FROM jobs")
            .fetch_one(&self.pool)
            .await?)
    }

    pub async fn close(&self) {
        self.pool.close().await;
    }

    pub async fn init_run(
        &self,
        run_dir: &str,
        dataset: Option<&str>,
        split: Option<&str>,
        task: Option<&str>,
    ) -> Result<()> {
        let mut tx = begin(&self.pool).await?;
        sqlx::query("INSERT INTO runs (id, run_dir, dataset, split, task, created_at) VALUES (1, ?, ?, ?, ?, ?) ON CONFLICT (id) DO NOTHING")
            .bind(run_dir).bind(dataset).bind(split).bind(task).bind(now_ms())
            .execute(&mut *tx).await?;
        tx.commit().await?;
        Ok(())
    }

    /// (first start, last end) in unix ms over the accepted attempts.
    pub async fn done_span_ms(&self) -> Result<(i64, i64)> {
        let row = sqlx::query("SELECT COALESCE(MIN(started_at), 0), COALESCE(MAX(ended_at), 0) FROM attempts WHERE outcome = 'done'").fetch_one(&self.pool).await?;
        Ok((row.get(0), row.get(1)))
    }

    /// The run folder this database was planned for.
    pub async fn run_dir(&self) -> Result<Option<String>> {
        Ok(sqlx::query_scalar("SELECT run_dir FROM runs WHERE id = 1")
            .fetch_optional(&self.pool)
            .await?)
    }

    /// Add jobs; existing (kind, key) pairs are left as they are. Returns (added, already there).
    pub async fn add_jobs(&self, jobs: &[NewJob]) -> Result<(usize, usize)> {
        let now = now_ms();
        let mut tx = begin(&self.pool).await?;
        let mut added = 0;
        for j in jobs {
            let r = sqlx::query("INSERT INTO jobs (kind, key, params, state, max_attempts, priority, created_at, updated_at) VALUES (?, ?, ?, 'pending', ?, ?, ?, ?) ON CONFLICT (kind, key) DO NOTHING")
                .bind(&j.kind).bind(&j.key).bind(j.params.to_string()).bind(j.max_attempts).bind(j.priority).bind(now).bind(now)
                .execute(&mut *tx).await?;
            added += r.rows_affected() as usize;
        }
        for j in jobs {
            for (dk, dkey) in &j.deps {
                let r = sqlx::query("INSERT OR IGNORE INTO job_deps (job_id, dep_id) SELECT a.id, b.id FROM jobs a, jobs b WHERE a.kind = ? AND a.key = ? AND b.kind = ? AND b.key = ?")
                    .bind(&j.kind).bind(&j.key).bind(dk).bind(dkey).execute(&mut *tx).await?;
                let exists: i64 =
                    sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE kind = ? AND key = ?")
                        .bind(dk)
                        .bind(dkey)
                        .fetch_one(&mut *tx)
                        .await?;
                if exists == 0 && r.rows_affected() == 0 {
                    return Err(DbError::Invalid(format!(
                        "job {}/{} depends on {dk}/{dkey}, which is not planned",
                        j.kind, j.key
                    )));
                }
            }
        }
        tx.commit().await?;
        Ok((added, jobs.len() - added))
    }

    pub async fn register_worker(&self, req: &RegisterRequest) -> Result<String> {
        let now = now_ms();
        let mut tx = begin(&self.pool).await?;
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM workers")
            .fetch_one(&mut *tx)
            .await?;
        let id = format!("w{:04}-{}-{}-e{}", n + 1, req.host, req.pid, self.epoch);
        sqlx::query("INSERT INTO workers (id, host, pid, device, scheduler_ids, registered_at, last_heartbeat) VALUES (?, ?, ?, ?, ?, ?, ?)")
            .bind(&id).bind(&req.host).bind(req.pid as i64).bind(req.device.to_string()).bind(serde_json::to_string(&req.scheduler).unwrap_or_default()).bind(now).bind(now)
            .execute(&mut *tx).await?;
        tx.commit().await?;
        Ok(id)
    }

    /// Lease the next runnable job (pending, backoff over, every dependency done). One
    /// statement: the choice and the claim are atomic; the `jobs_leased` trigger records the
    /// attempt and the worker's current job.
    pub async fn lease(&self, worker_id: &str) -> Result<LeaseOutcome> {
        let now = now_ms();
        let expires = now + self.cfg.lease_ttl_ms as i64;
        let secret = x0_protocol::rundir::random_hex(16)
            .map_err(|e| DbError::Invalid(format!("/dev/urandom: {e}")))?;
        let row = sqlx::query(
            "UPDATE jobs SET state = 'leased', attempt = attempt + 1, attempts_used = attempts_used + 1, lease_owner = ?1, lease_expires = ?2, updated_at = ?3, lease_secret = ?4, progress = NULL
             WHERE EXISTS (SELECT 1 FROM workers WHERE id = ?1)
               AND id = (SELECT j.id FROM jobs j WHERE j.state = 'pending' AND j.not_before <= ?3
                         AND NOT EXISTS (SELECT 1 FROM job_deps d JOIN jobs dj ON dj.id = d.dep_id WHERE d.job_id = j.id AND dj.state != 'done')
                         ORDER BY j.priority DESC, j.id LIMIT 1)
             RETURNING id, kind, key, params, attempt, attempts_used, max_attempts",
        )
        .bind(worker_id).bind(expires).bind(now).bind(&secret)
        .fetch_optional(&self.pool)
        .await?;
        let Some(r) = row else {
            // No lease: for a worker never issued (the claim above requires a registered one),
            // or nothing runnable now.
            let row = sqlx::query("SELECT (SELECT COUNT(*) FROM jobs WHERE state IN ('pending', 'leased')), (SELECT MIN(not_before) FROM jobs WHERE state = 'pending' AND not_before > ?1), EXISTS (SELECT 1 FROM workers WHERE id = ?2)")
                .bind(now)
                .bind(worker_id)
                .fetch_one(&self.pool)
                .await?;
            let (active, next, known): (i64, Option<i64>, bool) =
                (row.get(0), row.get(1), row.get(2));
            if !known {
                return Err(DbError::UnknownWorker(worker_id.to_string()));
            }
            return Ok(if active == 0 {
                LeaseOutcome::Drained
            } else {
                LeaseOutcome::Wait(next)
            });
        };
        let (id, kind, key, params, attempt, attempts_used, max_attempts): (
            i64,
            String,
            String,
            String,
            i64,
            i64,
            i64,
        ) = (
            r.get(0),
            r.get(1),
            r.get(2),
            r.get(3),
            r.get(4),
            r.get(5),
            r.get(6),
        );
        Ok(LeaseOutcome::Job(Box::new(LeasedJob {
            job_id: id,
            params: serde_json::from_str(&params).unwrap_or(serde_json::Value::Null),
            out_dir: x0_protocol::job::attempt_dir(&kind, &key, attempt),
            log_path: x0_protocol::job::attempt_log(&kind, &key, attempt),
            kind,
            key,
            attempt,
            lease_secret: secret,
            attempts_used,
            max_attempts,
            lease_ttl_ms: self.cfg.lease_ttl_ms,
        })))
    }

    /// Check that (job, attempt) is the current lease inside a transaction.
    async fn guard(tx: &mut Transaction<'static, Sqlite>, r: &JobRef) -> Result<(String, String)> {
        let row = sqlx::query(
            "SELECT state, attempt, kind, key, lease_owner, lease_secret FROM jobs WHERE id = ?",
        )
        .bind(r.job_id)
        .fetch_optional(&mut **tx)
        .await?;
        let Some(row) = row else {
            return Err(DbError::NotFound(format!("no job {}", r.job_id)));
        };
        let (state, attempt, owner): (String, i64, Option<String>) =
            (row.get(0), row.get(1), row.get(4));
        if state != "leased" || attempt != r.attempt {
            return Err(DbError::Stale {
                job_id: r.job_id,
                attempt: r.attempt,
            });
        }
        let secret: Option<String> = row.get(5);
        let shown = secret.as_deref().is_some_and(|s| {
            x0_protocol::rundir::constant_time_eq(s.as_bytes(), r.lease_secret.as_bytes())
        });
        if owner.as_deref() != Some(r.worker_id.as_str()) || !shown {
            return Err(DbError::NotHolder {
                job_id: r.job_id,
                worker_id: r.worker_id.clone(),
            });
        }
        Ok((row.get(2), row.get(3)))
    }

    /// The (kind, key) of a job.
    pub async fn job_kind_key(&self, job_id: i64) -> Result<(String, String)> {
        let row = sqlx::query("SELECT kind, key FROM jobs WHERE id = ?")
            .bind(job_id)
            .fetch_optional(&self.pool)
            .await?;
        row.map(|r| (r.get(0), r.get(1)))
            .ok_or_else(|| DbError::NotFound(format!("no job {job_id}")))
    }

    /// `Stale` unless (job, attempt) is the current lease.
    pub async fn check_lease(&self, job_id: i64, attempt: i64) -> Result<()> {
        let row = sqlx::query("SELECT state, attempt FROM jobs WHERE id = ?")
            .bind(job_id)
            .fetch_optional(&self.pool)
            .await?;
        match row {
            Some(r) if r.get::<String, _>(0) == "leased" && r.get::<i64, _>(1) == attempt => Ok(()),
            Some(_) => Err(DbError::Stale { job_id, attempt }),
            None => Err(DbError::NotFound(format!("no job {job_id}"))),
        }
    }

    /// Extend a lease, recording the job's progress where the heartbeat carries one. `Stale`
    /// if it is no longer this worker's.
    pub async fn heartbeat(&self, r: &JobRef, progress: Option<&Progress>) -> Result<()> {
        // One statement, atomic on its own: the lease is extended only if it is still this one.
        // The worker's liveness is the lease itself; `workers.last_heartbeat` moves with leases
        // and completions.
        let progress = progress.map(|p| serde_json::to_string(p).expect("serialisable"));
        let n = sqlx::query(
            "UPDATE jobs SET lease_expires = ?, progress = COALESCE(?, progress) WHERE id = ? AND attempt = ? AND state = 'leased' AND lease_owner = ? AND lease_secret = ?",
        )
        .bind(now_ms() + self.cfg.lease_ttl_ms as i64)
        .bind(progress)
        .bind(r.job_id)
        .bind(r.attempt)
        .bind(&r.worker_id)
        .bind(&r.lease_secret)
        .execute(&self.pool)
        .await?
        .rows_affected();
        if n == 0 {
            return Err(DbError::Stale {
                job_id: r.job_id,
                attempt: r.attempt,
            });
        }
        Ok(())
    }

    /// Complete a lease. `promote` runs inside the transaction, after the fencing check and
    /// before the commit: it moves the artifacts into place and returns their final
    /// (path, size, sha256); if it fails nothing changes.
    pub async fn complete<F>(&self, req: &CompleteRequest, promote: F) -> Result<()>
    where
        F: FnOnce(&str, &str) -> std::result::Result<Vec<(String, u64, String)>, String>,
    {
        let now = now_ms();
        let stage = serde_json::to_string(&req.stage_ms).unwrap_or_default();
        let mut tx = begin(&self.pool).await?;
        // The fencing check and the state change in one statement; the `jobs_done` trigger
        // closes the attempt and frees the worker.
        let row = sqlx::query(
            "UPDATE jobs SET state = 'done', lease_owner = NULL, lease_expires = NULL, done_at = ?1, updated_at = ?1, error_class = NULL, error_message = NULL, stage_ms = ?4
             WHERE id = ?2 AND attempt = ?3 AND state = 'leased' AND lease_owner = ?5 AND lease_secret = ?6 RETURNING kind, key",
        )
        .bind(now).bind(req.lease.job_id).bind(req.lease.attempt).bind(&stage).bind(&req.lease.worker_id).bind(&req.lease.lease_secret)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            drop(tx);
            return Err(match self.job_kind_key(req.lease.job_id).await {
                Ok(_) => DbError::Stale {
                    job_id: req.lease.job_id,
                    attempt: req.lease.attempt,
                },
                Err(e) => e,
            });
        };
        let (kind, key): (String, String) = (row.get(0), row.get(1));
        // Rolled back (nothing changes) if the promotion fails.
        let arts = promote(&kind, &key).map_err(DbError::Invalid)?;
        if !arts.is_empty() {
            let mut q = sqlx::QueryBuilder::<Sqlite>::new(
                "INSERT INTO artifacts (job_id, attempt, path, size, sha256) ",
            );
            q.push_values(&arts, |mut b, (p, size, sha)| {
                b.push_bind(req.lease.job_id)
                    .push_bind(req.lease.attempt)
                    .push_bind(p.clone())
                    .push_bind(*size as i64)
                    .push_bind(sha.clone());
            });
            q.push(" ON CONFLICT (job_id, path) DO UPDATE SET attempt = excluded.attempt, size = excluded.size, sha256 = excluded.sha256");
            q.build().execute(&mut *tx).await?;
        }
        tx.commit().await?;
        Ok(())
    }

    fn backoff(&self, attempts_used: i64) -> i64 {
        let exp = (attempts_used.max(1) - 1).min(20) as u32;
        (self.cfg.backoff_base_ms.saturating_mul(1u64 << exp)).min(self.cfg.backoff_max_ms) as i64
    }

    /// Cancel everything that (transitively) depends on `job_id`.
    async fn cancel_dependents(
        tx: &mut Transaction<'static, Sqlite>,
        job_id: i64,
        key: &str,
        now: i64,
    ) -> Result<()> {
        sqlx::query(
            "WITH RECURSIVE dep(id) AS (SELECT job_id FROM job_deps WHERE dep_id = ? UNION SELECT d.job_id FROM job_deps d JOIN dep ON d.dep_id = dep.id)
             UPDATE jobs SET state = 'cancelled', error_class = ?, error_message = ?, updated_at = ? WHERE id IN dep AND state = 'pending'",
        )
        .bind(job_id).bind(ErrorClass::DependencyFailed.as_str()).bind(format!("dependency {key} failed")).bind(now)
        .execute(&mut **tx).await?;
        Ok(())
    }

    /// Record a failed attempt: retried after a backoff, or failed for good after
    /// `max_attempts` (or at once for `bad_input`).
    pub async fn fail(&self, req: &FailRequest) -> Result<()> {
        let now = now_ms();
        let mut tx = begin(&self.pool).await?;
        let r = &req.lease;
        let (_, key) = Self::guard(&mut tx, r).await?;
        let (used, max): (i64, i64) = {
            let row = sqlx::query("SELECT attempts_used, max_attempts FROM jobs WHERE id = ?")
                .bind(r.job_id)
                .fetch_one(&mut *tx)
                .await?;
            (row.get(0), row.get(1))
        };
        let tail: String = tail_chars(&req.log_tail, 64 * 1024);
        // The message is returned in every status: a bounded head of it.
        let message: String = req.message.chars().take(MAX_ERROR_MESSAGE_CHARS).collect();
        sqlx::query("UPDATE attempts SET ended_at = ?, outcome = 'failed', error_class = ?, log_tail = ? WHERE job_id = ? AND attempt = ?")
            .bind(now).bind(req.error_class.as_str()).bind(&tail).bind(r.job_id).bind(r.attempt).execute(&mut *tx).await?;
        let permanent = used >= max || !req.error_class.retryable();
        if permanent {
            sqlx::query("UPDATE jobs SET state = 'failed', lease_owner = NULL, lease_expires = NULL, error_class = ?, error_message = ?, log_tail = ?, updated_at = ? WHERE id = ?")
                .bind(req.error_class.as_str()).bind(&message).bind(&tail).bind(now).bind(r.job_id).execute(&mut *tx).await?;
            Self::cancel_dependents(&mut tx, r.job_id, &key, now).await?;
        } else {
            sqlx::query("UPDATE jobs SET state = 'pending', lease_owner = NULL, lease_expires = NULL, not_before = ?, error_class = ?, error_message = ?, log_tail = ?, updated_at = ? WHERE id = ?")
                .bind(now + self.backoff(used)).bind(req.error_class.as_str()).bind(&message).bind(&tail).bind(now).bind(r.job_id).execute(&mut *tx).await?;
        }
        sqlx::query("UPDATE workers SET current_job = NULL WHERE id = ?")
            .bind(&r.worker_id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }

    /// Give a lease back (drain, preemption): pending again, the attempt not consumed.
    pub async fn release(&self, r: &JobRef) -> Result<()> {
        let now = now_ms();
        let mut tx = begin(&self.pool).await?;
        Self::guard(&mut tx, r).await?;
        sqlx::query("UPDATE jobs SET state = 'pending', attempts_used = attempts_used - 1, lease_owner = NULL, lease_expires = NULL, updated_at = ? WHERE id = ?")
            .bind(now).bind(r.job_id).execute(&mut *tx).await?;
        sqlx::query("UPDATE attempts SET ended_at = ?, outcome = 'released' WHERE job_id = ? AND attempt = ?").bind(now).bind(r.job_id).bind(r.attempt).execute(&mut *tx).await?;
        sqlx::query("UPDATE workers SET current_job = NULL WHERE id = ?")
            .bind(&r.worker_id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }

    /// Expire leases past their deadline: pending again with the attempt consumed (after a
    /// backoff), or failed with `timeout` when no attempt is left. Returns how many expired.
    pub async fn reap(&self, now: i64) -> Result<usize> {
        let mut tx = begin(&self.pool).await?;
        let rows = sqlx::query("SELECT id, attempt, attempts_used, max_attempts, key FROM jobs WHERE state = 'leased' AND lease_expires < ?").bind(now).fetch_all(&mut *tx).await?;
        for row in &rows {
            let (id, attempt, used, max, key): (i64, i64, i64, i64, String) =
                (row.get(0), row.get(1), row.get(2), row.get(3), row.get(4));
            sqlx::query("UPDATE attempts SET ended_at = ?, outcome = 'expired', error_class = ? WHERE job_id = ? AND attempt = ?").bind(now).bind(ErrorClass::Timeout.as_str()).bind(id).bind(attempt).execute(&mut *tx).await?;
            let msg = format!(
                "lease of attempt {attempt} expired (no heartbeat): the worker died or lost contact"
            );
            if used >= max {
                sqlx::query("UPDATE jobs SET state = 'failed', lease_owner = NULL, lease_expires = NULL, error_class = ?, error_message = ?, updated_at = ? WHERE id = ?")
                    .bind(ErrorClass::Timeout.as_str()).bind(&msg).bind(now).bind(id).execute(&mut *tx).await?;
                Self::cancel_dependents(&mut tx, id, &key, now).await?;
            } else {
                sqlx::query("UPDATE jobs SET state = 'pending', lease_owner = NULL, lease_expires = NULL, not_before = ?, error_class = ?, error_message = ?, updated_at = ? WHERE id = ?")
                    .bind(now + self.backoff(used)).bind(ErrorClass::Timeout.as_str()).bind(&msg).bind(now).bind(id).execute(&mut *tx).await?;
            }
            sqlx::query("UPDATE workers SET current_job = NULL WHERE current_job = ?")
                .bind(id)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok(rows.len())
    }

    /// Failed (and cancelled) jobs back to pending with fresh attempts.
    pub async fn retry(&self, key: Option<&str>) -> Result<usize> {
        let now = now_ms();
        let mut tx = begin(&self.pool).await?;
        let n = match key {
            Some(k) => sqlx::query("UPDATE jobs SET state = 'pending', attempts_used = 0, not_before = 0, updated_at = ? WHERE key = ? AND state IN ('failed', 'cancelled')").bind(now).bind(k).execute(&mut *tx).await?,
            None => sqlx::query("UPDATE jobs SET state = 'pending', attempts_used = 0, not_before = 0, updated_at = ? WHERE state IN ('failed', 'cancelled')").bind(now).execute(&mut *tx).await?,
        }
        .rows_affected() as usize;
        tx.commit().await?;
        if n == 0
            && let Some(k) = key
        {
            let exists: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE key = ?")
                .bind(k)
                .fetch_one(&self.pool)
                .await?;
            return Err(if exists == 0 {
                DbError::NotFound(format!("no job with key {k}"))
            } else {
                DbError::Invalid(format!("job {k} is not failed or cancelled"))
            });
        }
        Ok(n)
    }

    /// `x0 retry --force`: put the job `key` back to pending whatever it finished as (done
    /// included: its artifact changed or went missing), and with it every job that depends on
    /// it, transitively, that finished too; their artifact records are dropped and each
    /// change is recorded in `invalidations`. Refused while the job or a dependent is pending
    /// or leased (nothing to force, or a result on its way). Returns the keys re-queued.
    pub async fn invalidate(&self, key: &str) -> Result<Vec<String>> {
        let now = now_ms();
        let mut tx = begin(&self.pool).await?;
        let ids: Vec<(i64, String)> = sqlx::query_as("SELECT id, state FROM jobs WHERE key = ?")
            .bind(key)
            .fetch_all(&mut *tx)
            .await?;
        let (id, state) = match ids.as_slice() {
            [] => return Err(DbError::NotFound(format!("no job with key {key}"))),
            [one] => one.clone(),
            _ => return Err(DbError::Invalid(format!("several jobs have the key {key}"))),
        };
        if state == "pending" || state == "leased" {
            return Err(DbError::Invalid(format!(
                "job {key} is {state}; --force re-queues finished jobs"
            )));
        }
        let keys = Self::requeue_with_dependents(&mut tx, id, key, key, now).await?;
        tx.commit().await?;
        Ok(keys)
    }

    /// Put job `id` (`key`) and every finished job that depends on it back to pending, their
    /// artifacts forgotten, each recorded in `invalidations` with `cause`. A leased dependent
    /// refuses it all.
    async fn requeue_with_dependents(
        tx: &mut Transaction<'static, Sqlite>,
        id: i64,
        key: &str,
        cause: &str,
        now: i64,
    ) -> Result<Vec<String>> {
        let affected: Vec<(i64, String, String)> = sqlx::query_as(
            "WITH RECURSIVE dep(id) AS (SELECT ?1 UNION SELECT d.job_id FROM job_deps d JOIN dep ON d.dep_id = dep.id)
             SELECT j.id, j.key, j.state FROM jobs j WHERE j.id IN dep ORDER BY j.id",
        )
        .bind(id)
        .fetch_all(&mut **tx)
        .await?;
        if let Some((_, k, _)) = affected
            .iter()
            .find(|(i, _, st)| *i != id && st == "leased")
        {
            return Err(DbError::Invalid(format!(
                "job {k}, which depends on {key}, is leased; retry once it has finished"
            )));
        }
        let mut keys = Vec::new();
        for (jid, k, st) in affected.iter().filter(|(_, _, st)| st != "pending") {
            sqlx::query("UPDATE jobs SET state = 'pending', attempts_used = 0, not_before = 0, done_at = NULL, error_class = NULL, error_message = NULL, updated_at = ? WHERE id = ?")
                .bind(now).bind(jid).execute(&mut **tx).await?;
            sqlx::query("DELETE FROM artifacts WHERE job_id = ?")
                .bind(jid)
                .execute(&mut **tx)
                .await?;
            sqlx::query(
                "INSERT INTO invalidations (job_id, prior_state, cause, at) VALUES (?, ?, ?, ?)",
            )
            .bind(jid)
            .bind(st)
            .bind(cause)
            .bind(now)
            .execute(&mut **tx)
            .await?;
            keys.push(k.clone());
        }
        Ok(keys)
    }

    /// A planned job's parameters.
    pub async fn params(&self, kind: &str, key: &str) -> Result<serde_json::Value> {
        let text: Option<String> =
            sqlx::query_scalar("SELECT params FROM jobs WHERE kind = ? AND key = ?")
                .bind(kind)
                .bind(key)
                .fetch_optional(&self.pool)
                .await?;
        let text = text.ok_or_else(|| DbError::NotFound(format!("no {kind} job {key}")))?;
        serde_json::from_str(&text).map_err(|e| DbError::Invalid(format!("{kind} {key}: {e}")))
    }

    /// Of `jobs`, those already planned with other parameters: (kind, key) in the given order.
    pub async fn changed_params(&self, jobs: &[NewJob]) -> Result<Vec<(String, String)>> {
        let stored: std::collections::HashMap<(String, String), String> =
            sqlx::query_as::<_, (String, String, String)>("SELECT kind, key, params FROM jobs")
                .fetch_all(&self.pool)
                .await?
                .into_iter()
                .map(|(kind, key, params)| ((kind, key), params))
                .collect();
        Ok(jobs
            .iter()
            .filter(|j| {
                stored
                    .get(&(j.kind.clone(), j.key.clone()))
                    .is_some_and(|t| {
                        serde_json::from_str::<serde_json::Value>(t).ok().as_ref()
                            != Some(&j.params)
                    })
            })
            .map(|j| (j.kind.clone(), j.key.clone()))
            .collect())
    }

    /// `x0 plan --replan`: give the planned job (`kind`, `key`) new parameters and put it back
    /// to pending with every finished job that depends on it, recorded in `invalidations`
    /// (cause `replan`). A leased job is refused. Returns the keys re-queued.
    pub async fn replan(
        &self,
        kind: &str,
        key: &str,
        params: &serde_json::Value,
    ) -> Result<Vec<String>> {
        let now = now_ms();
        let mut tx = begin(&self.pool).await?;
        let row: Option<(i64, String)> =
            sqlx::query_as("SELECT id, state FROM jobs WHERE kind = ? AND key = ?")
                .bind(kind)
                .bind(key)
                .fetch_optional(&mut *tx)
                .await?;
        let Some((id, state)) = row else {
            return Err(DbError::NotFound(format!("no {kind} job {key}")));
        };
        if state == "leased" {
            return Err(DbError::Invalid(format!(
                "job {key} is leased; replan once it has finished (or stop its worker)"
            )));
        }
        sqlx::query("UPDATE jobs SET params = ?, updated_at = ? WHERE id = ?")
            .bind(params.to_string())
            .bind(now)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        let mut keys = Self::requeue_with_dependents(&mut tx, id, key, "replan", now).await?;
        if state == "pending" {
            keys.insert(0, key.to_string());
        }
        tx.commit().await?;
        Ok(keys)
    }

    /// The `invalidations` history: (job key, prior state, the key named), oldest first.
    pub async fn invalidations(&self) -> Result<Vec<(String, String, String)>> {
        Ok(sqlx::query_as(
            "SELECT j.key, i.prior_state, i.cause FROM invalidations i JOIN jobs j ON j.id = i.job_id ORDER BY i.id",
        )
        .fetch_all(&self.pool)
        .await?)
    }

    pub async fn status(&self) -> Result<Status> {
        let mut counts: BTreeMap<String, i64> = STATES.iter().map(|s| (s.to_string(), 0)).collect();
        let mut by_kind: BTreeMap<String, BTreeMap<String, i64>> = BTreeMap::new();
        for row in sqlx::query("SELECT kind, state, COUNT(*) FROM jobs GROUP BY kind, state")
            .fetch_all(&self.pool)
            .await?
        {
            let (k, s, n): (String, String, i64) = (row.get(0), row.get(1), row.get(2));
            *counts.entry(s.clone()).or_default() += n;
            *by_kind.entry(k).or_default().entry(s).or_default() += n;
        }
        let failures = sqlx::query("SELECT kind, key, error_class, error_message, attempts_used FROM jobs WHERE state IN ('failed', 'cancelled') ORDER BY id")
            .fetch_all(&self.pool).await?
            .iter()
            .map(|r| Failure { kind: r.get(0), key: r.get(1), error_class: r.get::<Option<String>, _>(2).as_deref().and_then(ErrorClass::parse), message: r.get(3), attempts_used: r.get(4) })
            .collect();
        let now = now_ms();
        let workers = sqlx::query("SELECT w.id, w.host, j.key, w.last_heartbeat, (SELECT COUNT(*) FROM attempts a WHERE a.worker_id = w.id AND a.outcome = 'done'), j.progress FROM workers w LEFT JOIN jobs j ON j.id = w.current_job ORDER BY w.registered_at")
            .fetch_all(&self.pool).await?
            .iter()
            .map(|r| WorkerInfo {
                worker_id: r.get(0),
                host: r.get(1),
                current_job: r.get(2),
                // Written by this server from a typed value; unreadable text shows as none.
                progress: r.get::<Option<String>, _>(5).and_then(|p| serde_json::from_str(&p).ok()),
                last_heartbeat_ms_ago: now - r.get::<i64, _>(3),
                jobs_done: r.get(4),
            })
            .collect();
        let recent: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE state = 'done' AND done_at > ?")
                .bind(now - 60_000)
                .fetch_one(&self.pool)
                .await?;
        let first: Option<i64> = sqlx::query_scalar(
            "SELECT MIN(done_at) FROM jobs WHERE state = 'done' AND done_at > ?",
        )
        .bind(now - 60_000)
        .fetch_one(&self.pool)
        .await?;
        let total: i64 = counts.values().sum();
        let remaining = counts["pending"] + counts["leased"];
        let rate = first
            .filter(|&f| recent > 1 && now > f)
            .map(|f| recent as f64 / ((now - f) as f64 / 1000.0));
        Ok(Status {
            eta_s: rate.map(|r| remaining as f64 / r),
            jobs_per_s: rate,
            counts,
            total,
            by_kind,
            failures,
            workers,
        })
    }

    /// The log tail recorded for a job's attempt (latest when `attempt` is None).
    pub async fn attempt_log(
        &self,
        key: &str,
        attempt: Option<i64>,
    ) -> Result<(String, i64, Option<String>)> {
        let row = sqlx::query(
            "SELECT j.kind, a.attempt, a.log_tail FROM attempts a JOIN jobs j ON j.id = a.job_id WHERE j.key = ? AND (? IS NULL OR a.attempt = ?) ORDER BY a.attempt DESC LIMIT 1",
        )
        .bind(key).bind(attempt).bind(attempt)
        .fetch_optional(&self.pool).await?;
        match row {
            Some(r) => Ok((r.get(0), r.get(1), r.get(2))),
            None => Err(DbError::NotFound(format!(
                "no attempt of job {key}{}",
                attempt
                    .map(|a| format!(" numbered {a}"))
                    .unwrap_or_default()
            ))),
        }
    }

    /// Recorded artifacts (job key, path, size, sha256) of done jobs.
    pub async fn artifacts(&self) -> Result<Vec<(String, String, i64, String)>> {
        Ok(sqlx::query("SELECT j.key, a.path, a.size, a.sha256 FROM artifacts a JOIN jobs j ON j.id = a.job_id WHERE j.state = 'done' ORDER BY j.id, a.path")
            .fetch_all(&self.pool).await?
            .iter()
            .map(|r| (r.get(0), r.get(1), r.get(2), r.get(3)))
            .collect())
    }

    /// Per-job attempt outcomes: (key, attempt, outcome) for tests and reports.
    pub async fn attempts(&self) -> Result<Vec<(String, i64, Option<String>)>> {
        Ok(sqlx::query("SELECT j.key, a.attempt, a.outcome FROM attempts a JOIN jobs j ON j.id = a.job_id ORDER BY j.id, a.attempt")
            .fetch_all(&self.pool).await?
            .iter()
            .map(|r| (r.get(0), r.get(1), r.get(2)))
            .collect())
    }

    /// A consistent copy of the database (`VACUUM INTO`), written to a temporary name and
    /// renamed into place.
    pub async fn snapshot(&self, dest: &Path) -> Result<()> {
        let tmp = dest.with_extension("db.tmp");
        let _ = std::fs::remove_file(&tmp);
        let p = tmp.to_string_lossy().replace('\'', "''");
        sqlx::query(sqlx::AssertSqlSafe(format!("VACUUM INTO '{p}'")))
            .execute(&self.pool)
            .await?;
        std::fs::rename(&tmp, dest)
            .map_err(|e| DbError::Invalid(format!("snapshot {}: {e}", dest.display())))?;
        Ok(())
    }
}

fn tail_chars(s: &str, max: usize) -> String {
    if s.len() <= max {
        return s.to_string();
    }
    let mut start = s.len() - max;
    while !s.is_char_boundary(start) {
        start += 1;
    }
    s[start..].to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn db(dir: &tempfile::TempDir, ttl: u64) -> Db {
        Db::open(
            &dir.path().join("q.db"),
            true,
            QueueConfig {
                lease_ttl_ms: ttl,
                backoff_base_ms: 0,
                backoff_max_ms: 0,
            },
        )
        .await
        .unwrap()
    }

    /// A queue whose retries wait `base` ms, doubling per attempt up to `max` ms.
    async fn db_with_backoff(dir: &tempfile::TempDir, base: u64, max: u64) -> Db {
        let cfg = QueueConfig {
            lease_ttl_ms: 10_000,
            backoff_base_ms: base,
            backoff_max_ms: max,
        };
        Db::open(&dir.path().join("q.db"), true, cfg).await.unwrap()
    }

    fn job(key: &str, max: i64) -> NewJob {
        NewJob {
            kind: "compute".into(),
            key: key.into(),
            params: serde_json::json!({"ms": 0}),
            max_attempts: max,
            priority: 0,
            deps: vec![],
        }
    }

    /// Jobs `a` and `b`, `b` waiting for `a`; and a registered worker.
    async fn a_then_b(db: &Db) -> String {
        let mut b = job("b", 3);
        b.deps = vec![("compute".into(), "a".into())];
        db.add_jobs(&[job("a", 3), b]).await.unwrap();
        worker(db).await
    }

    async fn worker(db: &Db) -> String {
        db.register_worker(&RegisterRequest {
            host: "h".into(),
            pid: 1,
            device: serde_json::Value::Null,
            scheduler: Default::default(),
        })
        .await
        .unwrap()
    }

    async fn lease(db: &Db, w: &str) -> LeasedJob {
        match db.lease(w).await.unwrap() {
            LeaseOutcome::Job(j) => *j,
            _ => panic!("expected a job"),
        }
    }

    /// A `bad_input` failure of `j` by `w`.
    fn bad_input(w: &str, j: &LeasedJob, message: impl Into<String>) -> FailRequest {
        FailRequest {
            lease: JobRef::of(w, j),
            error_class: x0_protocol::job::ErrorClass::BadInput,
            message: message.into(),
            log_tail: String::new(),
        }
    }

    fn complete(w: &str, j: &LeasedJob) -> CompleteRequest {
        CompleteRequest {
            lease: JobRef::of(w, j),
            artifacts: vec![],
            stage_ms: Default::default(),
        }
    }

    /// A log tail is cut at a character boundary, never inside one.
    #[test]
    fn a_log_tail_keeps_whole_characters() {
        assert_eq!(tail_chars("abc", 4), "abc");
        assert_eq!(tail_chars("abcdef", 4), "cdef");
        // "éééx" is 7 bytes: the last 4 would start inside an é.
        assert_eq!(tail_chars("éééx", 4), "éx");
    }

    /// The retry backoff doubles from its base with each attempt used, up to its maximum.
    #[tokio::test]
    async fn the_backoff_doubles_per_attempt_up_to_its_maximum() {
        let dir = tempfile::tempdir().unwrap();
        let db = db_with_backoff(&dir, 1_000, 3_000).await;
        let waits: Vec<i64> = [0, 1, 2, 3, 4, 100].map(|a| db.backoff(a)).to_vec();
        assert_eq!(waits, [1_000, 1_000, 2_000, 3_000, 3_000, 3_000]);
    }

    /// A retryable failure puts the job back after the backoff (not before, not much later),
    /// with the last 64 KiB of its log.
    #[tokio::test]
    async fn a_retryable_failure_waits_out_its_backoff_and_keeps_the_log_tail() {
        let dir = tempfile::tempdir().unwrap();
        let db = db_with_backoff(&dir, 60_000, 60_000).await;
        db.add_jobs(&[job("a", 3)]).await.unwrap();
        let w = worker(&db).await;
        let j = lease(&db, &w).await;
        let log: String = (0..70_000)
            .map(|i| char::from(b'a' + (i % 26) as u8))
            .collect();
        let before = now_ms();
        db.fail(&FailRequest {
            lease: JobRef::of(&w, &j),
            error_class: x0_protocol::job::ErrorClass::Storage,
            message: "disk full".into(),
            log_tail: log.clone(),
        })
        .await
        .unwrap();
        let after = now_ms();
        match db.lease(&w).await.unwrap() {
            LeaseOutcome::Wait(Some(not_before)) => {
                assert!(
                    (before + 60_000..=after + 60_000).contains(&not_before),
                    "{before} {not_before} {after}"
                );
            }
            _ => panic!("the job must wait out its backoff"),
        }
        let (_, attempt, tail) = db.attempt_log("a", None).await.unwrap();
        assert_eq!(attempt, 1);
        assert_eq!(tail.unwrap(), log[log.len() - 64 * 1024..]);
        // An expired lease waits out the same backoff, counted from the reaper's clock.
        db.add_jobs(&[job("b", 3)]).await.unwrap();
        let b = lease(&db, &w).await;
        assert_eq!(b.key, "b");
        let reaped_at = now_ms() + 20_000;
        assert_eq!(db.reap(reaped_at).await.unwrap(), 1);
        let not_before: i64 = sqlx::query("SELECT not_before FROM jobs WHERE key = 'b'")
            .fetch_one(db.pool())
            .await
            .unwrap()
            .get(0);
        assert_eq!(not_before, reaped_at + 60_000);
    }

    #[tokio::test]
    async fn plan_is_idempotent_and_deps_gate_leases() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 10_000).await;
        let mut b = job("b", 3);
        b.deps = vec![("compute".into(), "a".into())];
        assert_eq!(
            db.add_jobs(&[job("a", 3), b.clone()]).await.unwrap(),
            (2, 0)
        );
        assert_eq!(
            db.add_jobs(&[job("a", 3), b, job("c", 3)]).await.unwrap(),
            (1, 2)
        );
        let w = worker(&db).await;
        let a = lease(&db, &w).await;
        assert_eq!(a.key, "a");
        let c = lease(&db, &w).await;
        assert_eq!(c.key, "c", "b waits for a");
        assert!(matches!(db.lease(&w).await.unwrap(), LeaseOutcome::Wait(_)));
        db.complete(&complete(&w, &a), |_, _| Ok(vec![]))
            .await
            .unwrap();
        assert_eq!(lease(&db, &w).await.key, "b");
        let mut bad = job("d", 3);
        bad.deps = vec![("compute".into(), "nosuch".into())];
        assert!(db.add_jobs(&[bad]).await.is_err());
    }

    #[tokio::test]
    async fn late_completion_of_an_expired_lease_is_refused_and_changes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 50).await;
        db.add_jobs(&[job("a", 3)]).await.unwrap();
        let w1 = worker(&db).await;
        let w2 = worker(&db).await;
        let first = lease(&db, &w1).await;
        tokio::time::sleep(Duration::from_millis(80)).await;
        assert_eq!(db.reap(now_ms()).await.unwrap(), 1);
        let before = db.status().await.unwrap();
        assert_eq!(before.counts["pending"], 1);
        // The expired worker comes back: heartbeat, complete, fail and release are all stale.
        let r1 = JobRef::of(&w1, &first);
        assert!(matches!(
            db.heartbeat(&r1, None).await,
            Err(DbError::Stale { .. })
        ));
        assert!(matches!(
            db.complete(&complete(&w1, &first), |_, _| panic!(
                "promote must not run"
            ))
            .await,
            Err(DbError::Stale { .. })
        ));
        assert!(matches!(db.release(&r1).await, Err(DbError::Stale { .. })));
        assert_eq!(db.status().await.unwrap().counts, before.counts);
        // The second lease gets a new fencing token and attempt 2 of 3.
        let second = lease(&db, &w2).await;
        assert_eq!((second.attempt, second.attempts_used), (2, 2));
        assert!(matches!(
            db.complete(&complete(&w1, &first), |_, _| Ok(vec![])).await,
            Err(DbError::Stale { .. })
        ));
        db.complete(&complete(&w2, &second), |_, _| {
            Ok(vec![("compute/a/result.json".into(), 3, "x".into())])
        })
        .await
        .unwrap();
        let s = db.status().await.unwrap();
        assert_eq!(s.counts["done"], 1);
        // A duplicate completion of the done job is stale too.
        assert!(matches!(
            db.complete(&complete(&w2, &second), |_, _| Ok(vec![]))
                .await,
            Err(DbError::Stale { .. })
        ));
        let outcomes: Vec<_> = db
            .attempts()
            .await
            .unwrap()
            .into_iter()
            .map(|a| a.2)
            .collect();
        assert_eq!(outcomes, vec![Some("expired".into()), Some("done".into())]);
        assert_eq!(db.artifacts().await.unwrap().len(), 1);
    }

    #[tokio::test]
    async fn release_does_not_consume_an_attempt_and_failures_do() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 10_000).await;
        db.add_jobs(&[job("a", 2)]).await.unwrap();
        let w = worker(&db).await;
        let j = lease(&db, &w).await;
        db.release(&JobRef::of(&w, &j)).await.unwrap();
        let j = lease(&db, &w).await;
        assert_eq!(
            (j.attempt, j.attempts_used),
            (2, 1),
            "token moves on, the attempt was not consumed"
        );
        let fail = |j: &LeasedJob| FailRequest {
            lease: JobRef::of(&w, j),
            error_class: x0_protocol::job::ErrorClass::Internal,
            message: "boom".into(),
            log_tail: "last lines".into(),
        };
        db.fail(&fail(&j)).await.unwrap();
        assert_eq!(db.status().await.unwrap().counts["pending"], 1);
        let j = lease(&db, &w).await;
        assert_eq!(j.attempts_used, 2);
        db.fail(&fail(&j)).await.unwrap();
        let s = db.status().await.unwrap();
        assert_eq!(s.counts["failed"], 1);
        assert_eq!(s.failures[0].error_class, Some(ErrorClass::Internal));
        assert!(matches!(db.lease(&w).await.unwrap(), LeaseOutcome::Drained));
        let (_, _, tail) = db.attempt_log("a", None).await.unwrap();
        assert_eq!(tail.as_deref(), Some("last lines"));
        assert_eq!(db.retry(Some("a")).await.unwrap(), 1);
        assert_eq!(lease(&db, &w).await.attempts_used, 1);
    }

    #[tokio::test]
    async fn only_the_worker_holding_a_lease_and_its_secret_can_heartbeat_complete_fail_or_release_it()
     {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 10_000).await;
        db.add_jobs(&[job("a", 3)]).await.unwrap();
        let (holder, other) = (worker(&db).await, worker(&db).await);
        let j = lease(&db, &holder).await;
        let r = |w: &str| JobRef::of(w, &j);
        let fail = |w: &str| bad_input(w, &j, "forged");
        // Another registered worker with the right job id and attempt: refused every way.
        assert!(matches!(
            db.heartbeat(&r(&other), None).await,
            Err(DbError::Stale { .. })
        ));
        assert!(matches!(
            db.fail(&fail(&other)).await,
            Err(DbError::NotHolder { .. })
        ));
        assert!(matches!(
            db.release(&r(&other)).await,
            Err(DbError::NotHolder { .. })
        ));
        let promoted = std::sync::atomic::AtomicBool::new(false);
        let forged = db
            .complete(&complete(&other, &j), |_, _| {
                promoted.store(true, std::sync::atomic::Ordering::SeqCst);
                Ok(vec![])
            })
            .await;
        assert!(matches!(forged, Err(DbError::Stale { .. })), "{forged:?}");
        assert!(
            !promoted.load(std::sync::atomic::Ordering::SeqCst),
            "promoted for a forger"
        );
        // The holder's own id (it shows in statuses and logs) without the lease's secret:
        // refused every way too.
        let mut guessed = j.clone();
        guessed.lease_secret = "0".repeat(32);
        let g = JobRef::of(&holder, &guessed);
        assert!(matches!(
            db.heartbeat(&g, None).await,
            Err(DbError::Stale { .. })
        ));
        assert!(matches!(
            db.fail(&bad_input(&holder, &guessed, "forged")).await,
            Err(DbError::NotHolder { .. })
        ));
        assert!(matches!(
            db.release(&g).await,
            Err(DbError::NotHolder { .. })
        ));
        let forged = db
            .complete(&complete(&holder, &guessed), |_, _| {
                promoted.store(true, std::sync::atomic::Ordering::SeqCst);
                Ok(vec![])
            })
            .await;
        assert!(matches!(forged, Err(DbError::Stale { .. })), "{forged:?}");
        assert!(!promoted.load(std::sync::atomic::Ordering::SeqCst));
        // 128 random bits, as hex.
        assert_eq!(j.lease_secret.len(), 32);
        // The lease is untouched: its holder heartbeats and completes it.
        assert_eq!(db.status().await.unwrap().counts["leased"], 1);
        db.heartbeat(&r(&holder), None).await.unwrap();
        db.complete(&complete(&holder, &j), |_, _| Ok(vec![]))
            .await
            .unwrap();
        assert_eq!(db.status().await.unwrap().counts["done"], 1);
    }

    #[tokio::test]
    async fn a_replan_gives_new_parameters_and_requeues_the_finished_with_their_dependents() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 10_000).await;
        let w = a_then_b(&db).await;
        for _ in 0..2 {
            let j = lease(&db, &w).await;
            db.complete(&complete(&w, &j), |_, _| Ok(vec![]))
                .await
                .unwrap();
        }
        let mut new_a = job("a", 3);
        new_a.params = serde_json::json!({"ms": 5});
        let changed = db
            .changed_params(&[new_a.clone(), job("b", 3)])
            .await
            .unwrap();
        assert_eq!(changed, vec![("compute".to_string(), "a".to_string())]);
        let keys = db.replan("compute", "a", &new_a.params).await.unwrap();
        assert_eq!(keys, vec!["a", "b"]);
        assert_eq!(db.params("compute", "a").await.unwrap(), new_a.params);
        assert_eq!(db.status().await.unwrap().counts["pending"], 2);
        let history = db.invalidations().await.unwrap();
        assert_eq!(
            history,
            vec![
                ("a".to_string(), "done".to_string(), "replan".to_string()),
                ("b".to_string(), "done".to_string(), "replan".to_string())
            ]
        );
        // A leased job is not replanned.
        let _j = lease(&db, &w).await;
        assert!(matches!(
            db.replan("compute", "a", &serde_json::json!({"ms": 7}))
                .await,
            Err(DbError::Invalid(_))
        ));
        assert!(db.changed_params(&[new_a]).await.unwrap().is_empty());
    }

    #[tokio::test]
    async fn error_classes_are_typed_in_the_database() {
        for c in ErrorClass::ALL {
            assert_eq!(ErrorClass::parse(c.as_str()), Some(c));
            assert_eq!(ErrorClass::ALL[c.index()], c);
            // The wire's name is the database's.
            assert_eq!(serde_json::to_value(c).unwrap(), c.as_str());
        }
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 10_000).await;
        db.add_jobs(&[job("a", 1)]).await.unwrap();
        let e = sqlx::query("UPDATE jobs SET error_class = 'bad input' WHERE key = 'a'")
            .execute(&db.pool)
            .await
            .unwrap_err();
        assert!(e.to_string().contains("must be an ErrorClass"), "{e}");
        for c in ErrorClass::ALL {
            sqlx::query("UPDATE jobs SET error_class = ? WHERE key = 'a'")
                .bind(c.as_str())
                .execute(&db.pool)
                .await
                .unwrap();
        }
    }

    #[tokio::test]
    async fn a_worker_id_never_issued_gets_no_lease_and_failure_messages_are_bounded() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 10_000).await;
        db.add_jobs(&[job("a", 3)]).await.unwrap();
        assert!(matches!(
            db.lease("w9999-forged-1").await,
            Err(DbError::UnknownWorker(_))
        ));
        assert_eq!(db.status().await.unwrap().counts["pending"], 1);
        let w = worker(&db).await;
        let j = lease(&db, &w).await;
        db.fail(&bad_input(&w, &j, "x".repeat(1 << 20)))
            .await
            .unwrap();
        let s = db.status().await.unwrap();
        let stored = s.failures[0].message.as_deref().unwrap_or_default();
        assert_eq!(stored.chars().count(), MAX_ERROR_MESSAGE_CHARS);
    }

    #[tokio::test]
    async fn force_requeues_a_done_job_and_its_finished_dependents_and_records_it() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 10_000).await;
        let mut b = job("b", 3);
        b.deps = vec![("compute".into(), "a".into())];
        let mut c = job("c", 3);
        c.deps = vec![("compute".into(), "b".into())];
        db.add_jobs(&[job("a", 3), b, c, job("d", 3)])
            .await
            .unwrap();
        let w = worker(&db).await;
        for _ in 0..4 {
            let j = lease(&db, &w).await;
            db.complete(&complete(&w, &j), |_, _| {
                Ok(vec![("x".into(), 1, "00".into())])
            })
            .await
            .unwrap();
        }
        assert_eq!(db.status().await.unwrap().counts["done"], 4);
        // The plain retry refuses a done job; --force takes it and what depends on it.
        assert!(matches!(
            db.retry(Some("b")).await,
            Err(DbError::Invalid(_))
        ));
        assert_eq!(db.invalidate("b").await.unwrap(), vec!["b", "c"]);
        let s = db.status().await.unwrap();
        assert_eq!((s.counts["done"], s.counts["pending"]), (2, 2));
        let arts: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM artifacts")
            .fetch_one(&db.pool)
            .await
            .unwrap();
        assert_eq!(arts, 2, "the re-queued jobs' artifact records are gone");
        assert_eq!(
            db.invalidations().await.unwrap(),
            vec![
                ("b".to_string(), "done".to_string(), "b".to_string()),
                ("c".to_string(), "done".to_string(), "b".to_string())
            ]
        );
        // Pending now: nothing to force. A job with a leased dependent is refused.
        assert!(matches!(db.invalidate("b").await, Err(DbError::Invalid(_))));
        let j = lease(&db, &w).await;
        assert_eq!(j.key, "b");
        db.complete(&complete(&w, &j), |_, _| Ok(vec![]))
            .await
            .unwrap();
        let j = lease(&db, &w).await;
        assert_eq!(j.key, "c");
        assert!(matches!(db.invalidate("a").await, Err(DbError::Invalid(_))));
        assert!(matches!(
            db.invalidate("zz").await,
            Err(DbError::NotFound(_))
        ));
    }

    #[tokio::test]
    async fn bad_input_fails_at_once_and_cancels_dependents() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 10_000).await;
        let w = a_then_b(&db).await;
        let j = lease(&db, &w).await;
        db.fail(&bad_input(&w, &j, "scene_gt.json: ..."))
            .await
            .unwrap();
        let s = db.status().await.unwrap();
        assert_eq!((s.counts["failed"], s.counts["cancelled"]), (1, 1));
        assert!(matches!(db.lease(&w).await.unwrap(), LeaseOutcome::Drained));
    }

    #[tokio::test]
    async fn expiry_after_the_last_attempt_fails_with_timeout() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 20).await;
        db.add_jobs(&[job("a", 1)]).await.unwrap();
        let w = worker(&db).await;
        lease(&db, &w).await;
        tokio::time::sleep(Duration::from_millis(40)).await;
        db.reap(now_ms()).await.unwrap();
        let s = db.status().await.unwrap();
        assert_eq!(s.counts["failed"], 1);
        assert_eq!(s.failures[0].error_class, Some(ErrorClass::Timeout));
    }

    #[tokio::test]
    async fn snapshot_is_a_consistent_copy() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 10_000).await;
        db.add_jobs(&[job("a", 3), job("b", 3)]).await.unwrap();
        let snap = dir.path().join("snap.db");
        db.snapshot(&snap).await.unwrap();
        let copy = Db::open(&snap, false, QueueConfig::default())
            .await
            .unwrap();
        assert_eq!(copy.status().await.unwrap().total, 2);
    }

    /// The fencing check the artifact upload relies on: only the current (job, attempt) of a
    /// leased job passes; an older attempt, a finished job or an unknown job does not.
    #[tokio::test]
    async fn check_lease_passes_only_the_current_lease() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 10_000).await;
        db.add_jobs(&[job("a", 3)]).await.unwrap();
        let w = worker(&db).await;
        let a = lease(&db, &w).await;
        assert_eq!(a.attempt, 1);
        db.check_lease(a.job_id, 1).await.unwrap();
        for stale in [0, 2] {
            let e = db.check_lease(a.job_id, stale).await.unwrap_err();
            assert!(
                matches!(e, DbError::Stale { attempt, .. } if attempt == stale),
                "{e}"
            );
        }
        assert!(matches!(
            db.check_lease(a.job_id + 7, 1).await,
            Err(DbError::NotFound(_))
        ));
        db.complete(&complete(&w, &a), |_, _| Ok(vec![]))
            .await
            .unwrap();
        assert!(matches!(
            db.check_lease(a.job_id, 1).await,
            Err(DbError::Stale { .. })
        ));
        assert_eq!(
            db.job_kind_key(a.job_id).await.unwrap(),
            ("compute".into(), "a".into())
        );
        assert!(matches!(
            db.job_kind_key(a.job_id + 7).await,
            Err(DbError::NotFound(_))
        ));
    }

    /// A lease lasts its TTL from the moment it is taken: not reaped before, reaped after.
    #[tokio::test]
    async fn a_lease_expires_after_its_ttl_and_not_before() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 60_000).await;
        db.add_jobs(&[job("a", 3)]).await.unwrap();
        let w = worker(&db).await;
        let t0 = now_ms();
        let a = lease(&db, &w).await;
        assert_eq!(a.lease_ttl_ms, 60_000);
        assert_eq!(
            db.reap(t0 + 59_000).await.unwrap(),
            0,
            "reaped within its TTL"
        );
        db.check_lease(a.job_id, a.attempt).await.unwrap();
        // A heartbeat extends the lease by the TTL from now.
        let r = JobRef::of(&w, &a);
        db.heartbeat(&r, None).await.unwrap();
        // The job's progress rides on heartbeats; `x0 status` shows it on the worker, and a
        // heartbeat without one keeps the last.
        let p = Progress {
            stage: "images".into(),
            done: 3,
            total: 8,
            elapsed_s: 30.0,
        };
        db.heartbeat(&r, Some(&p)).await.unwrap();
        db.heartbeat(&r, None).await.unwrap();
        let shown = |st: Status| st.workers.into_iter().find_map(|x| x.progress);
        assert_eq!(shown(db.status().await.unwrap()), Some(p.clone()));
        assert_eq!(p.eta_s(), Some(50.0));
        assert_eq!(p.to_string(), "images 3/8, 50 s left");
        assert_eq!(db.reap(now_ms() + 59_000).await.unwrap(), 0);
        assert_eq!(db.reap(now_ms() + 61_000).await.unwrap(), 1);
        // The reaped lease's heartbeat is refused.
        assert!(matches!(
            db.heartbeat(&r, None).await,
            Err(DbError::Stale { .. })
        ));
        assert!(db.check_lease(a.job_id, a.attempt).await.is_err());
        // Leased again (past the retry's backoff), the job starts with no progress.
        sqlx::query("UPDATE jobs SET not_before = 0")
            .execute(&db.pool)
            .await
            .unwrap();
        let b = lease(&db, &w).await;
        assert_eq!(b.job_id, a.job_id);
        assert_eq!(shown(db.status().await.unwrap()), None);
    }

    /// Worker ids are unique, name their host and pid; the run's record is written once; the
    /// done span covers the accepted attempts.
    #[tokio::test]
    async fn workers_the_run_record_and_the_done_span() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 10_000).await;
        let (w1, w2) = (worker(&db).await, worker(&db).await);
        assert_eq!((w1.as_str(), w2.as_str()), ("w0001-h-1-e0", "w0002-h-1-e0"));
        // A later coordinator start (a restore from a snapshot that lacks w2) never issues
        // w2's id again.
        let db3 = db.clone().with_epoch(3);
        sqlx::query("DELETE FROM workers WHERE id = ?")
            .bind(&w2)
            .execute(&db.pool)
            .await
            .unwrap();
        assert_eq!(worker(&db3).await, "w0002-h-1-e3");
        assert_eq!(db.run_dir().await.unwrap(), None);
        db.init_run("/runs/r1", Some("/data/lmo"), Some("test"), Some("bop19"))
            .await
            .unwrap();
        db.init_run("/runs/other", None, None, None).await.unwrap();
        assert_eq!(db.run_dir().await.unwrap().as_deref(), Some("/runs/r1"));
        assert_eq!(db.done_span_ms().await.unwrap(), (0, 0), "nothing done yet");
        db.add_jobs(&[job("a", 3), job("b", 3)]).await.unwrap();
        let before = now_ms();
        for _ in 0..2 {
            let j = lease(&db, &w1).await;
            tokio::time::sleep(std::time::Duration::from_millis(5)).await;
            db.complete(&complete(&w1, &j), |_, _| Ok(vec![]))
                .await
                .unwrap();
        }
        let (first, last) = db.done_span_ms().await.unwrap();
        assert!(
            before <= first && first + 10 <= last && last <= now_ms(),
            "{first} {last}"
        );
    }

    /// `status` counts every state, in all and per kind, names the failures, shows each
    /// worker's current job, jobs done and heartbeat age, and rates the completions of the
    /// last minute only (none from a single one); `attempts`, `attempt_log` and `artifacts`
    /// read back what was recorded.
    #[tokio::test]
    async fn status_and_the_read_only_queries_report_what_happened() {
        let dir = tempfile::tempdir().unwrap();
        let db = db(&dir, 10_000).await;
        let (w1, w2) = (worker(&db).await, worker(&db).await);
        db.add_jobs(&[job("a", 3)]).await.unwrap();
        let a = lease(&db, &w1).await;
        let art = |_: &str, key: &str| Ok(vec![(format!("{key}/out.txt"), 3, "abc".into())]);
        db.complete(&complete(&w1, &a), art).await.unwrap();
        let one = db.status().await.unwrap();
        let no_rate = (one.jobs_per_s, one.eta_s);
        assert_eq!(no_rate, (None, None), "one completion gives no rate");
        for key in ["b", "old"] {
            db.add_jobs(&[job(key, 3)]).await.unwrap();
            let j = lease(&db, &w1).await;
            let req = complete(&w1, &j);
            db.complete(&req, |_, _| Ok(vec![])).await.unwrap();
        }
        db.add_jobs(&[job("c", 3)]).await.unwrap();
        let c = lease(&db, &w1).await;
        db.fail(&bad_input(&w1, &c, "broken")).await.unwrap();
        db.add_jobs(&[job("e", 3)]).await.unwrap();
        assert_eq!(lease(&db, &w2).await.key, "e");
        let mut d = job("d", 3);
        d.kind = "onboard".into();
        db.add_jobs(&[d]).await.unwrap();
        // The clock moved on: `a` done 30 s ago, `b` 10 s ago, `old` two minutes ago (out of
        // the rate's minute); both workers last heard from 5 s ago.
        let t = now_ms();
        for (key, ago) in [("a", 30_000), ("b", 10_000), ("old", 120_000)] {
            let q = sqlx::query("UPDATE jobs SET done_at = ? WHERE key = ?");
            q.bind(t - ago).bind(key).execute(db.pool()).await.unwrap();
        }
        let q = sqlx::query("UPDATE workers SET last_heartbeat = ?").bind(t - 5_000);
        q.execute(db.pool()).await.unwrap();
        let s = db.status().await.unwrap();
        let late = now_ms() - t;

        let counts: Vec<i64> = STATES.iter().map(|k| s.counts[*k]).collect();
        assert_eq!(
            counts,
            [1, 1, 3, 1, 0],
            "pending, leased, done, failed, cancelled"
        );
        assert_eq!(s.total, 6);
        let compute = &s.by_kind["compute"];
        let by_state = (compute["done"], compute["failed"], compute["leased"]);
        assert_eq!(by_state, (3, 1, 1));
        assert_eq!(s.by_kind["onboard"].values().collect::<Vec<_>>(), [&1]);
        assert_eq!(s.failures.len(), 1);
        let f = &s.failures[0];
        assert_eq!((f.kind.as_str(), f.key.as_str()), ("compute", "c"));
        assert_eq!(f.error_class, Some(x0_protocol::job::ErrorClass::BadInput));
        assert_eq!((f.message.as_deref(), f.attempts_used), (Some("broken"), 1));
        let ws: Vec<_> = s
            .workers
            .iter()
            .map(|w| (w.worker_id.as_str(), w.current_job.as_deref(), w.jobs_done))
            .collect();
        assert_eq!(ws, [(w1.as_str(), None, 3), (w2.as_str(), Some("e"), 0)]);
        for w in &s.workers {
            assert!(
                (5_000..=5_000 + late).contains(&w.last_heartbeat_ms_ago),
                "{w:?}"
            );
        }
        // Two completions in the last minute, the first 30 s (and the time `status` took)
        // before its clock: 2 / 30 per second, two jobs to go.
        let rate = s.jobs_per_s.expect("a rate from two completions");
        let (slowest, fastest) = (2000.0 / (30_000 + late) as f64, 2.0 / 30.0);
        assert!(
            (slowest..=fastest).contains(&rate),
            "{slowest} <= {rate} <= {fastest}"
        );
        let eta = s.eta_s.unwrap();
        assert!(
            (eta * rate - 2.0).abs() < 1e-9,
            "two to go: {eta} s at {rate}/s"
        );

        let attempts = db.attempts().await.unwrap();
        let outcomes: Vec<_> = attempts
            .iter()
            .map(|(k, n, o)| (k.as_str(), *n, o.as_deref()))
            .collect();
        let done = Some("done");
        let expected = [
            ("a", 1, done),
            ("b", 1, done),
            ("old", 1, done),
            ("c", 1, Some("failed")),
            ("e", 1, None),
        ];
        assert_eq!(outcomes, expected);
        assert_eq!(db.attempt_log("c", Some(1)).await.unwrap().0, "compute");
        assert_eq!(db.attempt_log("e", None).await.unwrap().1, 1);
        match db.attempt_log("a", Some(2)).await {
            Err(DbError::NotFound(m)) => assert_eq!(m, "no attempt of job a numbered 2"),
            other => panic!("{other:?}"),
        }
        let none = db.attempt_log("zz", None).await;
        assert!(matches!(none, Err(DbError::NotFound(_))), "{none:?}");
        let arts = db.artifacts().await.unwrap();
        let a_out = (
            "a".to_string(),
            "a/out.txt".to_string(),
            3,
            "abc".to_string(),
        );
        assert_eq!(arts, [a_out]);
        // A job no longer done lists none of its artifacts.
        db.invalidate("a").await.unwrap();
        assert_eq!(db.artifacts().await.unwrap(), []);
    }
}
