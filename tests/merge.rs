//! `x0 merge` and `x0 report` on a real run (`x0 run`: onboarding with tiny fits, then eval
//! jobs through the coordinator): a scene that fails keeps the merge below its coverage bar
//! (refused with the scene named, or merged with --allow-partial and the coverage recorded);
//! after `x0 retry` + `x0 resume` the merge validates, re-runs byte-identically and scores; a
//! results file changed after its job finished is refused by checksum.

mod common;

use common::{run, stderr, stdout};
use std::path::Path;

fn x0_ok(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        o.status.success(),
        "x0 {args:?} failed ({:?}):\n{}\n{}",
        o.status.code(),
        stdout(&o),
        stderr(&o)
    );
    stdout(&o)
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&common::read(p)).unwrap()
}

#[test]
fn merge_and_report_a_real_run() {
    let cached = common::run_dataset("merge2", "23");
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("merge2");
    common::copy_tree(&cached, &ds);
    // Scene 2's first image is damaged: its eval job fails as bad input.
    let rgb = ds.join("test/000002/rgb");
    let img = std::fs::read_dir(&rgb)
        .unwrap()
        .map(|e| e.unwrap().path())
        .min()
        .unwrap();
    let good = std::fs::read(&img).unwrap();
    std::fs::write(&img, &good[..good.len() / 3]).unwrap();

    let runp = tmp.path().join("run");
    let r = runp.to_str().unwrap();
    let o = run(&[
        "run",
        "--run",
        r,
        "--dataset",
        ds.to_str().unwrap(),
        "--onboard-iterations",
        "60",
        "--onboard-downscale",
        "2",
        "--db",
        tmp.path().join("q/queue.db").to_str().unwrap(),
        "--workers",
        "2",
    ]);
    assert_eq!(o.status.code(), Some(1), "one job failed: {}", stderr(&o));

    // Coverage 50%: refused, nothing written, the failed scene named with its reason.
    let o = run(&["merge", r]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("coverage 50.0%"), "{err}");
    assert!(err.contains("scene 000002: failed"), "{err}");
    assert!(err.contains("bad_input"), "{err}");
    assert!(!runp.join("results/x0_merge2-test.csv").exists());

    // --allow-partial: written, valid, and the sidecar says how partial.
    x0_ok(&["merge", r, "--allow-partial"]);
    let side = read_json(&runp.join("results/x0_merge2-test.json"));
    assert_eq!(side["partial"], true);
    assert_eq!(side["coverage"], 0.5);
    assert_eq!(side["scenes"][1]["state"], "failed");
    assert_eq!(side["missing_images"].as_array().unwrap().len(), 2);

    // Repair the image, retry the scene, resume the run.
    std::fs::write(&img, &good).unwrap();
    x0_ok(&["retry", r, "--job", "000002"]);
    x0_ok(&["resume", r, "--workers", "1"]);

    let out = x0_ok(&["merge", r]);
    assert!(out.contains("coverage 100.0%"), "{out}");
    let csv = runp.join("results/x0_merge2-test.csv");
    let json = runp.join("results/x0_merge2-test.json");
    let first = (std::fs::read(&csv).unwrap(), std::fs::read(&json).unwrap());
    let side = read_json(&json);
    assert_eq!(side["partial"], false);
    assert_eq!(side["covered_images"], 4);
    assert!(side["rows"].as_u64().unwrap() >= 4);
    // The merged file is what the validator and the metrics accept.
    x0_ok(&[
        "validate",
        csv.to_str().unwrap(),
        "--dataset",
        ds.to_str().unwrap(),
    ]);
    x0_ok(&[
        "eval",
        csv.to_str().unwrap(),
        "--dataset",
        ds.to_str().unwrap(),
    ]);
    // Re-running gives the same bytes.
    x0_ok(&["merge", r]);
    assert_eq!(
        first,
        (std::fs::read(&csv).unwrap(), std::fs::read(&json).unwrap())
    );

    // The report: self-contained HTML with the plots, and the same numbers as JSON and CSV.
    let o = x0_ok(&["report", r]);
    assert!(o.contains("report "), "{o}");
    let html = common::read(&runp.join("report/index.html"));
    for h in [
        "Time per image by stage",
        "Images per second",
        "Routes",
        "Worker timeline",
        "Queue wait",
    ] {
        assert!(html.contains(&format!("<h2>{h}</h2>")), "missing {h}");
    }
    assert!(html.matches("<svg").count() >= 5);
    // Self-contained: nothing is fetched. The only address allowed is the SVG namespace, which
    // names the vocabulary and is never loaded.
    for tag in [
        "<script src",
        "<link",
        "<iframe",
        "<img src=\"http",
        "url(http",
        "@import",
    ] {
        assert!(
            !html.contains(tag),
            "external resource {tag:?} in the report"
        );
    }
    let addresses = html.matches("http://").count() + html.matches("https://").count();
    let namespaces = html.matches("xmlns=\"http://www.w3.org/2000/svg\"").count();
    assert_eq!(
        addresses, namespaces,
        "an address other than the SVG namespace"
    );
    let rep = read_json(&runp.join("report/report.json"));
    assert_eq!(rep["summary"]["images"], 4);
    // The failed attempt of scene 2 and its retry.
    assert_eq!(rep["summary"]["retries"], 1);
    assert_eq!(rep["summary"]["failed_attempts"], 1);
    assert_eq!(rep["merge"]["coverage"], 1.0);
    let scenes = rep["per_scene"].as_array().unwrap();
    assert_eq!(scenes.len(), 2);
    assert!(
        scenes
            .iter()
            .all(|s| s["state"] == "done" && s["seconds_per_image"].as_f64().unwrap() > 0.0)
    );
    // Each scene names the device its worker ran on, as the workers table does.
    for s in scenes.iter().chain(rep["workers"].as_array().unwrap()) {
        let device = s["device"].as_str().unwrap_or("-");
        assert!(device != "-" && !device.is_empty(), "{s}");
    }
    // Scene 2 needed a second attempt (the failed one, then the retried one).
    assert_eq!(scenes[1]["attempts"], 2, "{scenes:?}");
    let per_scene = common::read(&runp.join("report/per_scene.csv"));
    let lines: Vec<&str> = per_scene.lines().collect();
    assert_eq!(lines.len(), 3, "{per_scene}");
    assert!(lines[0].starts_with("scene_id,state,attempts,worker,images"));
    assert!(lines[1].starts_with("000001,done,"));

    // A results file changed after its job finished: refused by checksum.
    let scene1 = runp.join("eval/000001/results.csv");
    let mut text = std::fs::read(&scene1).unwrap();
    text.extend_from_slice(b"\n");
    std::fs::write(&scene1, &text).unwrap();
    let o = run(&["merge", r]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(err.contains("eval/000001/results.csv"), "{err}");
    assert!(err.contains("SHA-256"), "{err}");
    // The earlier merged file is untouched.
    assert_eq!(std::fs::read(&csv).unwrap(), first.0);
    // The way out the message names: the done scene goes back to pending (a plain retry
    // refuses a done job), and the merge then refuses for coverage, not by checksum.
    assert!(err.contains("--force"), "{err}");
    let o = run(&["retry", r, "--job", "000001"]);
    assert_ne!(o.status.code(), Some(0), "a done job without --force");
    assert!(x0_ok(&["retry", r, "--job", "000001", "--force"]).contains("000001"));
    let st: serde_json::Value = serde_json::from_str(&x0_ok(&["status", r, "--json"])).unwrap();
    assert_eq!(st["counts"]["pending"], 1, "{st}");
    let o = run(&["merge", r]);
    assert_ne!(o.status.code(), Some(0));
    assert!(!stderr(&o).contains("SHA-256"), "{}", stderr(&o));
}

#[test]
fn merge_refuses_a_compute_run_and_report_plots_scaling() {
    let tmp = tempfile::tempdir().unwrap();
    let runp = tmp.path().join("run");
    let r = runp.to_str().unwrap();
    x0_ok(&[
        "run",
        "--run",
        r,
        "--compute",
        "6",
        "--compute-ms",
        "20",
        "--db",
        tmp.path().join("q/queue.db").to_str().unwrap(),
        "--workers",
        "2",
    ]);
    let o = run(&["merge", r]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("nothing to merge"), "{}", stderr(&o));

    x0_ok(&[
        "bench",
        "scaling",
        "--workers",
        "1,2",
        "--jobs",
        "4",
        "--job-ms",
        "50",
        "--simulate",
        "16",
        "--simulate-job-ms",
        "100",
        "--out",
        r,
    ]);
    let sc = read_json(&runp.join("scaling.json"));
    assert_eq!(sc["runs"].as_array().unwrap().len(), 2);
    assert!(common::read(&runp.join("scaling.svg")).contains("<svg"));
    x0_ok(&[
        "report",
        r,
        "--out",
        tmp.path().join("rep").to_str().unwrap(),
    ]);
    let html = common::read(&tmp.path().join("rep/index.html"));
    assert!(html.contains("<h2>Scaling</h2>"));
    assert!(html.contains("<h2>Worker timeline</h2>"));
    let rep = read_json(&tmp.path().join("rep/report.json"));
    assert_eq!(rep["summary"]["jobs"], 6);
    assert_eq!(rep["summary"]["jobs_by_state"]["done"], 6);
    assert_eq!(rep["workers"].as_array().unwrap().len(), 2);
}
