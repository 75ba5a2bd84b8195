//! PnP + RANSAC without OpenCV: Lambda Twist P3P (Persson & Nordberg, ECCV 2018) as the
//! minimal solver ([`p3p`]); MSAC (truncated quadratic) scoring, adaptive termination, local
//! optimisation of every new best model and a final Levenberg–Marquardt polish on the inliers
//! ([`solve_ransac`]); EPnP (Lepetit et al., IJCV 2009), a non-minimal solver for callers with
//! clean correspondences, planar ones included ([`epnp`]; RANSAC does not call it); and the
//! synthetic problems `x0 bench pnp` solves ([`synthetic`]).
//!
//! A crate of its own, with nothing of the GPU under it, so that its tests (each module's own
//! and `tests/solvers.rs`) and a mutation run (`cargo mutants -p x0-pnp`) rebuild it in seconds.
//!
//! Conventions: `K` is row-major, pixel coordinates are the image's (pixel centres at +0.5 are
//! the caller's business: 2D points are used as given), poses are object-to-camera
//! `x_cam = R·X + t`. Degenerate or non-finite solutions are dropped, never returned.

#![forbid(unsafe_code)]

mod epnp;
mod p3p;
mod ransac;
pub mod synthetic;

pub use epnp::epnp;
pub use p3p::p3p;
pub use ransac::{PnpResult, RansacConfig, solve_ransac};
pub use synthetic::{SyntheticProblem, success, synthetic_problem};
