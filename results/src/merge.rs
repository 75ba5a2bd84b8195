//! `x0 merge`: the run's per-scene `results.csv` files, as the coordinator recorded them
//! (checksums verified), concatenated into `RUN/results/METHOD_DATASET-SPLIT.csv`: sorted,
//! exact duplicates dropped, validated with the strict validator, written atomically, with a
//! sidecar JSON (coverage, scenes, checksums). The same records give byte-identical files.

use crate::records::{RecordsError, RunRecords};
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use x0_bop::layout::DatasetLayout;
use x0_bop::results::{Estimate, ResultFileName, format_results, parse_results};
use x0_bop::validate::{ValidateOptions, validate_text};

#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    #[error(transparent)]
    Records(#[from] RecordsError),
    #[error(transparent)]
    Bop(#[from] x0_bop::BopError),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The run cannot be merged as it is (no dataset, a bad name, a damaged artifact).
    #[error("{0}")]
    Invalid(String),
    /// Coverage below the bar: nothing was written.
    #[error(
        "coverage {:.1}% of {} target images is below {:.0}%; nothing written.\n{}\nFinish the run (`x0 resume RUN`, `x0 retry RUN --job KEY`) or pass --allow-partial to merge anyway (the coverage is recorded in the sidecar JSON)",
        100.0 * .coverage, .target_images, 100.0 * .min_coverage, .missing.join("\n")
    )]
    Coverage {
        coverage: f64,
        min_coverage: f64,
        target_images: usize,
        missing: Vec<String>,
    },
    /// The merged rows do not pass the strict validator: nothing was written.
    #[error("the merged results do not validate; nothing written:\n{}", .0.join("\n"))]
    NotValid(Vec<String>),
}

#[derive(Clone, Debug)]
pub struct MergeOptions {
    /// Method name in the file name (no `_`).
    pub method: String,
    /// Dataset name in the file name; default: the dataset folder's name.
    pub dataset_name: Option<String>,
    pub allow_partial: bool,
    /// Coverage needed without `allow_partial`.
    pub min_coverage: f64,
}

impl Default for MergeOptions {
    fn default() -> Self {
        MergeOptions {
            method: "x0".into(),
            dataset_name: None,
            allow_partial: false,
            min_coverage: 0.95,
        }
    }
}

/// One scene's part in the merge.
#[derive(Clone, Debug, Serialize)]
pub struct SceneMerge {
    pub scene_id: u32,
    /// The eval job's state (`done`, `failed`, `pending`, ...), `unplanned` without a job.
    pub state: String,
    pub target_images: usize,
    pub covered_images: usize,
    pub rows: usize,
    /// SHA-256 of the scene's recorded `results.csv` (verified).
    pub sha256: Option<String>,
    pub error: Option<String>,
}

/// What the merge did: also the sidecar JSON (no timestamps, so a re-run is byte-identical).
#[derive(Clone, Debug, Serialize)]
pub struct MergeReport {
    pub file: String,
    pub method: String,
    pub dataset: String,
    pub split: String,
    pub task: String,
    pub rows: usize,
    pub duplicates_dropped: usize,
    pub target_images: usize,
    pub covered_images: usize,
    pub coverage: f64,
    pub min_coverage: f64,
    /// Merged below `min_coverage` with `--allow-partial`.
    pub partial: bool,
    pub sha256: String,
    pub scenes: Vec<SceneMerge>,
    /// Target images without an estimate, as `scene/image`.
    pub missing_images: Vec<String>,
    #[serde(skip)]
    pub csv_path: PathBuf,
    #[serde(skip)]
    pub sidecar_path: PathBuf,
}

fn dataset_root(records: &RunRecords) -> Result<PathBuf, MergeError> {
    let ds = records.config.dataset.as_deref().ok_or_else(|| {
        MergeError::Invalid(format!(
            "{}: the run has no dataset (a `compute` run); there is nothing to merge",
            records.run.join("run.toml").display()
        ))
    })?;
    let p = PathBuf::from(ds);
    if !p.is_dir() {
        return Err(MergeError::Invalid(format!(
            "{}: field `dataset` = {ds:?} is not a folder here; run `x0 merge` where the dataset is reachable at that path",
            records.run.join("run.toml").display()
        )));
    }
    Ok(p)
}

/// Merge a run. Nothing is written unless the result validates and the coverage is enough
/// (or `allow_partial`).
pub async fn merge(run: &Path, opts: &MergeOptions) -> Result<MergeReport, MergeError> {
    merge_with_progress(run, opts, &|_| {}).await
}

/// As [`merge`], telling `progress` each step: every scene's results read, then the validation.
pub async fn merge_with_progress(
    run: &Path,
    opts: &MergeOptions,
    progress: &(dyn Fn(MergeStep) + Sync),
) -> Result<MergeReport, MergeError> {
    let records = RunRecords::load(run).await?;
    merge_records_with_progress(&records, opts, progress)
}

/// Where a merge is, for a progress bar.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MergeStep {
    /// `done` of the run's `total` eval jobs read.
    Scenes { done: usize, total: usize },
    /// The merged rows are being validated against the dataset.
    Validating,
}

pub fn merge_records(records: &RunRecords, opts: &MergeOptions) -> Result<MergeReport, MergeError> {
    merge_records_with_progress(records, opts, &|_| {})
}

pub fn merge_records_with_progress(
    records: &RunRecords,
    opts: &MergeOptions,
    progress: &(dyn Fn(MergeStep) + Sync),
) -> Result<MergeReport, MergeError> {
    if opts.method.is_empty() || opts.method.contains(['_', '/', '.']) {
        return Err(MergeError::Invalid(format!(
            "--method {:?}: expected a name without `_`, `/` or `.` (BOP file names are METHOD_DATASET-SPLIT.csv)",
            opts.method
        )));
    }
    let root = dataset_root(records)?;
    let layout = DatasetLayout::new(&root);
    let dataset = opts.dataset_name.clone().unwrap_or_else(|| layout.name());
    if dataset.is_empty() || dataset.contains(['_', '-', '/', '.']) {
        return Err(MergeError::Invalid(format!(
            "dataset name {dataset:?} (from the folder {}) cannot go into a BOP file name: expected no `_`, `-` or `.`; pass --dataset-name NAME",
            root.display()
        )));
    }
    let split = records
        .config
        .split
        .clone()
        .unwrap_or_else(|| "test".into());
    let task = records
        .config
        .task
        .clone()
        .unwrap_or_else(|| "bop19".into());
    // A task this version does not know reads the bop19 targets, as before.
    let targets_path = task
        .parse::<x0_bop::Task>()
        .unwrap_or_default()
        .targets_path(&layout);
    let targets = x0_bop::scene::read_target_images(&targets_path)?;

    // Per scene: its eval job and its recorded results.
    let mut rows: Vec<Estimate> = Vec::new();
    let mut scenes: BTreeMap<u32, SceneMerge> = BTreeMap::new();
    for &(scene_id, _) in &targets {
        scenes.entry(scene_id).or_insert_with(|| SceneMerge {
            scene_id,
            state: "unplanned".into(),
            target_images: 0,
            covered_images: 0,
            rows: 0,
            sha256: None,
            error: None,
        });
    }
    let eval_jobs: Vec<_> = records.jobs.iter().filter(|j| j.kind == "eval").collect();
    for (i, job) in eval_jobs.iter().enumerate() {
        progress(MergeStep::Scenes {
            done: i,
            total: eval_jobs.len(),
        });
        let scene_id: u32 = job.key.parse().map_err(|_| {
            MergeError::Invalid(format!("eval job key {:?}: expected a scene id", job.key))
        })?;
        let entry = scenes.entry(scene_id).or_insert_with(|| SceneMerge {
            scene_id,
            state: String::new(),
            target_images: 0,
            covered_images: 0,
            rows: 0,
            sha256: None,
            error: None,
        });
        entry.state = job.state.clone();
        entry.error = job
            .error_message
            .as_ref()
            .map(|m| format!("{}: {m}", job.error_class.as_deref().unwrap_or("error")));
        if job.state != "done" {
            continue;
        }
        let art = records.artifact("eval", &job.key, "results.csv").ok_or_else(|| {
            MergeError::Invalid(format!(
                "eval job {} is done but recorded no results.csv; retry it with `x0 retry RUN --job {}`",
                job.key, job.key
            ))
        })?;
        let path = records.artifact_path(art);
        let bytes = std::fs::read(&path).map_err(|source| MergeError::Io {
            path: path.clone(),
            source,
        })?;
        let sha = x0_core::fsutil::sha256_hex(&bytes);
        if bytes.len() as i64 != art.size || sha != art.sha256 {
            return Err(MergeError::Invalid(format!(
                "{}: {} bytes with SHA-256 {sha}, but the coordinator recorded {} bytes with SHA-256 {}; the file changed after its job finished. Restore it or re-run the scene (`x0 retry RUN --job {} --force`)",
                path.display(),
                bytes.len(),
                art.size,
                art.sha256,
                job.key
            )));
        }
        let text = String::from_utf8(bytes)
            .map_err(|_| MergeError::Invalid(format!("{}: not UTF-8 text", path.display())))?;
        let parsed = parse_results(&text);
        if let Some(e) = parsed.errors.first() {
            return Err(MergeError::Invalid(format!(
                "{}: line {}: {}",
                path.display(),
                e.line,
                e.message
            )));
        }
        for (line, e) in parsed.rows {
            if e.scene_id != scene_id {
                return Err(MergeError::Invalid(format!(
                    "{}: line {line}: scene_id {} in the results of scene {scene_id}",
                    path.display(),
                    e.scene_id
                )));
            }
            rows.push(e);
        }
        entry.sha256 = Some(sha);
    }
    progress(MergeStep::Scenes {
        done: eval_jobs.len(),
        total: eval_jobs.len(),
    });

    // Sorted by image, object, score (high first), then pose bits: a total order, so the
    // same rows always give the same bytes.
    let key = |e: &Estimate| {
        (
            e.scene_id,
            e.im_id,
            e.obj_id,
            std::cmp::Reverse(ordered(e.score)),
            e.r.map(ordered),
            e.t.map(ordered),
            ordered(e.time),
        )
    };
    rows.sort_by_key(key);
    let before = rows.len();
    rows.dedup_by(|a, b| key(a) == key(b));
    let duplicates_dropped = before - rows.len();

    let covered: BTreeSet<(u32, u32)> = rows.iter().map(|e| (e.scene_id, e.im_id)).collect();
    let mut missing_images = Vec::new();
    for &(s, im) in &targets {
        let sc = scenes
            .get_mut(&s)
            .expect("every target scene is in the map");
        sc.target_images += 1;
        if covered.contains(&(s, im)) {
            sc.covered_images += 1;
        } else {
            missing_images.push(format!("{s}/{im}"));
        }
    }
    for e in &rows {
        if let Some(sc) = scenes.get_mut(&e.scene_id) {
            sc.rows += 1;
        }
    }
    let covered_images = targets.len() - missing_images.len();
    let coverage = if targets.is_empty() {
        0.0
    } else {
        covered_images as f64 / targets.len() as f64
    };
    if coverage < opts.min_coverage && !opts.allow_partial {
        let missing = scenes
            .values()
            .filter(|s| s.covered_images < s.target_images)
            .map(|s| {
                format!(
                    "  scene {:06}: {} ({}/{} target images covered){}",
                    s.scene_id,
                    s.state,
                    s.covered_images,
                    s.target_images,
                    s.error
                        .as_ref()
                        .map(|e| format!(": {e}"))
                        .unwrap_or_default()
                )
            })
            .collect();
        return Err(MergeError::Coverage {
            coverage,
            min_coverage: opts.min_coverage,
            target_images: targets.len(),
            missing,
        });
    }

    let file = ResultFileName::format(&opts.method, &dataset, &split, None);
    let dir = records.run.join("results");
    let csv_path = dir.join(&file);
    let text = format_results(&rows);
    progress(MergeStep::Validating);
    let report = validate_text(
        &csv_path,
        &text,
        &ValidateOptions {
            dataset: Some(root.clone()),
            split: Some(split.clone()),
            targets: Some(targets_path.clone()),
            ..ValidateOptions::default()
        },
    )?;
    if !report.valid {
        let mut problems: Vec<String> = report
            .errors()
            .take(20)
            .map(|p| match p.line {
                Some(l) => format!("  line {l}: {}", p.message),
                None => format!("  {}", p.message),
            })
            .collect();
        let n = report.errors().count();
        if n > 20 {
            problems.push(format!("  ... and {} more", n - 20));
        }
        return Err(MergeError::NotValid(problems));
    }
    let sha256 = x0_core::fsutil::sha256_hex(text.as_bytes());
    let sidecar_path = csv_path.with_extension("json");
    let out = MergeReport {
        file,
        method: opts.method.clone(),
        dataset,
        split,
        task,
        rows: rows.len(),
        duplicates_dropped,
        target_images: targets.len(),
        covered_images,
        coverage,
        min_coverage: opts.min_coverage,
        partial: coverage < opts.min_coverage,
        sha256,
        scenes: scenes.into_values().collect(),
        missing_images,
        csv_path: csv_path.clone(),
        sidecar_path: sidecar_path.clone(),
    };
    let mut json = serde_json::to_string_pretty(&out).expect("serialisable");
    json.push('\n');
    let pair = Pair::of(&csv_path);
    pair.stage(json.as_bytes())?;
    pair.commit(text.as_bytes())?;
    Ok(out)
}

/// The merged CSV and its sidecar, written so that a crash at any point leaves the CSV on disk
/// with a sidecar that describes it (its `sha256` is the CSV's): [`Pair::stage`] keeps the
/// current pair's sidecar as `.NAME.json.prev` and writes the new sidecar; [`Pair::commit`]
/// renames the new CSV into place (the commit point) and drops the kept sidecar. Between the
/// two, the CSV is the old one and `.prev` describes it; [`read_sidecar`] finds it.
struct Pair {
    csv: PathBuf,
    sidecar: PathBuf,
    kept: PathBuf,
}

impl Pair {
    fn of(csv: &Path) -> Pair {
        let sidecar = csv.with_extension("json");
        let name = sidecar.file_name().unwrap_or_default().to_string_lossy();
        let kept = sidecar.with_file_name(format!(".{name}.prev"));
        Pair {
            csv: csv.to_path_buf(),
            sidecar,
            kept,
        }
    }

    fn stage(&self, sidecar: &[u8]) -> Result<(), MergeError> {
        let current = x0_core::fsutil::sha256_file(&self.csv).ok();
        if current.is_some_and(|sha| naming(&self.sidecar, &sha).is_some()) {
            x0_core::fsutil::atomic_copy(&self.sidecar, &self.kept).map_err(io(&self.kept))?;
        }
        x0_core::fsutil::atomic_write(&self.sidecar, sidecar).map_err(io(&self.sidecar))
    }

    fn commit(&self, csv: &[u8]) -> Result<(), MergeError> {
        x0_core::fsutil::atomic_write(&self.csv, csv).map_err(io(&self.csv))?;
        match std::fs::remove_file(&self.kept) {
            Ok(()) => x0_core::fsutil::sync_parent(&self.kept).map_err(io(&self.kept)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(io(&self.kept)(e)),
        }
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> MergeError + use<> {
    let path = path.to_path_buf();
    move |source| MergeError::Io { path, source }
}

/// The sidecar JSON at `sidecar` if it names `sha` (a CSV's SHA-256) as its file's.
fn naming(sidecar: &Path, sha: &str) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(sidecar).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    (v["sha256"].as_str() == Some(sha)).then_some(v)
}

/// The sidecar JSON of the merged CSV at `csv`: `NAME.json`, or the one a merge interrupted
/// before its commit kept; whichever names the CSV's SHA-256.
pub fn read_sidecar(csv: &Path) -> Result<serde_json::Value, MergeError> {
    let pair = Pair::of(csv);
    let sha = x0_core::fsutil::sha256_file(csv).map_err(io(csv))?;
    if let Some(v) = [&pair.sidecar, &pair.kept]
        .into_iter()
        .find_map(|p| naming(p, &sha))
    {
        return Ok(v);
    }
    Err(MergeError::Invalid(format!(
        "{}: no sidecar names this CSV's SHA-256 (it was changed after the merge, or its sidecar {} is missing); run `x0 merge` again",
        csv.display(),
        pair.sidecar.display()
    )))
}

/// f64 → a totally ordered integer (IEEE total order).
fn ordered(x: f64) -> i64 {
    let b = x.to_bits() as i64;
    b ^ (((b >> 63) as u64) >> 1) as i64
}

#[cfg(test)]
mod tests {
    //! `merge_records` on hand-made records: a tiny dataset folder, per-scene results files
    //! with their recorded sizes and checksums. (tests/merge.rs runs a real run end to end.)
    use super::*;
    use crate::records::{ArtifactRecord, JobRecord};
    use x0_protocol::rundir::RunConfig;

    const HEAD: &str = "scene_id,im_id,obj_id,score,R,t,time\n";

    fn row(scene: u32, im: u32, obj: u32, score: f64, r: &str) -> String {
        format!("{scene},{im},{obj},{score},{r},0 0 500,0.5\n")
    }

    const I: &str = "1 0 0 0 1 0 0 0 1";

    /// Dataset `tiny` (`x0_bop::test_data`: objects 1 and 2; scenes 1 and 2 with images 0 and
    /// 1, all targets), a run folder, and records of two eval jobs whose results are `texts`.
    struct Fixture {
        _dir: tempfile::TempDir,
        records: RunRecords,
    }

    fn fixture(texts: &[(&str, &str)]) -> Fixture {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("tiny");
        x0_bop::test_data::tiny_dataset(&root, &[1, 2], &[(1, 0), (1, 1), (2, 0), (2, 1)]);
        let run = dir.path().join("run");
        let mut jobs = Vec::new();
        let mut artifacts = Vec::new();
        for (i, (state, text)) in texts.iter().enumerate() {
            let key = format!("{:06}", i + 1);
            jobs.push(JobRecord {
                id: i as i64 + 1,
                kind: "eval".into(),
                key: key.clone(),
                state: state.to_string(),
                params: serde_json::Value::Null,
                attempts_used: 1,
                error_class: (*state == "failed").then(|| "bad_input".into()),
                error_message: (*state == "failed").then(|| "rgb/000000.png is truncated".into()),
                created_at: 0,
                done_at: None,
                stage_ms: Default::default(),
            });
            if *state == "done" {
                let rel = format!("eval/{key}/results.csv");
                std::fs::create_dir_all(run.join(format!("eval/{key}"))).unwrap();
                std::fs::write(run.join(&rel), text).unwrap();
                artifacts.push(ArtifactRecord {
                    kind: "eval".into(),
                    key,
                    path: rel,
                    size: text.len() as i64,
                    sha256: x0_core::fsutil::sha256_hex(text.as_bytes()),
                });
            }
        }
        let records = RunRecords {
            run,
            config: RunConfig {
                dataset: Some(root.display().to_string()),
                split: None,
                task: None,
                db_path: PathBuf::from("unused.db"),
                created_at_ms: 0,
                features: None,
                weights: None,
                layer: None,
                grid: None,
                pca: None,
                template_size: None,
            },
            source: PathBuf::from("unused.db"),
            jobs,
            attempts: Vec::new(),
            workers: Vec::new(),
            artifacts,
        };
        Fixture { _dir: dir, records }
    }

    fn scene1() -> String {
        // Out of order, one estimate twice more (exact duplicates), and two estimates of one
        // object in one image that differ in score and t.
        format!(
            "{HEAD}1,1,1,0.3,{I},0 0 600,0.5\n{}{}{}{}{}",
            row(1, 1, 1, 0.9, I),
            row(1, 0, 2, 0.5, I),
            row(1, 0, 1, 0.7, I),
            row(1, 0, 1, 0.7, I),
            row(1, 0, 1, 0.7, I)
        )
    }

    fn scene2() -> String {
        format!("{HEAD}{}{}", row(2, 0, 1, 0.8, I), row(2, 1, 1, 0.6, I))
    }

    #[test]
    fn two_done_scenes_merge_sorted_without_duplicates() {
        let f = fixture(&[("done", &scene1()), ("done", &scene2())]);
        let steps = std::sync::Mutex::new(Vec::new());
        let m = merge_records_with_progress(&f.records, &MergeOptions::default(), &|s| {
            steps.lock().unwrap().push(s)
        })
        .unwrap();
        let scenes = |done| MergeStep::Scenes { done, total: 2 };
        assert_eq!(
            steps.into_inner().unwrap(),
            [scenes(0), scenes(1), scenes(2), MergeStep::Validating]
        );
        assert_eq!(m.file, "x0_tiny-test.csv");
        assert_eq!((m.rows, m.duplicates_dropped), (6, 2));
        assert_eq!((m.target_images, m.covered_images, m.coverage), (4, 4, 1.0));
        assert!(!m.partial && m.missing_images.is_empty());
        let text = std::fs::read_to_string(&m.csv_path).unwrap();
        let rows: Vec<(u32, u32, u32, f64)> = parse_results(&text)
            .rows
            .iter()
            .map(|(_, e)| (e.scene_id, e.im_id, e.obj_id, e.score))
            .collect();
        // By image and object, then the higher score first.
        let want = [
            (1, 0, 1, 0.7),
            (1, 0, 2, 0.5),
            (1, 1, 1, 0.9),
            (1, 1, 1, 0.3),
            (2, 0, 1, 0.8),
            (2, 1, 1, 0.6),
        ];
        assert_eq!(rows, want);
        assert_eq!(m.sha256, x0_core::fsutil::sha256_hex(text.as_bytes()));
        let per: Vec<(u32, usize, usize, usize)> = m
            .scenes
            .iter()
            .map(|s| (s.scene_id, s.target_images, s.covered_images, s.rows))
            .collect();
        assert_eq!(per, [(1, 2, 2, 4), (2, 2, 2, 2)]);
        assert!(
            m.scenes
                .iter()
                .all(|s| s.state == "done" && s.sha256.is_some())
        );
        let side: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&m.sidecar_path).unwrap()).unwrap();
        assert_eq!(side["rows"], 6);
        assert_eq!(side["coverage"], 1.0);
        // The same records give the same bytes.
        let again = merge_records(&f.records, &MergeOptions::default()).unwrap();
        assert_eq!(std::fs::read_to_string(&again.csv_path).unwrap(), text);
    }

    #[test]
    fn low_coverage_writes_nothing_unless_partial_is_allowed() {
        let f = fixture(&[("done", &scene1()), ("failed", "")]);
        let e = merge_records(&f.records, &MergeOptions::default()).unwrap_err();
        let MergeError::Coverage {
            coverage,
            target_images,
            ref missing,
            ..
        } = e
        else {
            panic!("{e}");
        };
        assert_eq!((coverage, target_images), (0.5, 4));
        assert_eq!(missing.len(), 1);
        assert!(missing[0].contains("scene 000002: failed (0/2 target images covered): bad_input: rgb/000000.png is truncated"), "{missing:?}");
        assert!(!f.records.run.join("results").exists(), "nothing written");
        // Exactly at the bar is enough.
        let at_bar = MergeOptions {
            min_coverage: 0.5,
            ..Default::default()
        };
        let m = merge_records(&f.records, &at_bar).unwrap();
        assert!(!m.partial);
        let partial = MergeOptions {
            allow_partial: true,
            ..Default::default()
        };
        let m = merge_records(&f.records, &partial).unwrap();
        assert!(m.partial && m.coverage == 0.5);
        assert_eq!(m.missing_images, ["2/0", "2/1"]);
        assert_eq!(m.scenes[1].state, "failed");
        assert!(m.scenes[1].sha256.is_none());
    }

    /// Replaces job `i`'s results with `text`, as if the coordinator had recorded them so.
    fn recorded(records: &mut RunRecords, i: usize, text: &str) {
        let a = &mut records.artifacts[i];
        std::fs::write(records.run.join(&a.path), text).unwrap();
        a.size = text.len() as i64;
        a.sha256 = x0_core::fsutil::sha256_hex(text.as_bytes());
    }

    #[test]
    fn a_changed_artifact_a_foreign_row_and_an_invalid_row_are_refused() {
        let mut f = fixture(&[("done", &scene1()), ("done", &scene2())]);
        // Changed after its job finished.
        let p = f.records.run.join("eval/000002/results.csv");
        std::fs::write(&p, scene2().replace("0.8", "0.9")).unwrap();
        let e = merge_records(&f.records, &MergeOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("the file changed after its job finished"), "{e}");
        // A row of another scene in scene 2's file.
        let text = format!("{HEAD}{}{}", row(2, 0, 1, 0.8, I), row(1, 1, 1, 0.6, I));
        recorded(&mut f.records, 1, &text);
        let e = merge_records(&f.records, &MergeOptions::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("line 3: scene_id 1 in the results of scene 2"),
            "{e}"
        );
        // A row the strict validator refuses (a reflection).
        let text = format!(
            "{HEAD}{}{}",
            row(2, 0, 1, 0.8, "-1 0 0 0 1 0 0 0 1"),
            row(2, 1, 1, 0.6, I)
        );
        recorded(&mut f.records, 1, &text);
        let e = merge_records(&f.records, &MergeOptions::default()).unwrap_err();
        assert!(
            matches!(&e, MergeError::NotValid(p) if p.len() == 1 && p[0].contains("reflection")),
            "{e}"
        );
        // An object the dataset does not have: the validator is given the dataset.
        let text = format!("{HEAD}{}{}", row(2, 0, 3, 0.8, I), row(2, 1, 1, 0.6, I));
        recorded(&mut f.records, 1, &text);
        let e = merge_records(&f.records, &MergeOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("object 3 is not in the dataset"), "{e}");
        // More than 20 problems: the first 20 and a count of the rest.
        let mut text = HEAD.to_string();
        for k in 0..22 {
            text += &format!(
                "2,{},1,0.{k},-1 0 0 0 1 0 0 0 1,0 0 {},0.5\n",
                k % 2,
                100 + k
            );
        }
        recorded(&mut f.records, 1, &text);
        let Err(MergeError::NotValid(problems)) =
            merge_records(&f.records, &MergeOptions::default())
        else {
            panic!("22 reflections are not valid");
        };
        assert_eq!(problems.len(), 21);
        assert_eq!(problems[20], "  ... and 2 more");
        assert!(!f.records.run.join("results").exists(), "nothing written");
    }

    #[test]
    fn names_and_the_dataset_folder_are_checked_first() {
        let f = fixture(&[("done", &scene1()), ("done", &scene2())]);
        for method in ["", "my_method", "a.b"] {
            let o = MergeOptions {
                method: method.into(),
                ..Default::default()
            };
            assert!(
                matches!(merge_records(&f.records, &o), Err(MergeError::Invalid(_))),
                "{method:?}"
            );
        }
        let o = MergeOptions {
            dataset_name: Some("my-set".into()),
            ..Default::default()
        };
        let e = merge_records(&f.records, &o).unwrap_err().to_string();
        assert!(e.contains("cannot go into a BOP file name"), "{e}");
        let mut gone = f.records.clone();
        gone.config.dataset = Some(f.records.run.join("nowhere").display().to_string());
        let e = merge_records(&gone, &MergeOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("is not a folder here"), "{e}");
        gone.config.dataset = None;
        let e = merge_records(&gone, &MergeOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("a `compute` run"), "{e}");
        // A done job without its results.csv.
        let mut lost = f.records.clone();
        lost.artifacts.pop();
        let e = merge_records(&lost, &MergeOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("recorded no results.csv"), "{e}");
    }

    /// `ordered` is the IEEE total order on the values merge sorts: it agrees with `<` on
    /// every pair, negatives, zeros, subnormals and infinities included.
    #[test]
    fn ordered_follows_the_order_of_the_floats() {
        let xs = [
            f64::NEG_INFINITY,
            -1e300,
            -2.5,
            -1e-310,
            -0.0,
            0.0,
            1e-310,
            0.3,
            2.5,
            1e300,
            f64::INFINITY,
        ];
        for (i, a) in xs.iter().enumerate() {
            for (j, b) in xs.iter().enumerate() {
                assert_eq!(i.cmp(&j), ordered(*a).cmp(&ordered(*b)), "{a} vs {b}");
            }
        }
    }

    #[test]
    fn a_merge_interrupted_between_sidecar_and_csv_leaves_a_csv_with_its_sidecar() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("results/x0_tiny-test.csv");
        let side = |sha: &str| format!("{{\"sha256\": \"{sha}\"}}\n").into_bytes();
        let (old, new) = ("scene_id,old\n", "scene_id,new\n");
        let sha = |t: &str| x0_core::fsutil::sha256_hex(t.as_bytes());
        let pair = Pair::of(&csv);
        pair.stage(&side(&sha(old))).unwrap();
        pair.commit(old.as_bytes()).unwrap();
        assert_eq!(read_sidecar(&csv).unwrap()["sha256"], sha(old));
        // The next merge dies after writing its sidecar, before its CSV (the commit point):
        // the CSV on disk is the old one, and its sidecar is still found.
        pair.stage(&side(&sha(new))).unwrap();
        assert_eq!(std::fs::read_to_string(&csv).unwrap(), old);
        assert_eq!(read_sidecar(&csv).unwrap()["sha256"], sha(old));
        // Merging again (or finishing) commits the new pair and drops the kept sidecar.
        pair.stage(&side(&sha(new))).unwrap();
        pair.commit(new.as_bytes()).unwrap();
        assert_eq!(read_sidecar(&csv).unwrap()["sha256"], sha(new));
        assert!(!pair.kept.exists());
        let names: Vec<_> = std::fs::read_dir(csv.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
        // A CSV edited after the merge has no sidecar: a clear error, not a wrong one.
        std::fs::write(&csv, "scene_id,edited\n").unwrap();
        let e = read_sidecar(&csv).unwrap_err().to_string();
        assert!(
            e.contains("x0 merge") && e.contains("x0_tiny-test.csv"),
            "{e}"
        );
    }
}
