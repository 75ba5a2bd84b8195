//! x0 kernels: CubeCL GPU kernels (3DGS projection, rasterization and backward, Adam, retrieval
//! top-k) with plain-Rust CPU references, and device discovery and pinning.
//!
//! Built so far: [`device`], the device-selection rules. The kernels and the backends that
//! enumerate devices come with the kernels issue; see ARCHITECTURE.md.

pub mod backend;
pub mod device;
pub mod engine;
pub mod gpu;
pub mod splat;
