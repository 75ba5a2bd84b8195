//! DINOv2 as a describer on an x0 engine: the CPU reference and the GPU engine (the kernels'
//! own device, `X0_TEST_BACKEND`: vulkan by default, lavapipe in CI) give the same unit
//! descriptors, valid where the mask holds at the patch centre; the engine's own kernels still
//! run on the shared device afterwards.

use std::path::{Path, PathBuf};

use x0_dino::Describer;
use x0_kernels::engine::Engine;

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

/// A 73 × 60 image (cut to 70 × 56: 5 × 4 patches) and a mask of its middle.
fn scene() -> (Vec<f32>, Vec<bool>, u32, u32) {
    let (w, h) = (73u32, 60u32);
    let rgb = (0..w * h * 3)
        .map(|i| 0.5 + 0.5 * ((i as f32) * 0.011).sin())
        .collect();
    let mask = (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            (10..50).contains(&x) && (5..40).contains(&y)
        })
        .collect();
    (rgb, mask, w, h)
}

fn describe(engine: &Engine) -> x0_kernels::features::DenseDescriptors {
    let d = Describer::open(&fixture("tiny/hf/model.safetensors"), None, engine).unwrap();
    let (rgb, mask, w, h) = scene();
    d.describe(&rgb, &mask, w, h).unwrap()
}

#[test]
fn descriptors_are_unit_on_the_mask_and_zero_off_it() {
    let d = describe(&Engine::cpu("test"));
    assert_eq!((d.grid_w, d.grid_h, d.stride), (5, 4, 14));
    let (_, mask, w, _) = scene();
    for (p, v) in d.desc.chunks_exact(32).enumerate() {
        let (cx, cy) = d.centre(p);
        let on = mask[cy as usize * w as usize + cx as usize];
        assert_eq!(d.valid[p], on, "patch {p}");
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        let want = if on { 1.0 } else { 0.0 };
        assert!((norm - want).abs() < 1e-5, "patch {p}: norm {norm}");
    }
    assert!(d.valid.iter().any(|v| *v) && !d.valid.iter().all(|v| *v));
}

/// The shifted grid's token at (2i + p, 2j + q) is the patch token (i, j) of the image seen from
/// that pass's offset (−4 for p = 0, +3 for p = 1; black beyond the image): every pass lands
/// where its centre is, and the mask is read there.
#[test]
fn the_shifted_grid_interleaves_four_passes_at_stride_seven() {
    use x0_dino::Grid;
    let e = Engine::cpu("test");
    let path = fixture("tiny/hf/model.safetensors");
    let patch = Describer::open(&path, None, &e).unwrap();
    let shifted = Describer::open(&path, None, &e)
        .unwrap()
        .with_grid(Grid::Shifted);
    assert_eq!((patch.stride(), shifted.stride()), (14, 7));
    assert!(
        shifted.name().contains("/layer2/grid7/sha256:"),
        "{}",
        shifted.name()
    );
    let (rgb, mask, w, h) = scene();
    let s = shifted.describe(&rgb, &mask, w, h).unwrap();
    // 73 × 60 at stride 7: 10 × 8.
    assert_eq!((s.grid_w, s.grid_h, s.stride), (10, 8, 7));
    let (w, h) = (w as isize, h as isize);
    for (q, oy) in [(0, -4isize), (1, 3)] {
        for (p, ox) in [(0, -4isize), (1, 3)] {
            let (cols, rows) = ((10 - p + 1) / 2, (8 - q + 1) / 2);
            let (jw, jh) = (cols * 14, rows * 14);
            let mut jrgb = vec![0f32; (jw * jh * 3) as usize];
            let mut jmask = vec![false; (jw * jh) as usize];
            for y in 0..jh {
                for x in 0..jw {
                    let (sx, sy) = (x + ox, y + oy);
                    if (0..w).contains(&sx) && (0..h).contains(&sy) {
                        let (i, o) = ((sy * w + sx) as usize, (y * jw + x) as usize);
                        jrgb[o * 3..o * 3 + 3].copy_from_slice(&rgb[i * 3..i * 3 + 3]);
                        jmask[o] = mask[i];
                    }
                }
            }
            let d = patch.describe(&jrgb, &jmask, jw as u32, jh as u32).unwrap();
            assert_eq!((d.grid_w, d.grid_h), (cols as u32, rows as u32));
            for j in 0..rows as usize {
                for i in 0..cols as usize {
                    let g = (2 * j + q as usize) * 10 + 2 * i + p as usize;
                    let t = j * cols as usize + i;
                    assert_eq!(s.valid[g], d.valid[t], "pass ({p}, {q}) patch ({i}, {j})");
                    let (a, b) = (&s.desc[g * 32..(g + 1) * 32], &d.desc[t * 32..(t + 1) * 32]);
                    let diff = a
                        .iter()
                        .zip(b)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0f32, f32::max);
                    assert!(diff < 1e-5, "pass ({p}, {q}) patch ({i}, {j}): {diff}");
                }
            }
        }
    }
    assert!(
        s.valid.iter().filter(|v| **v).count() > 4 * 6,
        "{:?}",
        s.valid
    );
}

#[test]
fn the_name_carries_the_model_layer_and_weights() {
    let e = Engine::cpu("test");
    let path = fixture("tiny/official/model.pth");
    let last = Describer::open(&path, None, &e).unwrap();
    let first = Describer::open(&path, Some(1), &e).unwrap();
    assert!(
        last.name().starts_with("dinov2-custom/layer2/sha256:"),
        "{}",
        last.name()
    );
    assert_ne!(last.name(), first.name());
    let e3 = Describer::open(&path, Some(3), &e).err().unwrap();
    assert!(e3.to_string().contains("blocks 1 to 2"), "{e3}");
    let hf = Describer::open(&fixture("tiny/hf/model.safetensors"), None, &e).unwrap();
    // The same model in another file is other weights as far as a bank is concerned.
    assert_ne!(hf.name(), last.name());
}

#[cfg(any(feature = "wgpu", feature = "cuda", feature = "hip"))]
#[test]
fn the_gpu_engine_describes_as_the_cpu_reference_does() {
    use x0_kernels::engine::{BackendChoice, EngineOptions};
    let backend = match std::env::var("X0_TEST_BACKEND").as_deref() {
        Ok("cuda") => BackendChoice::Cuda,
        Ok("hip") => BackendChoice::Hip,
        _ => BackendChoice::Vulkan,
    };
    let opts = EngineOptions {
        backend,
        device: None,
        allow_software: true,
    };
    let engine = match Engine::open(&opts) {
        Ok(e) => e,
        Err(e) if std::env::var("CI").is_ok_and(|v| v == "true" || v == "1") => {
            panic!("CI=true but no {backend:?} device: {e}")
        }
        Err(e) => {
            eprintln!("skipped: no {backend:?} device: {e}");
            return;
        }
    };
    let gpu = describe(&engine);
    let cpu = describe(&Engine::cpu("test"));
    assert_eq!(gpu.valid, cpu.valid);
    let worst = gpu
        .desc
        .iter()
        .zip(&cpu.desc)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-4, "largest difference {worst}");
    // The kernels still run on the device the backbone shared.
    let (rgb, mask, w, h) = scene();
    let g = engine.describe(&rgb, &mask, w, h, 8).unwrap();
    let c = Engine::cpu("test").describe(&rgb, &mask, w, h, 8).unwrap();
    assert_eq!(g.valid, c.valid);
    let worst = g
        .desc
        .iter()
        .zip(&c.desc)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(
        worst < 1e-3,
        "gradient descriptor after DINOv2: largest difference {worst}"
    );
}
