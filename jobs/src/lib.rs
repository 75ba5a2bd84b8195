//! The built-in job kinds' work as a worker runs it ([`exec`]: the [`exec::DefaultRunner`] that
//! dispatches `onboard`, `eval` and `compute` jobs) and how a run is planned from a dataset
//! ([`plan`]: one `onboard` job per object, one `eval` job per test scene, with typed
//! parameters).

#![forbid(unsafe_code)]

pub mod exec;
pub mod plan;
