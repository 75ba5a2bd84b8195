//! Dynamic onboarding's pose recovery: COLMAP (the real program, run as subprocesses) on the
//! masked object, then a similarity that brings the reconstruction into the object frame and
//! metric scale.
//!
//! Stages, each one `colmap` subprocess with its output appended to `sfm/colmap.log`:
//! `feature_extractor` (SIFT on the mask only, one pinhole camera with the dataset's
//! intrinsics), `sequential_matcher` (or `exhaustive_matcher`), `mapper` (intrinsics fixed),
//! `model_converter` (to text). Every stage has a timeout and is killed on a drain.
//!
//! Alignment. COLMAP gives `x_k = R_k X + t_k` for frame k, up to one similarity. The first
//! frame's GT pose fixes rotation and translation; the scale σ (mm per COLMAP unit) comes from
//! depth: the median over all observations of (measured depth / COLMAP depth). Then
//! `R'_k = R_k R_0ᵀ R_gt`, `t'_k = R_k R_0ᵀ t_gt + σ (t_k − R_k R_0ᵀ t_0)`. Without depth the
//! scale cannot be fixed and the job fails as bad input.

use std::collections::BTreeMap;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::OnboardError;
use super::hull::{View, check_image_size, object_mask_path, to_kernel_pose};
use x0_bop::image::{Gray16Image, Mask, RgbImage};
use x0_bop::layout::{DatasetLayout, SceneLayout};
use x0_bop::scene::{DynamicOnboarding, camera_k};
use x0_core::geom::Pose;

/// Which COLMAP matcher pairs the frames.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Matcher {
    /// Exhaustive up to `exhaustive_max_frames`, sequential above.
    #[default]
    Auto,
    /// Video order: `overlap` neighbours and quadratic jumps, no loop closure.
    Sequential,
    /// All pairs: closes the loop of a full turn, O(n²).
    Exhaustive,
}

impl Matcher {
    pub fn as_str(self) -> &'static str {
        match self {
            Matcher::Auto => "auto",
            Matcher::Sequential => "sequential",
            Matcher::Exhaustive => "exhaustive",
        }
    }
}

impl std::fmt::Display for Matcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How COLMAP is run.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SfmConfig {
    /// The `colmap` program (`X0_COLMAP` overrides the default `colmap` on `PATH`).
    pub colmap: PathBuf,
    pub matcher: Matcher,
    pub exhaustive_max_frames: usize,
    pub overlap: usize,
    /// SIFT peak threshold; lower than COLMAP's default (0.0067) because object crops are small.
    pub peak_threshold: f64,
    pub threads: usize,
    /// Wall-clock limit of each COLMAP stage, seconds.
    pub stage_timeout_s: f64,
    /// Fewer registered frames than this fraction (or than 8) fails the job.
    pub min_registered_fraction: f64,
}

impl Default for SfmConfig {
    fn default() -> Self {
        SfmConfig {
            colmap: std::env::var_os("X0_COLMAP")
                .map(PathBuf::from)
                .unwrap_or_else(|| PathBuf::from("colmap")),
            matcher: Matcher::Auto,
            exhaustive_max_frames: 120,
            overlap: 10,
            peak_threshold: 0.001,
            threads: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1),
            stage_timeout_s: 1800.0,
            min_registered_fraction: 0.5,
        }
    }
}

/// What `sfm.json` records.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SfmReport {
    pub frames: usize,
    pub registered: usize,
    /// Frames COLMAP did not register (left out of the fit).
    pub unregistered: Vec<u32>,
    pub models: usize,
    pub points: usize,
    pub mean_reprojection_px: f64,
    /// mm per COLMAP unit, and the median absolute deviation of the per-point ratios relative
    /// to it.
    pub scale_mm_per_unit: f64,
    pub scale_rel_mad: f64,
    pub scale_samples: usize,
    pub first_frame: u32,
    pub matcher: String,
    pub stage_s: BTreeMap<String, f64>,
}

/// The failures of pose recovery, each with what the user should look at.
#[derive(Debug)]
pub enum SfmFailure {
    /// The input cannot give metric poses (no depth, too few frames, mismatched files).
    BadInput(String),
    /// COLMAP could not run or crashed; carries the log tail.
    Colmap(String),
    /// COLMAP ran but registered too little of the video (a property of the data: retrying
    /// does not help); carries the log tail.
    Registration(String),
    Timeout(String),
    Cancelled,
}

impl From<SfmFailure> for OnboardError {
    fn from(f: SfmFailure) -> Self {
        match f {
            SfmFailure::BadInput(m) => OnboardError::BadInput(m),
            SfmFailure::Colmap(m) => OnboardError::Sfm(m),
            SfmFailure::Registration(m) => OnboardError::BadInput(m),
            SfmFailure::Timeout(m) => OnboardError::Timeout(m),
            SfmFailure::Cancelled => OnboardError::Cancelled,
        }
    }
}

/// The last `n` lines of a log file, for error messages.
fn log_tail(path: &Path, n: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// Runs one COLMAP stage with its output appended to `log`; kills it on timeout or cancel.
fn run_stage(
    cfg: &SfmConfig,
    stage: &str,
    args: &[String],
    log: &Path,
    cancel: &dyn Fn() -> bool,
) -> Result<f64, SfmFailure> {
    let t = Instant::now();
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .map_err(|e| SfmFailure::Colmap(format!("{}: {e}", log.display())))?;
    let _ = writeln!(
        f,
        "==> {} {} {}",
        cfg.colmap.display(),
        stage,
        args.join(" ")
    );
    let err = f
        .try_clone()
        .map_err(|e| SfmFailure::Colmap(format!("{}: {e}", log.display())))?;
    let mut child = Command::new(&cfg.colmap)
        .arg(stage)
        .args(args)
        .env("QT_QPA_PLATFORM", "offscreen")
        .stdin(Stdio::null())
        .stdout(Stdio::from(f))
        .stderr(Stdio::from(err))
        .spawn()
        .map_err(|e| {
            SfmFailure::Colmap(format!(
                "cannot start COLMAP (`{}`): {e}; install it (Debian: apt-get install colmap) or set X0_COLMAP to the program",
                cfg.colmap.display()
            ))
        })?;
    let limit = Duration::from_secs_f64(cfg.stage_timeout_s.max(0.0));
    loop {
        match child.try_wait() {
            Ok(Some(status)) if status.success() => return Ok(t.elapsed().as_secs_f64()),
            Ok(Some(status)) => {
                return Err(SfmFailure::Colmap(format!(
                    "COLMAP {stage} failed ({status}); last lines of {}:\n{}",
                    log.display(),
                    log_tail(log, 15)
                )));
            }
            Ok(None) => {}
            Err(e) => {
                return Err(SfmFailure::Colmap(format!(
                    "waiting for COLMAP {stage}: {e}"
                )));
            }
        }
        if cancel() {
            let _ = child.kill();
            let _ = child.wait();
            return Err(SfmFailure::Cancelled);
        }
        if t.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            return Err(SfmFailure::Timeout(format!(
                "COLMAP {stage} ran past its limit of {:.0} s and was stopped; last lines of {}:\n{}",
                cfg.stage_timeout_s,
                log.display(),
                log_tail(log, 15)
            )));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The options one COLMAP command accepts, as `colmap COMMAND -h` lists them. COLMAP 3.13
/// moved `use_gpu` (with `gpu_index`) from `SiftExtraction`/`SiftMatching` to
/// `FeatureExtraction`/`FeatureMatching` and refuses the old names; 3.8 knows only those.
struct Accepted {
    command: String,
    help: String,
}

impl Accepted {
    fn probe(cfg: &SfmConfig, command: &str) -> Result<Accepted, SfmFailure> {
        let o = Command::new(&cfg.colmap)
            .args([command, "-h"])
            .env("QT_QPA_PLATFORM", "offscreen")
            .stdin(Stdio::null())
            .output()
            .map_err(|e| {
                SfmFailure::Colmap(format!(
                    "cannot start COLMAP (`{}`): {e}; install it (Debian: apt-get install colmap) or set X0_COLMAP to the program",
                    cfg.colmap.display()
                ))
            })?;
        let mut help = String::from_utf8_lossy(&o.stdout).into_owned();
        help.push_str(&String::from_utf8_lossy(&o.stderr));
        Ok(Accepted {
            command: command.to_string(),
            help,
        })
    }

    /// `--NAME VALUE` for the first of `names` this COLMAP accepts.
    fn option(&self, names: &[&str], value: String) -> Result<[String; 2], SfmFailure> {
        let known = |n: &&&str| {
            let flag = format!("--{n} ");
            self.help.lines().any(|l| l.trim_start().starts_with(&flag))
        };
        match names.iter().find(known) {
            Some(n) => Ok([format!("--{n}"), value]),
            None => Err(SfmFailure::Colmap(format!(
                "`colmap {} -h` lists none of --{}: x0 drives COLMAP 3.8 and later; check X0_COLMAP",
                self.command,
                names.join(", --")
            ))),
        }
    }
}

/// SIFT on the CPU with `threads` threads and x0's peak threshold, named as this COLMAP
/// names them.
fn extraction_options(cfg: &SfmConfig, threads: &str) -> Result<Vec<String>, SfmFailure> {
    let a = Accepted::probe(cfg, "feature_extractor")?;
    let gpu = ["FeatureExtraction.use_gpu", "SiftExtraction.use_gpu"];
    let n = [
        "FeatureExtraction.num_threads",
        "SiftExtraction.num_threads",
    ];
    let peak = ["SiftExtraction.peak_threshold"];
    Ok([
        a.option(&gpu, "0".into())?,
        a.option(&n, threads.into())?,
        a.option(&peak, cfg.peak_threshold.to_string())?,
    ]
    .concat())
}

/// Matching on the CPU with `threads` threads, named as this COLMAP's `command` names them.
fn matching_options(
    cfg: &SfmConfig,
    command: &str,
    threads: &str,
) -> Result<Vec<String>, SfmFailure> {
    let a = Accepted::probe(cfg, command)?;
    let gpu = ["FeatureMatching.use_gpu", "SiftMatching.use_gpu"];
    let n = ["FeatureMatching.num_threads", "SiftMatching.num_threads"];
    Ok([a.option(&gpu, "0".into())?, a.option(&n, threads.into())?].concat())
}

/// One frame of the dynamic video, loaded.
struct Frame {
    im_id: u32,
    k: [f64; 9],
    rgb: RgbImage,
    mask: Mask,
    /// Depth in mm, where the dataset has it.
    depth_mm: Option<Vec<f32>>,
}

fn load_frames(on: &DynamicOnboarding) -> Result<Vec<Frame>, OnboardError> {
    let l = SceneLayout::new(&on.dir);
    let mut out = Vec::new();
    for &im_id in &on.frames {
        let k = camera_k(&l.scene_camera(), &on.camera, im_id)?;
        let rgb = RgbImage::read(&l.find_colour_image(im_id)?)?;
        let mp = object_mask_path(&l, im_id, 0);
        let mask = Mask::read_png(&mp)?;
        let size = (rgb.width, rgb.height);
        check_image_size(&mp, "mask", (mask.width, mask.height), size)?;
        let dp = l.depth(im_id);
        let depth_mm = if dp.is_file() {
            let scale = on
                .camera
                .get(&im_id)
                .and_then(|c| c.depth_scale)
                .unwrap_or(1.0);
            let d = Gray16Image::read_png(&dp)?;
            check_image_size(&dp, "depth", (d.width, d.height), size)?;
            Some(d.data.iter().map(|&v| (v as f64 * scale) as f32).collect())
        } else {
            None
        };
        out.push(Frame {
            im_id,
            k,
            rgb,
            mask,
            depth_mm,
        });
    }
    Ok(out)
}

/// A registered image of the text model.
struct ColmapImage {
    /// cam_from_colmap.
    pose: Pose,
    /// (x, y, point id) of the observations that have a 3D point.
    obs: Vec<(f64, f64, u64)>,
}

fn parse_images_txt(path: &Path) -> Result<BTreeMap<String, ColmapImage>, SfmFailure> {
    let f = std::fs::File::open(path)
        .map_err(|e| SfmFailure::Colmap(format!("{}: {e}", path.display())))?;
    let lines: Vec<String> = std::io::BufReader::new(f)
        .lines()
        .map_while(|l| l.ok())
        .filter(|l| !l.starts_with('#'))
        .collect();
    let bad = |what: &str| SfmFailure::Colmap(format!("{}: {what}", path.display()));
    let mut out = BTreeMap::new();
    let mut i = 0;
    while i < lines.len() {
        let head: Vec<&str> = lines[i].split_whitespace().collect();
        if head.is_empty() {
            i += 1;
            continue;
        }
        if head.len() < 10 {
            return Err(bad("an image line with fewer than 10 fields"));
        }
        let num = |s: &str| s.parse::<f64>().map_err(|_| bad("a non-numeric field"));
        let q = Quaternion::new(num(head[1])?, num(head[2])?, num(head[3])?, num(head[4])?);
        let r = UnitQuaternion::from_quaternion(q)
            .to_rotation_matrix()
            .into_inner();
        let t = Vector3::new(num(head[5])?, num(head[6])?, num(head[7])?);
        let name = head[9..].join(" ");
        let pts: Vec<&str> = lines
            .get(i + 1)
            .map(|l| l.split_whitespace().collect())
            .unwrap_or_default();
        let mut obs = Vec::new();
        for c in pts.chunks(3) {
            if c.len() == 3 && c[2] != "-1" {
                let id = c[2].parse::<u64>().map_err(|_| bad("a bad POINT3D_ID"))?;
                obs.push((num(c[0])?, num(c[1])?, id));
            }
        }
        out.insert(
            name,
            ColmapImage {
                pose: Pose::new(r, t),
                obs,
            },
        );
        i += 2;
    }
    Ok(out)
}

/// point id → (xyz, reprojection error).
fn parse_points_txt(path: &Path) -> Result<BTreeMap<u64, (Vector3<f64>, f64)>, SfmFailure> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| SfmFailure::Colmap(format!("{}: {e}", path.display())))?;
    let mut out = BTreeMap::new();
    for l in text.lines().filter(|l| !l.starts_with('#')) {
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() < 8 {
            continue;
        }
        let n = |i: usize| f[i].parse::<f64>().unwrap_or(f64::NAN);
        if let Ok(id) = f[0].parse::<u64>() {
            out.insert(id, (Vector3::new(n(1), n(2), n(3)), n(7)));
        }
    }
    Ok(out)
}

fn image_name(im_id: u32) -> String {
    format!("{im_id:06}.png")
}

/// Recovers object-to-camera poses (object frame, mm) of every frame COLMAP registers, and
/// returns them as posed views ready for the fit and in `scene_gt.json` form. `work` is where COLMAP's files go; on
/// success the images, masks and database are removed and `colmap.log` plus the text model
/// stay.
pub fn recover_views(
    layout: &DatasetLayout,
    obj_id: u32,
    cfg: &SfmConfig,
    work: &Path,
    cancel: &dyn Fn() -> bool,
) -> Result<(Vec<View>, x0_bop::scene::SceneGt, SfmReport), OnboardError> {
    let on = DynamicOnboarding::load(layout, obj_id)?;
    let frames = load_frames(&on)?;
    let n = frames.len();
    if n < 8 {
        return Err(OnboardError::BadInput(format!(
            "{}: {n} frames; dynamic onboarding needs at least 8",
            on.dir.display()
        )));
    }
    let Some(first) = frames.iter().position(|f| f.im_id == on.first_frame) else {
        return Err(OnboardError::BadInput(format!(
            "{}: the frame with the GT pose ({}) has no RGB image",
            on.dir.display(),
            on.first_frame
        )));
    };
    if frames[first].depth_mm.is_none() {
        return Err(OnboardError::BadInput(format!(
            "{}: no depth image for frame {} ({}); SfM recovers poses only up to scale, and x0 fixes the metric scale from depth, so dynamic onboarding needs depth (use static onboarding for this object instead)",
            on.dir.display(),
            on.first_frame,
            SceneLayout::new(&on.dir).depth(on.first_frame).display()
        )));
    }
    let k0 = frames[first].k;
    let (w, h) = (frames[first].rgb.width, frames[first].rgb.height);
    for f in &frames {
        if (f.rgb.width, f.rgb.height) != (w, h) {
            return Err(OnboardError::BadInput(format!(
                "{}: frame {} is {}x{}, frame {} is {w}x{h}; expected one image size",
                on.dir.display(),
                f.im_id,
                f.rgb.width,
                f.rgb.height,
                on.first_frame
            )));
        }
        if f.k.iter().zip(&k0).any(|(a, b)| (a - b).abs() > 0.5) {
            return Err(OnboardError::BadInput(format!(
                "{}: frame {} has intrinsics {:?}, frame {} has {:?}; COLMAP is run with one camera, so expected one cam_K (within 0.5 px)",
                SceneLayout::new(&on.dir).scene_camera().display(),
                f.im_id,
                f.k,
                on.first_frame,
                k0
            )));
        }
    }

    // COLMAP's inputs: images, and masks named after them (zero = ignored).
    let io = |p: &Path, e: std::io::Error| OnboardError::Bop(x0_bop::BopError::io(p, e));
    let (img_dir, mask_dir, sparse) =
        (work.join("images"), work.join("masks"), work.join("sparse"));
    for d in [&img_dir, &mask_dir, &sparse] {
        std::fs::create_dir_all(d).map_err(|e| io(d, e))?;
    }
    for f in &frames {
        f.rgb.write_png(&img_dir.join(image_name(f.im_id)))?;
        f.mask
            .write_png(&mask_dir.join(format!("{}.png", image_name(f.im_id))))?;
    }
    let log = work.join("colmap.log");
    let db = work.join("database.db");
    let _ = std::fs::remove_file(&db);
    let s = |p: &Path| p.display().to_string();
    let threads = cfg.threads.max(1).to_string();
    let mut stage_s = BTreeMap::new();
    let t = run_stage(
        cfg,
        "feature_extractor",
        &[
            "--database_path".into(),
            s(&db),
            "--image_path".into(),
            s(&img_dir),
            "--ImageReader.mask_path".into(),
            s(&mask_dir),
            "--ImageReader.camera_model".into(),
            "PINHOLE".into(),
            "--ImageReader.single_camera".into(),
            "1".into(),
            "--ImageReader.camera_params".into(),
            format!("{},{},{},{}", k0[0], k0[4], k0[2], k0[5]),
        ]
        .into_iter()
        .chain(extraction_options(cfg, &threads)?)
        .collect::<Vec<_>>(),
        &log,
        cancel,
    )?;
    stage_s.insert("features".to_string(), t);
    let kind = match cfg.matcher {
        Matcher::Auto if n <= cfg.exhaustive_max_frames => Matcher::Exhaustive,
        Matcher::Auto => Matcher::Sequential,
        m => m,
    };
    let matcher = match kind {
        Matcher::Exhaustive | Matcher::Auto => "exhaustive_matcher",
        Matcher::Sequential => "sequential_matcher",
    };
    let mut margs = vec!["--database_path".to_string(), s(&db)];
    margs.extend(matching_options(cfg, matcher, &threads)?);
    if kind == Matcher::Sequential {
        margs.extend([
            "--SequentialMatching.overlap".into(),
            cfg.overlap.max(1).to_string(),
            "--SequentialMatching.loop_detection".into(),
            "0".into(),
        ]);
    }
    stage_s.insert(
        "matching".into(),
        run_stage(cfg, matcher, &margs, &log, cancel)?,
    );
    let matcher_used = kind.to_string();
    let t = run_stage(
        cfg,
        "mapper",
        &[
            "--database_path".into(),
            s(&db),
            "--image_path".into(),
            s(&img_dir),
            "--output_path".into(),
            s(&sparse),
            "--Mapper.ba_refine_focal_length".into(),
            "0".into(),
            "--Mapper.ba_refine_principal_point".into(),
            "0".into(),
            "--Mapper.ba_refine_extra_params".into(),
            "0".into(),
            "--Mapper.num_threads".into(),
            threads,
            "--Mapper.init_min_num_inliers".into(),
            "30".into(),
            "--Mapper.min_num_matches".into(),
            "15".into(),
            "--Mapper.init_min_tri_angle".into(),
            "4".into(),
            "--Mapper.abs_pose_min_num_inliers".into(),
            "15".into(),
        ],
        &log,
        cancel,
    )
    .map_err(|e| match e {
        // The mapper exits non-zero when it cannot start any model: that is the data.
        SfmFailure::Colmap(m) => SfmFailure::Registration(format!(
            "COLMAP's mapper could not reconstruct the video (too little texture on the masked object, or too few matches between frames): {m}"
        )),
        other => other,
    })?;
    stage_s.insert("mapping".into(), t);

    // Every model COLMAP wrote, as text; keep the one with the GT frame.
    let mut models: Vec<PathBuf> = std::fs::read_dir(&sparse)
        .map_err(|e| io(&sparse, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("images.bin").is_file() || p.join("images.txt").is_file())
        .collect();
    models.sort();
    let want = image_name(on.first_frame);
    let mut chosen = None;
    let t = Instant::now();
    for m in &models {
        let txt = m.join("txt");
        std::fs::create_dir_all(&txt).map_err(|e| io(&txt, e))?;
        run_stage(
            cfg,
            "model_converter",
            &[
                "--input_path".into(),
                s(m),
                "--output_path".into(),
                s(&txt),
                "--output_type".into(),
                "TXT".into(),
            ],
            &log,
            cancel,
        )?;
        let images = parse_images_txt(&txt.join("images.txt"))?;
        if images.contains_key(&want) {
            chosen = Some((txt, images));
            break;
        }
    }
    stage_s.insert("convert".into(), t.elapsed().as_secs_f64());
    let Some((txt, images)) = chosen else {
        return Err(SfmFailure::Registration(format!(
            "COLMAP made {} model(s), none with frame {} (the one with the GT pose), so the reconstruction cannot be put into the object frame; last lines of {}:\n{}",
            models.len(),
            on.first_frame,
            log.display(),
            log_tail(&log, 15)
        ))
        .into());
    };
    let min_reg = ((cfg.min_registered_fraction * n as f64).ceil() as usize).max(8);
    if images.len() < min_reg {
        return Err(SfmFailure::Registration(format!(
            "COLMAP registered {} of {n} frames in the model with frame {}; at least {min_reg} are needed (too little texture, motion blur, or too large steps between frames?); last lines of {}:\n{}",
            images.len(),
            on.first_frame,
            log.display(),
            log_tail(&log, 15)
        ))
        .into());
    }
    let points = parse_points_txt(&txt.join("points3D.txt"))?;

    // Scale from depth: measured depth / COLMAP depth at every observation on the mask.
    let by_name: BTreeMap<String, &Frame> =
        frames.iter().map(|f| (image_name(f.im_id), f)).collect();
    let mut ratios = Vec::new();
    for (name, im) in &images {
        let Some(fr) = by_name.get(name) else {
            continue;
        };
        let Some(depth) = &fr.depth_mm else {
            continue;
        };
        for &(x, y, id) in &im.obs {
            let Some((p, _)) = points.get(&id) else {
                continue;
            };
            let z = (im.pose.r * p + im.pose.t).z;
            let (px, py) = (x.floor() as i64, y.floor() as i64);
            if z <= 0.0 || px < 0 || py < 0 || px >= w as i64 || py >= h as i64 {
                continue;
            }
            let i = (py as u32 * w + px as u32) as usize;
            let d = depth[i] as f64;
            if d > 0.0 && fr.mask.data[i] {
                ratios.push(d / z);
            }
        }
    }
    if ratios.len() < 20 {
        return Err(OnboardError::BadInput(format!(
            "{}: only {} COLMAP points fall on valid depth inside the masks; the metric scale cannot be fixed (are the depth images empty, or in another resolution?)",
            on.dir.display(),
            ratios.len()
        )));
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    let sigma = median(&mut ratios);
    let mut dev: Vec<f64> = ratios.iter().map(|r| (r / sigma - 1.0).abs()).collect();
    let mad = median(&mut dev);
    if !(sigma.is_finite() && sigma > 0.0) || mad > 0.1 {
        return Err(OnboardError::BadInput(format!(
            "{}: the depth images disagree with the reconstruction (scale {sigma:.4} mm/unit, relative spread {mad:.3} over {} points); the metric scale cannot be fixed",
            on.dir.display(),
            ratios.len()
        )));
    }

    // The similarity into the object frame.
    let gt = &on.first_pose;
    let p0 = &images[&want].pose;
    let mut views = Vec::new();
    let mut poses = x0_bop::scene::SceneGt::new();
    let mut unregistered = Vec::new();
    for f in frames {
        let Some(im) = images.get(&image_name(f.im_id)) else {
            unregistered.push(f.im_id);
            continue;
        };
        let rk0: Matrix3<f64> = im.pose.r * p0.r.transpose();
        let pose = Pose::new(rk0 * gt.r, rk0 * gt.t + sigma * (im.pose.t - rk0 * p0.t));
        poses.insert(f.im_id, vec![x0_bop::scene::GtEntry::new(obj_id, &pose)]);
        views.push(View {
            k: f.k,
            pose: to_kernel_pose(&pose),
            width: f.rgb.width,
            height: f.rgb.height,
            rgb: f.rgb.data,
            mask: f.mask.data,
            name: format!("dynamic/{:06}", f.im_id),
        });
    }
    let errs: Vec<f64> = points
        .values()
        .map(|(_, e)| *e)
        .filter(|e| e.is_finite())
        .collect();
    let report = SfmReport {
        frames: n,
        registered: images.len(),
        unregistered,
        models: models.len(),
        points: points.len(),
        mean_reprojection_px: errs.iter().sum::<f64>() / errs.len().max(1) as f64,
        scale_mm_per_unit: sigma,
        scale_rel_mad: mad,
        scale_samples: ratios.len(),
        first_frame: on.first_frame,
        matcher: matcher_used,
        stage_s,
    };
    for d in [&img_dir, &mask_dir] {
        let _ = std::fs::remove_dir_all(d);
    }
    let _ = std::fs::remove_file(&db);
    Ok((views, poses, report))
}
