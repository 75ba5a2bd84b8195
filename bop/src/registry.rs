//! The toolkit's hard-coded dataset registry (`bop_toolkit_lib/dataset_params.py`): names,
//! object ids, test scene ids and image sizes. The toolkit accepts only these names, and MSPD
//! normalises by the registry width, not the image's. Multi-sensor datasets are evaluated on
//! one sensor ([`eval_sensor`]), whose file names and image size the toolkit fixes too.

use crate::layout::Sensor;

/// One registry entry (the test split).
#[derive(Clone, Debug, PartialEq)]
pub struct RegistryEntry {
    pub name: &'static str,
    pub obj_ids: Vec<u32>,
    pub test_scene_ids: Vec<u32>,
    /// (width, height) of the test images.
    pub im_size: (u32, u32),
    /// Whether the toolkit evaluates VSD on this dataset.
    pub vsd: bool,
}

/// Every dataset name the toolkit accepts.
pub const DATASET_NAMES: [&str; 19] = [
    "lm", "lmo", "tless", "tudl", "tyol", "ruapc", "icmi", "icbin", "itodd", "itoddmv", "hb",
    "hbs", "ycbv", "hope", "hopev2", "hot3d", "handal", "ipd", "xyzibd",
];

fn r(a: u32, b: u32) -> Vec<u32> {
    (a..=b).collect()
}

/// The registry entry of a dataset with one pinhole test sensor, or (ipd, xyzibd, itoddmv) one
/// evaluation sensor: its image size is that sensor's, and VSD is not evaluated (the toolkit
/// supports only MSSD and MSPD there). HOT3D returns None: its sensor and image size change
/// from scene to scene, and its cameras are fisheye.
pub fn lookup(name: &str) -> Option<RegistryEntry> {
    if let Some(e) = lookup_industrial(name) {
        return Some(e);
    }
    let (obj_ids, test_scene_ids, im_size) = match name {
        "lm" => (r(1, 15), r(1, 15), (640, 480)),
        "lmo" => (vec![1, 5, 6, 8, 9, 10, 11, 12], vec![2], (640, 480)),
        "tless" => (r(1, 30), r(1, 20), (720, 540)),
        "tudl" => (r(1, 3), r(1, 3), (640, 480)),
        "tyol" => (r(1, 21), r(1, 21), (640, 480)),
        "ruapc" => (r(1, 14), r(1, 14), (640, 480)),
        "icmi" => (r(1, 6), r(1, 6), (640, 480)),
        "icbin" => (r(1, 2), r(1, 3), (640, 480)),
        "itodd" => (r(1, 28), vec![1], (1280, 960)),
        "hb" => (r(1, 33), r(1, 13), (640, 480)),
        "hbs" => (
            vec![1, 3, 4, 8, 9, 10, 12, 15, 17, 18, 19, 22, 23, 29, 32, 33],
            vec![3, 5, 13],
            (640, 480),
        ),
        "ycbv" => (r(1, 21), r(48, 59), (640, 480)),
        "hope" => (r(1, 28), r(1, 40), (1920, 1080)),
        "hopev2" => (r(1, 28), r(1, 47), (1920, 1080)),
        "handal" => (r(1, 40), r(11, 71), (1920, 1440)),
        _ => return None,
    };
    Some(RegistryEntry {
        name: DATASET_NAMES.iter().find(|n| **n == name).copied()?,
        obj_ids,
        test_scene_ids,
        im_size,
        vsd: true,
    })
}

/// The BOP-Industrial sets: the objects, test scenes and evaluation sensor's image size.
fn lookup_industrial(name: &str) -> Option<RegistryEntry> {
    let (obj_ids, test_scene_ids) = match name {
        "ipd" => (vec![0, 1, 4, 8, 10, 11, 14, 18, 19, 20], r(0, 14)),
        "xyzibd" => (
            vec![1, 2, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17],
            r(1, 74).into_iter().filter(|s| s % 5 != 0).collect(),
        ),
        "itoddmv" => (r(1, 28), vec![1]),
        _ => return None,
    };
    Some(RegistryEntry {
        name: DATASET_NAMES.iter().find(|n| **n == name).copied()?,
        obj_ids,
        test_scene_ids,
        im_size: eval_sensor(name, 0)?.im_size,
        vsd: false,
    })
}

/// HOT3D's scene ranges: Quest3 recordings, then Aria (test and train).
const HOT3D_QUEST3: [std::ops::Range<u32>; 2] = [1288..1849, 0..1288];
const HOT3D_ARIA: [std::ops::Range<u32>; 2] = [3365..3832, 1849..3365];

/// The sensor a multi-sensor dataset's scene is evaluated on (the toolkit's `eval_sensor` and
/// `eval_modality`); None for the classic single-sensor datasets. HOT3D's depends on the
/// scene: Quest3 recordings are evaluated on `gray1`, Aria's on `rgb`.
pub fn eval_sensor(name: &str, scene_id: u32) -> Option<Sensor> {
    let industrial = |name, modality, im_size| Sensor {
        name,
        modality,
        per_modality: false,
        im_size,
    };
    match name {
        "ipd" => Some(industrial("photoneo", "rgb", (2064, 1544))),
        "xyzibd" => Some(industrial("xyz", "gray", (1440, 1080))),
        "itoddmv" => Some(industrial("3dlong", "gray", (1280, 960))),
        "hot3d" => {
            let (name, modality, im_size) = if HOT3D_QUEST3.iter().any(|r| r.contains(&scene_id)) {
                ("quest3", "gray1", (1280, 1024))
            } else if HOT3D_ARIA.iter().any(|r| r.contains(&scene_id)) {
                ("aria", "rgb", (1408, 1408))
            } else {
                return None;
            };
            Some(Sensor {
                name,
                modality,
                per_modality: true,
                im_size,
            })
        }
        _ => None,
    }
}

pub fn is_registry_name(name: &str) -> bool {
    DATASET_NAMES.contains(&name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_entries() {
        let y = lookup("ycbv").unwrap();
        assert_eq!(y.obj_ids.len(), 21);
        assert_eq!(y.test_scene_ids.first(), Some(&48));
        assert_eq!(
            lookup("lmo").unwrap().obj_ids,
            vec![1, 5, 6, 8, 9, 10, 11, 12]
        );
        assert_eq!(lookup("hopev2").unwrap().im_size, (1920, 1080));
        assert!(lookup("synth").is_none());
        assert!(is_registry_name("hot3d") && !is_registry_name("synth"));
    }

    #[test]
    fn multi_sensor_datasets_name_their_evaluation_sensor() {
        let ipd = lookup("ipd").unwrap();
        assert_eq!(ipd.obj_ids, vec![0, 1, 4, 8, 10, 11, 14, 18, 19, 20]);
        assert_eq!((ipd.im_size, ipd.vsd), ((2064, 1544), false));
        let xyz = lookup("xyzibd").unwrap();
        assert_eq!(xyz.test_scene_ids.len(), 74 - 14);
        assert!(!xyz.test_scene_ids.contains(&5) && xyz.test_scene_ids.contains(&6));
        assert_eq!(
            eval_sensor("xyzibd", 6).unwrap().image_folder("gray"),
            "gray_xyz"
        );
        assert_eq!(
            eval_sensor("itoddmv", 1).unwrap().annotation_suffix(),
            "3dlong"
        );
        assert!(lookup("hot3d").is_none() && lookup("ycbv").unwrap().vsd);
        let quest = eval_sensor("hot3d", 1288).unwrap();
        assert_eq!(
            (quest.name, quest.image_folder(quest.modality)),
            ("quest3", "gray1".into())
        );
        assert_eq!(quest.annotation_suffix(), "gray1");
        let aria = eval_sensor("hot3d", 3831).unwrap();
        assert_eq!((aria.name, aria.annotation_suffix()), ("aria", "rgb"));
        assert_eq!(eval_sensor("hot3d", 4000), None);
        assert_eq!(eval_sensor("lm", 1), None);
    }
}
