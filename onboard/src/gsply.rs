//! `gaussians.ply`: the standard 3DGS layout (INRIA `construct_list_of_attributes`), so common
//! 3DGS viewers open what x0 writes, and x0 loads what other trainers write.
//!
//! One `vertex` element, binary little-endian, every property `float`, in this order:
//! `x y z nx ny nz f_dc_0..2 f_rest_0..(3(K−1)−1) opacity scale_0..2 rot_0..3`, where
//! `f_rest` is channel-major (all red coefficients 1..K−1, then green, then blue), `opacity`
//! is a logit, `scale_*` are log-scales and `rot_*` a `wxyz` quaternion. Readers look fields
//! up by name; normals are optional on input.

use std::path::Path;

use x0_kernels::splat::{Gaussians, sh_coeffs};

use x0_bop::ply::{Column, Element, Format, Ply, ScalarType};
use x0_bop::{BopError, Result};

/// The property names for SH degree `degree`, in file order.
pub fn property_names(degree: u32) -> Vec<String> {
    let k = sh_coeffs(degree);
    let mut v: Vec<String> = ["x", "y", "z", "nx", "ny", "nz"].map(String::from).to_vec();
    v.extend((0..3).map(|c| format!("f_dc_{c}")));
    v.extend((0..3 * (k - 1)).map(|j| format!("f_rest_{j}")));
    v.push("opacity".into());
    v.extend((0..3).map(|c| format!("scale_{c}")));
    v.extend((0..4).map(|c| format!("rot_{c}")));
    v
}

/// Builds the PLY of a set of Gaussians.
pub fn to_ply(g: &Gaussians) -> Ply {
    let n = g.len();
    let k = g.k();
    let mut e = Element::new("vertex", n);
    let mut col = |name: &str, f: &dyn Fn(usize) -> f32| {
        e.push_scalar(name, ScalarType::F32, Column::F32((0..n).map(f).collect()));
    };
    for c in 0..3 {
        col(["x", "y", "z"][c], &|i| g.means[i][c]);
    }
    for name in ["nx", "ny", "nz"] {
        col(name, &|_| 0.0);
    }
    for c in 0..3 {
        col(&format!("f_dc_{c}"), &|i| g.sh[(i * k) * 3 + c]);
    }
    for j in 0..3 * (k - 1) {
        let (c, kk) = (j / (k - 1), 1 + j % (k - 1));
        col(&format!("f_rest_{j}"), &|i| g.sh[(i * k + kk) * 3 + c]);
    }
    col("opacity", &|i| g.opacity_logits[i]);
    for c in 0..3 {
        col(&format!("scale_{c}"), &|i| g.log_scales[i][c]);
    }
    for c in 0..4 {
        col(&format!("rot_{c}"), &|i| g.quats[i][c]);
    }
    Ply {
        format: Format::BinaryLittleEndian,
        comments: vec![format!("x0 3DGS model, SH degree {}", g.sh_degree)],
        elements: vec![e],
    }
}

/// Writes `gaussians.ply` atomically.
pub fn write(path: &Path, g: &Gaussians) -> Result<()> {
    to_ply(g).write(path)
}

/// Reads a 3DGS PLY written by x0 or another trainer (INRIA, gsplat, Brush).
pub fn read(path: &Path) -> Result<Gaussians> {
    let ply = Ply::read(path)?;
    from_ply(path, &ply)
}

pub fn from_ply(path: &Path, ply: &Ply) -> Result<Gaussians> {
    let e = ply
        .element("vertex")
        .ok_or_else(|| BopError::invalid(path, "no `vertex` element; expected a 3DGS PLY"))?;
    let get = |name: &str| -> Result<Vec<f32>> {
        let p = e.property(name).ok_or_else(|| {
            BopError::invalid(
                path,
                format!("vertex property `{name}` is missing; expected the 3DGS layout (x y z f_dc_* f_rest_* opacity scale_* rot_*)"),
            )
        })?;
        p.data.to_f32().ok_or_else(|| {
            BopError::invalid(
                path,
                format!("vertex property `{name}` is a list; expected a scalar"),
            )
        })
    };
    let rest = e
        .properties
        .iter()
        .filter(|p| p.name.starts_with("f_rest_"))
        .count();
    if rest % 3 != 0 {
        return Err(BopError::invalid(
            path,
            format!("{rest} f_rest_* properties; expected 3·((degree+1)²−1)"),
        ));
    }
    let k = rest / 3 + 1;
    let degree = (0..=3u32).find(|d| sh_coeffs(*d) == k).ok_or_else(|| {
        BopError::invalid(
            path,
            format!("{rest} f_rest_* properties do not match an SH degree 0..=3 (expected 0, 9, 24 or 45)"),
        )
    })?;
    let n = e.count;
    let xyz = [get("x")?, get("y")?, get("z")?];
    let dc = [get("f_dc_0")?, get("f_dc_1")?, get("f_dc_2")?];
    let rest: Vec<Vec<f32>> = (0..3 * (k - 1))
        .map(|j| get(&format!("f_rest_{j}")))
        .collect::<Result<_>>()?;
    let op = get("opacity")?;
    let sc = [get("scale_0")?, get("scale_1")?, get("scale_2")?];
    let rot = [get("rot_0")?, get("rot_1")?, get("rot_2")?, get("rot_3")?];
    let mut g = Gaussians {
        sh_degree: degree,
        ..Default::default()
    };
    for i in 0..n {
        g.means.push([xyz[0][i], xyz[1][i], xyz[2][i]]);
        g.log_scales.push([sc[0][i], sc[1][i], sc[2][i]]);
        g.quats.push([rot[0][i], rot[1][i], rot[2][i], rot[3][i]]);
        g.opacity_logits.push(op[i]);
        for kk in 0..k {
            for c in 0..3 {
                g.sh.push(if kk == 0 {
                    dc[c][i]
                } else {
                    rest[c * (k - 1) + kk - 1][i]
                });
            }
        }
    }
    let bad = (0..n).find(|&i| {
        g.means[i]
            .iter()
            .chain(&g.log_scales[i])
            .chain(&g.quats[i])
            .any(|v| !v.is_finite())
            || !g.opacity_logits[i].is_finite()
    });
    if let Some(i) = bad {
        return Err(BopError::invalid(
            path,
            format!("vertex {i} has a non-finite value"),
        ));
    }
    Ok(g)
}

#[cfg(test)]
mod tests {
    use super::*;
    use x0_kernels::splat::random_scene;

    #[test]
    fn round_trip_every_degree() {
        let dir = tempfile::tempdir().unwrap();
        for d in 0..=3 {
            let (g, _) = random_scene(d as u64, 17, d);
            let p = dir.path().join(format!("g{d}.ply"));
            write(&p, &g).unwrap();
            let back = read(&p).unwrap();
            assert_eq!(back, g);
            let ply = Ply::read(&p).unwrap();
            let names: Vec<&str> = ply.elements[0]
                .properties
                .iter()
                .map(|p| p.name.as_str())
                .collect();
            assert_eq!(
                names,
                property_names(d)
                    .iter()
                    .map(String::as_str)
                    .collect::<Vec<_>>()
            );
        }
    }

    #[test]
    fn missing_or_odd_fields_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let (g, _) = random_scene(1, 3, 1);
        let mut ply = to_ply(&g);
        ply.elements[0].properties.retain(|p| p.name != "opacity");
        let p = dir.path().join("bad.ply");
        ply.write(&p).unwrap();
        let e = read(&p).unwrap_err().to_string();
        assert!(
            e.contains("`opacity` is missing") && e.contains("bad.ply"),
            "{e}"
        );
        let mut ply = to_ply(&g);
        ply.elements[0].properties.retain(|p| p.name != "f_rest_8");
        ply.write(&p).unwrap();
        let e = read(&p).unwrap_err().to_string();
        assert!(e.contains("f_rest_"), "{e}");
    }
}
