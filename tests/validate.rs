//! `x0 validate` catches every defect class, each with a real bad file, through the CLI;
//! `--toolkit-compatible` rejects only what the toolkit rejects; `--project` fixes near
//! rotations and refuses far ones.

mod common;

use common::*;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// A valid results file for the small dataset, as lines (header first).
fn good_lines(ds: &Path, dir: &Path) -> Vec<String> {
    let out = dir.join("good_small11-test.csv");
    let o = run(&[
        "gt-results",
        "--dataset",
        ds.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--time",
        "0.25",
        "--rot-noise-deg",
        "1",
        "--t-noise-mm",
        "2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    read(&out).lines().map(String::from).collect()
}

fn write_lines(dir: &Path, name: &str, lines: &[String]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, lines.join("\n")).unwrap();
    p
}

fn fields(line: &str) -> Vec<String> {
    line.split(',').map(String::from).collect()
}

/// Run `x0 validate --json` and return (exit code, report).
fn validate(file: &Path, extra: &[&str]) -> (i32, Value) {
    let mut args = vec!["validate", file.to_str().unwrap(), "--json"];
    args.extend_from_slice(extra);
    let o = run(&args);
    let code = o.status.code().expect("exit code");
    let report = serde_json::from_str(&stdout(&o))
        .unwrap_or_else(|e| panic!("bad JSON ({e}): {}\n{}", stdout(&o), stderr(&o)));
    (code, report)
}

fn classes(report: &Value) -> Vec<(String, String, Option<u64>)> {
    report["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["class"].as_str().unwrap().to_string(),
                p["severity"].as_str().unwrap().to_string(),
                p["line"].as_u64(),
            )
        })
        .collect()
}

/// Assert the file is invalid (exit 1) with an error of `class` on `line`.
fn assert_error(file: &Path, extra: &[&str], class: &str, line: Option<u64>) -> Value {
    let (code, report) = validate(file, extra);
    assert_eq!(code, 1, "{class}: expected exit 1, report {report}");
    let cs = classes(&report);
    assert!(
        cs.iter()
            .any(|(c, s, l)| c == class && s == "error" && (line.is_none() || *l == line)),
        "{class} at {line:?} not in {cs:?}"
    );
    report
}

struct Fixture {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
    ds: PathBuf,
    lines: Vec<String>,
}

fn fixture() -> Fixture {
    let ds = small_dataset();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    let lines = good_lines(&ds, &dir);
    assert!(lines.len() > 5);
    Fixture {
        _tmp: tmp,
        dir,
        ds,
        lines,
    }
}

const NAME: &str = "m_small11-test.csv";

#[test]
fn the_good_file_is_valid_with_dataset_and_targets() {
    let f = fixture();
    let p = write_lines(&f.dir, NAME, &f.lines);
    let targets = f.ds.join("test_targets_bop19.json");
    let (code, report) = validate(
        &p,
        &[
            "--dataset",
            f.ds.to_str().unwrap(),
            "--targets",
            targets.to_str().unwrap(),
        ],
    );
    assert_eq!(code, 0, "{report}");
    assert!(classes(&report).iter().all(|(_, s, _)| s == "warning"));
    // SO(3) distance per row, every row.
    let rots = report["rotations"].as_array().unwrap();
    assert_eq!(rots.len(), f.lines.len() - 1);
    assert!(
        rots.iter()
            .all(|r| r["so3_distance"].as_f64().unwrap() < 1e-9)
    );
    // Human-readable output says VALID.
    let o = run(&["validate", p.to_str().unwrap()]);
    assert!(
        stdout(&o).contains("VALID") && stdout(&o).contains("SO(3) projection distance"),
        "{}",
        stdout(&o)
    );
}

#[test]
fn defect_field_count() {
    let f = fixture();
    let mut l = f.lines.clone();
    let mut x = fields(&l[3]);
    x.pop();
    l[3] = x.join(",");
    assert_error(&write_lines(&f.dir, NAME, &l), &[], "field_count", Some(4));
    // A blank line in the middle, as the toolkit.
    let mut l = f.lines.clone();
    l.insert(2, String::new());
    assert_error(&write_lines(&f.dir, NAME, &l), &[], "field_count", Some(3));
}

#[test]
fn defect_parse() {
    let f = fixture();
    let mut l = f.lines.clone();
    let mut x = fields(&l[2]);
    x[4] = x[4].replacen(' ', " abc ", 1);
    l[2] = x.join(",");
    let r = assert_error(&write_lines(&f.dir, NAME, &l), &[], "parse", Some(3));
    assert!(r.to_string().contains("R"), "{r}");
    let mut l = f.lines.clone();
    let mut x = fields(&l[2]);
    x[0] = "1.5".into();
    l[2] = x.join(",");
    assert_error(&write_lines(&f.dir, NAME, &l), &[], "parse", Some(3));
}

#[test]
fn defect_non_finite() {
    let f = fixture();
    let mut l = f.lines.clone();
    let mut x = fields(&l[1]);
    x[5] = "0 nan 500".into();
    l[1] = x.join(",");
    let p = write_lines(&f.dir, NAME, &l);
    assert_error(&p, &[], "non_finite", Some(2));
    // The toolkit accepts NaN.
    assert_eq!(validate(&p, &["--toolkit-compatible"]).0, 0);
}

fn scaled_r(line: &str, s: f64) -> String {
    let mut x = fields(line);
    let r: Vec<String> = x[4]
        .split_whitespace()
        .map(|v| (v.parse::<f64>().unwrap() * s).to_string())
        .collect();
    x[4] = r.join(" ");
    x.join(",")
}

#[test]
fn defect_not_orthonormal() {
    let f = fixture();
    let mut l = f.lines.clone();
    l[2] = scaled_r(&l[2], 1.01);
    let p = write_lines(&f.dir, NAME, &l);
    let r = assert_error(&p, &[], "not_orthonormal", Some(3));
    let d = r["rotations"][1]["so3_distance"].as_f64().unwrap();
    assert!(
        (d - 0.01 * 3f64.sqrt()).abs() < 1e-6,
        "distance of 1.01·R to SO(3) is 0.01·√3, got {d}"
    );
    assert_eq!(validate(&p, &["--toolkit-compatible"]).0, 0);
}

#[test]
fn defect_determinant() {
    let f = fixture();
    let mut l = f.lines.clone();
    let mut x = fields(&l[1]);
    let mut r: Vec<f64> = x[4]
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    for v in &mut r[6..9] {
        *v = -*v;
    }
    x[4] = r
        .iter()
        .map(|v| v.to_string())
        .collect::<Vec<_>>()
        .join(" ");
    l[1] = x.join(",");
    let r = assert_error(&write_lines(&f.dir, NAME, &l), &[], "determinant", Some(2));
    assert!(r.to_string().contains("reflection"));
}

#[test]
fn defect_unknown_ids() {
    let f = fixture();
    let ds = f.ds.to_str().unwrap().to_string();
    let name = "m_small11-test.csv";
    for (field, value, class) in [
        (0, "77", "unknown_scene"),
        (1, "999", "unknown_image"),
        (2, "42", "unknown_object"),
    ] {
        let mut l = f.lines.clone();
        let mut x = fields(&l[2]);
        x[field] = value.into();
        l[2] = x.join(",");
        let p = write_lines(&f.dir, name, &l);
        assert_error(&p, &["--dataset", &ds], class, Some(3));
        // Without a dataset, ids cannot be checked and the file is valid.
        assert_eq!(validate(&p, &[]).0, 0, "{class}");
    }
}

#[test]
fn defect_duplicate() {
    let f = fixture();
    let mut l = f.lines.clone();
    l.push(l[1].clone());
    let n = l.len() as u64;
    let r = assert_error(&write_lines(&f.dir, NAME, &l), &[], "duplicate", Some(n));
    assert!(r.to_string().contains("duplicate of line 2"), "{r}");
}

#[test]
fn defect_time_inconsistent() {
    let f = fixture();
    // Two rows of the same image.
    let key = |s: &str| {
        let x = fields(s);
        (x[0].clone(), x[1].clone())
    };
    let i = (2..f.lines.len())
        .find(|&i| key(&f.lines[i]) == key(&f.lines[i - 1]))
        .expect("an image with two estimates");
    let mut l = f.lines.clone();
    let mut x = fields(&l[i]);
    x[6] = "0.5".into();
    l[i] = x.join(",");
    let p = write_lines(&f.dir, NAME, &l);
    assert_error(&p, &[], "time_inconsistent", Some(i as u64 + 1));
    // The toolkit rejects this too.
    assert_eq!(validate(&p, &["--toolkit-compatible"]).0, 1);
    // Within 1 ms is accepted, as by the toolkit.
    x[6] = "0.2505".into();
    l[i] = x.join(",");
    assert_eq!(validate(&write_lines(&f.dir, NAME, &l), &[]).0, 0);
}

#[test]
fn defect_file_name_and_dataset_name() {
    let f = fixture();
    let p = write_lines(&f.dir, "results.csv", &f.lines);
    assert_error(&p, &[], "file_name", None);
    assert_eq!(
        validate(&p, &["--toolkit-compatible"]).0,
        0,
        "the toolkit's check ignores the name"
    );
    let p = write_lines(&f.dir, "my_method_x.csv", &f.lines);
    assert_error(&p, &[], "file_name", None);
    // A dataset name the toolkit does not know is a warning; one that contradicts --dataset an error.
    let p = write_lines(&f.dir, "m_small11-test.csv", &f.lines);
    let (code, r) = validate(&p, &[]);
    assert_eq!(code, 0);
    assert!(
        classes(&r)
            .iter()
            .any(|(c, s, _)| c == "dataset_name" && s == "warning")
    );
    let p = write_lines(&f.dir, "m_lmo-test.csv", &f.lines);
    assert_error(
        &p,
        &["--dataset", f.ds.to_str().unwrap(), "--split", "test"],
        "dataset_name",
        None,
    );
}

#[test]
fn defect_empty() {
    let f = fixture();
    let p = write_lines(&f.dir, NAME, &f.lines[..1]);
    assert_error(&p, &[], "empty", None);
    assert_eq!(validate(&p, &["--toolkit-compatible"]).0, 1);
}

#[test]
fn non_target_rows_and_missing_targets_are_warned() {
    let f = fixture();
    let targets = f.ds.join("test_targets_bop19.json");
    // Drop every row of scene 2: its target images are missing.
    let l: Vec<String> = f
        .lines
        .iter()
        .filter(|s| !s.starts_with("2,"))
        .cloned()
        .collect();
    let p = write_lines(&f.dir, NAME, &l);
    let (code, r) = validate(&p, &["--targets", targets.to_str().unwrap()]);
    assert_eq!(code, 0);
    assert!(
        classes(&r)
            .iter()
            .any(|(c, s, _)| c == "missing_targets" && s == "warning"),
        "{r}"
    );
    // A row for an image that is not a target.
    let bop24 = f.dir.join("t24.json");
    std::fs::write(&bop24, r#"[{"im_id": 0, "scene_id": 1}]"#).unwrap();
    let (code, r) = validate(&p, &["--targets", bop24.to_str().unwrap()]);
    assert_eq!(code, 0);
    assert!(
        classes(&r).iter().any(|(c, _, _)| c == "not_a_target"),
        "{r}"
    );
}

#[test]
fn header_is_optional_but_warned() {
    let f = fixture();
    let p = write_lines(&f.dir, NAME, &f.lines[1..]);
    let (code, r) = validate(&p, &[]);
    assert_eq!(code, 0);
    assert!(
        classes(&r)
            .iter()
            .any(|(c, s, l)| c == "header" && s == "warning" && *l == Some(1))
    );
}

#[test]
fn project_fixes_near_rotations_and_refuses_far_ones() {
    let f = fixture();
    let mut l = f.lines.clone();
    l[1] = scaled_r(&l[1], 1.002);
    l[3] = scaled_r(&l[3], 0.999);
    let p = write_lines(&f.dir, NAME, &l);
    let out = f.dir.join("m_small11-test-projected.csv");
    let o = run(&[
        "validate",
        p.to_str().unwrap(),
        "--project",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}{}", stdout(&o), stderr(&o));
    let (code, r) = validate(&out, &[]);
    assert_eq!(code, 0, "{r}");
    assert!(
        r["rotations"]
            .as_array()
            .unwrap()
            .iter()
            .all(|x| x["so3_distance"].as_f64().unwrap() < 1e-12)
    );
    // Far from SO(3): refused and nothing written.
    let mut l = f.lines.clone();
    l[2] = scaled_r(&l[2], 1.5);
    let p = write_lines(&f.dir, NAME, &l);
    let out2 = f.dir.join("m_small11-test-refused.csv");
    let o = run(&[
        "validate",
        p.to_str().unwrap(),
        "--project",
        out2.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("line 3"), "{}", stderr(&o));
    assert!(!out2.exists());
}

#[test]
fn io_and_usage_errors_exit_2() {
    let o = run(&["validate", "/nonexistent/m_lmo-test.csv"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("/nonexistent/m_lmo-test.csv"),
        "{}",
        stderr(&o)
    );
    let o = run(&["validate"]);
    assert_eq!(o.status.code(), Some(2));
    let f = fixture();
    let p = write_lines(&f.dir, NAME, &f.lines);
    let bad_ds = f.dir.join("notadataset");
    std::fs::create_dir_all(&bad_ds).unwrap();
    let o = run(&[
        "validate",
        p.to_str().unwrap(),
        "--dataset",
        bad_ds.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("models_info.json"), "{}", stderr(&o));
}

#[test]
fn help_lists_exit_codes_and_subcommands() {
    let o = run(&["--help"]);
    let s = stdout(&o);
    for w in ["synth", "validate", "gt-results", "demo", "Exit codes"] {
        assert!(s.contains(w), "--help lacks {w}: {s}");
    }
}

/// Completions, man pages and the settings' defaults come from the same definitions as the
/// commands: every subcommand is completed and has a page, and `x0 config show` prints JSON
/// that the config files take back unchanged.
#[test]
fn completions_man_pages_and_config_defaults() {
    let tmp = tempfile::tempdir().unwrap();
    let o = run(&["completions", "bash"]);
    assert!(o.status.success());
    let script = tmp.path().join("x0.bash");
    std::fs::write(&script, stdout(&o)).unwrap();
    let ok = std::process::Command::new("bash")
        .arg("-n")
        .arg(&script)
        .status()
        .unwrap();
    assert!(ok.success(), "not valid bash");
    for sub in [
        "plan",
        "coordinator",
        "worker",
        "merge",
        "localize",
        "slurm",
    ] {
        assert!(stdout(&o).contains(sub), "no {sub} in the completions");
    }
    let o = run(&["man", "--out", tmp.path().join("man").to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    for page in ["x0.1", "x0-plan.1", "x0-slurm-submit.1"] {
        let text = read(&tmp.path().join("man").join(page));
        assert!(text.contains(".TH"), "{page}: {text}");
    }
    assert!(read(&tmp.path().join("man/x0-plan.1")).contains("replan"));
    let o = run(&["config", "show", "eval"]);
    assert!(o.status.success());
    let cfg = x0_localize::scene::EvalConfig::from_json(&stdout(&o)).unwrap();
    let again = serde_json::to_value(&cfg).unwrap();
    let shown: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(again, shown);
    assert!(shown["coarse"]["structure_weight"].is_number(), "{shown}");
    let o = run(&["config", "show", "onboard"]);
    let shown: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!(
        shown["fit"]["iterations"].is_u64() && shown["sfm"]["matcher"].is_string(),
        "{shown}"
    );
}

#[test]
fn a_malformed_dataset_file_is_named_with_its_json_path() {
    let f = fixture();
    // A copy of the dataset with one broken rotation in scene 1's scene_camera.json.
    let copy = f.dir.join("small11");
    let o = std::process::Command::new("cp")
        .args(["-r", f.ds.to_str().unwrap(), copy.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(o.success());
    let cam = copy.join("test/000001/scene_camera.json");
    let text = read(&cam).replacen("\"cam_K\":[", "\"cam_K\":[\"x\",", 1);
    std::fs::write(&cam, text).unwrap();
    let p = write_lines(&f.dir, NAME, &f.lines);
    let o = run(&[
        "validate",
        p.to_str().unwrap(),
        "--dataset",
        copy.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(
        e.contains("test/000001/scene_camera.json")
            && e.contains("0.cam_K[0]")
            && e.contains("expected f64"),
        "{e}"
    );
}

#[test]
fn a_reader_that_stops_reading_ends_the_output_quietly() {
    // `x0 validate BIG.csv | head -1`: the first line comes after parsing, the rest after the
    // checks, by which time the reader has gone. Before, the next `println!` panicked on EPIPE
    // (exit 101, a backtrace on stderr).
    let dir = tempfile::tempdir().unwrap();
    let mut text = String::from("scene_id,im_id,obj_id,score,R,t,time\n");
    for i in 0..200_000 {
        text.push_str(&format!("1,{i},1,0.9,1 0 0 0 1 0 0 0 1,0 0 500,-{i}\n"));
    }
    let csv = dir.path().join("big.csv");
    std::fs::write(&csv, text).unwrap();
    let mut child = x0()
        .args(["validate", csv.to_str().unwrap()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    {
        use std::io::BufRead;
        let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
        out.read_line(&mut first).unwrap();
    } // the pipe's read end closes here
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(first.contains("big.csv"), "{first}");
    assert!(!err.contains("panicked"), "{err}");
    use std::os::unix::process::ExitStatusExt;
    // Killed by SIGPIPE as `head`'s writers are, or done before the reader left (1: the
    // times are invalid).
    assert!(
        o.status.signal() == Some(13) || o.status.code() == Some(1),
        "{:?} {err}",
        o.status
    );
}
