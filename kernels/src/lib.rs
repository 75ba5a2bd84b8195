//! x0 kernels: CubeCL GPU kernels (3DGS projection, rasterization and backward, Adam, retrieval
//! top-k) with plain-Rust CPU references, and device discovery and pinning.
//!
//! Not built yet: this crate is a workspace member so that the layout of the design card holds
//! from the start. The kernels issue fills it in; see ARCHITECTURE.md.
