//! Small primitives every x0 crate shares: rigid poses and rotation helpers ([`geom`]), the
//! deterministic PRNG ([`rng`]), atomic writes with SHA-256 ([`fsutil`]), sealed checkpoint
//! files ([`checkpoint`]) and a compute engine's work counters ([`counts`]).

#![forbid(unsafe_code)]

pub mod checkpoint;
pub mod counts;
pub mod fsutil;
pub mod geom;
pub mod rng;
