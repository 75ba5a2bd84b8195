//! A run's recorded history, read once from its queue database (or newest snapshot) into plain
//! structs: jobs, attempts, workers and the artifacts the coordinator promoted. `merge` and
//! `report` work from this, never from the folders alone: only what the coordinator recorded
//! counts.

use serde::Serialize;
use sqlx::Row;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use x0_coordinator::db::{Db, DbError, QueueConfig};
use x0_protocol::rundir::{RunConfig, RunDir, RunDirError};

#[derive(Debug, thiserror::Error)]
pub enum RecordsError {
    #[error(transparent)]
    RunDir(#[from] RunDirError),
    #[error(transparent)]
    Db(#[from] DbError),
    #[error(
        "{}: no queue database at {} and no snapshot in {}; is this a run folder made by `x0 plan`?",
        run.display(), db.display(), snapshots.display()
    )]
    NoDatabase {
        run: PathBuf,
        db: PathBuf,
        snapshots: PathBuf,
    },
}

#[derive(Clone, Debug, Serialize)]
pub struct JobRecord {
    pub id: i64,
    pub kind: String,
    pub key: String,
    pub state: String,
    pub params: serde_json::Value,
    pub attempts_used: i64,
    pub error_class: Option<String>,
    pub error_message: Option<String>,
    pub created_at: i64,
    pub done_at: Option<i64>,
    pub stage_ms: BTreeMap<String, f64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct AttemptRecord {
    pub kind: String,
    pub key: String,
    pub attempt: i64,
    pub worker_id: String,
    pub host: Option<String>,
    pub queued_at: Option<i64>,
    pub started_at: i64,
    pub ended_at: Option<i64>,
    /// `done`, `failed`, `expired` (the lease ran out: a lost worker) or `released` (drained,
    /// e.g. preempted); None while running.
    pub outcome: Option<String>,
    pub error_class: Option<String>,
}

#[derive(Clone, Debug, Serialize)]
pub struct WorkerRecord {
    pub id: String,
    pub host: String,
    pub device: serde_json::Value,
    pub scheduler: serde_json::Value,
    pub registered_at: i64,
}

#[derive(Clone, Debug, Serialize)]
pub struct ArtifactRecord {
    pub kind: String,
    pub key: String,
    /// Relative to the run folder (`eval/000001/results.csv`).
    pub path: String,
    pub size: i64,
    pub sha256: String,
}

/// Everything recorded about a run.
#[derive(Clone, Debug, Serialize)]
pub struct RunRecords {
    pub run: PathBuf,
    pub config: RunConfig,
    /// The database file read (the coordinator's, or a snapshot).
    pub source: PathBuf,
    pub jobs: Vec<JobRecord>,
    pub attempts: Vec<AttemptRecord>,
    pub workers: Vec<WorkerRecord>,
    /// Artifacts of `done` jobs only.
    pub artifacts: Vec<ArtifactRecord>,
}

fn json_or_null(s: Option<String>) -> serde_json::Value {
    s.and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(serde_json::Value::Null)
}

/// A run's queue as read after (or beside) the coordinator: which file, opened.
pub struct NewestQueue {
    pub config: RunConfig,
    /// This host's database or the run's newest snapshot.
    pub path: PathBuf,
    pub db: Db,
}

/// The newer of this host's queue database and the run's newest snapshot, by content: the
/// later last state change (`jobs.updated_at`), this host's database on a tie. The coordinator
/// may have run on another node, in which case only its snapshots are here; and file times do
/// not tell (in WAL mode `queue.db` keeps its last checkpoint's time, so after a crash an older
/// snapshot looked newer than the database that had moved on). Each file is opened once; the
/// one chosen is returned open.
pub async fn open_newest(run: &Path) -> Result<NewestQueue, RecordsError> {
    let rd = RunDir::new(run);
    let config = rd.read_config()?;
    let open = |p: PathBuf| async move {
        let db = Db::open(&p, false, QueueConfig::default()).await?;
        Ok::<_, RecordsError>((p, db))
    };
    let (path, db) = match (
        config.db_path.exists().then(|| config.db_path.clone()),
        rd.newest_snapshot(),
    ) {
        (Some(local), Some(snap)) => {
            let (local, snap) = (open(local).await?, open(snap).await?);
            let (keep, other) = if snap.1.last_change().await? > local.1.last_change().await? {
                (snap, local)
            } else {
                (local, snap)
            };
            other.1.close().await;
            keep
        }
        (Some(local), None) => open(local).await?,
        (None, Some(snap)) => open(snap).await?,
        (None, None) => {
            return Err(RecordsError::NoDatabase {
                run: run.to_path_buf(),
                db: config.db_path.clone(),
                snapshots: rd.snapshots_dir(),
            });
        }
    };
    Ok(NewestQueue { config, path, db })
}

impl RunRecords {
    pub async fn load(run: &Path) -> Result<RunRecords, RecordsError> {
        let NewestQueue {
            config,
            path: source,
            db,
        } = open_newest(run).await?;
        let r = Self::read(&db).await;
        db.close().await;
        let (jobs, attempts, workers, artifacts) = r?;
        Ok(RunRecords {
            run: run.to_path_buf(),
            config,
            source,
            jobs,
            attempts,
            workers,
            artifacts,
        })
    }

    #[allow(clippy::type_complexity)]
    async fn read(
        db: &Db,
    ) -> Result<
        (
            Vec<JobRecord>,
            Vec<AttemptRecord>,
            Vec<WorkerRecord>,
            Vec<ArtifactRecord>,
        ),
        DbError,
    > {
        let pool = db.pool();
        let jobs = sqlx::query("SELECT id, kind, key, state, params, attempts_used, error_class, error_message, created_at, done_at, stage_ms FROM jobs ORDER BY id")
            .fetch_all(pool).await.map_err(DbError::from)?
            .into_iter()
            .map(|r| JobRecord {
                id: r.get(0),
                kind: r.get(1),
                key: r.get(2),
                state: r.get(3),
                params: json_or_null(r.get(4)),
                attempts_used: r.get(5),
                error_class: r.get(6),
                error_message: r.get(7),
                created_at: r.get(8),
                done_at: r.get(9),
                stage_ms: r
                    .get::<Option<String>, _>(10)
                    .and_then(|s| serde_json::from_str(&s).ok())
                    .unwrap_or_default(),
            })
            .collect();
        let attempts = sqlx::query("SELECT j.kind, j.key, a.attempt, a.worker_id, a.host, a.queued_at, a.started_at, a.ended_at, a.outcome, a.error_class FROM attempts a JOIN jobs j ON j.id = a.job_id ORDER BY a.started_at, a.id")
            .fetch_all(pool).await.map_err(DbError::from)?
            .into_iter()
            .map(|r| AttemptRecord {
                kind: r.get(0),
                key: r.get(1),
                attempt: r.get(2),
                worker_id: r.get(3),
                host: r.get(4),
                queued_at: r.get(5),
                started_at: r.get(6),
                ended_at: r.get(7),
                outcome: r.get(8),
                error_class: r.get(9),
            })
            .collect();
        let workers = sqlx::query("SELECT id, host, device, scheduler_ids, registered_at FROM workers ORDER BY registered_at, id")
            .fetch_all(pool).await.map_err(DbError::from)?
            .into_iter()
            .map(|r| WorkerRecord {
                id: r.get(0),
                host: r.get(1),
                device: json_or_null(r.get(2)),
                scheduler: json_or_null(r.get(3)),
                registered_at: r.get(4),
            })
            .collect();
        let artifacts = sqlx::query("SELECT j.kind, j.key, a.path, a.size, a.sha256 FROM artifacts a JOIN jobs j ON j.id = a.job_id WHERE j.state = 'done' ORDER BY j.id, a.path")
            .fetch_all(pool).await.map_err(DbError::from)?
            .into_iter()
            .map(|r| ArtifactRecord {
                kind: r.get(0),
                key: r.get(1),
                path: r.get(2),
                size: r.get(3),
                sha256: r.get(4),
            })
            .collect();
        Ok((jobs, attempts, workers, artifacts))
    }

    /// Where a recorded artifact is.
    pub fn artifact_path(&self, a: &ArtifactRecord) -> PathBuf {
        self.run.join(&a.path)
    }

    /// A done job's recorded artifact `name` (relative to the job's folder).
    pub fn artifact(&self, kind: &str, key: &str, name: &str) -> Option<&ArtifactRecord> {
        let path = format!("{}/{name}", x0_coordinator::db::job_dir(kind, key));
        self.artifacts
            .iter()
            .find(|a| a.kind == kind && a.key == key && a.path == path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A queue at `path` whose one job last changed at `at` ms.
    async fn queue_changed_at(path: &Path, at: i64) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        let db = Db::open(path, true, QueueConfig::default()).await.unwrap();
        db.add_jobs(&[x0_coordinator::db::NewJob {
            kind: "compute".into(),
            key: "c000001".into(),
            params: serde_json::json!({"ms": 0}),
            max_attempts: 1,
            priority: 0,
            deps: vec![],
        }])
        .await
        .unwrap();
        sqlx::query("UPDATE jobs SET updated_at = ?")
            .bind(at)
            .execute(db.pool())
            .await
            .unwrap();
        db.close().await;
    }

    /// The file `open_newest` reads (closed again).
    async fn database_path(run: &Path) -> Result<(RunConfig, PathBuf), RecordsError> {
        let q = open_newest(run).await?;
        q.db.close().await;
        Ok((q.config, q.path))
    }

    /// Of this host's database and the newest snapshot, the one whose jobs changed last is
    /// read; either alone is read; neither is a `NoDatabase` error naming both places.
    #[tokio::test]
    async fn the_newer_of_database_and_snapshot_is_read_by_content_not_file_time() {
        let dir = tempfile::tempdir().unwrap();
        let rd = RunDir::new(dir.path());
        let db = dir.path().join("local/queue.db");
        rd.write_config(&RunConfig {
            dataset: None,
            split: None,
            task: None,
            db_path: db.clone(),
            created_at_ms: 0,
            features: None,
            weights: None,
            layer: None,
            grid: None,
            pca: None,
            template_size: None,
        })
        .unwrap();
        let e = database_path(dir.path()).await.unwrap_err().to_string();
        assert!(e.contains("queue.db") && e.contains("snapshots"), "{e}");
        queue_changed_at(&db, 2_000).await;
        assert_eq!(database_path(dir.path()).await.unwrap().1, db);
        let snap = rd.snapshots_dir().join("queue-000001.db");
        queue_changed_at(&snap, 1_000).await;
        // The snapshot's file is the newer (as after a crash in WAL mode, where queue.db
        // keeps its last checkpoint's time), its content the older: the database is read.
        let age = |p: &Path, secs: u64| {
            let t = std::time::SystemTime::now() - std::time::Duration::from_secs(secs);
            std::fs::File::options()
                .write(true)
                .open(p)
                .unwrap()
                .set_modified(t)
                .unwrap();
        };
        age(&db, 100);
        age(&snap, 10);
        assert_eq!(
            database_path(dir.path()).await.unwrap().1,
            db,
            "the database that moved on"
        );
        queue_changed_at(&snap, 3_000).await;
        age(&snap, 200);
        assert_eq!(
            database_path(dir.path()).await.unwrap().1,
            snap,
            "the snapshot that moved on, though its file is older"
        );
        std::fs::remove_file(&db).unwrap();
        assert_eq!(
            database_path(dir.path()).await.unwrap().1,
            snap,
            "the snapshot alone"
        );
    }
}
