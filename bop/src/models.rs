//! Object models: `models_info.json` (extents, diameters, declared symmetries) and triangle meshes in BOP model PLYs.

use super::ply::{Column, Element, Format, Ply, ScalarType};
use super::{BopError, Result, read_json, write_json};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// A continuous rotational symmetry about the line through `offset` (mm) along `axis`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ContinuousSymmetry {
    pub axis: [f64; 3],
    pub offset: [f64; 3],
}

/// One entry of `models_info.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub diameter: f64,
    pub min_x: f64,
    pub min_y: f64,
    pub min_z: f64,
    pub size_x: f64,
    pub size_y: f64,
    pub size_z: f64,
    /// Row-major 4x4 rigid transforms mapping the model onto itself (identity not listed).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub symmetries_discrete: Vec<[f64; 16]>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub symmetries_continuous: Vec<ContinuousSymmetry>,
}

/// `models_info.json`: obj_id → info.
pub type ModelsInfo = BTreeMap<u32, ModelInfo>;

/// Read and check `models_info.json`: positive diameter, rigid discrete symmetries (R
/// orthonormal with det +1, last row 0 0 0 1), non-zero continuous axes.
pub fn read_models_info(path: &Path) -> Result<ModelsInfo> {
    let info: ModelsInfo = read_json(path)?;
    for (obj_id, m) in &info {
        if !(m.diameter.is_finite() && m.diameter > 0.0) {
            return Err(BopError::json(
                path,
                format!("{obj_id}.diameter"),
                format!("expected a positive diameter in mm, got {}", m.diameter),
            ));
        }
        for (i, s) in m.symmetries_discrete.iter().enumerate() {
            let pose = x0_core::geom::Pose::from_row_major_4x4(s);
            let ortho = (pose.r.transpose() * pose.r - nalgebra::Matrix3::identity()).norm();
            let last_row_ok =
                (s[12].abs() + s[13].abs() + s[14].abs() + (s[15] - 1.0).abs()) < 1e-6;
            if ortho > 1e-4 || (pose.r.determinant() - 1.0).abs() > 1e-4 || !last_row_ok {
                return Err(BopError::json(
                    path,
                    format!("{obj_id}.symmetries_discrete[{i}]"),
                    "expected a row-major 4x4 rigid transform [R t; 0 0 0 1] with R a rotation",
                ));
            }
        }
        for (i, s) in m.symmetries_continuous.iter().enumerate() {
            let n = (s.axis[0].powi(2) + s.axis[1].powi(2) + s.axis[2].powi(2)).sqrt();
            if !(n.is_finite() && n > 1e-12) {
                return Err(BopError::json(
                    path,
                    format!("{obj_id}.symmetries_continuous[{i}].axis"),
                    "expected a non-zero axis",
                ));
            }
        }
    }
    Ok(info)
}

pub fn write_models_info(path: &Path, info: &ModelsInfo) -> Result<()> {
    write_json(path, info)
}

/// A triangle mesh as BOP model PLYs carry it (mm, object frame).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub normals: Option<Vec<[f32; 3]>>,
    pub colors: Option<Vec<[u8; 3]>>,
    /// Per-vertex texture coordinates (`texture_u`, `texture_v`).
    pub uvs: Option<Vec<[f32; 2]>>,
    pub faces: Vec<[u32; 3]>,
    /// Per-face texture coordinates (`texcoord` list of 6 values), when given per face.
    pub face_uvs: Option<Vec<[f32; 6]>>,
    /// `comment TextureFile NAME`, relative to the PLY's folder.
    pub texture_file: Option<String>,
}

fn column_f32(ply_path: &Path, el: &Element, name: &str) -> Result<Option<Vec<f32>>> {
    match el.property(name) {
        None => Ok(None),
        Some(p) => p.data.to_f32().map(Some).ok_or_else(|| {
            BopError::invalid(
                ply_path,
                format!("vertex property `{name}` is a list; expected a scalar"),
            )
        }),
    }
}

impl Mesh {
    pub fn read(path: &Path) -> Result<Mesh> {
        Mesh::from_ply(path, &Ply::read(path)?)
    }

    /// Interpret a parsed PLY as a BOP model. `path` names the file in errors.
    pub fn from_ply(path: &Path, ply: &Ply) -> Result<Mesh> {
        let v = ply
            .element("vertex")
            .ok_or_else(|| BopError::invalid(path, "no `vertex` element"))?;
        let get3 = |a: &str, b: &str, c: &str| -> Result<Option<Vec<[f32; 3]>>> {
            match (
                column_f32(path, v, a)?,
                column_f32(path, v, b)?,
                column_f32(path, v, c)?,
            ) {
                (Some(x), Some(y), Some(z)) => Ok(Some(
                    x.iter()
                        .zip(&y)
                        .zip(&z)
                        .map(|((&x, &y), &z)| [x, y, z])
                        .collect(),
                )),
                _ => Ok(None),
            }
        };
        let vertices = get3("x", "y", "z")?.ok_or_else(|| {
            BopError::invalid(path, "vertex element lacks one of the properties x, y, z")
        })?;
        if let Some(i) = vertices
            .iter()
            .position(|p| p.iter().any(|c| !c.is_finite()))
        {
            return Err(BopError::invalid(
                path,
                format!("vertex {i} has a non-finite coordinate"),
            ));
        }
        let normals = get3("nx", "ny", "nz")?;
        let colors = get3("red", "green", "blue")?.map(|c| {
            c.iter()
                .map(|p| {
                    [
                        p[0].clamp(0.0, 255.0) as u8,
                        p[1].clamp(0.0, 255.0) as u8,
                        p[2].clamp(0.0, 255.0) as u8,
                    ]
                })
                .collect()
        });
        let uvs = match (
            column_f32(path, v, "texture_u")?,
            column_f32(path, v, "texture_v")?,
        ) {
            (Some(u), Some(w)) => Some(u.iter().zip(&w).map(|(&u, &w)| [u, w]).collect()),
            _ => None,
        };
        let mut faces = Vec::new();
        let mut face_uvs = None;
        if let Some(f) = ply.element("face") {
            let idx = f
                .property("vertex_indices")
                .or_else(|| f.property("vertex_index"))
                .ok_or_else(|| {
                    BopError::invalid(path, "face element has no `vertex_indices` list")
                })?;
            let Column::List { offsets, values } = &idx.data else {
                return Err(BopError::invalid(
                    path,
                    "face `vertex_indices` must be a list",
                ));
            };
            faces.reserve(f.count);
            for i in 0..f.count {
                let vals = &values[offsets[i]..offsets[i + 1]];
                if vals.len() != 3 {
                    return Err(BopError::invalid(
                        path,
                        format!(
                            "face {i} has {} corners; only triangles are supported",
                            vals.len()
                        ),
                    ));
                }
                let mut tri = [0u32; 3];
                for (k, &x) in vals.iter().enumerate() {
                    if x < 0.0 || x as usize >= vertices.len() {
                        return Err(BopError::invalid(
                            path,
                            format!(
                                "face {i} refers to vertex {x}, but there are {} vertices",
                                vertices.len()
                            ),
                        ));
                    }
                    tri[k] = x as u32;
                }
                faces.push(tri);
            }
            if let Some(tc) = f.property("texcoord") {
                let Column::List { offsets, values } = &tc.data else {
                    return Err(BopError::invalid(path, "face `texcoord` must be a list"));
                };
                let mut out = Vec::with_capacity(f.count);
                for i in 0..f.count {
                    let vals = &values[offsets[i]..offsets[i + 1]];
                    if vals.len() != 6 {
                        return Err(BopError::invalid(
                            path,
                            format!("face {i} has {} texcoord values; expected 6", vals.len()),
                        ));
                    }
                    let mut a = [0f32; 6];
                    for (k, &x) in vals.iter().enumerate() {
                        a[k] = x as f32;
                    }
                    out.push(a);
                }
                face_uvs = Some(out);
            }
        }
        let texture_file = ply
            .comments
            .iter()
            .find_map(|c| c.strip_prefix("TextureFile").map(|s| s.trim().to_string()))
            .filter(|s| !s.is_empty());
        Ok(Mesh {
            vertices,
            normals,
            colors,
            uvs,
            faces,
            face_uvs,
            texture_file,
        })
    }

    /// As a PLY with the property names and types the toolkit's reader understands.
    pub fn to_ply(&self, format: Format) -> Ply {
        let n = self.vertices.len();
        let mut v = Element::new("vertex", n);
        for (k, name) in ["x", "y", "z"].iter().enumerate() {
            v.push_scalar(
                name,
                ScalarType::F32,
                Column::F32(self.vertices.iter().map(|p| p[k]).collect()),
            );
        }
        if let Some(nm) = &self.normals {
            for (k, name) in ["nx", "ny", "nz"].iter().enumerate() {
                v.push_scalar(
                    name,
                    ScalarType::F32,
                    Column::F32(nm.iter().map(|p| p[k]).collect()),
                );
            }
        }
        if let Some(c) = &self.colors {
            for (k, name) in ["red", "green", "blue"].iter().enumerate() {
                v.push_scalar(
                    name,
                    ScalarType::U8,
                    Column::Int(c.iter().map(|p| p[k] as i64).collect()),
                );
            }
        }
        if let Some(uv) = &self.uvs {
            for (k, name) in ["texture_u", "texture_v"].iter().enumerate() {
                v.push_scalar(
                    name,
                    ScalarType::F32,
                    Column::F32(uv.iter().map(|p| p[k]).collect()),
                );
            }
        }
        let mut f = Element::new("face", self.faces.len());
        let rows: Vec<[f64; 3]> = self
            .faces
            .iter()
            .map(|t| [t[0] as f64, t[1] as f64, t[2] as f64])
            .collect();
        let refs: Vec<&[f64]> = rows.iter().map(|r| &r[..]).collect();
        f.push_list("vertex_indices", ScalarType::U8, ScalarType::I32, &refs);
        if let Some(fu) = &self.face_uvs {
            let rows: Vec<Vec<f64>> = fu
                .iter()
                .map(|r| r.iter().map(|&x| x as f64).collect())
                .collect();
            let refs: Vec<&[f64]> = rows.iter().map(|r| &r[..]).collect();
            f.push_list("texcoord", ScalarType::U8, ScalarType::F32, &refs);
        }
        let mut comments = vec!["x0 model (mm)".to_string()];
        if let Some(t) = &self.texture_file {
            comments.push(format!("TextureFile {t}"));
        }
        Ply {
            format,
            comments,
            elements: vec![v, f],
        }
    }

    pub fn write(&self, path: &Path, format: Format) -> Result<()> {
        self.to_ply(format).write(path)
    }

    /// The `models_info.json` entry of this mesh (diameter exhaustive over all vertex pairs,
    /// as the toolkit computes it), without symmetries.
    pub fn info(&self) -> ModelInfo {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in &self.vertices {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k] as f64);
                hi[k] = hi[k].max(p[k] as f64);
            }
        }
        ModelInfo {
            diameter: diameter(&self.vertices),
            min_x: lo[0],
            min_y: lo[1],
            min_z: lo[2],
            size_x: hi[0] - lo[0],
            size_y: hi[1] - lo[1],
            size_z: hi[2] - lo[2],
            symmetries_discrete: Vec::new(),
            symmetries_continuous: Vec::new(),
        }
    }
}

/// Largest distance between any two points (exhaustive, O(n²), parallel over rows).
pub fn diameter(pts: &[[f32; 3]]) -> f64 {
    use rayon::prelude::*;
    let max_sq = (0..pts.len())
        .into_par_iter()
        .map(|i| {
            let a = pts[i];
            let mut m = 0f64;
            for b in &pts[i + 1..] {
                let d = (a[0] as f64 - b[0] as f64).powi(2)
                    + (a[1] as f64 - b[1] as f64).powi(2)
                    + (a[2] as f64 - b[2] as f64).powi(2);
                m = m.max(d);
            }
            m
        })
        .reduce(|| 0.0, f64::max);
    max_sq.sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tri_mesh() -> Mesh {
        Mesh {
            vertices: vec![[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 50.0, 0.0]],
            normals: Some(vec![[0.0, 0.0, 1.0]; 3]),
            colors: Some(vec![[255, 0, 0], [0, 255, 0], [0, 0, 255]]),
            uvs: Some(vec![[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
            faces: vec![[0, 1, 2]],
            face_uvs: Some(vec![[0.0, 0.0, 1.0, 0.0, 0.0, 1.0]]),
            texture_file: Some("obj_000001.png".into()),
        }
    }

    #[test]
    fn mesh_round_trip_binary_and_ascii() {
        let dir = tempfile::tempdir().unwrap();
        for fmt in [Format::BinaryLittleEndian, Format::Ascii] {
            let p = dir.path().join("m.ply");
            tri_mesh().write(&p, fmt).unwrap();
            assert_eq!(Mesh::read(&p).unwrap(), tri_mesh());
        }
    }

    #[test]
    fn info_has_exhaustive_diameter() {
        let info = tri_mesh().info();
        assert!((info.diameter - (100f64.powi(2) + 50f64.powi(2)).sqrt()).abs() < 1e-9);
        assert_eq!((info.size_x, info.size_y, info.size_z), (100.0, 50.0, 0.0));
    }

    #[test]
    fn quad_faces_and_bad_indices_are_errors() {
        let text = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n";
        let err = Mesh::from_ply(
            Path::new("q.ply"),
            &Ply::parse(Path::new("q.ply"), text.as_bytes()).unwrap(),
        )
        .unwrap_err();
        assert!(err.to_string().contains("only triangles"), "{err}");
        let text = text.replace("4 0 1 2 3", "3 0 1 9");
        let err = Mesh::from_ply(
            Path::new("q.ply"),
            &Ply::parse(Path::new("q.ply"), text.as_bytes()).unwrap(),
        )
        .unwrap_err();
        assert!(err.to_string().contains("vertex 9"), "{err}");
    }

    #[test]
    fn models_info_checks_symmetries() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("models_info.json");
        let mut info = ModelsInfo::new();
        let mut m = tri_mesh().info();
        m.symmetries_discrete
            .push(x0_core::geom::Pose::identity().to_row_major_4x4());
        m.symmetries_continuous.push(ContinuousSymmetry {
            axis: [0.0, 0.0, 1.0],
            offset: [0.0; 3],
        });
        info.insert(1, m.clone());
        write_models_info(&p, &info).unwrap();
        assert_eq!(read_models_info(&p).unwrap(), info);
        m.symmetries_discrete[0][0] = 2.0;
        info.insert(1, m);
        write_models_info(&p, &info).unwrap();
        let err = read_models_info(&p).unwrap_err().to_string();
        assert!(err.contains("1.symmetries_discrete[0]"), "{err}");
    }
}
