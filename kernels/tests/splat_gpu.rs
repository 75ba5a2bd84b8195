mod common;

use x0_kernels::splat::{PixelGrads, cpu, random_scene, test_camera};

#[test]
fn forward_matches_cpu_reference() {
    let Some(engine) = common::vulkan() else {
        return;
    };
    let cam = test_camera(80, 56);
    for (seed, n, deg) in [(1u64, 200usize, 0u32), (2, 300, 1), (3, 250, 3)] {
        let (g, pose) = random_scene(seed, n, deg);
        let bg = [0.1, 0.2, 0.3];
        let want = cpu::render(&g, &cam, &pose, bg);
        let got = engine.render(&g, &cam, &pose, bg).unwrap();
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
    let Some(engine) = common::vulkan() else {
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
    let (_, got) = engine.render_backward(&g, &cam, &pose, bg, &dl).unwrap();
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
