//! A compiled-in CUDA or HIP runtime whose vendor library is missing is an error, never a
//! crash: `x0 devices` reports it, `--backend cuda|hip` (a worker's `X0_BACKEND`) refuses to
//! start with the reason, and `--backend auto` falls back to the CPU reference saying why.
//! Built with `--features cuda,hip` (`tests/run.sh` does). Where the library is there (a GPU
//! machine), the missing-library half is skipped, and says so.
#![cfg(any(feature = "cuda", feature = "hip"))]

use x0_kernels::backend::{self, enumerate};
use x0_kernels::device::Backend;
use x0_kernels::engine::{BackendChoice, Engine, EngineOptions};

fn open(backend: BackendChoice) -> Result<Engine, String> {
    let opts = EngineOptions {
        backend,
        device: None,
        allow_software: false,
    };
    // No environment: the scheduler's variables must not decide this test.
    Engine::open_with_env(&opts, &|_| None).map_err(|e| e.to_string())
}

/// `backend`'s vendor library is missing here (`probe` says why): every entry point says so.
fn refused_without_its_library(b: Backend, choice: BackendChoice, probe: Result<(), String>) {
    let Err(why) = probe else {
        eprintln!("{b:?}: its vendor library loads here; the missing-library half is skipped");
        return;
    };
    let report = enumerate(b);
    assert!(report.compiled, "{b:?} is compiled in");
    assert!(report.devices.is_empty());
    assert_eq!(report.error.as_deref(), Some(why.as_str()));
    assert!(why.contains("cannot be loaded"), "{why}");
    let Err(e) = open(choice) else {
        panic!("{b:?} opened without its library");
    };
    assert!(e.contains("cannot be loaded"), "{e}");
    // auto goes on to the next backend, and at the end to the CPU reference, with the reason
    if let Ok(Engine::Cpu(info, _)) = open(BackendChoice::Auto) {
        assert!(
            info.reason.contains(backend::backend_name(b)),
            "{}",
            info.reason
        );
    }
}

#[cfg(feature = "cuda")]
#[test]
fn cuda_without_its_library_is_an_error_not_a_crash() {
    refused_without_its_library(
        Backend::Cuda,
        BackendChoice::Cuda,
        backend::cuda_available(),
    );
}

#[cfg(feature = "hip")]
#[test]
fn hip_without_its_library_is_an_error_not_a_crash() {
    refused_without_its_library(Backend::Hip, BackendChoice::Hip, backend::hip_available());
}
