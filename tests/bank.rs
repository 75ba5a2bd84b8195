//! The feature bank: viewpoints, templates and their 3D points, the density model, and the
//! file format's refusals.

use x0_kernels::engine::Engine;
use x0_kernels::splat::random_scene;
use x0_onboard::bank::{BankConfig, FeatureBank, Gmm, GradientColour, build, icosphere};

#[test]
fn icosphere_covers_both_hemispheres_evenly() {
    for (level, n) in [(0, 12), (1, 42), (2, 162)] {
        let v = icosphere(level);
        assert_eq!(v.len(), n);
        assert!(v.iter().all(|d| (d.norm() - 1.0).abs() < 1e-12));
        assert!(v.iter().filter(|d| d.z > 0.1).count() >= n / 3);
        assert!(v.iter().filter(|d| d.z < -0.1).count() >= n / 3);
        // No two viewpoints coincide; at level 1 neighbours are ~20° apart.
        let mut min_angle = f64::MAX;
        for i in 0..n {
            for j in i + 1..n {
                min_angle = min_angle.min(v[i].dot(&v[j]).clamp(-1.0, 1.0).acos());
            }
        }
        if level == 1 {
            assert!(min_angle.to_degrees() > 15.0, "{}", min_angle.to_degrees());
        }
        assert!(min_angle > 0.1);
    }
}

fn small_bank() -> FeatureBank {
    let engine = Engine::cpu("test");
    let (g, _) = random_scene(3, 600, 1);
    let cfg = BankConfig {
        icosphere_level: 0,
        template_size: 64,
        gmm_components: 4,
        gmm_iterations: 10,
        ..Default::default()
    };
    let ex = GradientColour {
        engine: &engine,
        stride: 8,
    };
    build(&engine, &g, 7, &cfg, &ex).unwrap()
}

#[test]
fn every_patch_point_projects_back_onto_its_template_pixel_at_its_depth() {
    let b = small_bank();
    assert_eq!(b.templates.len(), 12);
    assert!(b.len() > 100, "{} patches", b.len());
    assert_eq!(b.extractor, "gradient-colour-v1/s8");
    let [fx, fy, cx, cy] = b.template_k;
    for i in 0..b.len() {
        let t = &b.templates[b.template_of[i] as usize];
        let p = &b.points[i * 3..i * 3 + 3];
        let r = &t.pose;
        let c: Vec<f64> = (0..3)
            .map(|k| {
                r[k * 3] * p[0] as f64
                    + r[k * 3 + 1] * p[1] as f64
                    + r[k * 3 + 2] * p[2] as f64
                    + r[9 + k]
            })
            .collect();
        let (u, v) = (fx * c[0] / c[2] + cx, fy * c[1] / c[2] + cy);
        let [pu, pv] = b.pixel[i];
        assert!(
            (u - pu as f64).abs() < 1e-2 && (v - pv as f64).abs() < 1e-2,
            "patch {i}: ({u}, {v}) vs ({pu}, {pv})"
        );
        let px = (pv.floor() as u32 * b.template_size + pu.floor() as u32) as usize;
        assert_eq!(t.mask[px], 1);
        assert!((c[2] - t.depth[px] as f64).abs() < 1e-2 * c[2]);
        let d = &b.desc[i * b.dim..(i + 1) * b.dim];
        let n: f32 = d.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-4);
    }
}

#[test]
fn bank_files_round_trip_and_refuse_truncated_foreign_corrupt_and_newer_files() {
    let b = small_bank();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bank.x0fb");
    b.write(&p).unwrap();
    assert_eq!(FeatureBank::read(&p).unwrap(), b);
    let bytes = std::fs::read(&p).unwrap();
    let err = |bytes: &[u8]| {
        let q = dir.path().join("broken.x0fb");
        std::fs::write(&q, bytes).unwrap();
        let e = FeatureBank::read(&q).unwrap_err().to_string();
        assert!(e.contains("broken.x0fb"), "names the file: {e}");
        e
    };
    let e = err(&bytes[..bytes.len() / 2]);
    assert!(e.contains("truncated"), "{e}");
    let e = err(b"ply\nformat binary_little_endian 1.0\nend_header\n");
    assert!(e.contains("not an x0 feature bank"), "{e}");
    let mut flipped = bytes.clone();
    let at = bytes.len() - 1000;
    flipped[at] ^= 0x40;
    let e = err(&flipped);
    assert!(e.contains("checksum mismatch"), "{e}");
    let mut newer = bytes.clone();
    newer[8] = 9;
    let e = err(&newer);
    assert!(e.contains("format version 9"), "{e}");
    let mut longer = bytes.clone();
    longer.splice(bytes.len() - 32..bytes.len() - 32, [0u8; 8]);
    let e = err(&longer);
    assert!(e.contains("do not match"), "{e}");
}

#[test]
fn the_mixture_finds_separated_clusters_and_scores_outliers_higher() {
    let mut r = x0_core::rng::Rng::new(4);
    let dim = 6;
    let centres = [[0.2f32; 6], [0.8f32; 6]];
    let mut rows = Vec::new();
    for i in 0..2000 {
        let c = &centres[i % 2];
        for cj in c {
            rows.push(cj + 0.03 * r.normal() as f32);
        }
    }
    let g = Gmm::fit(&rows, dim, 2, 30, 1);
    let mut found: Vec<f32> = (0..2).map(|c| g.means[c * dim]).collect();
    found.sort_by(|a, b| a.total_cmp(b));
    assert!(
        (found[0] - 0.2).abs() < 0.01 && (found[1] - 0.8).abs() < 0.01,
        "{found:?}"
    );
    assert!(g.weights.iter().all(|w| (w - 0.5).abs() < 0.02));
    assert!(
        g.vars.iter().all(|v| (v.sqrt() - 0.03).abs() < 0.005),
        "{:?}",
        g.vars
    );
    let inlier = g.nll(&[0.21; 6]);
    let outlier = g.nll(&[0.5; 6]);
    assert!(outlier > inlier + 50.0, "{inlier} vs {outlier}");
}
