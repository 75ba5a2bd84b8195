//! A tiny hand-made dataset folder for the tests of the crates that read BOP data (feature
//! `test-data`; the crate's own tests always have it): objects 1 and 2 (diameter 100 mm), test
//! scenes with images 0 and 1, and a bop19 targets file (object 1, one instance).

use std::path::{Path, PathBuf};

/// Writes the dataset into `root` with the test scenes `scenes` and the targets `targets`
/// (scene, image), which may name images the split does not have. Returns the targets file.
pub fn tiny_dataset(root: &Path, scenes: &[u32], targets: &[(u32, u32)]) -> PathBuf {
    let info = r#"{"diameter": 100, "min_x": -1, "min_y": -1, "min_z": -1, "size_x": 2, "size_y": 2, "size_z": 2}"#;
    std::fs::create_dir_all(root.join("models_eval")).unwrap();
    std::fs::write(
        root.join("models_eval/models_info.json"),
        format!(r#"{{"1": {info}, "2": {info}}}"#),
    )
    .unwrap();
    let cam = r#"{"cam_K": [500, 0, 320, 0, 500, 240, 0, 0, 1], "depth_scale": 1.0}"#;
    for s in scenes {
        let dir = root.join(format!("test/{s:06}"));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("scene_camera.json"),
            format!(r#"{{"0": {cam}, "1": {cam}}}"#),
        )
        .unwrap();
    }
    let rows: Vec<String> = targets
        .iter()
        .map(|(s, i)| format!(r#"{{"scene_id": {s}, "im_id": {i}, "obj_id": 1, "inst_count": 1}}"#))
        .collect();
    let path = root.join("test_targets_bop19.json");
    std::fs::write(&path, format!("[{}]", rows.join(", "))).unwrap();
    path
}
