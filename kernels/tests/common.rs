//! Shared helpers for the kernel tests.

use x0_kernels::engine::{BackendChoice, Engine, EngineOptions};

/// The Vulkan engine on whatever device is there (lavapipe in CI). Outside CI a machine
/// without Vulkan skips the GPU half of a test; in CI (`CI=true`) that is a failure.
pub fn vulkan() -> Option<Engine> {
    let opts = EngineOptions {
        backend: BackendChoice::Vulkan,
        device: None,
        allow_software: true,
    };
    match Engine::open(&opts) {
        Ok(e) => Some(e),
        Err(e) => {
            if std::env::var("CI").is_ok_and(|v| v == "true" || v == "1") {
                panic!(
                    "CI=true but no Vulkan device: {e} (install mesa-vulkan-drivers libvulkan1)"
                );
            }
            eprintln!("skipping the GPU half: {e}");
            None
        }
    }
}

/// Largest |a-b| relative to max(1, |b|)-scaled tolerance: returns (max abs error, index).
pub fn max_err(a: &[f32], b: &[f32]) -> (f64, usize) {
    assert_eq!(a.len(), b.len());
    let mut worst = (0.0, 0);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let e = (*x as f64 - *y as f64).abs();
        if e > worst.0 || e.is_nan() {
            worst = (e, i);
        }
    }
    worst
}
