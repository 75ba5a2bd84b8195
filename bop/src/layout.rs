//! Where things are in a BOP dataset folder: models, splits and scenes, targets, default
//! detections and the BOP-H3 onboarding folders, named as the official toolkit names them.
//! A multi-sensor dataset's scene (IPD, XYZ-IBD, ITODD-MV, HOT3D) is read through its
//! evaluation sensor ([`Sensor`]), as the toolkit reads it.

use super::{BopError, Result};
use crate::registry;
use std::path::{Path, PathBuf};

/// Image extensions probed, in order, for `rgb/`, `gray/` and `depth/`.
pub const IMAGE_EXTS: [&str; 4] = ["png", "jpg", "jpeg", "tif"];

/// The root of one BOP dataset (the folder that holds `models/`, `test/`, ...).
#[derive(Clone, Debug)]
pub struct DatasetLayout {
    pub root: PathBuf,
}

/// Side of a static onboarding video.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Side {
    Up,
    Down,
}

impl Side {
    pub fn as_str(self) -> &'static str {
        match self {
            Side::Up => "up",
            Side::Down => "down",
        }
    }
}

impl DatasetLayout {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        DatasetLayout { root: root.into() }
    }

    /// The dataset's name: the folder name, as the toolkit uses it.
    pub fn name(&self) -> String {
        self.root
            .canonicalize()
            .unwrap_or_else(|_| self.root.clone())
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    }

    pub fn models_dir(&self) -> PathBuf {
        self.root.join("models")
    }

    /// `models_eval/`: all metrics use these models.
    pub fn models_eval_dir(&self) -> PathBuf {
        self.root.join("models_eval")
    }

    pub fn model_path(models_dir: &Path, obj_id: u32) -> PathBuf {
        models_dir.join(format!("obj_{obj_id:06}.ply"))
    }

    /// Folder of a split, e.g. `test`, `val`, or `test_primesense` for split type `primesense`.
    pub fn split_dir(&self, split: &str, split_type: Option<&str>) -> PathBuf {
        match split_type {
            Some(t) => self.root.join(format!("{split}_{t}")),
            None => self.root.join(split),
        }
    }

    pub fn scene_dir(&self, split: &str, scene_id: u32) -> PathBuf {
        self.split_dir(split, None).join(format!("{scene_id:06}"))
    }

    /// The files of a test scene: the classic names, or those of the evaluation sensor where
    /// the toolkit's registry gives the dataset one (`rgb_photoneo/`, `scene_gt_photoneo.json`
    /// for IPD).
    pub fn scene_layout(&self, split: &str, scene_id: u32) -> SceneLayout {
        SceneLayout {
            dir: self.scene_dir(split, scene_id),
            sensor: registry::eval_sensor(&self.name(), scene_id),
        }
    }

    /// Scene ids present in a split folder (folders named with six digits), sorted.
    pub fn scene_ids(&self, split: &str) -> Result<Vec<u32>> {
        let dir = self.split_dir(split, None);
        let mut ids = Vec::new();
        let rd = std::fs::read_dir(&dir).map_err(|e| BopError::io(&dir, e))?;
        for entry in rd {
            let entry = entry.map_err(|e| BopError::io(&dir, e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if entry.path().is_dir() && name.len() == 6 && name.bytes().all(|b| b.is_ascii_digit())
            {
                ids.push(name.parse().expect("six digits"));
            }
        }
        ids.sort_unstable();
        Ok(ids)
    }

    pub fn targets_bop19_path(&self) -> PathBuf {
        self.root.join("test_targets_bop19.json")
    }

    pub fn targets_bop24_path(&self) -> PathBuf {
        self.root.join("test_targets_bop24.json")
    }

    pub fn onboarding_static_dir(&self, obj_id: u32, side: Side) -> PathBuf {
        self.root
            .join("onboarding_static")
            .join(format!("obj_{obj_id:06}_{}", side.as_str()))
    }

    pub fn onboarding_dynamic_dir(&self, obj_id: u32) -> PathBuf {
        self.root
            .join("onboarding_dynamic")
            .join(format!("obj_{obj_id:06}"))
    }

    /// Default-detections folder written by `x0 synth` (BOP distributes these separately).
    pub fn default_detections_dir(&self) -> PathBuf {
        self.root.join("default_detections")
    }
}

/// The sensor a multi-sensor dataset is evaluated on, and how the toolkit names its files
/// (`bop_toolkit_lib/dataset_params.py`). The BOP-Industrial sets keep one set of annotation
/// files per sensor and one image folder per modality and sensor (`scene_camera_photoneo.json`,
/// `rgb_photoneo/`, `depth_photoneo/`, `mask_visib_photoneo/`); HOT3D keeps them per modality
/// (`scene_camera_rgb.json`, `rgb/`, `mask_visib_rgb/`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Sensor {
    /// The sensor's name: `photoneo`, `xyz`, `3dlong`, `aria`, `quest3`.
    pub name: &'static str,
    /// The image modality that is evaluated: `rgb`, `gray` or `gray1`.
    pub modality: &'static str,
    /// Annotation files and image folders are named by the modality alone (HOT3D).
    pub per_modality: bool,
    /// (width, height) of its images: the width MSPD normalises by.
    pub im_size: (u32, u32),
}

impl Sensor {
    /// The suffix of the annotation files and mask folders: `photoneo`, or `rgb` for HOT3D.
    pub fn annotation_suffix(&self) -> &'static str {
        if self.per_modality {
            self.modality
        } else {
            self.name
        }
    }

    /// The folder of one image modality: `rgb_photoneo`, `depth_xyz`, or `gray1` for HOT3D.
    pub fn image_folder(&self, modality: &str) -> String {
        if self.per_modality {
            modality.to_string()
        } else {
            format!("{modality}_{}", self.name)
        }
    }
}

/// File names inside one scene folder (also used for onboarding folders).
#[derive(Clone, Debug)]
pub struct SceneLayout {
    pub dir: PathBuf,
    /// The evaluation sensor of a multi-sensor dataset; `None`: the classic names.
    pub sensor: Option<Sensor>,
}

impl SceneLayout {
    /// A folder with the classic names (`scene_camera.json`, `rgb/`): onboarding folders, and
    /// the scenes of every single-sensor dataset.
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        SceneLayout {
            dir: dir.into(),
            sensor: None,
        }
    }

    /// `name.json`, or `name_{suffix}.json` for a sensor.
    fn annotation(&self, name: &str) -> PathBuf {
        match &self.sensor {
            Some(s) => self
                .dir
                .join(format!("{name}_{}.json", s.annotation_suffix())),
            None => self.dir.join(format!("{name}.json")),
        }
    }

    /// The folder of an image modality (`rgb`, `gray`, `depth`), as the sensor names it.
    fn image_dir(&self, modality: &str) -> PathBuf {
        match &self.sensor {
            Some(s) => self.dir.join(s.image_folder(modality)),
            None => self.dir.join(modality),
        }
    }

    /// A mask folder (`mask`, `mask_visib`), with the sensor's suffix.
    fn mask_dir(&self, name: &str) -> PathBuf {
        match &self.sensor {
            Some(s) => self.dir.join(format!("{name}_{}", s.annotation_suffix())),
            None => self.dir.join(name),
        }
    }

    pub fn scene_camera(&self) -> PathBuf {
        self.annotation("scene_camera")
    }
    pub fn scene_gt(&self) -> PathBuf {
        self.annotation("scene_gt")
    }
    pub fn scene_gt_info(&self) -> PathBuf {
        self.annotation("scene_gt_info")
    }
    /// `rgb/{im_id:06}.png` (the name used when writing).
    pub fn rgb(&self, im_id: u32) -> PathBuf {
        self.image_dir("rgb").join(format!("{im_id:06}.png"))
    }
    pub fn depth(&self, im_id: u32) -> PathBuf {
        self.image_dir("depth").join(format!("{im_id:06}.png"))
    }
    pub fn mask(&self, im_id: u32, gt_id: usize) -> PathBuf {
        self.mask_dir("mask")
            .join(format!("{im_id:06}_{gt_id:06}.png"))
    }
    pub fn mask_visib(&self, im_id: u32, gt_id: usize) -> PathBuf {
        self.mask_dir("mask_visib")
            .join(format!("{im_id:06}_{gt_id:06}.png"))
    }
    /// The colour image of `im_id`: the sensor's evaluated modality (`rgb_photoneo/`,
    /// `gray_xyz/`); classic scenes: `rgb/`, or `gray/` where the scene has no `rgb/` (ITODD,
    /// other gray-only sensors); an error names both folders.
    pub fn find_colour_image(&self, im_id: u32) -> Result<PathBuf> {
        if let Some(s) = &self.sensor {
            return self.find_image(s.modality, im_id);
        }
        self.find_image("rgb", im_id)
            .or_else(|rgb| self.find_image("gray", im_id).map_err(|_| rgb))
            .map_err(|e| match e {
                BopError::Invalid { path, message } => BopError::Invalid {
                    path,
                    message: format!("{message} (nor in gray/)"),
                },
                other => other,
            })
    }

    /// Find an existing image of `modality` (`rgb`, `gray`, `depth`) probing the extensions
    /// the toolkit's datasets use.
    pub fn find_image(&self, modality: &str, im_id: u32) -> Result<PathBuf> {
        let folder = self.image_dir(modality);
        for ext in IMAGE_EXTS {
            let p = folder.join(format!("{im_id:06}.{ext}"));
            if p.is_file() {
                return Ok(p);
            }
        }
        Err(BopError::invalid(
            &folder,
            format!(
                "no image {im_id:06}.{{{}}} for image id {im_id}",
                IMAGE_EXTS.join(",")
            ),
        ))
    }
}
