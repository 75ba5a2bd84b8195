//! A CPU triangle rasterizer: z-buffer, near-plane clipping, perspective-correct attribute
//! interpolation, bilinear texturing and simple Lambert shading. It renders the synthetic
//! datasets and the model depth VSD compares. Pixel (i, j) samples the image point
//! (i + 0.5, j + 0.5), the convention of the toolkit's renderer.

#![forbid(unsafe_code)]

use nalgebra::Vector3;
use x0_bop::models::Mesh;
use x0_core::geom::Pose;

/// Pinhole intrinsics and image size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl Camera {
    pub fn from_k(k: &[f64; 9], width: u32, height: u32) -> Self {
        Camera {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            width,
            height,
        }
    }

    pub fn k(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    /// The same camera on a canvas enlarged by `(mx, my)` pixels on every side (used for
    /// unclipped amodal boxes, as the toolkit does on a 3x canvas).
    pub fn padded(&self, mx: u32, my: u32) -> Self {
        Camera {
            cx: self.cx + mx as f64,
            cy: self.cy + my as f64,
            width: self.width + 2 * mx,
            height: self.height + 2 * my,
            ..*self
        }
    }

    pub fn project(&self, p: &Vector3<f64>) -> (f64, f64) {
        (self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy)
    }
}

/// An RGB texture (8-bit), `v = 0` at the bottom row as in PLY/OpenGL texture coordinates.
#[derive(Clone, Debug, PartialEq)]
pub struct Texture {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl Texture {
    /// Bilinear sample with wrap-around, returning linear 0..1 RGB.
    pub fn sample(&self, u: f32, v: f32) -> [f32; 3] {
        let w = self.width as f32;
        let h = self.height as f32;
        let x = u * w - 0.5;
        let y = (1.0 - v) * h - 0.5;
        let x0 = x.floor();
        let y0 = y.floor();
        let fx = x - x0;
        let fy = y - y0;
        let wrap = |a: f32, n: u32| -> usize { (a as i64).rem_euclid(n as i64) as usize };
        let (xa, xb) = (wrap(x0, self.width), wrap(x0 + 1.0, self.width));
        let (ya, yb) = (wrap(y0, self.height), wrap(y0 + 1.0, self.height));
        let px =
            |x: usize, y: usize, c: usize| self.data[(y * self.width as usize + x) * 3 + c] as f32;
        let mut out = [0f32; 3];
        for (c, o) in out.iter_mut().enumerate() {
            let top = px(xa, ya, c) * (1.0 - fx) + px(xb, ya, c) * fx;
            let bot = px(xa, yb, c) * (1.0 - fx) + px(xb, yb, c) * fx;
            *o = (top * (1.0 - fy) + bot * fy) / 255.0;
        }
        out
    }
}

/// One mesh to draw. `id` goes to the id buffer (-1 for background geometry).
pub struct DrawItem<'a> {
    pub mesh: &'a Mesh,
    pub texture: Option<&'a Texture>,
    pub cam_from_model: Pose,
    pub id: i32,
}

/// What a render produces. `depth` is camera z in mm, 0 where nothing was drawn.
#[derive(Clone, Debug)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub color: Option<Vec<[f32; 3]>>,
    pub depth: Vec<f32>,
    pub id: Vec<i32>,
}

#[derive(Clone, Copy, Debug)]
pub struct RenderOptions {
    pub color: bool,
    /// Colour where nothing is drawn.
    pub background: [f32; 3],
    /// Near plane (mm).
    pub near: f64,
    /// Ambient share of the Lambert shading (1 = unshaded).
    pub ambient: f32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            color: true,
            background: [0.0; 3],
            near: 10.0,
            ambient: 0.5,
        }
    }
}

#[derive(Clone, Copy)]
struct ClipVert {
    p: Vector3<f64>,
    uv: [f32; 2],
    rgb: [f32; 3],
}

fn lerp_vert(a: &ClipVert, b: &ClipVert, s: f64) -> ClipVert {
    let sf = s as f32;
    ClipVert {
        p: a.p + (b.p - a.p) * s,
        uv: [
            a.uv[0] + (b.uv[0] - a.uv[0]) * sf,
            a.uv[1] + (b.uv[1] - a.uv[1]) * sf,
        ],
        rgb: [
            a.rgb[0] + (b.rgb[0] - a.rgb[0]) * sf,
            a.rgb[1] + (b.rgb[1] - a.rgb[1]) * sf,
            a.rgb[2] + (b.rgb[2] - a.rgb[2]) * sf,
        ],
    }
}

/// Sutherland–Hodgman against z = near; at most 4 vertices out.
fn clip_near(tri: [ClipVert; 3], near: f64, out: &mut Vec<ClipVert>) {
    out.clear();
    for i in 0..3 {
        let a = &tri[i];
        let b = &tri[(i + 1) % 3];
        let ina = a.p.z >= near;
        let inb = b.p.z >= near;
        if ina {
            out.push(*a);
        }
        if ina != inb {
            let s = (near - a.p.z) / (b.p.z - a.p.z);
            out.push(lerp_vert(a, b, s));
        }
    }
}

/// Light direction in the camera frame (towards the light): from above and behind the camera.
fn light_dir() -> Vector3<f64> {
    Vector3::new(0.25, -0.6, -1.0).normalize()
}

/// Render `items` with a z-buffer.
pub fn render(cam: &Camera, items: &[DrawItem], opts: &RenderOptions) -> Frame {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut depth = vec![f32::INFINITY; w * h];
    let mut id = vec![-1i32; w * h];
    let mut color = opts.color.then(|| vec![opts.background; w * h]);
    let light = light_dir();
    let mut poly = Vec::with_capacity(4);
    for item in items {
        let mesh = item.mesh;
        let cam_pts: Vec<Vector3<f64>> = mesh
            .vertices
            .iter()
            .map(|v| {
                item.cam_from_model
                    .apply(&Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64))
            })
            .collect();
        for (fi, f) in mesh.faces.iter().enumerate() {
            let mk = |k: usize| {
                let vi = f[k] as usize;
                let uv = match (&mesh.face_uvs, &mesh.uvs) {
                    (Some(fu), _) => [fu[fi][2 * k], fu[fi][2 * k + 1]],
                    (None, Some(uv)) => uv[vi],
                    _ => [0.0, 0.0],
                };
                let rgb = mesh
                    .colors
                    .as_ref()
                    .map(|c| {
                        [
                            c[vi][0] as f32 / 255.0,
                            c[vi][1] as f32 / 255.0,
                            c[vi][2] as f32 / 255.0,
                        ]
                    })
                    .unwrap_or([0.7, 0.7, 0.7]);
                ClipVert {
                    p: cam_pts[vi],
                    uv,
                    rgb,
                }
            };
            let tri = [mk(0), mk(1), mk(2)];
            if tri.iter().all(|v| v.p.z < opts.near) {
                continue;
            }
            // Face normal facing the camera, for shading.
            let mut n = (tri[1].p - tri[0].p).cross(&(tri[2].p - tri[0].p));
            let nn = n.norm();
            if nn < 1e-12 {
                continue;
            }
            n /= nn;
            if n.dot(&tri[0].p) > 0.0 {
                n = -n;
            }
            let shade = opts.ambient + (1.0 - opts.ambient) * (n.dot(&light).max(0.0) as f32);
            clip_near(tri, opts.near, &mut poly);
            for k in 1..poly.len().saturating_sub(1) {
                raster_triangle(
                    cam,
                    [&poly[0], &poly[k], &poly[k + 1]],
                    item,
                    shade,
                    &mut depth,
                    &mut id,
                    color.as_deref_mut(),
                );
            }
        }
    }
    for d in depth.iter_mut() {
        if !d.is_finite() {
            *d = 0.0;
        }
    }
    Frame {
        width: cam.width,
        height: cam.height,
        color,
        depth,
        id,
    }
}

fn raster_triangle(
    cam: &Camera,
    v: [&ClipVert; 3],
    item: &DrawItem,
    shade: f32,
    depth: &mut [f32],
    ids: &mut [i32],
    color: Option<&mut [[f32; 3]]>,
) {
    let s: Vec<(f64, f64)> = v.iter().map(|c| cam.project(&c.p)).collect();
    let area = (s[1].0 - s[0].0) * (s[2].1 - s[0].1) - (s[2].0 - s[0].0) * (s[1].1 - s[0].1);
    if area.abs() < 1e-12 {
        return;
    }
    let (w, h) = (cam.width as i64, cam.height as i64);
    let minx = s
        .iter()
        .map(|p| p.0)
        .fold(f64::INFINITY, f64::min)
        .floor()
        .max(0.0) as i64;
    let maxx = (s
        .iter()
        .map(|p| p.0)
        .fold(f64::NEG_INFINITY, f64::max)
        .ceil() as i64)
        .min(w - 1);
    let miny = s
        .iter()
        .map(|p| p.1)
        .fold(f64::INFINITY, f64::min)
        .floor()
        .max(0.0) as i64;
    let maxy = (s
        .iter()
        .map(|p| p.1)
        .fold(f64::NEG_INFINITY, f64::max)
        .ceil() as i64)
        .min(h - 1);
    if minx > maxx || miny > maxy {
        return;
    }
    let iz = [1.0 / v[0].p.z, 1.0 / v[1].p.z, 1.0 / v[2].p.z];
    let mut color = color;
    for py in miny..=maxy {
        let y = py as f64 + 0.5;
        for px in minx..=maxx {
            let x = px as f64 + 0.5;
            let w0 = ((s[1].0 - x) * (s[2].1 - y) - (s[2].0 - x) * (s[1].1 - y)) / area;
            let w1 = ((s[2].0 - x) * (s[0].1 - y) - (s[0].0 - x) * (s[2].1 - y)) / area;
            let w2 = 1.0 - w0 - w1;
            if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                continue;
            }
            let inv_z = w0 * iz[0] + w1 * iz[1] + w2 * iz[2];
            let z = (1.0 / inv_z) as f32;
            let idx = (py * w + px) as usize;
            if z >= depth[idx] {
                continue;
            }
            depth[idx] = z;
            ids[idx] = item.id;
            if let Some(col) = color.as_deref_mut() {
                // Perspective-correct weights.
                let b = [w0 * iz[0] / inv_z, w1 * iz[1] / inv_z, w2 * iz[2] / inv_z];
                let base = match item.texture {
                    Some(tex) => {
                        let u = (b[0] * v[0].uv[0] as f64
                            + b[1] * v[1].uv[0] as f64
                            + b[2] * v[2].uv[0] as f64) as f32;
                        let vv = (b[0] * v[0].uv[1] as f64
                            + b[1] * v[1].uv[1] as f64
                            + b[2] * v[2].uv[1] as f64) as f32;
                        tex.sample(u, vv)
                    }
                    None => {
                        let mut c = [0f32; 3];
                        for (k, ck) in c.iter_mut().enumerate() {
                            *ck = (b[0] * v[0].rgb[k] as f64
                                + b[1] * v[1].rgb[k] as f64
                                + b[2] * v[2].rgb[k] as f64)
                                as f32;
                        }
                        c
                    }
                };
                col[idx] = [base[0] * shade, base[1] * shade, base[2] * shade];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(size: f32) -> Mesh {
        let s = size / 2.0;
        Mesh {
            vertices: vec![[-s, -s, 0.0], [s, -s, 0.0], [s, s, 0.0], [-s, s, 0.0]],
            uvs: Some(vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]),
            faces: vec![[0, 1, 2], [0, 2, 3]],
            ..Default::default()
        }
    }

    fn cam() -> Camera {
        Camera {
            fx: 100.0,
            fy: 100.0,
            cx: 32.0,
            cy: 32.0,
            width: 64,
            height: 64,
        }
    }

    #[test]
    fn square_covers_expected_pixels_and_depth() {
        let m = square(100.0);
        let pose = Pose::new(nalgebra::Matrix3::identity(), Vector3::new(0.0, 0.0, 500.0));
        let f = render(
            &cam(),
            &[DrawItem {
                mesh: &m,
                texture: None,
                cam_from_model: pose,
                id: 3,
            }],
            &RenderOptions::default(),
        );
        // 100 mm at 500 mm with f = 100 px: 20 px wide, centred.
        let count = f.id.iter().filter(|&&i| i == 3).count();
        assert_eq!(count, 400);
        let c = (32 * 64 + 32) as usize;
        assert!((f.depth[c] - 500.0).abs() < 1e-3);
        assert_eq!(f.depth[0], 0.0);
    }

    #[test]
    fn nearer_object_occludes_and_clipping_keeps_the_visible_part() {
        let m = square(100.0);
        let far = Pose::new(nalgebra::Matrix3::identity(), Vector3::new(0.0, 0.0, 500.0));
        let near = Pose::new(nalgebra::Matrix3::identity(), Vector3::new(0.0, 0.0, 400.0));
        let f = render(
            &cam(),
            &[
                DrawItem {
                    mesh: &m,
                    texture: None,
                    cam_from_model: far,
                    id: 1,
                },
                DrawItem {
                    mesh: &m,
                    texture: None,
                    cam_from_model: near,
                    id: 2,
                },
            ],
            &RenderOptions::default(),
        );
        assert_eq!(f.id[(32 * 64 + 32) as usize], 2);
        // A plane crossing the camera (tilted 80°) is clipped, not dropped or inverted.
        let big = square(4000.0);
        let tilt = x0_core::geom::axis_angle(Vector3::new(1.0, 0.0, 0.0), 80f64.to_radians());
        let p = Pose::new(tilt, Vector3::new(0.0, 100.0, 300.0));
        let f = render(
            &cam(),
            &[DrawItem {
                mesh: &big,
                texture: None,
                cam_from_model: p,
                id: 0,
            }],
            &RenderOptions::default(),
        );
        let covered = f.id.iter().filter(|&&i| i == 0).count();
        assert!(covered > 0 && covered < 64 * 64, "{covered}");
        assert!(f.depth.iter().all(|&d| d == 0.0 || d >= 10.0));
    }

    #[test]
    fn perspective_correct_texture() {
        // Texture: left half black, right half white. On a plane tilted away, the boundary
        // projects where the 3D midline projects, not at the screen-space midpoint.
        let tex = Texture {
            width: 2,
            height: 1,
            data: vec![0, 0, 0, 255, 255, 255],
        };
        let m = square(200.0);
        let tilt = x0_core::geom::axis_angle(Vector3::new(0.0, 1.0, 0.0), 60f64.to_radians());
        let p = Pose::new(tilt, Vector3::new(0.0, 0.0, 500.0));
        let opts = RenderOptions {
            ambient: 1.0,
            ..Default::default()
        };
        let cam = Camera {
            fx: 200.0,
            fy: 200.0,
            ..cam()
        };
        let f = render(
            &cam,
            &[DrawItem {
                mesh: &m,
                texture: Some(&tex),
                cam_from_model: p,
                id: 0,
            }],
            &opts,
        );
        let col = f.color.unwrap();
        let row = 32usize;
        let xs: Vec<usize> = (0..64).filter(|&x| f.id[row * 64 + x] == 0).collect();
        let midline_u = cam.project(&p.apply(&Vector3::zeros())).0;
        // Colour at the midline's projection is mid-grey (bilinear across the two texels).
        let xm = midline_u.floor() as usize;
        let g = col[row * 64 + xm][0];
        assert!(
            (0.25..0.75).contains(&g),
            "grey {g} at {xm}, span {:?}",
            (xs[0], xs[xs.len() - 1])
        );
        let screen_mid = (xs[0] + xs[xs.len() - 1] + 1) as f64 / 2.0;
        assert!(
            (screen_mid - midline_u).abs() > 1.0,
            "tilt too small for the test"
        );
    }
}
