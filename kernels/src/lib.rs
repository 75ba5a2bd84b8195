//! x0 kernels: the GPU kernels, written once in Rust with CubeCL (runtimes: wgpu/Vulkan, CUDA,
//! HIP), each with a plain-Rust CPU reference; device discovery and pinning.
//!
//! - [`splat`]: 3D Gaussian Splatting forward and backward (with the se(3) pose gradient):
//!   [`splat::cpu`] is the f64 reference, [`splat::gpu`] the kernels, [`splat::pipeline`] the
//!   host side.
//! - [`optim`]: Adam and densification statistics. [`retrieval`]: exact cosine top-k.
//!   [`features`]: the weight-free dense patch descriptor.
//! - [`device`]: the selection rules; [`backend`]: enumeration per backend (ash on Vulkan);
//!   [`engine`]: the opened backend a worker computes with; [`gpu`]: buffers and launches.

// Matrix and tile math reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

pub mod backend;
pub mod device;
pub mod engine;
pub mod features;
pub mod gpu;
pub mod optim;
pub mod retrieval;
pub mod splat;
