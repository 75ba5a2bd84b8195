//! The feature bank: viewpoints, templates and their 3D points, the density model, the PCA it
//! may carry, and the file format's refusals (and its older version, still read).

use x0_kernels::engine::Engine;
use x0_kernels::splat::random_scene;
use x0_onboard::bank::{
    BankConfig, FeatureBank, FeatureExtractor, Gmm, GradientColour, Image, build, icosphere,
};
use x0_onboard::features::{Extractor, FeatureSpec};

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
    bank_with(&Engine::cpu("test"), None)
}

/// The small bank, its descriptors reduced to `pca` components where given.
fn bank_with(engine: &Engine, pca: Option<usize>) -> FeatureBank {
    let (g, _) = random_scene(3, 600, 1);
    let cfg = BankConfig {
        icosphere_level: 0,
        template_size: 64,
        gmm_components: 4,
        gmm_iterations: 10,
        features: FeatureSpec {
            pca,
            ..Default::default()
        },
        ..Default::default()
    };
    let ex = GradientColour { engine, stride: 8 };
    build(engine, &g, 7, &cfg, &ex).unwrap()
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

/// A bank fitted with a PCA holds reduced unit descriptors, its mixture in that width, and the
/// projection; crops described against it (`Extractor::for_bank`) go through the same one.
#[test]
fn a_pca_bank_is_reduced_stored_and_applied_to_crops() {
    let engine = Engine::cpu("test");
    let b = bank_with(&engine, Some(6));
    let pca = b.pca.clone().expect("the bank carries its PCA");
    assert_eq!((b.dim, b.gmm.dim, pca.k(), pca.dim), (6, 6, 6, 76));
    for d in b.desc.chunks_exact(6) {
        let n = d.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-4, "{n}");
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bank.x0fb");
    b.write(&p).unwrap();
    assert_eq!(FeatureBank::read(&p).unwrap(), b);

    let ex = Extractor::Gradient(&engine);
    let t = &b.templates[0];
    let rgb: Vec<f32> = t.rgb.iter().map(|&v| v as f32 / 255.0).collect();
    let mask: Vec<bool> = t.mask.iter().map(|&m| m == 1).collect();
    let image = Image {
        width: b.template_size,
        height: b.template_size,
        rgb: &rgb,
    };
    let crop = ex.for_bank(&b);
    assert_eq!((crop.dim(), crop.stride()), (6, 8));
    let got = crop.describe(&image, &mask).unwrap();
    let full = ex.at_stride(8).describe(&image, &mask).unwrap();
    assert_eq!(full.desc.len(), full.valid.len() * 76);
    assert_eq!(got, pca.project(&full));
    assert!(got.valid.iter().any(|v| *v));

    // A PCA section whose width is not the descriptors' is refused.
    let mut bad = b.clone();
    bad.pca.as_mut().unwrap().basis.truncate(5 * 76);
    let q = dir.path().join("bad.x0fb");
    bad.write(&q).unwrap();
    let e = FeatureBank::read(&q).unwrap_err().to_string();
    assert!(
        e.contains("bad.x0fb") && e.contains("maps 76 values to 5"),
        "{e}"
    );
}

/// A version 1 bank (before the PCA section) still reads, as a bank without a PCA.
#[test]
fn a_version_one_bank_still_reads() {
    use sha2::{Digest, Sha256};
    let b = small_bank();
    let bytes = b.to_bytes();
    let body = &bytes[..bytes.len() - 32];
    assert_eq!(&body[body.len() - 4..], &[0u8; 4], "no PCA: a zero width");
    let mut v1 = body[..body.len() - 4].to_vec();
    v1[8..12].copy_from_slice(&1u32.to_le_bytes());
    let sum = Sha256::digest(&v1);
    v1.extend(sum);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("v1.x0fb");
    std::fs::write(&p, &v1).unwrap();
    assert_eq!(FeatureBank::read(&p).unwrap(), b);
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
