//! Relighting a render to the crop's light before their colours are compared. A 3DGS model
//! carries the onboarding's light baked into its colours; a test image is lit otherwise, so
//! the faces of a box come out brighter or darker than the model has them, and a comparison of
//! raw colours (or of grey levels about a crease) weighs that shading as if it were print. On
//! a plain object that decides between a pose and its turns by the light, not the object.
//!
//! The fix is a Lambertian model of the difference: each colour channel of the render is
//! scaled by `a + b·n`, an affine function of the surface normal (camera frame, from the
//! render's own depth), fitted to the crop by least squares over the pixels both cover. On a
//! box that is about one gain per visible face; on a curved surface a smooth light field. Four
//! numbers per channel cannot draw a print where the render has none, so a wrong turn of a
//! printed object still differs, while the wrong turn of a plain one no longer wins by its
//! shading.

use nalgebra::{Matrix4, Vector4};
use x0_kernels::splat::{Camera, RenderOutput};

/// Pixels where a render is taken to cover the object.
const MIN_ALPHA: f32 = 0.5;
/// Fewer overlapping pixels than this: no fit, the render is compared as it is.
const MIN_PIXELS: usize = 32;
/// Ridge on the normal terms, relative to the gain term's weight: with little evidence the
/// fit falls back to one gain per channel.
const RIDGE: f64 = 0.001;
/// The relit scale stays in this range (a fit is not allowed to blacken or blow out a pixel).
const SCALE_RANGE: (f64, f64) = (0.05, 8.0);
/// Neighbours whose depth differs by more than this fraction of the depth are across an edge
/// of the object, not on one surface.
const EDGE_JUMP: f32 = 0.05;

/// The render's surface normals (camera frame, unit, pointing towards the camera) from its
/// expected depth, by central differences two pixels wide; `None` where the pixel or a
/// neighbour is uncovered or across a depth edge.
pub fn normals(out: &RenderOutput, cam: &Camera) -> Vec<Option<[f64; 3]>> {
    let (w, h) = (out.width as usize, out.height as usize);
    let z = |x: usize, y: usize| -> Option<f32> {
        let i = y * w + x;
        (out.alpha[i] >= MIN_ALPHA).then(|| out.depth[i] / out.alpha[i])
    };
    let point = |x: usize, y: usize, z: f32| -> [f64; 3] {
        let z = z as f64;
        [
            (x as f64 + 0.5 - cam.cx) / cam.fx * z,
            (y as f64 + 0.5 - cam.cy) / cam.fy * z,
            z,
        ]
    };
    const STEP: usize = 2;
    let mut res = vec![None; w * h];
    for y in STEP..h.saturating_sub(STEP) {
        for x in STEP..w.saturating_sub(STEP) {
            let Some(zc) = z(x, y) else { continue };
            let near = [
                z(x - STEP, y),
                z(x + STEP, y),
                z(x, y - STEP),
                z(x, y + STEP),
            ];
            let Some(zs) = near
                .iter()
                .map(|v| v.filter(|v| (v - zc).abs() <= EDGE_JUMP * zc))
                .collect::<Option<Vec<f32>>>()
            else {
                continue;
            };
            let (l, r) = (point(x - STEP, y, zs[0]), point(x + STEP, y, zs[1]));
            let (u, d) = (point(x, y - STEP, zs[2]), point(x, y + STEP, zs[3]));
            let dx = [r[0] - l[0], r[1] - l[1], r[2] - l[2]];
            let dy = [d[0] - u[0], d[1] - u[1], d[2] - u[2]];
            // dy × dx points towards the camera (−z) for a surface facing it.
            let n = [
                dy[1] * dx[2] - dy[2] * dx[1],
                dy[2] * dx[0] - dy[0] * dx[2],
                dy[0] * dx[1] - dy[1] * dx[0],
            ];
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if len > 0.0 && len.is_finite() {
                res[y * w + x] = Some([n[0] / len, n[1] / len, n[2] / len]);
            }
        }
    }
    res
}

/// The render with each channel's colour scaled by the affine function of the normal that
/// best maps it onto the crop (RGB 0..1) over the pixels of `mask` it covers; uncovered
/// pixels and those without a normal take the fit at the mean normal. `None` (compare the
/// render as it is) where too few pixels overlap.
pub fn relight(
    out: &RenderOutput,
    cam: &Camera,
    crop_rgb: &[f32],
    mask: &[bool],
) -> Option<RenderOutput> {
    let n = mask.len();
    let normals = normals(out, cam);
    let fit_px: Vec<(usize, [f64; 3])> = (0..n)
        .filter(|&i| mask[i] && out.alpha[i] >= MIN_ALPHA)
        .filter_map(|i| normals[i].map(|v| (i, v)))
        .collect();
    if fit_px.len() < MIN_PIXELS {
        return None;
    }
    let mean = fit_px.iter().fold([0.0; 3], |acc, (_, v)| {
        std::array::from_fn(|k| acc[k] + v[k] / fit_px.len() as f64)
    });
    let mut relit = out.clone();
    for c in 0..3 {
        let w = fit_channel(out, crop_rgb, &fit_px, c)?;
        for (i, v) in normals.iter().enumerate() {
            let v = v.unwrap_or(mean);
            let s = (w[0] + w[1] * v[0] + w[2] * v[1] + w[3] * v[2])
                .clamp(SCALE_RANGE.0, SCALE_RANGE.1);
            relit.color[i * 3 + c] = (out.color[i * 3 + c] as f64 * s) as f32;
        }
    }
    Some(relit)
}

/// Robust least squares of `crop = u · (w₀ + w₁ nx + w₂ ny + w₃ nz)` over `px` for channel
/// `c`, `u` the render's un-premultiplied colour, with a ridge on w₁..w₃: a plain fit, then
/// [`IRLS_ROUNDS`] reweighted ones (Huber weights), so that the pixels at a crease, whose
/// normals are an average of two faces, or a print the render lacks do not drag the light.
fn fit_channel(
    out: &RenderOutput,
    crop_rgb: &[f32],
    px: &[(usize, [f64; 3])],
    c: usize,
) -> Option<Vector4<f64>> {
    let rows: Vec<(Vector4<f64>, f64)> = px
        .iter()
        .map(|&(i, v)| {
            let u = (out.color[i * 3 + c] / out.alpha[i]) as f64;
            (
                Vector4::new(u, u * v[0], u * v[1], u * v[2]),
                crop_rgb[i * 3 + c] as f64,
            )
        })
        .collect();
    let mut w = solve(&rows, |_| 1.0)?;
    for _ in 0..IRLS_ROUNDS {
        let prev = w;
        w = solve(&rows, |(a, b)| HUBER / (a.dot(&prev) - b).abs().max(HUBER))?;
    }
    Some(w)
}

/// Reweighted rounds of the robust fit, and the residual (colour 0..1) below which a pixel
/// keeps its full weight.
const IRLS_ROUNDS: usize = 2;
const HUBER: f64 = 0.03;

/// The weighted normal equations of `rows` (features, target), ridge on the normal terms.
fn solve(
    rows: &[(Vector4<f64>, f64)],
    weight: impl Fn(&(Vector4<f64>, f64)) -> f64,
) -> Option<Vector4<f64>> {
    let (mut ata, mut atb) = (Matrix4::<f64>::zeros(), Vector4::<f64>::zeros());
    for r in rows {
        let k = weight(r);
        ata += r.0 * r.0.transpose() * k;
        atb += r.0 * (r.1 * k);
    }
    if ata[(0, 0)] <= 1e-9 {
        return None;
    }
    let ridge = RIDGE * ata[(0, 0)];
    for k in 1..4 {
        ata[(k, k)] += ridge;
    }
    ata.lu()
        .solve(&atb)
        .filter(|w| w.iter().all(|x| x.is_finite()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A render of two faces of a box meeting in a vertical crease at x = 16: the left face
    /// turned towards −x, the right one towards +x, both at depth about 500 mm, colour `col`.
    fn crease(side: usize, col: impl Fn(usize, usize) -> f32) -> (RenderOutput, Camera) {
        let cam = Camera {
            fx: 100.0,
            fy: 100.0,
            cx: side as f64 / 2.0,
            cy: side as f64 / 2.0,
            width: side as u32,
            height: side as u32,
            near: 1.0,
            far: 1e6,
        };
        let mut out = RenderOutput {
            width: side as u32,
            height: side as u32,
            color: vec![0.0; side * side * 3],
            alpha: vec![1.0; side * side],
            depth: vec![0.0; side * side],
            visible: 0,
            intersections: 0,
        };
        for y in 0..side {
            for x in 0..side {
                let i = y * side + x;
                out.depth[i] = 500.0 + 3.0 * (x as f32 - side as f32 / 2.0).abs();
                for c in 0..3 {
                    out.color[i * 3 + c] = col(x, y);
                }
            }
        }
        (out, cam)
    }

    #[test]
    fn normals_of_two_faces_point_apart_and_towards_the_camera() {
        let (out, cam) = crease(32, |_, _| 0.5);
        let n = normals(&out, &cam);
        let (l, r) = (n[16 * 32 + 6].unwrap(), n[16 * 32 + 26].unwrap());
        assert!(l[2] < -0.2 && r[2] < -0.2, "{l:?} {r:?}");
        assert!(l[0] < -0.4 && r[0] > 0.4, "{l:?} {r:?}");
    }

    #[test]
    fn another_light_on_each_face_is_fitted_away_but_a_print_is_not() {
        let side = 32;
        let (out, cam) = crease(side, |_, _| 0.5);
        let mask = vec![true; side * side];
        // The crop: the same plain box, its left face lit twice as bright as its right one.
        let lit: Vec<f32> = (0..side * side * 3)
            .map(|k| if (k / 3) % side < side / 2 { 0.8 } else { 0.4 })
            .collect();
        let relit = relight(&out, &cam, &lit, &mask).unwrap();
        let err = |img: &[f32]| -> f64 {
            let inner: Vec<usize> = (0..side * side)
                .filter(|i| {
                    (i % side).abs_diff(side / 2) > 3 && i % side > 2 && i % side < side - 3
                })
                .collect();
            inner
                .iter()
                .map(|&i| (img[i * 3] - lit[i * 3]).abs() as f64)
                .sum::<f64>()
                / inner.len() as f64
        };
        assert!(err(&out.color) > 0.15, "{}", err(&out.color));
        assert!(err(&relit.color) < 0.03, "{}", err(&relit.color));
        // A printed stripe the render lacks stays a difference after the fit.
        let printed: Vec<f32> = (0..side * side * 3)
            .map(|k| if ((k / 3) / side) % 8 < 4 { 0.9 } else { 0.2 })
            .collect();
        let relit = relight(&out, &cam, &printed, &mask).unwrap();
        let e: f64 = (0..side * side)
            .map(|i| (relit.color[i * 3] - printed[i * 3]).abs() as f64)
            .sum::<f64>()
            / (side * side) as f64;
        assert!(e > 0.25, "{e}");
    }

    #[test]
    fn too_little_overlap_is_compared_unrelit() {
        let (out, cam) = crease(32, |_, _| 0.5);
        let mut mask = vec![false; 32 * 32];
        mask[16 * 32 + 6] = true;
        assert!(relight(&out, &cam, &vec![0.5; 32 * 32 * 3], &mask).is_none());
    }
}
