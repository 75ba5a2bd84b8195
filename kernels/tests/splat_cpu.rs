//! The CPU reference against closed-form renders and its gradients against central finite
//! differences of its own f64 forward.
#![allow(clippy::needless_range_loop)]

use x0_kernels::splat::cpu::{self, Gaussians64, PixelGrads64};
use x0_kernels::splat::{
    Camera, Gaussians, Pose, SH_C0, SplitMix, random_scene, sigmoid_f64, test_camera,
};

fn loss(g: &Gaussians64, cam: &Camera, pose: &Pose, bg: [f64; 3], w: &PixelGrads64) -> f64 {
    let r = cpu::render64(g, cam, pose, bg);
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    dot(&r.color, &w.color) + dot(&r.alpha, &w.alpha) + dot(&r.depth, &w.depth)
}

fn weights(cam: &Camera, seed: u64) -> PixelGrads64 {
    let mut r = SplitMix(seed);
    let n = cam.pixels();
    PixelGrads64 {
        color: (0..n * 3).map(|_| r.range(-1.0, 1.0)).collect(),
        alpha: (0..n).map(|_| r.range(-1.0, 1.0)).collect(),
        depth: (0..n).map(|_| r.range(-1e-3, 1e-3)).collect(),
    }
}

/// Central difference of the loss along one parameter, compared with the analytic value.
fn check(name: &str, an: f64, fd: f64, scale: f64) -> bool {
    let err = (an - fd).abs();
    let ok = err <= 1e-5 * scale.max(1e-3) + 1e-4 * an.abs();
    if !ok {
        eprintln!("{name}: analytic {an:.9e} vs finite difference {fd:.9e} (err {err:.3e})");
    }
    ok
}

#[test]
fn gradients_match_finite_differences() {
    let cam = test_camera(48, 40);
    let mut bad = 0;
    let mut total = 0;
    for (seed, deg) in [(11u64, 3u32), (12, 1), (13, 0)] {
        let (g32, pose) = random_scene(seed, 40, deg);
        let g: Gaussians64 = (&g32).into();
        let bg = [0.3, 0.5, 0.1];
        let w = weights(&cam, seed + 100);
        let an = cpu::backward64(&g, &cam, &pose, bg, &w);
        let f = |g2: &Gaussians64| loss(g2, &cam, &pose, bg, &w);
        let scale_of = |v: &[f64]| v.iter().fold(0f64, |m, x| m.max(x.abs()));
        let k = g.k();
        for i in (0..g.len()).step_by(3) {
            let mut probe =
                |name: &str, eps: f64, set: &dyn Fn(&mut Gaussians64, f64), an: f64, scale: f64| {
                    let mut a = g.clone();
                    set(&mut a, eps);
                    let mut b = g.clone();
                    set(&mut b, -eps);
                    let fd = (f(&a) - f(&b)) / (2.0 * eps);
                    total += 1;
                    if !check(&format!("seed {seed} gaussian {i} {name}"), an, fd, scale) {
                        bad += 1;
                    }
                };
            let sm = scale_of(&an.means.iter().flatten().copied().collect::<Vec<_>>());
            let ss = scale_of(&an.log_scales.iter().flatten().copied().collect::<Vec<_>>());
            let sq = scale_of(&an.quats.iter().flatten().copied().collect::<Vec<_>>());
            let so = scale_of(&an.opacity_logits);
            let ssh = scale_of(&an.sh);
            for c in 0..3 {
                probe(
                    &format!("mean[{c}]"),
                    1e-5,
                    &|g, e| g.means[i][c] += e,
                    an.means[i][c],
                    sm,
                );
                probe(
                    &format!("log_scale[{c}]"),
                    1e-6,
                    &|g, e| g.log_scales[i][c] += e,
                    an.log_scales[i][c],
                    ss,
                );
            }
            for c in 0..4 {
                probe(
                    &format!("quat[{c}]"),
                    1e-6,
                    &|g, e| g.quats[i][c] += e,
                    an.quats[i][c],
                    sq,
                );
            }
            probe(
                "opacity",
                1e-6,
                &|g, e| g.opacity_logits[i] += e,
                an.opacity_logits[i],
                so,
            );
            for kk in [0, k / 2, k - 1] {
                for c in 0..3 {
                    let j = (i * k + kk) * 3 + c;
                    probe(
                        &format!("sh[{kk}][{c}]"),
                        1e-6,
                        &|g, e| g.sh[j] += e,
                        an.sh[j],
                        ssh,
                    );
                }
            }
        }
        // Pose: left-multiplied se(3) increment.
        let sp = an.pose.iter().fold(0f64, |m, x| m.max(x.abs()));
        for c in 0..6 {
            let eps = if c < 3 { 1e-5 } else { 1e-7 };
            let mut xi = [0.0; 6];
            xi[c] = eps;
            let lp = loss(&g, &cam, &pose.left_perturb(xi), bg, &w);
            xi[c] = -eps;
            let lm = loss(&g, &cam, &pose.left_perturb(xi), bg, &w);
            let fd = (lp - lm) / (2.0 * eps);
            total += 1;
            if !check(&format!("seed {seed} pose[{c}]"), an.pose[c], fd, sp) {
                bad += 1;
            }
        }
    }
    assert_eq!(bad, 0, "{bad} of {total} gradient checks failed");
}

fn single(mean: [f32; 3], log_scale: f32, logit: f32, dc: [f32; 3]) -> Gaussians {
    Gaussians {
        means: vec![mean],
        log_scales: vec![[log_scale; 3]],
        quats: vec![[1.0, 0.0, 0.0, 0.0]],
        opacity_logits: vec![logit],
        sh: dc.to_vec(),
        sh_degree: 0,
    }
}

#[test]
fn single_isotropic_gaussian_has_the_closed_form_profile() {
    let cam = Camera {
        fx: 100.0,
        fy: 100.0,
        cx: 32.0,
        cy: 24.0,
        width: 64,
        height: 48,
        near: 1.0,
        far: 1e4,
    };
    // σ = 4 mm at z = 200 mm: 2 px on screen; colour (SH dc) chosen so the colour is 0.8.
    let dc = ((0.8 - 0.5) / SH_C0) as f32;
    let g = single([0.0, 0.0, 0.0], 4f32.ln(), 0.0, [dc, dc, dc]);
    let pose = Pose {
        r: Pose::identity().r,
        t: [0.0, 0.0, 200.0],
    };
    let bg = [0.25, 0.25, 0.25];
    let out = cpu::render(&g, &cam, &pose, bg);
    let var = 2.0f64 * 2.0 + 0.3;
    let o = sigmoid_f64(0.0);
    for (x, y) in [(32u32, 24u32), (33, 24), (34, 25), (30, 21)] {
        let d2 = (x as f64 + 0.5 - 32.0).powi(2) + (y as f64 + 0.5 - 24.0).powi(2);
        let alpha = o * (-0.5 * d2 / var).exp();
        let want = alpha * 0.8 + (1.0 - alpha) * 0.25;
        let pix = (y * cam.width + x) as usize;
        assert!(
            (out.color[pix * 3] as f64 - want).abs() < 1e-6,
            "({x},{y}): {} vs {want}",
            out.color[pix * 3]
        );
        assert!((out.alpha[pix] as f64 - alpha).abs() < 1e-6);
        assert!((out.depth[pix] as f64 - alpha * 200.0).abs() < 1e-4);
    }
    // Far outside 3σ: untouched background.
    let pix = (2 * cam.width + 2) as usize;
    assert_eq!(out.color[pix * 3], 0.25);
    assert_eq!(out.alpha[pix], 0.0);
}

#[test]
fn two_overlapping_gaussians_composite_front_to_back() {
    let cam = Camera {
        fx: 100.0,
        fy: 100.0,
        cx: 16.5,
        cy: 16.5,
        width: 32,
        height: 32,
        near: 1.0,
        far: 1e4,
    };
    let to_dc = |c: f64| ((c - 0.5) / SH_C0) as f32;
    // Large, nearly flat splats (σ = 20 px) centred on the pixel: α ≈ opacity there.
    let mut g = single(
        [0.0, 0.0, 0.0],
        40f32.ln(),
        (0.6f64 / 0.4).ln() as f32,
        [to_dc(1.0), to_dc(0.0), to_dc(0.0)],
    );
    let back = single(
        [0.0, 0.0, 100.0],
        60f32.ln(),
        (0.5f64 / 0.5).ln() as f32,
        [to_dc(0.0), to_dc(1.0), to_dc(0.0)],
    );
    g.means.extend(back.means);
    g.log_scales.extend(back.log_scales);
    g.quats.extend(back.quats);
    g.opacity_logits.extend(back.opacity_logits);
    g.sh.extend(back.sh);
    let pose = Pose {
        r: Pose::identity().r,
        t: [0.0, 0.0, 200.0],
    };
    let bg = [0.0, 0.0, 1.0];
    let out = cpu::render(&g, &cam, &pose, bg);
    let pix = (16 * cam.width + 16) as usize;
    let (a1, a2) = (0.6, 0.5);
    let want = [a1, (1.0 - a1) * a2, (1.0 - a1) * (1.0 - a2)];
    for c in 0..3 {
        assert!(
            (out.color[pix * 3 + c] as f64 - want[c]).abs() < 1e-6,
            "channel {c}: {} vs {}",
            out.color[pix * 3 + c],
            want[c]
        );
    }
    assert!((out.alpha[pix] as f64 - (1.0 - (1.0 - a1) * (1.0 - a2))).abs() < 1e-6);
    let want_depth = a1 * 200.0 + (1.0 - a1) * a2 * 300.0;
    assert!((out.depth[pix] as f64 - want_depth).abs() < 1e-3);
}
