//! `gaussians.ply` as Python's `plyfile` (the reader most 3DGS tools use) sees it.

mod common;

use x0_kernels::splat::random_scene;
use x0_onboard::gsply;

#[test]
fn plyfile_reads_the_standard_layout() {
    let Some(python) = std::env::var_os("X0_PYTHON") else {
        common::missing_dependency(
            "X0_PYTHON (a Python with plyfile)",
            "set X0_PYTHON to a Python with plyfile installed",
        );
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (g, _) = random_scene(3, 25, 3);
    let p = dir.path().join("gaussians.ply");
    gsply::write(&p, &g).unwrap();
    let script = r#"
import sys, json
from plyfile import PlyData
ply = PlyData.read(sys.argv[1])
v = ply['vertex']
print(json.dumps({
    'count': v.count,
    'names': [p.name for p in v.properties],
    'types': sorted({str(p.val_dtype) for p in v.properties}),
    'x0': float(v['x'][0]), 'f_rest_44_last': float(v['f_rest_44'][-1]),
    'opacity_3': float(v['opacity'][3]), 'rot_0_0': float(v['rot_0'][0]),
}))
"#;
    let out = std::process::Command::new(python)
        .arg("-c")
        .arg(script)
        .arg(&p)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["count"], 25);
    let names: Vec<String> = v["names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap().to_string())
        .collect();
    assert_eq!(names, gsply::property_names(3));
    assert_eq!(
        names.len(),
        62,
        "x y z, normals, 3 dc, 45 rest, opacity, 3 scales, 4 rot"
    );
    assert_eq!(v["types"], serde_json::json!(["f4"]));
    assert_eq!(v["x0"].as_f64().unwrap() as f32, g.means[0][0]);
    // f_rest is channel-major: f_rest_44 is blue's coefficient 15.
    assert_eq!(
        v["f_rest_44_last"].as_f64().unwrap() as f32,
        g.sh[(24 * 16 + 15) * 3 + 2]
    );
    assert_eq!(v["opacity_3"].as_f64().unwrap() as f32, g.opacity_logits[3]);
    assert_eq!(v["rot_0_0"].as_f64().unwrap() as f32, g.quats[0][0]);
}
