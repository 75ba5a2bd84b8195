//! `x0 devices` and `x0 bench kernels` on the machine's Vulkan (lavapipe in CI).

mod common;

use common::in_ci;

#[test]
fn devices_lists_vulkan_and_selects_by_the_rules() {
    let out = common::x0()
        .args([
            "devices",
            "--json",
            "--backend",
            "vulkan",
            "--allow-software-device",
        ])
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    let vk = v["backends"]
        .as_array()
        .unwrap()
        .iter()
        .find(|b| b["backend"] == "vulkan")
        .unwrap()
        .clone();
    assert_eq!(vk["compiled"], true);
    if vk["devices"].as_array().unwrap().is_empty() {
        assert!(
            !in_ci(),
            "CI=true but x0 devices found no Vulkan device: {vk}"
        );
        return;
    }
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let d = &vk["devices"][0];
    assert_eq!(
        d["uuid"].as_str().unwrap().len(),
        32,
        "deviceUUID as 32 hex digits: {d}"
    );
    assert_eq!(v["selected"]["backend"], "vulkan");
    assert_eq!(v["selected"]["uuid"], d["uuid"]);

    // The same device by its UUID; a UUID that is not there is an error naming what was found.
    let uuid = d["uuid"].as_str().unwrap();
    let ok = common::x0()
        .args([
            "devices",
            "--backend",
            "vulkan",
            "--allow-software-device",
            "--device",
            uuid,
        ])
        .output()
        .unwrap();
    assert!(ok.status.success());
    let bad = common::x0()
        .args([
            "devices",
            "--backend",
            "vulkan",
            "--device",
            "GPU-00000000-1111-2222-3333-444444444444",
        ])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    let text = String::from_utf8_lossy(&bad.stdout);
    assert!(
        text.contains("not among the Vulkan devices found"),
        "{text}"
    );

    // Without --allow-software-device a software device is not taken: CPU reference, with why.
    let auto = common::x0().args(["devices", "--json"]).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&auto.stdout).unwrap();
    if d["device_type"] == "cpu" {
        assert_eq!(v["selected"]["backend"], "cpu");
        assert!(
            v["selected"]["reason"]
                .as_str()
                .unwrap()
                .contains("only software devices")
        );
        // `--backend gpu` (what `x0 slurm submit` exports) never falls back to the CPU: an
        // error, which a worker turns into exit 3; with the software device allowed, it is used.
        let gpu = common::x0()
            .args(["devices", "--backend", "gpu"])
            .output()
            .unwrap();
        assert_eq!(gpu.status.code(), Some(2));
        let text = String::from_utf8_lossy(&gpu.stdout).into_owned()
            + &String::from_utf8_lossy(&gpu.stderr);
        assert!(text.contains("does not fall back"), "{text}");
        let w = common::x0()
            .args(["worker", "--run", "/nonexistent", "--backend", "gpu"])
            .output()
            .unwrap();
        assert_eq!(w.status.code(), Some(3));
        let sw = common::x0()
            .args([
                "devices",
                "--json",
                "--backend",
                "gpu",
                "--allow-software-device",
            ])
            .output()
            .unwrap();
        let v: serde_json::Value = serde_json::from_slice(&sw.stdout).unwrap();
        assert_eq!(v["selected"]["backend"], "vulkan", "{v}");
    }
}

/// `x0 bench ARGS --backend vulkan --allow-software-device --json`, parsed; None (skip) where
/// no Vulkan device is usable outside CI.
fn bench_on_vulkan(args: &[&str]) -> Option<serde_json::Value> {
    let out = common::x0()
        .arg("bench")
        .args(args)
        .args(["--backend", "vulkan", "--allow-software-device", "--json"])
        .output()
        .unwrap();
    if !out.status.success() && !in_ci() {
        eprintln!("skipping: {}", String::from_utf8_lossy(&out.stderr));
        return None;
    }
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    Some(serde_json::from_slice(&out.stdout).unwrap())
}

#[test]
fn bench_kernels_runs_and_backends_agree() {
    let Some(v) = bench_on_vulkan(&[
        "kernels",
        "--gaussians",
        "300",
        "--resolution",
        "48",
        "--bank",
        "3000",
        "--dim",
        "64",
        "--queries",
        "20",
        "--reps",
        "1",
    ]) else {
        return;
    };
    assert_eq!(v["engine"]["backend"], "vulkan");
    let r = &v["render"][0];
    assert!(r["gpu_ms"].as_f64().unwrap() > 0.0 && r["cpu_ms"].as_f64().unwrap() > 0.0);
    assert!(r["intersections"].as_u64().unwrap() > 0);
    assert!(r["pose_grad_rel_diff"].as_f64().unwrap() < 1e-2, "{r}");
    assert_eq!(v["retrieval"]["agree"], true);
}

/// `x0 bench onboard` on lavapipe beside the CPU reference: one whole static onboarding (fit and
/// feature bank) on each, the same Gaussians and the same held-out PSNR from both (the report's
/// speed numbers are benchmarks, never asserted here).
#[test]
fn bench_onboard_runs_both_backends_and_they_agree() {
    let Some(v) = bench_on_vulkan(&["onboard", "--iterations", "30", "--downscale", "4"]) else {
        return;
    };
    assert_eq!(v["iterations"], 30);
    let rows = v["rows"].as_array().unwrap();
    let backends: Vec<&str> = rows
        .iter()
        .map(|r| r["backend"].as_str().unwrap())
        .collect();
    assert_eq!(backends, ["vulkan", "cpu"]);
    let (gpu, cpu) = (&rows[0], &rows[1]);
    assert_eq!(gpu["gaussians"], cpu["gaussians"], "{v}");
    let (pg, pc) = (
        gpu["heldout_psnr"].as_f64().unwrap(),
        cpu["heldout_psnr"].as_f64().unwrap(),
    );
    // 26.20 dB on both when this was written (30 iterations at a quarter of the resolution).
    assert!(
        (pg - pc).abs() < 0.05,
        "PSNR {pg} on the GPU, {pc} on the CPU"
    );
    assert!(pc > 22.0, "{v}");
    for r in rows {
        for k in [
            "seconds",
            "train_seconds",
            "bank_seconds",
            "iterations_per_s",
        ] {
            assert!(r[k].as_f64().unwrap() > 0.0, "{k}: {r}");
        }
    }
    assert!(v["speedup"].as_f64().unwrap() > 0.0);
}
