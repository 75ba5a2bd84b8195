//! x0 coordinator: owns the run's SQLite job database and serves workers over HTTP
//! (leases, heartbeats, fencing tokens).
//!
//! Not built yet: this crate is a workspace member so that the layout of the design card holds
//! from the start. The job-system issue fills it in; see ARCHITECTURE.md.
