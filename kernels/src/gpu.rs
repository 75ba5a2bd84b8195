//! A compute context on one device of one CubeCL runtime, and buffer helpers.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use cubecl::client::ComputeClient;
use cubecl::ir::{StorageType, features::AtomicUsage};
use cubecl::prelude::*;
use cubecl::server::Handle;

use crate::splat::gpu::{fill_f32, fill_u32, grid};
use x0_core::counts::Counters;

/// The next [`Gpu::id`].
static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// Errors from a GPU backend.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error("GPU execution failed: {0}")]
    Execution(String),
    #[error(
        "{what} needs {bytes} bytes in one buffer, above this device's binding limit of {limit} bytes; use fewer elements per call"
    )]
    TooLarge {
        what: String,
        bytes: u64,
        limit: u64,
    },
    #[error("no usable device: {0}")]
    NoDevice(String),
}

/// Which float-atomic path the backward pass uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum AtomicPath {
    /// `Atomic<f32>::fetch_add`.
    Native,
    /// A compare-and-swap loop on the bits of an `Atomic<u32>`.
    CompareAndSwap,
}

/// A device of runtime `R`, ready to launch kernels.
pub struct Gpu<R: Runtime> {
    pub client: ComputeClient<R>,
    /// The runtime's device the client serves: other CubeCL users (burn, for the learned
    /// backbone) reach the same device, and the same client, through it.
    pub device: R::Device,
    pub atomics: AtomicPath,
    /// Largest single storage binding, bytes.
    pub max_binding: u64,
    pub name: String,
    /// Unique per opened context (clones share it): what a buffer uploaded through this
    /// context belongs to.
    pub id: u64,
    /// Launches, uploads and reads through this context (clones share them).
    pub counters: Arc<Counters>,
}

impl<R: Runtime> Clone for Gpu<R> {
    fn clone(&self) -> Self {
        Gpu {
            client: self.client.clone(),
            device: self.device.clone(),
            atomics: self.atomics,
            max_binding: self.max_binding,
            name: self.name.clone(),
            id: self.id,
            counters: self.counters.clone(),
        }
    }
}

impl<R: Runtime> Gpu<R> {
    pub fn new(
        client: ComputeClient<R>,
        device: R::Device,
        name: String,
        max_binding: u64,
    ) -> Self {
        let ty = StorageType::Atomic(f32::as_type_native_unchecked().elem_type());
        let native = client
            .properties()
            .atomic_type_usage(Type::new(ty).with_vector_size(1))
            .contains(AtomicUsage::Add);
        Gpu {
            client,
            device,
            atomics: if native {
                AtomicPath::Native
            } else {
                AtomicPath::CompareAndSwap
            },
            max_binding,
            name,
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            counters: Arc::default(),
        }
    }

    /// Counts one kernel launch; every launch site calls it.
    pub fn launched(&self) {
        self.counters.launch();
    }

    /// Forces an atomic path (tests use it to exercise compare-and-swap on devices that have
    /// native float atomics). Forcing `Native` where the device lacks it is refused.
    pub fn with_atomics(mut self, path: AtomicPath) -> Result<Self, GpuError> {
        if path == AtomicPath::Native && self.atomics != AtomicPath::Native {
            return Err(GpuError::Execution(
                "this device has no native f32 atomic add".into(),
            ));
        }
        self.atomics = path;
        Ok(self)
    }

    pub fn check_size(&self, what: &str, bytes: usize) -> Result<(), GpuError> {
        if bytes as u64 > self.max_binding {
            return Err(GpuError::TooLarge {
                what: what.into(),
                bytes: bytes as u64,
                limit: self.max_binding,
            });
        }
        Ok(())
    }

    pub fn upload_f32(&self, v: &[f32]) -> Handle {
        self.counters.upload(v.len().max(1) * 4);
        if v.is_empty() {
            return self.client.create_from_slice(f32::as_bytes(&[0.0]));
        }
        self.client.create_from_slice(f32::as_bytes(v))
    }

    pub fn upload_u32(&self, v: &[u32]) -> Handle {
        self.counters.upload(v.len().max(1) * 4);
        if v.is_empty() {
            return self.client.create_from_slice(u32::as_bytes(&[0]));
        }
        self.client.create_from_slice(u32::as_bytes(v))
    }

    /// A buffer of `n` f32 set to `value` on the device.
    pub fn full_f32(&self, n: usize, value: f32) -> Handle {
        let h = self.client.empty(n.max(1) * 4);
        self.launched();
        fill_f32::launch::<R>(
            &self.client,
            grid(n.max(1), 256),
            CubeDim::new_1d(256),
            unsafe { ArrayArg::from_raw_parts(h.clone(), n.max(1)) },
            value,
            n.max(1) as u32,
        );
        h
    }

    /// A buffer of `n` u32 set to `value` on the device.
    pub fn full_u32(&self, n: usize, value: u32) -> Handle {
        let h = self.client.empty(n.max(1) * 4);
        self.launched();
        fill_u32::launch::<R>(
            &self.client,
            grid(n.max(1), 256),
            CubeDim::new_1d(256),
            unsafe { ArrayArg::from_raw_parts(h.clone(), n.max(1)) },
            value,
            n.max(1) as u32,
        );
        h
    }

    pub fn read_f32(&self, h: &Handle, n: usize) -> Result<Vec<f32>, GpuError> {
        let bytes = self
            .client
            .read_one(h.clone())
            .map_err(|e| GpuError::Execution(format!("{e:?}")))?;
        self.counters.read(bytes.len());
        Ok(f32::from_bytes(&bytes)[..n].to_vec())
    }

    pub fn read_u32(&self, h: &Handle, n: usize) -> Result<Vec<u32>, GpuError> {
        let bytes = self
            .client
            .read_one(h.clone())
            .map_err(|e| GpuError::Execution(format!("{e:?}")))?;
        self.counters.read(bytes.len());
        Ok(u32::from_bytes(&bytes)[..n].to_vec())
    }

    /// Waits for all queued work.
    pub fn sync(&self) -> Result<(), GpuError> {
        cubecl::future::block_on(self.client.sync())
            .map_err(|e| GpuError::Execution(format!("{e:?}")))
    }
}

/// An array argument over a handle of `n` elements.
pub fn arg<R: Runtime>(h: &Handle, n: usize) -> ArrayArg<R> {
    // SAFETY: every handle passed here was allocated with at least max(n, 1) elements.
    unsafe { ArrayArg::from_raw_parts(h.clone(), n.max(1)) }
}
