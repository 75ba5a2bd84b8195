//! Where things are in a BOP dataset folder: models, splits and scenes, targets, default
//! detections and the BOP-H3 onboarding folders, named as the official toolkit names them.

use super::{BopError, Result};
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

/// File names inside one scene folder (also used for onboarding folders).
#[derive(Clone, Debug)]
pub struct SceneLayout {
    pub dir: PathBuf,
}

impl SceneLayout {
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        SceneLayout { dir: dir.into() }
    }
    pub fn scene_camera(&self) -> PathBuf {
        self.dir.join("scene_camera.json")
    }
    pub fn scene_gt(&self) -> PathBuf {
        self.dir.join("scene_gt.json")
    }
    pub fn scene_gt_info(&self) -> PathBuf {
        self.dir.join("scene_gt_info.json")
    }
    /// `rgb/{im_id:06}.png` (the name used when writing).
    pub fn rgb(&self, im_id: u32) -> PathBuf {
        self.dir.join("rgb").join(format!("{im_id:06}.png"))
    }
    pub fn depth(&self, im_id: u32) -> PathBuf {
        self.dir.join("depth").join(format!("{im_id:06}.png"))
    }
    pub fn mask(&self, im_id: u32, gt_id: usize) -> PathBuf {
        self.dir
            .join("mask")
            .join(format!("{im_id:06}_{gt_id:06}.png"))
    }
    pub fn mask_visib(&self, im_id: u32, gt_id: usize) -> PathBuf {
        self.dir
            .join("mask_visib")
            .join(format!("{im_id:06}_{gt_id:06}.png"))
    }
    /// The colour image of `im_id`: `rgb/`, or `gray/` where the scene has no `rgb/` (ITODD,
    /// other gray-only sensors); an error names both folders.
    pub fn find_colour_image(&self, im_id: u32) -> Result<PathBuf> {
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
        let folder = self.dir.join(modality);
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
