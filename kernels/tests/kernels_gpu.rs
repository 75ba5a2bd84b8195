//! Adam, densification statistics, retrieval and the compare-and-swap atomic path on the GPU
//! backend against the CPU reference.

mod common;

use x0_kernels::gpu::AtomicPath;
use x0_kernels::optim::{AdamConfig, DensifyStats, adam_cpu};
use x0_kernels::retrieval::topk_cpu;
use x0_kernels::splat::{PixelGrads, SplitMix, cpu, random_scene, test_camera};

#[test]
fn adam_matches_cpu_reference() {
    let Some(engine) = common::vulkan() else {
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
    let Some(engine) = common::vulkan() else {
        return;
    };
    let cam = test_camera(64, 48);
    let (g, pose) = random_scene(21, 120, 1);
    let mut dl = PixelGrads::zeros(&cam);
    let mut r = SplitMix(3);
    dl.color
        .iter_mut()
        .for_each(|v| *v = r.range(-1.0, 1.0) as f32);
    let x0_kernels::engine::Engine::Wgpu(gpu, _) = &engine else {
        panic!("expected the wgpu engine")
    };
    let d = x0_kernels::splat::pipeline::DeviceGaussians::upload(gpu, &g).unwrap();
    let stats = x0_kernels::optim::DeviceDensifyStats::new(gpu, g.len());
    let mut want = DensifyStats::new(g.len());
    for view in 0..3 {
        let p = pose.left_perturb([view as f64 * 4.0, 0.0, 0.0, 0.0, 0.05 * view as f64, 0.0]);
        let f = x0_kernels::splat::pipeline::forward(gpu, &d, &cam, &p, [0.0; 3]).unwrap();
        let dc = gpu.upload_f32(&dl.color);
        let da = gpu.upload_f32(&dl.alpha);
        let dd = gpu.upload_f32(&dl.depth);
        let gr = x0_kernels::splat::pipeline::backward_device(gpu, &d, &f, &dc, &da, &dd).unwrap();
        stats.accumulate(gpu, &gr.mean2d_norm, &f.proj);
        let c = cpu::backward(&g, &cam, &p, [0.0; 3], &dl);
        want.accumulate(&c.mean2d_norm, &c.radii);
    }
    let got = stats.read(gpu).unwrap();
    assert_eq!(got.views, want.views);
    assert_eq!(got.max_radius, want.max_radius);
    let (e, i) = common::max_err(&got.grad_sum, &want.grad_sum);
    assert!(e < 1e-3, "grad_sum err {e} at {i}");
    assert!(want.views.contains(&3.0));
}

#[test]
fn retrieval_matches_cpu_reference() {
    let Some(engine) = common::vulkan() else {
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
    }
}

#[test]
fn compare_and_swap_atomics_match_native() {
    let Some(engine) = common::vulkan() else {
        return;
    };
    let cas = common::vulkan()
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
        .render_backward(&g, &cam, &pose, [0.1; 3], &dl)
        .unwrap();
    let (_, b) = cas.render_backward(&g, &cam, &pose, [0.1; 3], &dl).unwrap();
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
    let Some(engine) = common::vulkan() else {
        return;
    };
    let x0_kernels::engine::Engine::Wgpu(gpu, _) = &engine else {
        panic!("expected the wgpu engine")
    };
    // 17M elements in cubes of 256 need a 2D grid (at most 65535 cubes per axis).
    let n = 17_000_000;
    let h = gpu.full_u32(n, 7);
    let v = gpu.read_u32(&h, n).unwrap();
    assert!(v.iter().all(|&x| x == 7), "an element was not written");
}

#[test]
fn gaussians_round_trip_through_the_device() {
    let Some(engine) = common::vulkan() else {
        return;
    };
    let x0_kernels::engine::Engine::Wgpu(gpu, _) = &engine else {
        panic!("expected the wgpu engine")
    };
    let (g, _) = random_scene(41, 77, 3);
    let d = x0_kernels::splat::pipeline::DeviceGaussians::upload(gpu, &g).unwrap();
    assert_eq!(d.download(gpu).unwrap(), g);
}
