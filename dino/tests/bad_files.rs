//! Wrong, truncated and foreign weight files are errors that name the file and the key; none
//! panics, whatever sizes the file claims.

use std::path::{Path, PathBuf};

use x0_dino::{Cpu, DinoError, Vit, weights};

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

/// A safetensors file of `tensors` (name, shape, f32 values), written by hand.
fn safetensors(path: &Path, tensors: &[(&str, Vec<usize>, Vec<f32>)]) {
    let mut header = serde_json::Map::new();
    let mut data = Vec::new();
    for (name, shape, values) in tensors {
        let start = data.len();
        values
            .iter()
            .for_each(|v| data.extend_from_slice(&v.to_le_bytes()));
        header.insert(
            name.to_string(),
            serde_json::json!({"dtype": "F32", "shape": shape, "data_offsets": [start, data.len()]}),
        );
    }
    let mut text = serde_json::Value::Object(header).to_string().into_bytes();
    while !text.len().is_multiple_of(8) {
        text.push(b' ');
    }
    let mut bytes = (text.len() as u64).to_le_bytes().to_vec();
    bytes.extend(text);
    bytes.extend(data);
    std::fs::write(path, bytes).unwrap();
}

/// The fixture's tiny Hugging Face model, its tensors read back so that one can be changed.
fn tiny_hf_tensors() -> Vec<(String, Vec<usize>, Vec<f32>)> {
    use burn_store::{ModuleStore, SafetensorsStore};
    let mut store = SafetensorsStore::from_file(fixture("tiny/hf/model.safetensors"));
    store
        .get_all_snapshots()
        .unwrap()
        .iter()
        .map(|(k, s)| {
            let v = s
                .to_data()
                .unwrap()
                .convert::<f32>()
                .to_vec::<f32>()
                .unwrap();
            (k.clone(), s.shape.to_vec(), v)
        })
        .collect()
}

fn write_tiny(dir: &Path, edit: impl Fn(&mut Vec<(String, Vec<usize>, Vec<f32>)>)) -> PathBuf {
    let mut t = tiny_hf_tensors();
    edit(&mut t);
    let refs: Vec<_> = t
        .iter()
        .map(|(k, s, v)| (k.as_str(), s.clone(), v.clone()))
        .collect();
    let path = dir.join("model.safetensors");
    safetensors(&path, &refs);
    std::fs::copy(fixture("tiny/hf/config.json"), dir.join("config.json")).unwrap();
    path
}

fn load(path: &Path) -> Result<(), DinoError> {
    let w = weights::read(path)?;
    Vit::<Cpu>::load(w, &Default::default()).map(|_| ())
}

#[test]
fn truncated_files_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    for rel in ["tiny/hf/model.safetensors", "tiny/official/model.pth"] {
        let bytes = std::fs::read(fixture(rel)).unwrap();
        for keep in [0, 7, 100, bytes.len() / 2, bytes.len() - 1] {
            let path = dir.path().join(format!("cut-{keep}"));
            std::fs::write(&path, &bytes[..keep]).unwrap();
            let e = load(&path)
                .err()
                .unwrap_or_else(|| panic!("{rel} cut at {keep} loaded"));
            assert!(e.to_string().contains(&path.display().to_string()), "{e}");
        }
    }
}

#[test]
fn a_header_claiming_more_than_the_file_holds_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.safetensors");
    let mut bytes = u64::MAX.to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{}");
    std::fs::write(&path, bytes).unwrap();
    assert!(matches!(load(&path), Err(DinoError::Open { .. })));
    let lie = dir.path().join("lie.safetensors");
    safetensors(&lie, &[("a", vec![1 << 40, 1 << 20], vec![0.0; 2])]);
    assert!(load(&lie).is_err());
}

#[test]
fn a_foreign_file_is_refused_with_what_it_holds() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("other.safetensors");
    safetensors(&path, &[("conv1.weight", vec![2], vec![1.0, 2.0])]);
    let e = load(&path).err().unwrap();
    assert!(matches!(e, DinoError::Layout { count: 1, .. }), "{e}");
    assert!(e.to_string().contains("conv1.weight"), "{e}");
}

#[test]
fn a_wrong_shape_names_the_files_own_key() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_tiny(dir.path(), |t| {
        let fc2 = t
            .iter_mut()
            .find(|x| x.0 == "encoder.layer.1.mlp.fc2.bias")
            .unwrap();
        fc2.1 = vec![16];
        fc2.2.truncate(16);
    });
    let e = load(&path).err().unwrap();
    match &e {
        DinoError::Shape { key, found, .. } => {
            assert_eq!(
                (key.as_str(), found.as_slice()),
                ("encoder.layer.1.mlp.fc2.bias", &[16][..])
            )
        }
        other => panic!("{other}"),
    }
}

#[test]
fn a_missing_tensor_names_the_files_own_key() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_tiny(dir.path(), |t| {
        t.retain(|x| x.0 != "encoder.layer.0.layer_scale2.lambda1")
    });
    let e = load(&path).err().unwrap();
    assert!(
        matches!(&e, DinoError::Missing { key, .. } if key == "encoder.layer.0.layer_scale2.lambda1"),
        "{e}"
    );
    let path = write_tiny(dir.path(), |t| {
        t.retain(|x| x.0 != "encoder.layer.1.attention.attention.value.bias")
    });
    let e = load(&path).err().unwrap();
    assert!(
        e.to_string()
            .contains("encoder.layer.1.attention.attention.value.bias"),
        "{e}"
    );
}

#[test]
fn a_non_finite_value_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_tiny(dir.path(), |t| {
        t.iter_mut().find(|x| x.0 == "layernorm.weight").unwrap().2[3] = f32::NAN;
    });
    let e = load(&path).err().unwrap();
    assert!(
        matches!(&e, DinoError::Data { key, .. } if key == "layernorm.weight"),
        "{e}"
    );
}

#[test]
fn heads_that_do_not_divide_the_width_are_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_tiny(dir.path(), |_| {});
    let cfg = std::fs::read_to_string(dir.path().join("config.json")).unwrap();
    let cfg = cfg.replace("\"num_attention_heads\": 2", "\"num_attention_heads\": 5");
    std::fs::write(dir.path().join("config.json"), cfg).unwrap();
    let e = load(&path).err().unwrap();
    assert!(matches!(e, DinoError::Config { .. }), "{e}");
    std::fs::write(dir.path().join("config.json"), "{ not json").unwrap();
    assert!(matches!(load(&path), Err(DinoError::Config { .. })));
}
