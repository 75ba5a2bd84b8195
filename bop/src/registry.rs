//! The toolkit's hard-coded dataset registry (`bop_toolkit_lib/dataset_params.py`): names,
//! object ids, test scene ids and image sizes. The toolkit accepts only these names, and MSPD
//! normalises by the registry width, not the image's.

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

/// The registry entry of a classic or BOP-H3 dataset with a single pinhole test sensor.
/// Multi-sensor datasets (hot3d, ipd, xyzibd, itoddmv) return None.
pub fn lookup(name: &str) -> Option<RegistryEntry> {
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
}
