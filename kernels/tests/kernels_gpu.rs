//! Adam, densification statistics, retrieval and the compare-and-swap atomic path on the GPU
//! backend against the CPU reference.

mod common;

use cubecl::prelude::Runtime;
use x0_kernels::engine::{Engine, Model};
use x0_kernels::gpu::{AtomicPath, Gpu};
use x0_kernels::optim::{AdamConfig, DensifyStats, adam_cpu};
use x0_kernels::retrieval::{DeviceBank, TopK, topk_cpu};
use x0_kernels::splat::{
    Camera, Gaussians, PixelGrads, Pose, SplitMix, cpu, random_scene, test_camera,
};

#[test]
fn adam_matches_cpu_reference() {
    let Some(engine) = common::gpu() else {
        return;
    };
    let mut r = SplitMix(5);
    let n = 10_000;
    let p0: Vec<f32> = (0..n).map(|_| r.range(-1.0, 1.0) as f32).collect();
    let g: Vec<f32> = (0..n).map(|_| r.range(-1e-2, 1e-2) as f32).collect();
    let cfg = AdamConfig {
        lr: 1e-2,
        eps: 1e-8,
        ..Default::default()
    };
    let mut want = p0.clone();
    let (mut m, mut v) = (vec![0.0; n], vec![0.0; n]);
    for t in 1..=5 {
        adam_cpu(&mut want, &g, &mut m, &mut v, &cfg, t);
    }
    let mut got = p0.clone();
    engine.adam(&mut got, &g, &cfg, 5).unwrap();
    let (e, i) = common::max_err(&got, &want);
    assert!(e < 1e-6, "Adam err {e} at {i}");
    // Each step moves a parameter by about lr in the direction opposite its gradient.
    assert!((p0[0] - got[0]).signum() == g[0].signum());
}

#[test]
fn densification_stats_match_cpu_reference() {
    let Some(engine) = common::gpu() else {
        return;
    };
    let cam = test_camera(64, 48);
    let (g, pose) = random_scene(21, 120, 1);
    let mut dl = PixelGrads::zeros(&cam);
    let mut r = SplitMix(3);
    dl.color
        .iter_mut()
        .for_each(|v| *v = r.range(-1.0, 1.0) as f32);
    on_gpu!(&engine, gpu => densify_on(gpu, &cam, &g, &pose, &dl));
}

fn densify_on<R: Runtime>(gpu: &Gpu<R>, cam: &Camera, g: &Gaussians, pose: &Pose, dl: &PixelGrads) {
    let d = x0_kernels::splat::pipeline::DeviceGaussians::upload(gpu, g).unwrap();
    let stats = x0_kernels::optim::DeviceDensifyStats::new(gpu, g.len());
    let mut want = DensifyStats::new(g.len());
    for view in 0..3 {
        let p = pose.left_perturb([view as f64 * 4.0, 0.0, 0.0, 0.0, 0.05 * view as f64, 0.0]);
        let f = x0_kernels::splat::pipeline::forward(gpu, &d, cam, &p, [0.0; 3]).unwrap();
        let dc = gpu.upload_f32(&dl.color);
        let da = gpu.upload_f32(&dl.alpha);
        let dd = gpu.upload_f32(&dl.depth);
        let gr = x0_kernels::splat::pipeline::backward_device(gpu, &d, &f, &dc, &da, &dd).unwrap();
        stats.accumulate(gpu, &gr.mean2d_norm, &f.proj);
        let c = cpu::backward(g, cam, &p, [0.0; 3], dl);
        want.accumulate(&c.mean2d_norm, &c.radii);
    }
    let got = stats.read(gpu).unwrap();
    assert_eq!(got.views, want.views);
    assert_eq!(got.max_radius, want.max_radius);
    let (e, i) = common::max_err(&got.grad_sum, &want.grad_sum);
    assert!(e < 1e-3, "grad_sum err {e} at {i}");
    assert!(want.views.contains(&3.0));
}

/// Query `qi`'s top `k` from the GPU against the CPU reference: the same scores, and the same
/// indices wherever the scores are not tied.
fn assert_ranks_match(got: &TopK, want: &TopK, qi: usize, k: usize) {
    for j in 0..k {
        let at = qi * k + j;
        assert!(
            (got.scores[at] - want.scores[at]).abs() < 1e-5,
            "q{qi} rank {j}: {} vs {}",
            got.scores[at],
            want.scores[at]
        );
        if j + 1 < k && (want.scores[at] - want.scores[at + 1]).abs() > 1e-5 {
            assert_eq!(got.indices[at], want.indices[at], "q{qi} rank {j}");
        }
    }
}

#[test]
fn retrieval_matches_cpu_reference() {
    let Some(engine) = common::gpu() else {
        return;
    };
    let mut r = SplitMix(8);
    for (nq, nb, d, k) in [
        (37usize, 3000usize, 64usize, 5usize),
        (5, 2500, 100, 16),
        (3, 70, 384, 1),
    ] {
        let q: Vec<f32> = (0..nq * d).map(|_| r.range(-1.0, 1.0) as f32).collect();
        let mut b: Vec<f32> = (0..nb * d).map(|_| r.range(-1.0, 1.0) as f32).collect();
        // Plant exact matches (scaled copies: cosine 1) so the winner is known.
        for qi in 0..nq {
            let target = (qi * 7919) % nb;
            for j in 0..d {
                b[target * d + j] = 3.0 * q[qi * d + j];
            }
        }
        let want = topk_cpu(&q, &b, d, k).unwrap();
        let got = engine.topk(&q, &b, d, k).unwrap();
        for qi in 0..nq {
            assert_eq!(want.indices[qi * k], ((qi * 7919) % nb) as u32);
            assert!((want.scores[qi * k] - 1.0).abs() < 1e-5);
            assert_ranks_match(&got, &want, qi, k);
        }
    }
}

/// A bank larger than one binding: split into chunks (the last one partial), the queries into
/// blocks, and the top-k merged across chunks, exactly as the CPU reference ranks them.
#[test]
fn retrieval_over_several_bank_chunks_and_query_blocks_matches_cpu_reference() {
    let Some(engine) = common::gpu() else {
        return;
    };
    on_gpu!(&engine, gpu => chunked_retrieval_on(gpu));
}

fn chunked_retrieval_on<R: Runtime>(gpu: &Gpu<R>) {
    let (nq, nb, d, k) = (150usize, 2300usize, 64usize, 8usize);
    // A binding of 500 rows: 5 bank chunks (4 × 500 + 300) and query blocks of 64.
    let mut small = gpu.clone();
    small.max_binding = (500 * d * 4) as u64;
    let mut r = SplitMix(21);
    let q: Vec<f32> = (0..nq * d).map(|_| r.range(-1.0, 1.0) as f32).collect();
    let mut b: Vec<f32> = (0..nb * d).map(|_| r.range(-1.0, 1.0) as f32).collect();
    // Each query's exact match in a different chunk, the last one included; a near copy in
    // the next chunk, so the top ranks span chunk borders.
    for qi in 0..nq {
        let target = (qi * 499 + 7) % nb;
        let near = (target + 500) % nb;
        for j in 0..d {
            b[target * d + j] = 2.0 * q[qi * d + j];
            b[near * d + j] = q[qi * d + j] + 0.05 * b[near * d + j];
        }
    }
    let bank = DeviceBank::upload(&small, &b, d, 1 << 16).unwrap();
    let sizes: Vec<usize> = bank.chunks.iter().map(|c| c.2).collect();
    assert_eq!(sizes, vec![500, 500, 500, 500, 300]);
    let got = bank.search(&small, &q, k).unwrap();
    let want = topk_cpu(&q, &b, d, k).unwrap();
    for qi in 0..nq {
        let target = ((qi * 499 + 7) % nb) as u32;
        assert_eq!(want.indices[qi * k], target, "q{qi}");
        assert_eq!(got.indices[qi * k], target, "q{qi}");
        assert_eq!(got.indices[qi * k + 1], (target + 500) % nb as u32, "q{qi}");
        assert_ranks_match(&got, &want, qi, k);
    }
}

#[test]
fn compare_and_swap_atomics_match_native() {
    let Some(engine) = common::gpu() else {
        return;
    };
    let cas = common::gpu()
        .unwrap()
        .with_atomics(AtomicPath::CompareAndSwap)
        .unwrap();
    assert_eq!(cas.info().atomics, Some(AtomicPath::CompareAndSwap));
    let cam = test_camera(64, 48);
    let (g, pose) = random_scene(31, 200, 2);
    let mut dl = PixelGrads::zeros(&cam);
    let mut r = SplitMix(4);
    dl.color
        .iter_mut()
        .for_each(|v| *v = r.range(-1.0, 1.0) as f32);
    dl.alpha
        .iter_mut()
        .for_each(|v| *v = r.range(-1.0, 1.0) as f32);
    let (_, a) = engine
        .render_backward(&Model::on_host(&g), &cam, &pose, [0.1; 3], &dl)
        .unwrap();
    let (_, b) = cas
        .render_backward(&Model::on_host(&g), &cam, &pose, [0.1; 3], &dl)
        .unwrap();
    let want = cpu::backward(&g, &cam, &pose, [0.1; 3], &dl);
    let fl = |v: &Vec<[f32; 3]>| v.iter().flatten().copied().collect::<Vec<f32>>();
    let scale = fl(&want.means)
        .iter()
        .fold(0f64, |m, x| m.max(x.abs() as f64));
    for (name, got) in [("native", &a), ("cas", &b)] {
        let (e, i) = common::max_err(&fl(&got.means), &fl(&want.means));
        assert!(e / scale < 2e-3, "{name}: mean grad err {e} at {i}");
        assert!(
            (got.pose[5] - want.pose[5]).abs() < 2e-3 * want.pose[5].abs().max(1.0),
            "{name} pose"
        );
    }
}

#[test]
fn launches_beyond_65535_cubes_cover_every_element() {
    let Some(engine) = common::gpu() else {
        return;
    };
    // 17M elements in cubes of 256 need a 2D grid (at most 65535 cubes per axis).
    let n = 17_000_000;
    let v = on_gpu!(&engine, gpu => gpu.read_u32(&gpu.full_u32(n, 7), n).unwrap());
    assert!(v.iter().all(|&x| x == 7), "an element was not written");
}

#[test]
fn gaussians_round_trip_through_the_device() {
    let Some(engine) = common::gpu() else {
        return;
    };
    let (g, _) = random_scene(41, 77, 3);
    let back = on_gpu!(&engine, gpu => {
        let d = x0_kernels::splat::pipeline::DeviceGaussians::upload(gpu, &g).unwrap();
        d.download(gpu).unwrap()
    });
    assert_eq!(back, g);
}

/// A textured test image: smooth colour waves, a disc mask, a few sharp edges.
fn descriptor_image(w: u32, h: u32) -> (Vec<f32>, Vec<bool>) {
    let mut rgb = vec![0f32; (w * h * 3) as usize];
    let mut mask = vec![false; (w * h) as usize];
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            let (fx, fy) = (x as f32 / w as f32, y as f32 / h as f32);
            rgb[i * 3] = 0.5 + 0.4 * (fx * 17.0 + fy * 5.0).sin();
            rgb[i * 3 + 1] = 0.5 + 0.4 * (fy * 23.0).cos();
            rgb[i * 3 + 2] = if (x / 9 + y / 13) % 2 == 0 { 0.9 } else { 0.1 };
            let (dx, dy) = (fx - 0.5, fy - 0.5);
            mask[i] = dx * dx + dy * dy < 0.16;
        }
    }
    (rgb, mask)
}

#[test]
fn dense_descriptors_match_cpu_reference() {
    use x0_kernels::features::{DIM, describe_cpu};
    let Some(engine) = common::gpu() else {
        return;
    };
    let (w, h, stride) = (96, 80, 8);
    let (rgb, mask) = descriptor_image(w, h);
    let want = describe_cpu(&rgb, &mask, w, h, stride);
    let got = engine.describe(&rgb, &mask, w, h, stride).unwrap();
    assert_eq!((got.grid_w, got.grid_h), (12, 10));
    assert_eq!(got.valid, want.valid);
    let nv = want.valid.iter().filter(|&&v| v).count();
    assert!(nv > 30 && nv < 120, "{nv} valid patches");
    let (e, i) = common::max_err(&got.desc, &want.desc);
    assert!(e < 1e-4, "descriptor err {e} at {i}");
    for (p, v) in want.valid.iter().enumerate() {
        let d = &want.desc[p * DIM..(p + 1) * DIM];
        let n: f32 = d.iter().map(|x| x * x).sum::<f32>().sqrt();
        if *v {
            assert!((n - 1.0).abs() < 1e-4, "patch {p}: norm {n}");
            assert!(d.iter().all(|x| *x >= 0.0));
        } else {
            assert_eq!(n, 0.0);
        }
    }
}

/// The descriptor sees the image: a shifted copy of the image gives the same descriptors at
/// the shifted patches, and different patches differ.
#[test]
fn dense_descriptors_follow_the_image_content() {
    use x0_kernels::features::{DIM, describe_cpu};
    let (w, h, stride) = (96, 80, 8);
    let (rgb, _) = descriptor_image(w, h);
    let full = vec![true; (w * h) as usize];
    let a = describe_cpu(&rgb, &full, w, h, stride);
    // Shift by one patch to the right.
    let mut shifted = vec![0f32; rgb.len()];
    for y in 0..h {
        for x in 0..w {
            let sx = x.saturating_sub(stride);
            for c in 0..3 {
                shifted[((y * w + x) * 3 + c) as usize] = rgb[((y * w + sx) * 3 + c) as usize];
            }
        }
    }
    let b = describe_cpu(&shifted, &full, w, h, stride);
    let row = |d: &x0_kernels::features::DenseDescriptors, gx: u32, gy: u32| {
        let p = (gy * d.grid_w + gx) as usize;
        d.desc[p * DIM..(p + 1) * DIM].to_vec()
    };
    let dot = |u: &[f32], v: &[f32]| u.iter().zip(v).map(|(a, b)| a * b).sum::<f32>();
    // Interior patches (away from the borders, whose clamping differs).
    let (same, other) = (
        dot(&row(&a, 5, 5), &row(&b, 6, 5)),
        dot(&row(&a, 5, 5), &row(&a, 8, 2)),
    );
    assert!(same > 0.999, "shifted copy: cosine {same}");
    assert!(other < 0.95, "different content: cosine {other}");
}

/// A bank indexed once searches as `topk` over it does, on the CPU reference and on the
/// device, where a search uploads only its queries; an index is refused by another engine.
#[test]
fn an_index_made_once_searches_as_topk_does() {
    let (nq, nb, d, k) = (40usize, 900usize, 32usize, 5usize);
    let mut r = SplitMix(8);
    let q: Vec<f32> = (0..nq * d).map(|_| r.range(-1.0, 1.0) as f32).collect();
    let b: Vec<f32> = (0..nb * d).map(|_| r.range(-1.0, 1.0) as f32).collect();
    let want = topk_cpu(&q, &b, d, k).unwrap();
    let cpu = Engine::cpu("test");
    let on_cpu = cpu.index(&b, d).unwrap();
    assert_eq!(cpu.search(&on_cpu, &q, k).unwrap().indices, want.indices);
    let Some(engine) = common::gpu() else {
        return;
    };
    let index = engine.index(&b, d).unwrap();
    let before = engine.counts();
    let got = engine.search(&index, &q, k).unwrap();
    let used = engine.counts().since(&before);
    for qi in 0..nq {
        assert_ranks_match(&got, &want, qi, k);
    }
    assert_eq!(used.uploads, 1, "{used:?}");
    assert_eq!(used.upload_bytes, (nq * d * 4) as u64);
    assert!(matches!(
        engine.search(&on_cpu, &q, k),
        Err(x0_kernels::retrieval::RetrievalError::OtherEngine)
    ));
    assert!(matches!(
        cpu.search(&index, &q, k),
        Err(x0_kernels::retrieval::RetrievalError::OtherEngine)
    ));
}
