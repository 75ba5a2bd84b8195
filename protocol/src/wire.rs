//! The HTTP API's request and response bodies (JSON, under `/v1/`). Shared by the coordinator
//! and the worker so the two cannot drift apart.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

pub const API: &str = "/v1";

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RegisterRequest {
    pub host: String,
    pub pid: u32,
    /// Backend, name, UUID, PCI bus id, memory, as the worker found them.
    pub device: serde_json::Value,
    /// SLURM_JOB_ID, SLURM_ARRAY_TASK_ID, SLURM_PROCID, SLURM_LOCALID, JOB_COMPLETION_INDEX, ...
    pub scheduler: BTreeMap<String, String>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RegisterResponse {
    pub worker_id: String,
    pub lease_ttl_ms: u64,
    pub heartbeat_ms: u64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LeaseRequest {
    pub worker_id: String,
    /// Long-poll: wait up to this long for a job.
    #[serde(default)]
    pub wait_ms: u64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LeasedJob {
    pub job_id: i64,
    pub kind: String,
    pub key: String,
    pub params: serde_json::Value,
    /// The fencing token: send it back with every heartbeat, completion, failure or release.
    pub attempt: i64,
    /// This lease's secret (only its holder has it): sent back with the fencing token.
    pub lease_secret: String,
    pub attempts_used: i64,
    pub max_attempts: i64,
    /// Relative to the run folder: where to write artifacts (promoted on completion).
    pub out_dir: String,
    /// Relative to the run folder: the attempt's log file.
    pub log_path: String,
    pub lease_ttl_ms: u64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LeaseResponse {
    pub job: Option<LeasedJob>,
    /// No job is pending or leased any more: the worker may exit.
    pub drained: bool,
}

/// A lease as its holder names it in heartbeat, release, completion and failure.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JobRef {
    pub worker_id: String,
    pub job_id: i64,
    pub attempt: i64,
    pub lease_secret: String,
}

impl JobRef {
    /// The lease `job`, held by `worker_id`.
    pub fn of(worker_id: &str, job: &LeasedJob) -> JobRef {
        JobRef {
            worker_id: worker_id.to_string(),
            job_id: job.job_id,
            attempt: job.attempt,
            lease_secret: job.lease_secret.clone(),
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ArtifactEntry {
    /// Relative to the job's output folder.
    pub path: String,
    pub size: u64,
    pub sha256: String,
}

/// `/heartbeat`: the lease held, and how far its job is.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct HeartbeatRequest {
    /// The lease extended (its fields sit at the top level of the JSON).
    #[serde(flatten)]
    pub lease: JobRef,
    /// The job's latest progress, where it reports any.
    #[serde(default)]
    pub progress: Option<crate::job::Progress>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CompleteRequest {
    /// The lease completed (its fields sit at the top level of the JSON).
    #[serde(flatten)]
    pub lease: JobRef,
    pub artifacts: Vec<ArtifactEntry>,
    #[serde(default)]
    pub stage_ms: BTreeMap<String, f64>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FailRequest {
    /// The lease failed (its fields sit at the top level of the JSON).
    #[serde(flatten)]
    pub lease: JobRef,
    /// Decides the retry: `bad_input` is permanent.
    pub error_class: crate::job::ErrorClass,
    pub message: String,
    #[serde(default)]
    pub log_tail: String,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RetryRequest {
    pub key: String,
    /// Re-queue a job that finished (done included) and its finished dependents.
    #[serde(default)]
    pub force: bool,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Failure {
    pub kind: String,
    pub key: String,
    pub error_class: Option<crate::job::ErrorClass>,
    pub message: Option<String>,
    pub attempts_used: i64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct WorkerInfo {
    pub worker_id: String,
    pub host: String,
    pub current_job: Option<String>,
    /// The current job's progress, as its last heartbeat reported it.
    #[serde(default)]
    pub progress: Option<crate::job::Progress>,
    pub last_heartbeat_ms_ago: i64,
    pub jobs_done: i64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Status {
    /// pending, leased, done, failed, cancelled → count.
    pub counts: BTreeMap<String, i64>,
    pub total: i64,
    /// kind → state → count.
    pub by_kind: BTreeMap<String, BTreeMap<String, i64>>,
    pub failures: Vec<Failure>,
    pub workers: Vec<WorkerInfo>,
    /// Seconds to go at the rate of the last minute, when known.
    pub eta_s: Option<f64>,
    pub jobs_per_s: Option<f64>,
}

impl Status {
    /// Nothing is pending or leased: the queue has run to its end (done, failed or cancelled).
    pub fn settled(&self) -> bool {
        ["pending", "leased"]
            .iter()
            .all(|s| self.counts.get(*s).copied().unwrap_or(0) == 0)
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ErrorBody {
    pub error: String,
}
