//! What happens after a run: [`records`] reads a run's jobs, attempts, workers and recorded
//! artifacts once (from the newer of the coordinator's local database and the newest snapshot),
//! [`merge`] turns the recorded per-scene CSVs into one validated BOP results file, and
//! [`report`] renders the HTML report with its plots.

#![forbid(unsafe_code)]

pub mod merge;
pub mod records;
pub mod report;
