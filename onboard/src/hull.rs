//! Visual-hull initialisation: voxels in the object frame carved by the onboarding masks,
//! coloured from the images, turned into initial Gaussians. The object frame and its metric
//! scale (mm) are those of the given poses.

use rayon::prelude::*;
use x0_kernels::splat::{Gaussians, Pose, SH_C0};

use x0_bop::image::{Mask, RgbImage};
use x0_bop::layout::{DatasetLayout, SceneLayout, Side};
use x0_bop::scene::{StaticOnboarding, camera_k};
use x0_bop::{BopError, Result};

/// One posed, masked onboarding view.
#[derive(Clone, Debug)]
pub struct View {
    /// Row-major intrinsics.
    pub k: [f64; 9],
    /// Object-to-camera, mm.
    pub pose: Pose,
    pub width: u32,
    pub height: u32,
    /// 8-bit RGB, row-major.
    pub rgb: Vec<u8>,
    pub mask: Vec<bool>,
    /// `up`/`down` and frame id, for reports.
    pub name: String,
}

impl View {
    /// Pixel coordinates (continuous, pixel (i, j) centred at (i + 0.5, j + 0.5)) and depth of
    /// an object-frame point.
    pub fn project(&self, p: &[f64; 3]) -> Option<(f64, f64, f64)> {
        let r = &self.pose.r;
        let c: [f64; 3] =
            [0, 1, 2].map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + self.pose.t[i]);
        if c[2] <= 0.0 {
            return None;
        }
        Some((
            self.k[0] * c[0] / c[2] + self.k[2],
            self.k[4] * c[1] / c[2] + self.k[5],
            c[2],
        ))
    }

    /// Camera centre in the object frame.
    pub fn centre(&self) -> [f64; 3] {
        let r = &self.pose.r;
        let t = &self.pose.t;
        [0, 1, 2].map(|j| -(r[0][j] * t[0] + r[1][j] * t[1] + r[2][j] * t[2]))
    }
}

/// The visible mask of instance `gt_id` where the dataset has one, else the full mask.
pub(crate) fn object_mask_path(l: &SceneLayout, im_id: u32, gt_id: usize) -> std::path::PathBuf {
    if l.mask_visib(im_id, gt_id).is_file() {
        l.mask_visib(im_id, gt_id)
    } else {
        l.mask(im_id, gt_id)
    }
}

/// `what` read from `path` must have the image's size.
pub(crate) fn check_image_size(
    path: &std::path::Path,
    what: &str,
    got: (u32, u32),
    want: (u32, u32),
) -> Result<()> {
    if got != want {
        return Err(BopError::invalid(
            path,
            format!(
                "{what} is {}x{}, expected the image size {}x{}",
                got.0, got.1, want.0, want.1
            ),
        ));
    }
    Ok(())
}

pub fn to_kernel_pose(p: &x0_core::geom::Pose) -> Pose {
    Pose {
        r: [0, 1, 2].map(|i| [0, 1, 2].map(|j| p.r[(i, j)])),
        t: [p.t[0], p.t[1], p.t[2]],
    }
}

/// Loads every frame of the static onboarding videos of `obj_id` (`up` and, where present,
/// `down`), with the visible mask where the dataset has one, else the full mask.
pub fn load_static_views(layout: &DatasetLayout, obj_id: u32) -> Result<Vec<View>> {
    let mut views = Vec::new();
    for side in [Side::Up, Side::Down] {
        let dir = layout.onboarding_static_dir(obj_id, side);
        if !dir.is_dir() {
            continue;
        }
        let on = StaticOnboarding::load(layout, obj_id, side)?;
        let l = SceneLayout::new(&dir);
        for (im_id, insts) in &on.scene.gt {
            let (gt_id, g) = insts
                .iter()
                .enumerate()
                .find(|(_, g)| g.obj_id == obj_id && !g.is_placeholder())
                .expect("checked by StaticOnboarding::load");
            let k = camera_k(&l.scene_camera(), &on.scene.camera, *im_id)?;
            let rgb = RgbImage::read(&l.find_colour_image(*im_id)?)?;
            let mp = object_mask_path(&l, *im_id, gt_id);
            let mask = Mask::read_png(&mp)?;
            check_image_size(
                &mp,
                "mask",
                (mask.width, mask.height),
                (rgb.width, rgb.height),
            )?;
            views.push(View {
                k,
                pose: to_kernel_pose(&g.pose()),
                width: rgb.width,
                height: rgb.height,
                rgb: rgb.data,
                mask: mask.data,
                name: format!("{}/{im_id:06}", side.as_str()),
            });
        }
    }
    if views.is_empty() {
        return Err(BopError::invalid(
            &layout.onboarding_static_dir(obj_id, Side::Up),
            format!("no static onboarding views of object {obj_id}"),
        ));
    }
    Ok(views)
}

/// The carved hull: occupied surface voxels with colours and outward normals.
#[derive(Clone, Debug, Default)]
pub struct Hull {
    /// Voxel edge, mm.
    pub voxel: f64,
    /// Half-size of the carved cube, mm.
    pub half: f64,
    pub centers: Vec<[f64; 3]>,
    pub colors: Vec<[f32; 3]>,
    pub normals: Vec<[f64; 3]>,
    /// Occupied voxels before keeping the surface.
    pub occupied: usize,
}

/// Half-size of a cube around the object origin that every mask fits in: the mask's extent
/// back-projected at the depth of the origin, with a margin.
fn bounds(views: &[View]) -> f64 {
    let mut half: f64 = 1.0;
    for v in views {
        let Some((ou, ov, z)) = v.project(&[0.0; 3]) else {
            continue;
        };
        for (i, &m) in v.mask.iter().enumerate() {
            if m {
                let (x, y) = (
                    (i as u32 % v.width) as f64 + 0.5,
                    (i as u32 / v.width) as f64 + 0.5,
                );
                half = half
                    .max((x - ou).abs() * z / v.k[0])
                    .max((y - ov).abs() * z / v.k[4]);
            }
        }
    }
    half * 1.5
}

/// Carves a `res`³ grid: a voxel survives if every view that sees its centre inside the image
/// sees it inside the mask.
pub fn carve(views: &[View], res: usize) -> Hull {
    let half = bounds(views);
    let voxel = 2.0 * half / res as f64;
    let center = |i: usize, j: usize, k: usize| [i, j, k].map(|a| -half + (a as f64 + 0.5) * voxel);
    let occ: Vec<bool> = (0..res * res * res)
        .into_par_iter()
        .map(|idx| {
            let (i, j, k) = (idx % res, (idx / res) % res, idx / (res * res));
            let p = center(i, j, k);
            views.iter().all(|v| match v.project(&p) {
                Some((u, w, _))
                    if u >= 0.0 && w >= 0.0 && u < v.width as f64 && w < v.height as f64 =>
                {
                    v.mask[w as usize * v.width as usize + u as usize]
                }
                _ => true,
            })
        })
        .collect();
    let at = |i: isize, j: isize, k: isize| -> bool {
        let r = res as isize;
        if i < 0 || j < 0 || k < 0 || i >= r || j >= r || k >= r {
            return false;
        }
        occ[(k * r * r + j * r + i) as usize]
    };
    let mut hull = Hull {
        voxel,
        half,
        occupied: occ.iter().filter(|&&o| o).count(),
        ..Default::default()
    };
    for idx in 0..occ.len() {
        if !occ[idx] {
            continue;
        }
        let (i, j, k) = (
            (idx % res) as isize,
            ((idx / res) % res) as isize,
            (idx / (res * res)) as isize,
        );
        // Outward normal: from occupied towards empty neighbours.
        let n = [
            at(i - 1, j, k) as i32 - at(i + 1, j, k) as i32,
            at(i, j - 1, k) as i32 - at(i, j + 1, k) as i32,
            at(i, j, k - 1) as i32 - at(i, j, k + 1) as i32,
        ];
        let surface = !(at(i - 1, j, k)
            && at(i + 1, j, k)
            && at(i, j - 1, k)
            && at(i, j + 1, k)
            && at(i, j, k - 1)
            && at(i, j, k + 1));
        if !surface {
            continue;
        }
        let len = ((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) as f64).sqrt();
        let normal = if len > 0.0 {
            n.map(|v| v as f64 / len)
        } else {
            [0.0; 3]
        };
        let p = center(i as usize, j as usize, k as usize);
        hull.centers.push(p);
        hull.normals.push(normal);
    }
    hull.colors = hull
        .centers
        .par_iter()
        .zip(&hull.normals)
        .map(|(p, n)| color_of(views, p, n))
        .collect();
    hull
}

/// Mean colour over the views that face the voxel and see it inside the mask.
fn color_of(views: &[View], p: &[f64; 3], n: &[f64; 3]) -> [f32; 3] {
    let mut sum = [0.0f64; 3];
    let mut wsum = 0.0;
    for v in views {
        let c = v.centre();
        let d = [c[0] - p[0], c[1] - p[1], c[2] - p[2]];
        let dl = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let facing = (d[0] * n[0] + d[1] * n[1] + d[2] * n[2]) / dl;
        let w = if n == &[0.0; 3] { 1.0 } else { facing };
        if w <= 0.0 {
            continue;
        }
        let Some((u, y, _)) = v.project(p) else {
            continue;
        };
        if u < 0.0 || y < 0.0 || u >= v.width as f64 || y >= v.height as f64 {
            continue;
        }
        let pix = y as usize * v.width as usize + u as usize;
        if !v.mask[pix] {
            continue;
        }
        for ch in 0..3 {
            sum[ch] += w * v.rgb[pix * 3 + ch] as f64 / 255.0;
        }
        wsum += w;
    }
    if wsum > 0.0 {
        sum.map(|s| (s / wsum) as f32)
    } else {
        [0.5; 3]
    }
}

/// Initial Gaussians: one isotropic splat per surface voxel (radius half a voxel, opacity 0.1,
/// the voxel's colour in the SH DC term, higher bands zero).
pub fn init_gaussians(hull: &Hull, sh_degree: u32) -> Gaussians {
    let k = x0_kernels::splat::sh_coeffs(sh_degree);
    let ls = (0.5 * hull.voxel).ln() as f32;
    let logit = (0.1f32 / 0.9).ln();
    let mut g = Gaussians {
        sh_degree,
        ..Default::default()
    };
    for (p, c) in hull.centers.iter().zip(&hull.colors) {
        g.means.push(p.map(|v| v as f32));
        g.log_scales.push([ls; 3]);
        g.quats.push([1.0, 0.0, 0.0, 0.0]);
        g.opacity_logits.push(logit);
        for kk in 0..k {
            for ch in 0..3 {
                g.sh.push(if kk == 0 {
                    ((c[ch] as f64 - 0.5) / SH_C0) as f32
                } else {
                    0.0
                });
            }
        }
    }
    g
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Views on a ring around a sphere of radius 30 mm, masks by exact projection.
    pub(crate) fn sphere_views() -> Vec<View> {
        let (w, h) = (96u32, 80u32);
        let k = [120.0, 0.0, 48.0, 0.0, 120.0, 40.0, 0.0, 0.0, 1.0];
        let mut views = Vec::new();
        for a in 0..12 {
            let phi = a as f64 * std::f64::consts::TAU / 12.0;
            let tilt = if a % 2 == 0 { 0.4 } else { -0.4 };
            let base = Pose {
                r: Pose::identity().r,
                t: [0.0, 0.0, 250.0],
            };
            let pose = base.left_perturb([0.0; 6]);
            // rotate the object: R = Rx(tilt) Ry(phi)
            let (cp, sp, ct, st) = (phi.cos(), phi.sin(), f64::cos(tilt), f64::sin(tilt));
            let ry = [[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]];
            let rx = [[1.0, 0.0, 0.0], [0.0, ct, -st], [0.0, st, ct]];
            let mut r = [[0.0; 3]; 3];
            for i in 0..3 {
                for j in 0..3 {
                    r[i][j] = (0..3).map(|m| rx[i][m] * ry[m][j]).sum();
                }
            }
            let pose = Pose { r, t: pose.t };
            let mut v = View {
                k,
                pose,
                width: w,
                height: h,
                rgb: vec![200; (w * h * 3) as usize],
                mask: vec![false; (w * h) as usize],
                name: format!("{a}"),
            };
            // sphere centred at the origin: the projected disc
            let (cu, cv, z) = v.project(&[0.0; 3]).unwrap();
            let rad = 120.0 * 30.0 / (z * z - 900.0).sqrt();
            for y in 0..h {
                for x in 0..w {
                    let (dx, dy) = (x as f64 + 0.5 - cu, y as f64 + 0.5 - cv);
                    v.mask[(y * w + x) as usize] = dx * dx + dy * dy <= rad * rad;
                }
            }
            views.push(v);
        }
        views
    }

    #[test]
    fn carving_a_sphere_keeps_it_and_little_else() {
        let views = sphere_views();
        let hull = carve(&views, 48);
        assert!(
            hull.half > 30.0 && hull.half < 80.0,
            "half-size {}",
            hull.half
        );
        // The sphere's points are inside occupied voxels; the surface voxels hug the sphere.
        let max_r = hull
            .centers
            .iter()
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
            .fold(0.0, f64::max);
        let min_r = hull
            .centers
            .iter()
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
            .fold(f64::MAX, f64::min);
        assert!(
            min_r > 30.0 - 2.0 * hull.voxel,
            "a surface voxel inside the sphere at r = {min_r}"
        );
        // A 12-view ring hull is larger than the sphere near the poles, but bounded.
        assert!(max_r < 30.0 * 1.6, "hull reaches r = {max_r}");
        let g = init_gaussians(&hull, 1);
        assert_eq!(g.len(), hull.centers.len());
        g.check().unwrap();
        // Colour 200/255 everywhere.
        let dc = g.sh[0] as f64 * SH_C0 + 0.5;
        assert!((dc - 200.0 / 255.0).abs() < 1e-6);
    }
}
