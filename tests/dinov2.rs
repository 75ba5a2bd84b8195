//! The learned path end to end through the binary, with the fixture's random-weight DINOv2
//! (`dino/tests/fixtures`, made by `bench/dino/make_fixture.py`): onboarding builds a DINOv2
//! bank, localisation with the same flags runs and records the extractor, and localisation
//! with another extractor, another layer or no weights is refused with exit 2. Structure, not
//! accuracy: the weights are random.

mod common;

use common::*;
use std::path::{Path, PathBuf};

fn weights() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("dino/tests/fixtures/tiny/official/model.pth")
}

fn dataset() -> PathBuf {
    cached_dataset(
        "dino",
        &[
            "--seed",
            "5",
            "--objects",
            "1",
            "--scenes",
            "1",
            "--images",
            "1",
            "--onboarding-images",
            "3",
        ],
    )
}

fn localize(ds: &Path, onb: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "localize",
        "--dataset",
        ds.to_str().unwrap(),
        "--scene",
        "1",
        "--onboarding",
        onb.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--oracle-masks",
        "--backend",
        "cpu",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

#[test]
fn a_dinov2_bank_is_built_searched_and_guarded() {
    let ds = dataset();
    let tmp = tempfile::tempdir().unwrap();
    let onb = tmp.path().join("onboarding");
    let w = weights();
    let w = w.to_str().unwrap();
    let o = run(&[
        "onboard",
        "--dataset",
        ds.to_str().unwrap(),
        "--obj",
        "1",
        "--out",
        onb.join("obj_000001").to_str().unwrap(),
        "--iterations",
        "60",
        "--downscale",
        "2",
        "--backend",
        "cpu",
        "--features",
        "dinov2",
        "--weights",
        w,
        "--template-size",
        "98",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let b = x0_onboard::bank::FeatureBank::read(&onb.join("obj_000001/bank.x0fb")).unwrap();
    assert_eq!((b.template_size, b.stride, b.pca.is_none()), (98, 14, true));
    let bank: serde_json::Value =
        serde_json::from_str(&read(&onb.join("obj_000001/bank.json"))).unwrap();
    let name = bank["extractor"].as_str().unwrap().to_string();
    assert!(name.starts_with("dinov2-custom/layer2/sha256:"), "{name}");
    assert_eq!(bank["dim"], 32);

    let out = tmp.path().join("scene");
    let o = localize(&ds, &onb, &out, &["--features", "dinov2", "--weights", w]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let routes = read(&out.join("routes.jsonl"));
    assert!(!routes.is_empty());
    for line in routes.lines() {
        let r: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(r["features"].as_str(), Some(name.as_str()), "{line}");
    }
    assert!(read(&out.join("results.csv")).lines().count() >= 1);

    // The built-in descriptor, another layer, or no weights: refused before any work.
    for (extra, says) in [
        (vec![], "its bank was made with `dinov2-custom/layer2"),
        (
            vec!["--features", "dinov2", "--weights", w, "--layer", "1"],
            "describes crops with `dinov2-custom/layer1",
        ),
        (vec!["--features", "dinov2"], "needs --weights"),
        (
            vec!["--features", "dinov2", "--weights", "/nonexistent/w.pth"],
            "/nonexistent/w.pth",
        ),
    ] {
        let o = localize(&ds, &onb, &tmp.path().join("refused"), &extra);
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(says), "{extra:?}: {}", stderr(&o));
    }

    // `x0 bank` rebuilds the bank at another layer; that layer is then the one accepted.
    let o = run(&[
        "bank",
        "--model",
        onb.join("obj_000001/gaussians.ply").to_str().unwrap(),
        "--obj",
        "1",
        "--out",
        onb.join("obj_000001/bank.x0fb").to_str().unwrap(),
        "--backend",
        "cpu",
        "--features",
        "dinov2",
        "--weights",
        w,
        "--layer",
        "1",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    assert!(
        stdout(&o).contains("dinov2-custom/layer1"),
        "{}",
        stdout(&o)
    );
    let o = localize(
        &ds,
        &onb,
        &tmp.path().join("layer1"),
        &["--features", "dinov2", "--weights", w, "--layer", "1"],
    );
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));

    // Larger templates, the shifted grid and a PCA: the bank carries all three, localisation
    // with the same flags projects its crops with the bank's PCA; without them it is refused.
    let dense = [
        "--features",
        "dinov2",
        "--weights",
        w,
        "--grid",
        "shifted",
        "--pca",
        "8",
    ];
    let bank = onb.join("obj_000001/bank.x0fb");
    let ply = onb.join("obj_000001/gaussians.ply");
    let mut args = vec![
        "bank",
        "--model",
        ply.to_str().unwrap(),
        "--obj",
        "1",
        "--out",
        bank.to_str().unwrap(),
        "--backend",
        "cpu",
        "--size",
        "112",
    ];
    args.extend(dense);
    let o = run(&args);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    assert!(
        stdout(&o).contains("dinov2-custom/layer2/grid7/pca8/sha256:"),
        "{}",
        stdout(&o)
    );
    let b = x0_onboard::bank::FeatureBank::read(&bank).unwrap();
    let pca = b.pca.as_ref().expect("a PCA");
    assert_eq!((b.dim, b.stride, b.template_size), (8, 7, 112));
    assert_eq!((pca.k(), pca.dim), (8, 32));
    let o = localize(&ds, &onb, &tmp.path().join("dense"), &dense);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    assert!(read(&tmp.path().join("dense/results.csv")).lines().count() >= 1);
    let o = localize(&ds, &onb, &tmp.path().join("refused"), &dense[..4]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("/grid7/pca8/"), "{}", stderr(&o));
    let o = localize(&ds, &onb, &tmp.path().join("refused"), &["--pca", "8"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("--pca is for --features dinov2"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn a_plan_records_the_features_for_its_jobs() {
    let ds = dataset();
    let tmp = tempfile::tempdir().unwrap();
    let runp = tmp.path().join("run");
    let w = weights();
    let o = run(&[
        "plan",
        "--run",
        runp.to_str().unwrap(),
        "--dataset",
        ds.to_str().unwrap(),
        "--db",
        tmp.path().join("q.db").to_str().unwrap(),
        "--features",
        "dinov2",
        "--weights",
        w.to_str().unwrap(),
        "--layer",
        "2",
        "--grid",
        "shifted",
        "--pca",
        "16",
        "--template-size",
        "224",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let toml = read(&runp.join("run.toml"));
    assert!(toml.contains("features = \"dinov2\""), "{toml}");
    assert!(toml.contains("layer = 2"), "{toml}");
    assert!(toml.contains("model.pth"), "{toml}");
    for line in ["grid = \"shifted\"", "pca = 16", "template_size = 224"] {
        assert!(toml.contains(line), "{line}: {toml}");
    }
    let o = run(&[
        "plan",
        "--run",
        tmp.path().join("run2").to_str().unwrap(),
        "--dataset",
        ds.to_str().unwrap(),
        "--db",
        tmp.path().join("q2.db").to_str().unwrap(),
        "--layer",
        "2",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("--layer is for --features dinov2"),
        "{}",
        stderr(&o)
    );
}
