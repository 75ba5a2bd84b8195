mod common;

use std::borrow::Cow;

use x0_kernels::engine::{Engine, Model};
use x0_kernels::splat::{PixelGrads, cpu, random_scene, test_camera};

#[test]
fn forward_matches_cpu_reference() {
    let Some(engine) = common::gpu() else {
        return;
    };
    let cam = test_camera(80, 56);
    for (seed, n, deg) in [(1u64, 200usize, 0u32), (2, 300, 1), (3, 250, 3)] {
        let (g, pose) = random_scene(seed, n, deg);
        let bg = [0.1, 0.2, 0.3];
        let want = cpu::render(&g, &cam, &pose, bg);
        let got = engine.render(&Model::on_host(&g), &cam, &pose, bg).unwrap();
        assert_eq!(got.intersections, want.intersections, "seed {seed}");
        let (e, i) = common::max_err(&got.color, &want.color);
        assert!(e < 2e-3, "seed {seed} colour err {e} at {i}");
        let (e, i) = common::max_err(&got.alpha, &want.alpha);
        assert!(e < 2e-3, "seed {seed} alpha err {e} at {i}");
        let (e, i) = common::max_err(&got.depth, &want.depth);
        assert!(e < 0.5, "seed {seed} depth err {e} at {i}");
    }
}

#[test]
fn backward_matches_cpu_reference() {
    let Some(engine) = common::gpu() else {
        return;
    };
    let cam = test_camera(64, 48);
    let (g, pose) = random_scene(7, 150, 3);
    let bg = [0.2, 0.1, 0.0];
    let mut dl = PixelGrads::zeros(&cam);
    let mut r = x0_kernels::splat::SplitMix(99);
    for v in dl.color.iter_mut().chain(dl.alpha.iter_mut()) {
        *v = r.range(-1.0, 1.0) as f32;
    }
    for v in dl.depth.iter_mut() {
        *v = r.range(-1e-3, 1e-3) as f32;
    }
    let want = cpu::backward(&g, &cam, &pose, bg, &dl);
    let (_, got) = engine
        .render_backward(&Model::on_host(&g), &cam, &pose, bg, &dl)
        .unwrap();
    let flat = |v: &Vec<[f32; 3]>| v.iter().flatten().copied().collect::<Vec<f32>>();
    let scale = |v: &[f32]| v.iter().fold(0f64, |m, x| m.max(x.abs() as f64)).max(1e-6);
    for (name, a, b) in [
        ("means", flat(&got.means), flat(&want.means)),
        ("log_scales", flat(&got.log_scales), flat(&want.log_scales)),
        (
            "quats",
            got.quats.iter().flatten().copied().collect(),
            want.quats.iter().flatten().copied().collect(),
        ),
        (
            "opacity",
            got.opacity_logits.clone(),
            want.opacity_logits.clone(),
        ),
        ("sh", got.sh.clone(), want.sh.clone()),
        (
            "mean2d_norm",
            got.mean2d_norm.clone(),
            want.mean2d_norm.clone(),
        ),
    ] {
        let (e, i) = common::max_err(&a, &b);
        let s = scale(&b);
        println!("{name}: max err {e:.3e} (scale {s:.3e}) at {i}");
        assert!(
            e / s < 2e-3,
            "{name}: relative err {} at {i}: got {} want {}",
            e / s,
            a[i],
            b[i]
        );
    }
    for c in 0..6 {
        let s = want.pose.iter().fold(0f64, |m, x| m.max(x.abs()));
        let e = (got.pose[c] - want.pose[c]).abs() / s;
        println!("pose[{c}] got {} want {}", got.pose[c], want.pose[c]);
        assert!(e < 2e-3, "pose[{c}] relative err {e}");
    }
}

/// A model loaded once renders the same images as one uploaded per render, and each of its
/// renders uploads only the camera block; the counters see every launch and read.
#[test]
fn a_loaded_model_renders_without_uploading_its_gaussians() {
    let Some(engine) = common::gpu() else {
        return;
    };
    let cam = test_camera(80, 56);
    let (g, pose) = random_scene(5, 300, 1);
    let bg = [0.1, 0.2, 0.3];
    let per_render = |m: &Model| {
        let before = engine.counts();
        let out = engine.render(m, &cam, &pose, bg).unwrap();
        (out, engine.counts().since(&before))
    };
    let (fresh, uploaded) = per_render(&Model::on_host(&g));
    let loaded = engine.load(Cow::Borrowed(&g)).unwrap();
    assert!(loaded.is_resident());
    let (kept, resident) = per_render(&loaded);
    assert_eq!(kept.color, fresh.color);
    assert_eq!(kept.depth, fresh.depth);
    assert_eq!((uploaded.renders, resident.renders), (1, 1));
    // means, scales, quaternions, opacities, three SH planes, and the camera
    assert_eq!(uploaded.uploads, 8);
    assert_eq!(resident.uploads, 1);
    assert!(uploaded.upload_bytes >= 300 * (3 + 3 + 4 + 1 + 3 * 4) * 4);
    assert!(resident.upload_bytes < 1024, "{resident:?}");
    assert_eq!(resident.launches, uploaded.launches);
    assert!(resident.launches > 10, "{resident:?}");
    // the intersection count, then the frame's counts, colour, alpha and depth
    assert_eq!(resident.reads, 5, "{resident:?}");
    let (_, again) = per_render(&loaded);
    assert_eq!(again, resident);
}

/// The CPU reference counts its renders and nothing else.
#[test]
fn the_cpu_reference_counts_renders_and_no_transfers() {
    let engine = Engine::cpu("test");
    let cam = test_camera(40, 30);
    let (g, pose) = random_scene(6, 50, 0);
    let m = engine.load(Cow::Borrowed(&g)).unwrap();
    assert!(!m.is_resident());
    engine.render(&m, &cam, &pose, [0.0; 3]).unwrap();
    let dl = PixelGrads::zeros(&cam);
    engine
        .render_backward(&m, &cam, &pose, [0.0; 3], &dl)
        .unwrap();
    let c = engine.counts();
    assert_eq!((c.renders, c.backwards), (2, 1));
    assert_eq!((c.launches, c.uploads, c.reads), (0, 0, 0));
}

/// A batch of views renders each view exactly as a render of its pose alone, with one chain
/// of launches and one read per buffer for the batch; the CPU reference renders the same.
#[test]
fn a_batch_of_views_renders_each_as_alone_with_fewer_launches_and_reads() {
    let Some(engine) = common::gpu() else {
        return;
    };
    let cam = test_camera(80, 56);
    let (g, pose) = random_scene(9, 400, 2);
    let bg = [0.3, 0.1, 0.2];
    let poses: Vec<_> = (0..8)
        .map(|v| pose.left_perturb([v as f64 * 3.0, -2.0, 5.0, 0.04 * v as f64, 0.02, -0.03]))
        .collect();
    let m = engine.load(Cow::Borrowed(&g)).unwrap();
    let before = engine.counts();
    let alone: Vec<_> = poses
        .iter()
        .map(|p| engine.render(&m, &cam, p, bg).unwrap())
        .collect();
    let singles = engine.counts().since(&before);
    let before = engine.counts();
    let batch = engine.render_views(&m, &cam, &poses, bg).unwrap();
    let batched = engine.counts().since(&before);
    assert_eq!(batch.len(), poses.len());
    eprintln!("8 views alone: {singles:?}; as one batch: {batched:?}");
    for (v, (a, b)) in alone.iter().zip(&batch).enumerate() {
        assert_eq!(a.color, b.color, "view {v}");
        assert_eq!(a.alpha, b.alpha, "view {v}");
        assert_eq!(a.depth, b.depth, "view {v}");
        assert_eq!(
            (a.visible, a.intersections),
            (b.visible, b.intersections),
            "view {v}"
        );
    }
    assert_eq!((singles.renders, batched.renders), (8, 8));
    assert_eq!(
        (singles.reads, batched.reads),
        (40, 5),
        "{singles:?} {batched:?}"
    );
    assert_eq!(batched.uploads, 1, "one upload of the 8 camera blocks");
    assert!(
        batched.launches * 4 < singles.launches,
        "{batched:?} against {singles:?}"
    );
    let cpu = Engine::cpu("test");
    let on_cpu = cpu
        .render_views(&Model::on_host(&g), &cam, &poses, bg)
        .unwrap();
    for (v, (a, b)) in on_cpu.iter().zip(&batch).enumerate() {
        let (e, i) = common::max_err(&b.color, &a.color);
        assert!(e < 2e-3, "view {v} colour err {e} at {i}");
    }
}
