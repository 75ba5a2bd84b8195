//! `x0 validate`: checks a results CSV. The strict mode (default) adds to what the toolkit
//! checks: finite values, R orthonormal with det +1 (and its distance to SO(3) per row), ids known
//! to the dataset and targets, duplicate rows, one time per image, and the file name. The
//! toolkit-compatible mode rejects only what the toolkit rejects
//! (`bop_toolkit_lib/inout.py`: field count, numbers, one time per image).

use super::layout::DatasetLayout;
use super::models::read_models_info;
use super::registry;
use super::results::{Estimate, ParsedResults, ResultFileName, RowErrorKind, parse_results};
use super::scene::{read_scene_camera, read_target_images};
use super::{BopError, Result};
use nalgebra::Matrix3;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use x0_core::geom::nearest_rotation;

/// The kinds of problem the validator reports; each has its own test with a real bad file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ProblemClass {
    /// No data rows.
    Empty,
    /// The first line is not the header.
    Header,
    /// A line without exactly 7 comma-separated fields.
    FieldCount,
    /// A field that does not parse (id, number, 9 R values, 3 t values).
    Parse,
    /// NaN or infinity in score, R, t or time.
    NonFinite,
    /// ‖RᵀR − I‖ above the tolerance.
    NotOrthonormal,
    /// det R is not +1 (a reflection or a degenerate matrix).
    Determinant,
    UnknownScene,
    UnknownImage,
    UnknownObject,
    /// An image the targets file does not list (the toolkit drops such rows).
    NotATarget,
    /// Target images without any estimate.
    MissingTargets,
    /// The same estimate twice (same scene, image, object, R and t).
    Duplicate,
    /// Rows of one image with different times.
    TimeInconsistent,
    /// The file name does not follow METHOD_DATASET-SPLIT[-TYPE].csv.
    FileName,
    /// The dataset in the file name is not a name the toolkit accepts, or not the dataset given.
    DatasetName,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    Warning,
    Error,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Problem {
    pub class: ProblemClass,
    pub severity: Severity,
    /// 1-based line, when the problem belongs to one.
    pub line: Option<usize>,
    pub message: String,
}

/// Per-row rotation diagnostics.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RowRotation {
    pub line: usize,
    /// ‖R − proj_SO(3)(R)‖_F, the nearest rotation found by SVD.
    pub so3_distance: f64,
    /// ‖RᵀR − I‖_F.
    pub orthonormality_error: f64,
    pub det: f64,
}

#[derive(Clone, Debug)]
pub struct ValidateOptions {
    /// Dataset root, to check scene, image and object ids.
    pub dataset: Option<PathBuf>,
    /// Split folder to check ids against; default: the file name's split, else `test`.
    pub split: Option<String>,
    /// A targets file (bop19 or bop24) to check images against.
    pub targets: Option<PathBuf>,
    pub toolkit_compatible: bool,
    /// Tolerance on ‖RᵀR − I‖_F and |det R − 1|.
    pub rotation_tolerance: f64,
    /// Time agreement within one image, seconds (the toolkit's 1e-3).
    pub time_tolerance: f64,
}

impl Default for ValidateOptions {
    fn default() -> Self {
        ValidateOptions {
            dataset: None,
            split: None,
            targets: None,
            toolkit_compatible: false,
            rotation_tolerance: 1e-3,
            time_tolerance: 1e-3,
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub file: PathBuf,
    pub mode: &'static str,
    pub lines_with_data: usize,
    pub rows_parsed: usize,
    pub valid: bool,
    pub problems: Vec<Problem>,
    pub counts: BTreeMap<ProblemClass, usize>,
    pub rotations: Vec<RowRotation>,
    #[serde(skip)]
    pub parsed: ParsedResults,
}

impl Report {
    pub fn errors(&self) -> impl Iterator<Item = &Problem> {
        self.problems
            .iter()
            .filter(|p| p.severity == Severity::Error)
    }

    pub fn has(&self, class: ProblemClass) -> bool {
        self.problems.iter().any(|p| p.class == class)
    }

    /// The largest SO(3) projection distance and its line.
    pub fn worst_rotation(&self) -> Option<&RowRotation> {
        self.rotations
            .iter()
            .filter(|r| r.so3_distance.is_finite())
            .max_by(|a, b| a.so3_distance.total_cmp(&b.so3_distance))
    }
}

struct Collector {
    problems: Vec<Problem>,
}

impl Collector {
    fn push(
        &mut self,
        class: ProblemClass,
        severity: Severity,
        line: Option<usize>,
        message: String,
    ) {
        self.problems.push(Problem {
            class,
            severity,
            line,
            message,
        });
    }
    fn error(&mut self, class: ProblemClass, line: usize, message: String) {
        self.push(class, Severity::Error, Some(line), message);
    }
}

/// Ids known to a dataset split.
struct KnownIds {
    split_dir: PathBuf,
    objects: BTreeSet<u32>,
    scenes: BTreeMap<u32, BTreeSet<u32>>,
}

fn load_known_ids(root: &Path, split: &str) -> Result<KnownIds> {
    let layout = DatasetLayout::new(root);
    let mut info_path = layout.models_eval_dir().join("models_info.json");
    if !info_path.is_file() {
        info_path = layout.models_dir().join("models_info.json");
    }
    let objects = read_models_info(&info_path)?.keys().copied().collect();
    let mut scenes = BTreeMap::new();
    for scene_id in layout.scene_ids(split)? {
        let sl = layout.scene_layout(split, scene_id);
        crate::scene::refuse_unnamed_sensors(&sl)?;
        let cam_path = sl.scene_camera();
        let cams = read_scene_camera(&cam_path)?;
        scenes.insert(scene_id, cams.keys().copied().collect());
    }
    Ok(KnownIds {
        split_dir: layout.split_dir(split, None),
        objects,
        scenes,
    })
}

/// Validate a results file. Only I/O and unreadable dataset files are `Err`; problems with the
/// results themselves are in the report.
pub fn validate_file(path: &Path, opts: &ValidateOptions) -> Result<Report> {
    let bytes = std::fs::read(path).map_err(|e| BopError::io(path, e))?;
    let text = String::from_utf8(bytes)
        .map_err(|_| BopError::invalid(path, "not UTF-8 text; expected a CSV file"))?;
    validate_text(path, &text, opts)
}

pub fn validate_text(path: &Path, text: &str, opts: &ValidateOptions) -> Result<Report> {
    let strict = !opts.toolkit_compatible;
    let parsed = parse_results(text);
    let mut c = Collector {
        problems: Vec::new(),
    };

    // File name.
    let file_name = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = ResultFileName::parse(&file_name);
    if strict {
        match &name {
            Err(m) => c.push(ProblemClass::FileName, Severity::Error, None, m.clone()),
            Ok(n) => {
                if n.extension != "csv" {
                    c.push(
                        ProblemClass::FileName,
                        Severity::Error,
                        None,
                        format!(
                            "{file_name:?}: expected the extension .csv, got .{}",
                            n.extension
                        ),
                    );
                }
                if !registry::is_registry_name(&n.dataset) {
                    c.push(ProblemClass::DatasetName, Severity::Warning, None, format!(
                        "dataset {:?} is not a name the official toolkit accepts ({}); its evaluation scripts will refuse this file",
                        n.dataset, registry::DATASET_NAMES.join(", ")));
                }
                if let Some(root) = &opts.dataset {
                    let ds_name = DatasetLayout::new(root).name();
                    if ds_name != n.dataset {
                        c.push(ProblemClass::DatasetName, Severity::Error, None, format!(
                            "the file name says dataset {:?} but --dataset is the folder {ds_name:?}", n.dataset));
                    }
                }
            }
        }
        if !parsed.has_header {
            c.push(
                ProblemClass::Header,
                Severity::Warning,
                Some(1),
                format!(
                    "the first line is not the header `{}`; the toolkit then reads it as data",
                    super::results::HEADER
                ),
            );
        }
    }

    for e in &parsed.errors {
        let class = match e.kind {
            RowErrorKind::FieldCount => ProblemClass::FieldCount,
            RowErrorKind::Parse => ProblemClass::Parse,
        };
        c.error(class, e.line, e.message.clone());
    }
    if parsed.rows.is_empty() {
        c.push(
            ProblemClass::Empty,
            Severity::Error,
            None,
            "the file has no estimates".into(),
        );
    }

    // Rotations: measured for every row; judged in strict mode.
    let mut rotations = Vec::with_capacity(parsed.rows.len());
    for (line, e) in &parsed.rows {
        if strict {
            let mut bad = Vec::new();
            if !e.score.is_finite() {
                bad.push("score");
            }
            if e.r.iter().any(|v| !v.is_finite()) {
                bad.push("R");
            }
            if e.t.iter().any(|v| !v.is_finite()) {
                bad.push("t");
            }
            if !e.time.is_finite() {
                bad.push("time");
            }
            if !bad.is_empty() {
                c.error(
                    ProblemClass::NonFinite,
                    *line,
                    format!("non-finite value in {}", bad.join(", ")),
                );
            }
        }
        if !e.r.iter().all(|v| v.is_finite()) {
            rotations.push(RowRotation {
                line: *line,
                so3_distance: f64::NAN,
                orthonormality_error: f64::NAN,
                det: f64::NAN,
            });
            continue;
        }
        let m = Matrix3::from_row_slice(&e.r);
        let (_, dist) = nearest_rotation(&m);
        let ortho = (m.transpose() * m - Matrix3::identity()).norm();
        let det = m.determinant();
        rotations.push(RowRotation {
            line: *line,
            so3_distance: dist,
            orthonormality_error: ortho,
            det,
        });
        if strict {
            let tol = opts.rotation_tolerance;
            if det < 0.0 {
                c.error(ProblemClass::Determinant, *line, format!(
                    "det R = {det:.6}: R is a reflection, not a rotation (SO(3) distance {dist:.3e})"));
            } else if (det - 1.0).abs() > tol && ortho <= tol {
                c.error(
                    ProblemClass::Determinant,
                    *line,
                    format!("det R = {det:.6}, expected +1 (tolerance {tol:e})"),
                );
            } else if ortho > tol || (det - 1.0).abs() > tol {
                c.error(ProblemClass::NotOrthonormal, *line, format!(
                    "‖RᵀR − I‖ = {ortho:.3e} > {tol:e}, det R = {det:.6}; nearest rotation is {dist:.3e} away (x0 validate --project fixes rows up to --max-projection)"));
            }
        }
    }

    // Time consistency (both modes; the toolkit skips rows with time < 0).
    let mut first_time: HashMap<(u32, u32), (usize, f64)> = HashMap::new();
    let mut sign_seen: HashMap<(u32, u32), (usize, bool)> = HashMap::new();
    for (line, e) in &parsed.rows {
        let key = (e.scene_id, e.im_id);
        if strict {
            let neg = e.time < 0.0;
            let (l0, n0) = *sign_seen.entry(key).or_insert((*line, neg));
            if n0 != neg {
                c.error(ProblemClass::TimeInconsistent, *line, format!(
                    "scene {} image {}: time {} here but a {} time on line {l0}; the time is per image and must be on all its rows",
                    e.scene_id, e.im_id, e.time, if n0 { "missing (negative)" } else { "non-negative" }));
                continue;
            }
        }
        if e.time < 0.0 || e.time.is_nan() {
            continue;
        }
        let (l0, t0) = *first_time.entry(key).or_insert((*line, e.time));
        if (t0 - e.time).abs() > opts.time_tolerance {
            c.error(
                ProblemClass::TimeInconsistent,
                *line,
                format!(
                    "scene {} image {}: time {} differs from {t0} on line {l0} by more than {} s",
                    e.scene_id, e.im_id, e.time, opts.time_tolerance
                ),
            );
        }
    }

    if strict {
        // Duplicates: the same estimate twice.
        let mut seen: HashMap<(u32, u32, u32, [u64; 12]), usize> = HashMap::new();
        for (line, e) in &parsed.rows {
            let mut bits = [0u64; 12];
            for (k, v) in e.r.iter().chain(&e.t).enumerate() {
                bits[k] = v.to_bits();
            }
            if let Some(first) = seen.insert((e.scene_id, e.im_id, e.obj_id, bits), *line) {
                c.error(ProblemClass::Duplicate, *line, format!(
                    "duplicate of line {first}: scene {} image {} object {} with the same R and t",
                    e.scene_id, e.im_id, e.obj_id));
            }
        }

        // Known ids.
        if let Some(root) = &opts.dataset {
            let split = opts
                .split
                .clone()
                .or_else(|| {
                    name.as_ref().ok().map(|n| match &n.split_type {
                        Some(t) => format!("{}_{t}", n.split),
                        None => n.split.clone(),
                    })
                })
                .unwrap_or_else(|| "test".to_string());
            let known = load_known_ids(root, &split)?;
            for (line, e) in &parsed.rows {
                if !known.objects.contains(&e.obj_id) {
                    c.error(
                        ProblemClass::UnknownObject,
                        *line,
                        format!(
                            "object {} is not in the dataset's models_info.json",
                            e.obj_id
                        ),
                    );
                }
                match known.scenes.get(&e.scene_id) {
                    None => c.error(
                        ProblemClass::UnknownScene,
                        *line,
                        format!(
                            "scene {} is not in {}",
                            e.scene_id,
                            known.split_dir.display()
                        ),
                    ),
                    Some(ims) if !ims.contains(&e.im_id) => c.error(
                        ProblemClass::UnknownImage,
                        *line,
                        format!(
                            "scene {} has no image {} (not in its scene_camera.json)",
                            e.scene_id, e.im_id
                        ),
                    ),
                    Some(_) => {}
                }
            }
        }

        // Targets.
        if let Some(tp) = &opts.targets {
            let targets = read_target_images(tp)?;
            let mut covered = BTreeSet::new();
            for (line, e) in &parsed.rows {
                let key = (e.scene_id, e.im_id);
                if targets.contains(&key) {
                    covered.insert(key);
                } else {
                    c.push(
                        ProblemClass::NotATarget,
                        Severity::Warning,
                        Some(*line),
                        format!(
                            "scene {} image {} is not listed in {}; the toolkit ignores this row",
                            e.scene_id,
                            e.im_id,
                            tp.display()
                        ),
                    );
                }
            }
            let missing: Vec<_> = targets.difference(&covered).collect();
            if !missing.is_empty() {
                let shown: Vec<String> = missing
                    .iter()
                    .take(5)
                    .map(|(s, i)| format!("{s}/{i}"))
                    .collect();
                c.push(
                    ProblemClass::MissingTargets,
                    Severity::Warning,
                    None,
                    format!(
                        "{} of {} target images have no estimate (scene/image: {}{})",
                        missing.len(),
                        targets.len(),
                        shown.join(", "),
                        if missing.len() > 5 { ", ..." } else { "" }
                    ),
                );
            }
        }
    }

    let mut counts = BTreeMap::new();
    for p in &c.problems {
        *counts.entry(p.class).or_insert(0) += 1;
    }
    let valid = !c.problems.iter().any(|p| p.severity == Severity::Error);
    Ok(Report {
        file: path.to_path_buf(),
        mode: if strict {
            "strict"
        } else {
            "toolkit-compatible"
        },
        lines_with_data: parsed.rows.len() + parsed.errors.len(),
        rows_parsed: parsed.rows.len(),
        valid,
        problems: c.problems,
        counts,
        rotations,
        parsed,
    })
}

/// Rows with every R replaced by its nearest rotation. Refuses (returns the offending lines)
/// when any row is unreadable or farther than `max_distance` from SO(3): nothing is fixed
/// silently.
pub fn project_rows(
    report: &Report,
    max_distance: f64,
) -> std::result::Result<Vec<Estimate>, Vec<String>> {
    let mut refused = Vec::new();
    for e in &report.parsed.errors {
        refused.push(format!("line {}: unreadable ({})", e.line, e.message));
    }
    let mut out = Vec::with_capacity(report.parsed.rows.len());
    for ((line, e), rot) in report.parsed.rows.iter().zip(&report.rotations) {
        if rot.so3_distance.is_nan() || rot.so3_distance > max_distance {
            refused.push(format!(
                "line {line}: R is {:.3e} from the nearest rotation (limit {max_distance:e})",
                rot.so3_distance
            ));
            continue;
        }
        let (r, _) = nearest_rotation(&Matrix3::from_row_slice(&e.r));
        let mut e2 = e.clone();
        e2.r = x0_core::geom::Pose::new(r, nalgebra::Vector3::zeros()).r_row_major();
        out.push(e2);
    }
    if refused.is_empty() {
        Ok(out)
    } else {
        Err(refused)
    }
}

#[cfg(test)]
mod tests {
    //! Each rule on a few hand-written rows (the CLI's own tests with generated datasets are in
    //! the workspace's tests/validate.rs).
    use super::*;

    const HEAD: &str = "scene_id,im_id,obj_id,score,R,t,time\n";
    const I: &str = "1 0 0 0 1 0 0 0 1";

    fn row(scene: u32, im: u32, obj: u32, r: &str, t: &str, time: f64) -> String {
        format!("{scene},{im},{obj},0.9,{r},{t},{time}\n")
    }

    fn check(text: &str, opts: &ValidateOptions) -> Report {
        validate_text(Path::new("x0_lmo-test.csv"), text, opts).unwrap()
    }

    fn strict(text: &str) -> Report {
        check(text, &ValidateOptions::default())
    }

    fn classes(r: &Report) -> Vec<(ProblemClass, Option<usize>)> {
        r.problems.iter().map(|p| (p.class, p.line)).collect()
    }

    #[test]
    fn a_clean_file_is_valid_and_reports_its_rows() {
        let text = format!(
            "{HEAD}{}{}",
            row(1, 0, 1, I, "0 0 500", 0.5),
            row(1, 0, 2, I, "1 0 500", 0.5)
        );
        let r = strict(&text);
        assert!(r.valid && r.problems.is_empty(), "{:?}", r.problems);
        assert_eq!((r.lines_with_data, r.rows_parsed, r.mode), (2, 2, "strict"));
        assert_eq!(r.rotations.len(), 2);
        assert!(
            r.rotations
                .iter()
                .all(|x| x.so3_distance < 1e-12 && (x.det - 1.0).abs() < 1e-12)
        );
        assert_eq!(r.errors().count(), 0);
        assert!(!r.has(ProblemClass::Empty));
    }

    #[test]
    fn errors_and_warnings_are_told_apart() {
        // No header: a warning; an empty file: an error.
        let r = strict(&row(1, 0, 1, I, "0 0 1", 0.5));
        assert!(r.valid && r.has(ProblemClass::Header), "{:?}", r.problems);
        assert_eq!(r.errors().count(), 0);
        let r = strict(HEAD);
        assert!(!r.valid && r.has(ProblemClass::Empty) && !r.has(ProblemClass::Header));
        assert_eq!(r.errors().count(), 1);
        assert_eq!(r.counts[&ProblemClass::Empty], 1);
    }

    #[test]
    fn unreadable_rows_are_named_by_line() {
        let text = format!(
            "{HEAD}1,0,1,0.9\n1,x,1,0.9,{I},0 0 1,0.5\n{}",
            row(1, 0, 1, I, "0 0 1", 0.5)
        );
        let r = strict(&text);
        assert_eq!(
            classes(&r),
            [
                (ProblemClass::FieldCount, Some(2)),
                (ProblemClass::Parse, Some(3))
            ]
        );
        assert_eq!((r.lines_with_data, r.rows_parsed), (3, 1));
        assert!(!r.valid);
    }

    #[test]
    fn non_finite_values_are_named_by_field() {
        let cases = [
            ("1,0,1,NaN,1 0 0 0 1 0 0 0 1,0 0 1,0.5\n", "score"),
            ("1,0,1,0.9,1 0 0 0 inf 0 0 0 1,0 0 1,0.5\n", "R"),
            ("1,0,1,0.9,1 0 0 0 1 0 0 0 1,0 NaN 1,0.5\n", "t"),
            ("1,0,1,0.9,1 0 0 0 1 0 0 0 1,0 0 1,inf\n", "time"),
        ];
        for (line, field) in cases {
            let r = strict(&format!("{HEAD}{line}"));
            let p: Vec<&Problem> = r
                .problems
                .iter()
                .filter(|p| p.class == ProblemClass::NonFinite)
                .collect();
            assert_eq!(p.len(), 1, "{field}: {:?}", r.problems);
            assert_eq!(p[0].message, format!("non-finite value in {field}"));
            assert_eq!(p[0].line, Some(2));
            // The toolkit's mode does not judge values.
            let t = check(
                &format!("{HEAD}{line}"),
                &ValidateOptions {
                    toolkit_compatible: true,
                    ..Default::default()
                },
            );
            assert!(!t.has(ProblemClass::NonFinite), "{field}");
        }
        // A non-finite R is measured as NaN, never projected.
        let r = strict(&format!("{HEAD}{}", cases[1].0));
        assert!(r.rotations[0].so3_distance.is_nan());
        assert!(r.worst_rotation().is_none());
        assert!(project_rows(&r, 1.0).is_err());
    }

    #[test]
    fn rotations_are_judged_by_determinant_and_orthonormality() {
        let tol = ValidateOptions::default().rotation_tolerance;
        let cases = [
            // A reflection.
            ("-1 0 0 0 1 0 0 0 1", Some(ProblemClass::Determinant)),
            // Orthogonal columns scaled: RᵀR ≠ I.
            ("1.01 0 0 0 1 0 0 0 1", Some(ProblemClass::NotOrthonormal)),
            // Within the tolerance.
            ("1.0002 0 0 0 1 0 0 0 1", None),
            // Singular: det 0.
            ("1 0 0 0 1 0 0 0 0", Some(ProblemClass::NotOrthonormal)),
        ];
        for (r, want) in cases {
            let rep = strict(&format!("{HEAD}{}", row(1, 0, 1, r, "0 0 1", 0.5)));
            let got: Vec<ProblemClass> = rep.problems.iter().map(|p| p.class).collect();
            assert_eq!(got, want.into_iter().collect::<Vec<_>>(), "R = {r}");
            let rot = &rep.rotations[0];
            if want.is_some() {
                assert!(
                    rot.orthonormality_error > tol || (rot.det - 1.0).abs() > tol,
                    "{r}: {rot:?}"
                );
            }
        }
        // The tolerance decides: R = diag(s, 1, 1) has ‖RᵀR − I‖ = s² − 1 and det s.
        let with_tol = |s: f64, tol: f64| {
            let r = format!("{s} 0 0 0 1 0 0 0 1");
            let opts = ValidateOptions {
                rotation_tolerance: tol,
                ..Default::default()
            };
            let rep = check(&format!("{HEAD}{}", row(1, 0, 1, &r, "0 0 1", 0.5)), &opts);
            rep.problems.iter().map(|p| p.class).collect::<Vec<_>>()
        };
        // 0.0201 and 0.01 within 0.025; 0.0404 and 0.02 within 0.041, not within 0.03.
        assert_eq!(with_tol(1.01, 0.025), []);
        assert_eq!(with_tol(1.02, 0.041), []);
        assert_eq!(with_tol(1.02, 0.03), [ProblemClass::NotOrthonormal]);
    }

    #[test]
    fn the_worst_rotation_is_the_farthest_from_so3() {
        let text = format!(
            "{HEAD}{}{}{}",
            row(1, 0, 1, "1.001 0 0 0 1 0 0 0 1", "0 0 1", 0.5),
            row(1, 0, 2, "1.1 0 0 0 1 0 0 0 1", "0 0 1", 0.5),
            row(1, 0, 3, I, "0 0 1", 0.5)
        );
        let r = strict(&text);
        let w = r.worst_rotation().unwrap();
        assert_eq!(w.line, 3);
        assert!((w.so3_distance - 0.1).abs() < 1e-9, "{w:?}");
    }

    #[test]
    fn times_must_agree_within_an_image_and_be_given_on_all_its_rows() {
        let text = format!(
            "{HEAD}{}{}{}{}",
            row(1, 0, 1, I, "0 0 1", 0.5),
            row(1, 0, 2, I, "0 0 2", 0.5005),
            row(1, 0, 3, I, "0 0 3", 0.6),
            row(1, 1, 1, I, "0 0 1", 0.9)
        );
        let r = strict(&text);
        assert_eq!(classes(&r), [(ProblemClass::TimeInconsistent, Some(4))]);
        // A missing (negative) time beside a given one, in strict mode only.
        let text = format!(
            "{HEAD}{}{}",
            row(1, 0, 1, I, "0 0 1", 0.5),
            row(1, 0, 2, I, "0 0 2", -1.0)
        );
        assert_eq!(
            classes(&strict(&text)),
            [(ProblemClass::TimeInconsistent, Some(3))]
        );
        let tk = ValidateOptions {
            toolkit_compatible: true,
            ..Default::default()
        };
        assert!(check(&text, &tk).valid);
        // Negative on every row of an image is fine (no time given).
        let text = format!(
            "{HEAD}{}{}",
            row(1, 0, 1, I, "0 0 1", -1.0),
            row(1, 0, 2, I, "0 0 2", -1.0)
        );
        assert!(strict(&text).valid);
        // The toolkit's mode still checks the times it has.
        let text = format!(
            "{HEAD}{}{}",
            row(1, 0, 1, I, "0 0 1", 0.5),
            row(1, 0, 2, I, "0 0 2", 0.7)
        );
        assert_eq!(
            classes(&check(&text, &tk)),
            [(ProblemClass::TimeInconsistent, Some(3))]
        );
        assert_eq!(check(&text, &tk).mode, "toolkit-compatible");
        // 0 s is a time like any other: beside a missing one it is inconsistent, beside 0.5 s
        // it differs; a difference of exactly the tolerance is allowed.
        let text = format!(
            "{HEAD}{}{}",
            row(1, 0, 1, I, "0 0 1", 0.0),
            row(1, 0, 2, I, "0 0 2", -1.0)
        );
        assert_eq!(
            classes(&strict(&text)),
            [(ProblemClass::TimeInconsistent, Some(3))]
        );
        let text = format!(
            "{HEAD}{}{}",
            row(1, 0, 1, I, "0 0 1", 0.0),
            row(1, 0, 2, I, "0 0 2", 0.5)
        );
        assert_eq!(
            classes(&strict(&text)),
            [(ProblemClass::TimeInconsistent, Some(3))]
        );
        let text = format!(
            "{HEAD}{}{}",
            row(1, 0, 1, I, "0 0 1", 0.25),
            row(1, 0, 2, I, "0 0 2", 0.375)
        );
        let exact = ValidateOptions {
            time_tolerance: 0.125,
            ..Default::default()
        };
        assert!(check(&text, &exact).valid);
    }

    #[test]
    fn duplicates_are_the_same_estimate_twice() {
        let a = row(1, 0, 1, I, "0 0 1", 0.5);
        let text = format!(
            "{HEAD}{a}{}{}{a}",
            row(1, 0, 2, I, "0 0 1", 0.5),
            row(1, 0, 1, I, "0 0 2", 0.5)
        );
        let r = strict(&text);
        assert_eq!(classes(&r), [(ProblemClass::Duplicate, Some(5))]);
        assert!(
            r.problems[0].message.contains("line 2"),
            "{}",
            r.problems[0].message
        );
    }

    #[test]
    fn the_file_name_is_checked_in_strict_mode() {
        let text = format!("{HEAD}{}", row(1, 0, 1, I, "0 0 1", 0.5));
        let at = |name: &str, opts: &ValidateOptions| {
            validate_text(Path::new(name), &text, opts).unwrap()
        };
        let d = ValidateOptions::default();
        assert!(at("x0_lmo-test.csv", &d).valid);
        let r = at("x0_lmo-test.txt", &d);
        assert_eq!(classes(&r), [(ProblemClass::FileName, None)]);
        assert!(!at("results.csv", &d).valid);
        let r = at("x0_mydata-test.csv", &d);
        assert!(
            r.valid && r.has(ProblemClass::DatasetName),
            "{:?}",
            r.problems
        );
        let tk = ValidateOptions {
            toolkit_compatible: true,
            ..Default::default()
        };
        assert!(at("results.csv", &tk).problems.is_empty());
    }

    /// A dataset folder named `lmo` ([`crate::test_data::tiny_dataset`]): scene 1 with images
    /// 0 and 1, and targets listing scene 1 images 0 and 1 and scene 2 image 0.
    fn tiny_dataset(dir: &Path) -> (PathBuf, PathBuf) {
        let root = dir.join("lmo");
        let targets = crate::test_data::tiny_dataset(&root, &[1], &[(1, 0), (1, 1), (2, 0)]);
        (root, targets)
    }

    #[test]
    fn ids_are_checked_against_the_dataset_and_the_targets() {
        let dir = tempfile::tempdir().unwrap();
        let (root, targets) = tiny_dataset(dir.path());
        let text = format!(
            "{HEAD}{}{}{}{}",
            row(1, 0, 1, I, "0 0 1", 0.5),
            row(1, 0, 3, I, "0 0 1", 0.5),
            row(1, 5, 1, I, "0 0 1", 0.5),
            row(4, 0, 1, I, "0 0 1", 0.5)
        );
        let opts = ValidateOptions {
            dataset: Some(root.clone()),
            targets: Some(targets),
            ..Default::default()
        };
        let r = check(&text, &opts);
        let want = [
            (ProblemClass::UnknownObject, Some(3)),
            (ProblemClass::UnknownImage, Some(4)),
            (ProblemClass::UnknownScene, Some(5)),
            (ProblemClass::NotATarget, Some(4)),
            (ProblemClass::NotATarget, Some(5)),
            (ProblemClass::MissingTargets, None),
        ];
        assert_eq!(classes(&r), want);
        let missing = r
            .problems
            .iter()
            .find(|p| p.class == ProblemClass::MissingTargets)
            .unwrap();
        assert!(
            missing.message.starts_with("2 of 3 target images"),
            "{}",
            missing.message
        );
        assert!(
            missing.message.contains("1/1, 2/0") && !missing.message.contains("..."),
            "{}",
            missing.message
        );
        // Known ids only: the first row alone is valid against the dataset.
        let one = format!(
            "{HEAD}{}{}",
            row(1, 0, 1, I, "0 0 1", 0.5),
            row(1, 1, 2, I, "0 0 1", 0.5)
        );
        let r = check(
            &one,
            &ValidateOptions {
                dataset: Some(root.clone()),
                ..Default::default()
            },
        );
        assert!(r.problems.is_empty(), "{:?}", r.problems);
        // The file name's dataset must be the folder's.
        let r = validate_text(
            Path::new("x0_ycbv-test.csv"),
            &one,
            &ValidateOptions {
                dataset: Some(root),
                ..Default::default()
            },
        )
        .unwrap();
        assert!(
            !r.valid && r.has(ProblemClass::DatasetName),
            "{:?}",
            r.problems
        );
    }

    #[test]
    fn projection_fixes_near_rotations_and_refuses_far_ones() {
        let text = format!(
            "{HEAD}{}{}",
            row(1, 0, 1, "1.001 0 0 0 1 0 0 0 1", "0 0 1", 0.5),
            row(1, 0, 2, I, "0 0 1", 0.5)
        );
        let r = strict(&text);
        let fixed = project_rows(&r, 0.01).unwrap();
        assert_eq!(fixed.len(), 2);
        assert!(
            (fixed[0].r[0] - 1.0).abs() < 1e-12 && fixed[0].obj_id == 1 && fixed[1].obj_id == 2
        );
        assert_eq!(fixed[0].t, [0.0, 0.0, 1.0]);
        let refused = project_rows(&r, 1e-4).unwrap_err();
        assert_eq!(refused.len(), 1);
        assert!(refused[0].starts_with("line 2:"), "{refused:?}");
        // Exactly at the limit is still fixed.
        let d = r.rotations[0].so3_distance;
        assert!(project_rows(&r, d).is_ok());
        let bad = strict(&format!("{HEAD}1,0,1\n{}", row(1, 0, 2, I, "0 0 1", 0.5)));
        let refused = project_rows(&bad, 1.0).unwrap_err();
        assert!(refused[0].starts_with("line 2: unreadable"), "{refused:?}");
    }
}
