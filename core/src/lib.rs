//! Small primitives every x0 crate shares: rigid poses and rotation helpers ([`geom`]), the
//! deterministic PRNG ([`rng`]) and atomic writes with SHA-256 ([`fsutil`]).

#![forbid(unsafe_code)]

pub mod fsutil;
pub mod geom;
pub mod rng;
