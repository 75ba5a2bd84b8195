//! x0 coordinator: the run's job queue. It alone opens the SQLite database (on local disk) and
//! serves workers over HTTP: register, lease (long-poll), heartbeat, complete, fail, release,
//! status, Prometheus metrics. Leases carry a fencing token (the job's attempt number); a stale
//! completion is refused with 409 and changes nothing.

pub mod db;
pub mod protocol;
