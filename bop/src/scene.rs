//! Per-scene annotation files (`scene_camera.json`, `scene_gt.json`, `scene_gt_info.json`),
//! test targets (`test_targets_bop19.json`, `test_targets_bop24.json`) and the BOP-H3
//! onboarding folders (`onboarding_static/`, `onboarding_dynamic/`). Top-level keys are image ids as unpadded decimal strings.

use super::layout::{DatasetLayout, SceneLayout, Side};
use super::{BopError, Result, read_json, write_json};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use x0_core::geom::Pose;

/// One image of `scene_camera.json`. Unknown keys are kept in `extra`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CameraEntry {
    #[serde(rename = "cam_K", default, skip_serializing_if = "Option::is_none")]
    pub cam_k: Option<[f64; 9]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_scale: Option<f64>,
    #[serde(rename = "cam_R_w2c", default, skip_serializing_if = "Option::is_none")]
    pub cam_r_w2c: Option<[f64; 9]>,
    #[serde(rename = "cam_t_w2c", default, skip_serializing_if = "Option::is_none")]
    pub cam_t_w2c: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub view_level: Option<i64>,
    /// HOT3D's camera model (fisheye); replaces `cam_K`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cam_model: Option<serde_json::Value>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

/// `scene_camera.json`: im_id → camera.
pub type SceneCamera = BTreeMap<u32, CameraEntry>;

/// One annotated object instance of `scene_gt.json`; its list position is the `gt_id`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GtEntry {
    pub obj_id: u32,
    #[serde(rename = "cam_R_m2c")]
    pub cam_r_m2c: [f64; 9],
    #[serde(rename = "cam_t_m2c")]
    pub cam_t_m2c: [f64; 3],
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl GtEntry {
    pub fn new(obj_id: u32, cam_from_model: &Pose) -> Self {
        GtEntry {
            obj_id,
            cam_r_m2c: cam_from_model.r_row_major(),
            cam_t_m2c: cam_from_model.t_array(),
            extra: BTreeMap::new(),
        }
    }

    pub fn pose(&self) -> Pose {
        Pose::from_bop(&self.cam_r_m2c, &self.cam_t_m2c)
    }

    /// HOT3D writes every R and t value as -1 for an object not visible in a stream.
    pub fn is_placeholder(&self) -> bool {
        self.cam_r_m2c
            .iter()
            .chain(&self.cam_t_m2c)
            .all(|&v| v == -1.0)
    }
}

/// `scene_gt.json`: im_id → instances.
pub type SceneGt = BTreeMap<u32, Vec<GtEntry>>;

/// One instance of `scene_gt_info.json` (same order as `scene_gt.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GtInfo {
    /// `[x, y, w, h]` of the full silhouette, not clipped to the image; w = x_max − x_min.
    pub bbox_obj: [i64; 4],
    pub bbox_visib: [i64; 4],
    pub px_count_all: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub px_count_valid: Option<u64>,
    pub px_count_visib: u64,
    pub visib_fract: f64,
}

/// `scene_gt_info.json`: im_id → per-instance info.
pub type SceneGtInfo = BTreeMap<u32, Vec<GtInfo>>;

/// Intrinsics of one image, row-major.
pub fn camera_k(path: &Path, cams: &SceneCamera, im_id: u32) -> Result<[f64; 9]> {
    let cam = cams.get(&im_id).ok_or_else(|| {
        BopError::json(
            path,
            im_id.to_string(),
            format!("image {im_id} has no camera entry"),
        )
    })?;
    cam.cam_k.ok_or_else(|| {
        BopError::json(
            path,
            format!("{im_id}.cam_K"),
            if cam.cam_model.is_some() {
                "this image has a `cam_model` (fisheye) and no pinhole cam_K".to_string()
            } else {
                "expected `cam_K`: 9 numbers, row-major".to_string()
            },
        )
    })
}

pub fn read_scene_camera(path: &Path) -> Result<SceneCamera> {
    let cams: SceneCamera = read_json(path)?;
    for (im_id, c) in &cams {
        if c.cam_k.is_some() && c.cam_model.is_some() {
            return Err(BopError::json(
                path,
                im_id.to_string(),
                "both `cam_K` and `cam_model` are present; expected one of them",
            ));
        }
        if let Some(s) = c.depth_scale
            && !(s.is_finite() && s > 0.0)
        {
            return Err(BopError::json(
                path,
                format!("{im_id}.depth_scale"),
                format!("expected a positive depth scale, got {s}"),
            ));
        }
        if let Some(k) = c.cam_k
            && (k.iter().any(|v| !v.is_finite()) || k[0] <= 0.0 || k[4] <= 0.0)
        {
            return Err(BopError::json(
                path,
                format!("{im_id}.cam_K"),
                "expected finite intrinsics with positive fx and fy",
            ));
        }
    }
    Ok(cams)
}

pub fn read_scene_gt(path: &Path) -> Result<SceneGt> {
    let gt: SceneGt = read_json(path)?;
    for (im_id, insts) in &gt {
        for (gt_id, g) in insts.iter().enumerate() {
            if g.cam_r_m2c
                .iter()
                .chain(&g.cam_t_m2c)
                .any(|v| !v.is_finite())
            {
                return Err(BopError::json(
                    path,
                    format!("{im_id}[{gt_id}]"),
                    "expected finite cam_R_m2c and cam_t_m2c",
                ));
            }
        }
    }
    Ok(gt)
}

pub fn read_scene_gt_info(path: &Path) -> Result<SceneGtInfo> {
    read_json(path)
}

pub fn write_scene_camera(path: &Path, v: &SceneCamera) -> Result<()> {
    write_json(path, v)
}
pub fn write_scene_gt(path: &Path, v: &SceneGt) -> Result<()> {
    write_json(path, v)
}
pub fn write_scene_gt_info(path: &Path, v: &SceneGtInfo) -> Result<()> {
    write_json(path, v)
}

/// A scene's three annotation files, loaded and checked against each other.
#[derive(Clone, Debug)]
pub struct SceneAnnotations {
    pub dir: PathBuf,
    /// The files they were read from (a sensor's, where the scene has one).
    pub files: SceneLayout,
    pub camera: SceneCamera,
    pub gt: SceneGt,
    pub gt_info: Option<SceneGtInfo>,
}

impl SceneAnnotations {
    /// Load `scene_camera.json`, `scene_gt.json` and (if present) `scene_gt_info.json` and check
    /// that they agree: every GT image has a camera, and `scene_gt_info` has the same images and
    /// instance counts as `scene_gt`.
    pub fn load(dir: &Path) -> Result<Self> {
        Self::load_from(&SceneLayout::new(dir))
    }

    /// As [`SceneAnnotations::load`], with the file names of `l` (a sensor's, where it has one).
    pub fn load_from(l: &SceneLayout) -> Result<Self> {
        let dir = l.dir.as_path();
        refuse_unnamed_sensors(l)?;
        let camera = read_scene_camera(&l.scene_camera())?;
        let gt = read_scene_gt(&l.scene_gt())?;
        let info_path = l.scene_gt_info();
        let gt_info = if info_path.is_file() {
            Some(read_scene_gt_info(&info_path)?)
        } else {
            None
        };
        for im_id in gt.keys() {
            if !camera.contains_key(im_id) {
                return Err(BopError::json(
                    &l.scene_camera(),
                    im_id.to_string(),
                    format!("image {im_id} is in scene_gt.json but has no camera entry"),
                ));
            }
        }
        if let Some(info) = &gt_info {
            for (im_id, insts) in &gt {
                let n = info.get(im_id).map(|v| v.len());
                if n != Some(insts.len()) {
                    return Err(BopError::json(
                        &info_path,
                        im_id.to_string(),
                        format!(
                            "expected {} entries (as in scene_gt.json), found {}",
                            insts.len(),
                            n.map_or("none".to_string(), |n| n.to_string())
                        ),
                    ));
                }
            }
        }
        Ok(SceneAnnotations {
            dir: dir.to_path_buf(),
            files: l.clone(),
            camera,
            gt,
            gt_info,
        })
    }
}

/// A classic read of a scene that has only per-sensor files (`scene_camera_photoneo.json`)
/// fails with the sensors it found and what to do, not with a bare "file not found".
pub fn refuse_unnamed_sensors(l: &SceneLayout) -> Result<()> {
    if l.sensor.is_some() || l.scene_camera().is_file() {
        return Ok(());
    }
    let Ok(entries) = std::fs::read_dir(&l.dir) else {
        return Ok(());
    };
    let mut sensors: Vec<String> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            Some(
                name.strip_prefix("scene_camera_")?
                    .strip_suffix(".json")?
                    .to_string(),
            )
        })
        .collect();
    if sensors.is_empty() {
        return Ok(());
    }
    sensors.sort();
    Err(BopError::invalid(
        &l.scene_camera(),
        format!(
            "missing; the scene has per-sensor files instead (scene_camera_{{{}}}.json). \
             Multi-sensor datasets are read on the toolkit's evaluation sensor, chosen by the \
             dataset's name: name the dataset folder as the toolkit does (ipd, xyzibd, \
             itoddmv, hot3d)",
            sensors.join(",")
        ),
    ))
}

/// An entry of `test_targets_bop19.json` (6D localization).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct TargetBop19 {
    pub im_id: u32,
    pub inst_count: u32,
    pub obj_id: u32,
    pub scene_id: u32,
}

/// An entry of `test_targets_bop24.json` (6D detection): images only.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct TargetBop24 {
    pub im_id: u32,
    pub scene_id: u32,
}

pub fn read_targets_bop19(path: &Path) -> Result<Vec<TargetBop19>> {
    read_json(path)
}
pub fn read_targets_bop24(path: &Path) -> Result<Vec<TargetBop24>> {
    read_json(path)
}

/// True if a targets file is the bop19 kind (its entries have `obj_id`), false for bop24.
pub fn targets_are_bop19(path: &Path) -> Result<bool> {
    let raw: Vec<serde_json::Value> = read_json(path)?;
    Ok(raw.first().is_some_and(|v| v.get("obj_id").is_some()))
}

/// Either targets file, reduced to the (scene, image) pairs it lists.
pub fn read_target_images(path: &Path) -> Result<std::collections::BTreeSet<(u32, u32)>> {
    if targets_are_bop19(path)? {
        Ok(read_targets_bop19(path)?
            .iter()
            .map(|t| (t.scene_id, t.im_id))
            .collect())
    } else {
        Ok(read_targets_bop24(path)?
            .iter()
            .map(|t| (t.scene_id, t.im_id))
            .collect())
    }
}

/// One static onboarding video (`onboarding_static/obj_XXXXXX_{up,down}/`): poses on every frame.
#[derive(Clone, Debug)]
pub struct StaticOnboarding {
    pub obj_id: u32,
    pub side: Side,
    pub scene: SceneAnnotations,
}

/// A dynamic onboarding video (`onboarding_dynamic/obj_XXXXXX/`): the object turned in the hands,
/// with the GT pose of the first frame only.
#[derive(Clone, Debug)]
pub struct DynamicOnboarding {
    pub obj_id: u32,
    pub dir: PathBuf,
    pub camera: SceneCamera,
    /// Frame ids that have an RGB image, sorted.
    pub frames: Vec<u32>,
    pub first_frame: u32,
    pub first_pose: Pose,
}

impl StaticOnboarding {
    pub fn load(layout: &DatasetLayout, obj_id: u32, side: Side) -> Result<Self> {
        let dir = layout.onboarding_static_dir(obj_id, side);
        let scene = SceneAnnotations::load(&dir)?;
        for (im_id, insts) in &scene.gt {
            if !insts
                .iter()
                .any(|g| g.obj_id == obj_id && !g.is_placeholder())
            {
                return Err(BopError::json(
                    &SceneLayout::new(&dir).scene_gt(),
                    im_id.to_string(),
                    format!("static onboarding frame {im_id} has no pose of object {obj_id}"),
                ));
            }
        }
        Ok(StaticOnboarding {
            obj_id,
            side,
            scene,
        })
    }
}

impl DynamicOnboarding {
    /// Accepts either form of `scene_gt.json`: only the first frame listed, or every frame listed
    /// with placeholder (-1) poses after the first.
    pub fn load(layout: &DatasetLayout, obj_id: u32) -> Result<Self> {
        let dir = layout.onboarding_dynamic_dir(obj_id);
        let l = SceneLayout::new(&dir);
        let camera = read_scene_camera(&l.scene_camera())?;
        let gt = read_scene_gt(&l.scene_gt())?;
        let rgb_dir = dir.join("rgb");
        let mut frames: Vec<u32> = std::fs::read_dir(&rgb_dir)
            .map_err(|e| BopError::io(&rgb_dir, e))?
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                name.split('.').next()?.parse().ok()
            })
            .collect();
        frames.sort_unstable();
        let (first_frame, first_pose) = gt
            .iter()
            .find_map(|(im_id, insts)| {
                insts
                    .iter()
                    .find(|g| g.obj_id == obj_id && !g.is_placeholder())
                    .map(|g| (*im_id, g.pose()))
            })
            .ok_or_else(|| {
                BopError::invalid(
                    &l.scene_gt(),
                    format!(
                        "no frame has a pose of object {obj_id}; expected the first frame's GT pose"
                    ),
                )
            })?;
        if frames.first() != Some(&first_frame) {
            return Err(BopError::invalid(
                &l.scene_gt(),
                format!(
                    "the pose is given for frame {first_frame}, but the first frame in rgb/ is {:?}",
                    frames.first()
                ),
            ));
        }
        for f in &frames {
            if !camera.contains_key(f) {
                return Err(BopError::json(
                    &l.scene_camera(),
                    f.to_string(),
                    format!("frame {f} has an image but no camera entry"),
                ));
            }
        }
        Ok(DynamicOnboarding {
            obj_id,
            dir,
            camera,
            frames,
            first_frame,
            first_pose,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_files_round_trip_and_keep_unknown_keys() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("scene_camera.json");
        std::fs::write(
            &p,
            r#"{"0": {"cam_K": [500,0,320,0,500,240,0,0,1], "depth_scale": 0.1, "elev": 30}}"#,
        )
        .unwrap();
        let cams = read_scene_camera(&p).unwrap();
        assert_eq!(cams[&0].extra["elev"], serde_json::json!(30));
        write_scene_camera(&p, &cams).unwrap();
        assert_eq!(read_scene_camera(&p).unwrap(), cams);
        assert_eq!(camera_k(&p, &cams, 0).unwrap()[0], 500.0);
        assert!(
            camera_k(&p, &cams, 5)
                .unwrap_err()
                .to_string()
                .contains("image 5")
        );
    }

    #[test]
    fn short_rotation_is_reported_with_its_path() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("scene_gt.json");
        std::fs::write(
            &p,
            r#"{"3": [{"obj_id": 1, "cam_R_m2c": [1,0,0,0,1,0,0,0], "cam_t_m2c": [0,0,1]}]}"#,
        )
        .unwrap();
        let msg = read_scene_gt(&p).unwrap_err().to_string();
        assert!(
            msg.contains("scene_gt.json") && msg.contains("3[0].cam_R_m2c"),
            "{msg}"
        );
        assert!(msg.contains("expected an array of length 9"), "{msg}");
    }

    #[test]
    fn dynamic_onboarding_accepts_both_scene_gt_forms() {
        let dir = tempfile::tempdir().unwrap();
        let layout = DatasetLayout::new(dir.path());
        let d = layout.onboarding_dynamic_dir(7);
        std::fs::create_dir_all(d.join("rgb")).unwrap();
        let mut cams = SceneCamera::new();
        for f in 0..3u32 {
            std::fs::write(d.join("rgb").join(format!("{f:06}.png")), b"").unwrap();
            cams.insert(
                f,
                CameraEntry {
                    cam_k: Some([500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0]),
                    ..Default::default()
                },
            );
        }
        write_scene_camera(&d.join("scene_camera.json"), &cams).unwrap();
        let pose = Pose::new(
            nalgebra::Matrix3::identity(),
            nalgebra::Vector3::new(0.0, 0.0, 500.0),
        );
        let placeholder = GtEntry {
            obj_id: 7,
            cam_r_m2c: [-1.0; 9],
            cam_t_m2c: [-1.0; 3],
            extra: BTreeMap::new(),
        };
        // Form 1: only the first frame listed.
        let first_only: SceneGt = [(0, vec![GtEntry::new(7, &pose)])].into_iter().collect();
        write_scene_gt(&d.join("scene_gt.json"), &first_only).unwrap();
        let a = DynamicOnboarding::load(&layout, 7).unwrap();
        assert_eq!((a.first_frame, a.frames.len()), (0, 3));
        assert_eq!(a.first_pose, pose);
        // Form 2: every frame listed, placeholders after the first.
        let all: SceneGt = [
            (0, vec![GtEntry::new(7, &pose)]),
            (1, vec![placeholder.clone()]),
            (2, vec![placeholder]),
        ]
        .into_iter()
        .collect();
        write_scene_gt(&d.join("scene_gt.json"), &all).unwrap();
        let b = DynamicOnboarding::load(&layout, 7).unwrap();
        assert_eq!((b.first_frame, b.first_pose), (0, pose));
        // No pose at all is a clear error.
        write_scene_gt(&d.join("scene_gt.json"), &SceneGt::new()).unwrap();
        let e = DynamicOnboarding::load(&layout, 7).unwrap_err().to_string();
        assert!(e.contains("first frame's GT pose"), "{e}");
    }

    #[test]
    fn targets_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.json");
        let t = vec![TargetBop19 {
            im_id: 3,
            inst_count: 2,
            obj_id: 1,
            scene_id: 48,
        }];
        write_json(&p, &t).unwrap();
        assert_eq!(read_targets_bop19(&p).unwrap(), t);
        assert!(read_target_images(&p).unwrap().contains(&(48, 3)));
        let t24 = vec![TargetBop24 {
            im_id: 3,
            scene_id: 48,
        }];
        write_json(&p, &t24).unwrap();
        assert_eq!(read_targets_bop24(&p).unwrap(), t24);
        assert!(read_target_images(&p).unwrap().contains(&(48, 3)));
    }

    /// An IPD-style scene: the evaluation sensor's files are read (`_photoneo`), never another
    /// sensor's (`_cam1`) nor classic names; a folder not named as the toolkit names the
    /// dataset is refused with the sensors it has.
    #[test]
    fn a_multi_sensor_scene_is_read_through_its_evaluation_sensor() {
        let tmp = tempfile::tempdir().unwrap();
        let cam = |f: f64| {
            format!(r#"{{"0": {{"cam_K": [{f},0,320,0,{f},240,0,0,1], "depth_scale": 0.1}}}}"#)
        };
        let gt = |obj: u32| {
            format!(
                r#"{{"0": [{{"obj_id": {obj}, "cam_R_m2c": [1,0,0,0,1,0,0,0,1], "cam_t_m2c": [0,0,900]}}]}}"#
            )
        };
        for root in ["ipd", "ipd_copy"] {
            let scene = tmp.path().join(root).join("test/000003");
            for (sensor, f, obj) in [("photoneo", 1800.0, 4), ("cam1", 3000.0, 8)] {
                let d = scene.join(format!("rgb_{sensor}"));
                std::fs::create_dir_all(&d).unwrap();
                std::fs::write(d.join("000000.png"), b"png").unwrap();
                let json = |name: &str, text: String| {
                    std::fs::write(scene.join(format!("{name}_{sensor}.json")), text).unwrap()
                };
                json("scene_camera", cam(f));
                json("scene_gt", gt(obj));
            }
            std::fs::create_dir_all(scene.join("depth_photoneo")).unwrap();
            std::fs::write(scene.join("depth_photoneo/000000.png"), b"png").unwrap();
        }
        let l = DatasetLayout::new(tmp.path().join("ipd")).scene_layout("test", 3);
        assert_eq!(l.sensor.map(|s| s.name), Some("photoneo"));
        let a = SceneAnnotations::load_from(&l).unwrap();
        assert_eq!(a.camera[&0].cam_k.unwrap()[0], 1800.0);
        assert_eq!(a.gt[&0][0].obj_id, 4);
        assert!(a.gt_info.is_none());
        let colour = l.find_colour_image(0).unwrap();
        assert!(colour.ends_with("rgb_photoneo/000000.png"), "{colour:?}");
        assert!(
            l.find_image("depth", 0)
                .unwrap()
                .ends_with("depth_photoneo/000000.png")
        );
        assert!(
            l.mask_visib(0, 1)
                .ends_with("mask_visib_photoneo/000000_000001.png")
        );
        // Not a registry name: the classic read says which sensors the scene has.
        let other = DatasetLayout::new(tmp.path().join("ipd_copy")).scene_layout("test", 3);
        assert!(other.sensor.is_none());
        let e = SceneAnnotations::load_from(&other).unwrap_err().to_string();
        assert!(
            e.contains("scene_camera.json")
                && e.contains("{cam1,photoneo}")
                && e.contains("ipd, xyzibd"),
            "{e}"
        );
    }
}
