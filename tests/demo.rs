//! The README's first command, `x0 demo`, runs the whole pipeline end to end (synth → run →
//! merge → eval → report) and is re-runnable. CI runs it at a smaller size than the default.

mod common;

use common::*;

/// The demo's AR at the CI size may not fall below this: 0.890 at this size when it was set
/// (seed 0, 60 onboarding iterations), less 0.05. A single lost target of the six costs about
/// 0.17, so the floor allows none.
const DEMO_AR_FLOOR: f64 = 0.84;

#[test]
fn demo_runs_and_reruns() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    for _ in 0..2 {
        let o = run(&[
            "demo",
            "--out",
            out.to_str().unwrap(),
            "--scenes",
            "1",
            "--images",
            "2",
            "--onboard-iterations",
            "60",
            "--backend",
            "cpu",
        ]);
        assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
        let s = stdout(&o);
        for step in [
            "1/5 x0 synth",
            "2/5 x0 run",
            "3/5 x0 merge",
            "4/5 x0 eval (bop19): AR ",
            "5/5 x0 report",
        ] {
            assert!(s.contains(step), "missing {step:?}:\n{s}");
        }
        assert!(s.contains("coverage 100.0%"), "{s}");
        let ar: f64 = s
            .split("x0 eval (bop19): AR ")
            .nth(1)
            .and_then(|rest| rest.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no AR in:\n{s}"));
        assert!(
            ar >= DEMO_AR_FLOOR,
            "demo AR {ar} below {DEMO_AR_FLOOR}:\n{s}"
        );
    }
    let run = out.join("run");
    let merged = run.join("results/x0_synth-test.csv");
    assert!(merged.is_file());
    assert!(run.join("scores/x0_synth-test/scores_bop19.json").is_file());
    // The report shows what the run reached: the eval's scores (overall and per object) and
    // each object's onboarding quality with its training curve.
    let html = std::fs::read_to_string(run.join("report/index.html")).unwrap();
    for part in [
        "<h2>Accuracy",
        "bop19_average_recall",
        "<th class=\"l\">object</th><th>vsd</th><th>mssd</th><th>mspd</th><th>mean</th>",
        "<h2>Onboarding</h2>",
        "held-out PSNR dB",
        "<img alt=\"obj_000001 held-out views\" src=\"data:image/png;base64,iVBORw0KGgo",
        "Onboarding: training PSNR",
        "<h2>Pose gallery</h2>",
        "<img alt=\"scene 000001 image 0\" src=\"data:image/png;base64,iVBORw0KGgo",
    ] {
        assert!(html.contains(part), "report lacks {part:?}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("report/report.json")).unwrap())
            .unwrap();
    let ar = report["accuracy"][0]["scores"]["bop19_average_recall"]
        .as_f64()
        .expect("the report's AR");
    assert!(ar >= DEMO_AR_FLOOR, "{ar}");
    // The gallery draws both images of the scene, with the GT (synth writes it).
    let gallery = report["gallery"].as_array().expect("gallery");
    assert_eq!(gallery.len(), 2, "{gallery:?}");
    assert!(
        gallery
            .iter()
            .all(|g| g["gt"] == true && g["estimates"].as_u64() > Some(0))
    );
    look_in_a_browser(&run.join("report/index.html"), tmp.path());
    let objects = report["onboarding"].as_array().expect("onboarding rows");
    assert!(!objects.is_empty());
    for o in objects {
        let psnr = o["heldout_psnr"].as_f64().unwrap();
        assert!(psnr > 15.0 && psnr < 60.0, "{o}");
        // The least-squares gain can only bring a render closer to its image.
        let aligned = o["heldout_psnr_gain_aligned"].as_f64().unwrap();
        assert!(aligned >= psnr - 1e-9, "{o}");
        assert!(o["device"].as_str().unwrap() != "-", "{o}");
    }
    let o = common::run(&[
        "validate",
        merged.to_str().unwrap(),
        "--dataset",
        out.join("synth").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stdout(&o));
    // A folder the demo did not make is never deleted.
    let other = tmp.path().join("other");
    std::fs::create_dir_all(other.join("synth")).unwrap();
    let o = common::run(&["demo", "--out", other.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("was not made by x0 demo"),
        "{}",
        stderr(&o)
    );
}

/// Opens the report in a real headless browser (Debian's chromium): it must render without a
/// console message (the report has no script, so any is an error such as an SVG attribute the
/// browser refuses) to a screenshot that is not blank.
fn look_in_a_browser(html: &std::path::Path, tmp: &std::path::Path) {
    let browser = std::env::var("X0_CHROMIUM").unwrap_or_else(|_| "chromium".into());
    let present = std::process::Command::new(&browser)
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !present {
        common::missing_dependency(
            "chromium (the report's browser check)",
            "apt-get install chromium, or set X0_CHROMIUM",
        );
        return;
    }
    let shot = tmp.join("report.png");
    let o = std::process::Command::new("timeout")
        .arg("120")
        .arg(&browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--enable-logging=stderr",
            "--v=0",
            "--window-size=1000,2400",
        ])
        .arg(format!(
            "--user-data-dir={}",
            tmp.join("chromium").display()
        ))
        .arg(format!("--screenshot={}", shot.display()))
        .arg(format!("file://{}", html.display()))
        .output()
        .expect("run chromium");
    let err = stderr(&o);
    assert!(o.status.success(), "chromium failed: {err}");
    let console: Vec<&str> = err.lines().filter(|l| l.contains(":CONSOLE")).collect();
    assert!(
        console.is_empty(),
        "the browser complained:\n{}",
        console.join("\n")
    );
    let img = x0_bop::image::RgbImage::read_png(&shot).expect("the screenshot");
    assert_eq!((img.width, img.height), (1000, 2400));
    let px: Vec<&[u8]> = img.data.chunks(3).collect();
    let inked = px.iter().filter(|p| p.iter().any(|&v| v < 200)).count();
    let colourful = px
        .iter()
        .filter(|p| p.iter().max().unwrap() - p.iter().min().unwrap() > 60)
        .count();
    // Text and tables ink a few percent of the page; the gallery's images and the plots
    // bring colour.
    assert!(inked * 50 > px.len(), "a blank page: {inked} inked pixels");
    assert!(colourful * 100 > px.len(), "no colour: {colourful} pixels");
}
