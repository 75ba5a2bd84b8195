//! x0 worker: one process per GPU that leases jobs from the coordinator, runs them through
//! `x0-jobs`, commits artifacts atomically and heartbeats.
//!
//! Not built yet: this crate is a workspace member so that the layout of the design card holds
//! from the start. The job-system issue fills it in; see ARCHITECTURE.md.
