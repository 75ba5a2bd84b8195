//! The contract between the coordinator and its workers: the HTTP API's bodies ([`wire`]), what
//! a job is and where its files go ([`job`]), the run folder on shared storage ([`rundir`]) and
//! the schemas of artifacts read by tools other than the job that wrote them ([`artifacts`]).
//! Both sides depend on this crate and on nothing of each other.

#![forbid(unsafe_code)]

pub mod artifacts;
pub mod job;
pub mod rundir;
pub mod wire;
