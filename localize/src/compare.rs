//! Comparing a render with a crop by the structure of its texture: local normalised
//! cross-correlation of the grey levels, pooled over the pixels both cover and weighted by how
//! much texture each window has. A pose and its half-turn have about the same silhouette,
//! depth and mean colour; what tells them apart is where the print's edges are, which a
//! global colour statistic dilutes and this keeps. It ignores the gain and offset that the
//! test lighting puts on each window, so shading that differs from the onboarding's costs
//! little.

/// Pixels where a render is taken to cover the object.
const MIN_ALPHA: f32 = 0.5;

/// Two images on the same square grid, with the pixels to compare.
pub struct GreyPair<'a> {
    pub side: usize,
    /// Grey levels (0..1), row-major.
    pub a: &'a [f32],
    pub b: &'a [f32],
    /// The pixels both images cover.
    pub valid: &'a [bool],
}

/// Summed-area table of a row-major `side`² image, with a zero row and column in front.
fn integral(side: usize, v: impl Fn(usize) -> f64) -> Vec<f64> {
    let w = side + 1;
    let mut s = vec![0.0; w * w];
    for y in 0..side {
        let mut row = 0.0;
        for x in 0..side {
            row += v(y * side + x);
            s[(y + 1) * w + x + 1] = s[y * w + x + 1] + row;
        }
    }
    s
}

fn window_sum(s: &[f64], side: usize, x0: usize, y0: usize, x1: usize, y1: usize) -> f64 {
    let w = side + 1;
    s[y1 * w + x1] - s[y0 * w + x1] - s[y1 * w + x0] + s[y0 * w + x0]
}

/// Below this mean window variance (grey levels 0..1) an image is flat there: sensor noise,
/// not texture.
const FLAT: f64 = 2e-4;

/// Fewer valid pixels than this leave nothing to compare.
const MIN_PIXELS: usize = 16;

/// The sums a pooled local correlation is made of: over the valid pixels whose window is at
/// least half valid, the windows' covariance and mean variance, and the count of valid pixels.
struct Pooled {
    cov: f64,
    var: f64,
    count: usize,
}

impl Pooled {
    /// Enough valid pixels ([`MIN_PIXELS`]), and a mean window variance above flatness.
    fn textured(&self) -> bool {
        self.count >= MIN_PIXELS && self.var > FLAT * self.count as f64
    }
}

/// [`Pooled`] sums of `p.a` and `p.b` over windows of `2 radius + 1` pixels.
fn pooled(p: &GreyPair, radius: usize) -> Pooled {
    let side = p.side;
    let on = |i: usize| p.valid[i] as u8 as f64;
    let n = integral(side, on);
    let sa = integral(side, |i| on(i) * p.a[i] as f64);
    let sb = integral(side, |i| on(i) * p.b[i] as f64);
    let saa = integral(side, |i| on(i) * (p.a[i] as f64).powi(2));
    let sbb = integral(side, |i| on(i) * (p.b[i] as f64).powi(2));
    let sab = integral(side, |i| on(i) * p.a[i] as f64 * p.b[i] as f64);
    let full = ((2 * radius + 1) * (2 * radius + 1)) as f64;
    let mut sum = Pooled {
        cov: 0.0,
        var: 0.0,
        count: 0,
    };
    for y in 0..side {
        for x in 0..side {
            if !p.valid[y * side + x] {
                continue;
            }
            sum.count += 1;
            let (x0, y0) = (x.saturating_sub(radius), y.saturating_sub(radius));
            let (x1, y1) = ((x + radius + 1).min(side), (y + radius + 1).min(side));
            let k = window_sum(&n, side, x0, y0, x1, y1);
            if k < full / 2.0 {
                continue;
            }
            let mean = |s: &[f64]| window_sum(s, side, x0, y0, x1, y1) / k;
            let (ma, mb) = (mean(&sa), mean(&sb));
            let va = (mean(&saa) - ma * ma).max(0.0);
            let vb = (mean(&sbb) - mb * mb).max(0.0);
            sum.cov += mean(&sab) - ma * mb;
            sum.var += (va + vb) / 2.0;
        }
    }
    sum
}

/// The pooled local correlation of `p.a` and `p.b` over windows of `2 radius + 1` pixels:
/// Σ cov / Σ (var_a + var_b)/2 over the valid windows (at least half their pixels valid), in
/// [−1, 1]. 1 when the two agree in every window up to a gain and offset per window; 0 when
/// their textures are unrelated, or one is flat where the other is textured. `None` when
/// neither image has texture there (nothing to compare) or fewer than 16 pixels are valid.
pub fn local_structure(p: &GreyPair, radius: usize) -> Option<f64> {
    let s = pooled(p, radius);
    s.textured().then(|| s.cov / s.var)
}

/// [`local_structure`] as evidence for one image against a textured other: where both are
/// flat, or fewer than 16 pixels are valid, the images show nothing alike, so it is 0 (as
/// for unrelated textures) rather than undefined, and the denominator never falls below
/// flatness. It is continuous, and a candidate cannot score better by covering less texture.
fn local_evidence(p: &GreyPair, radius: usize) -> f64 {
    let s = pooled(p, radius);
    if s.count < MIN_PIXELS {
        return 0.0;
    }
    s.cov / s.var.max(FLAT * s.count as f64)
}

/// Whether `grey` has texture on `mask`: its mean window variance over the mask's pixels
/// (windows at least half in the mask) is above flatness.
fn has_texture(grey: &[f32], mask: &[bool], side: usize, radius: usize) -> bool {
    pooled(
        &GreyPair {
            side,
            a: grey,
            b: grey,
            valid: mask,
        },
        radius,
    )
    .textured()
}

fn grey(rgb: &[f32]) -> f32 {
    0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]
}

/// A render's grey levels, its premultiplied colour divided by its alpha (at least
/// [`MIN_ALPHA`]).
fn render_grey(out: &x0_kernels::splat::RenderOutput, n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| grey(&out.color[i * 3..i * 3 + 3]) / out.alpha[i].max(MIN_ALPHA))
        .collect()
}

/// [`local_structure`] of a render (premultiplied colour, un-premultiplied here) against a
/// crop (RGB 0..1) over the pixels of `mask` the render covers, at the best of the render's
/// shifts by up to `shift` crop pixels in x and y. A detector's mask is off by a pixel or two,
/// and a candidate placed on it is off by as much, which the crop's upsampling of a small
/// object makes several crop pixels: enough for a print's edges to miss each other in every
/// window, so that the right pose's texture no longer tells it from its turns. The shift
/// only aligns; it cannot draw a print where the render has none.
///
/// `None` when the crop has no texture on `mask` (nothing to compare, whatever the pose),
/// so that the term is given or left out for every candidate of a crop alike; otherwise a
/// flat render, or one that covers too little of the mask, scores 0 ([`local_evidence`]):
/// a wrong pose that shows only a blank face must not pass as a perfect match while the
/// right one, whose shading the crop shows, pays for an imperfect one.
pub fn render_structure(
    out: &x0_kernels::splat::RenderOutput,
    crop_rgb: &[f32],
    mask: &[bool],
    side: usize,
    radius: usize,
    shift: usize,
) -> Option<f64> {
    let n = side * side;
    let a: Vec<f32> = (0..n).map(|i| grey(&crop_rgb[i * 3..i * 3 + 3])).collect();
    if !has_texture(&a, mask, side, radius) {
        return None;
    }
    let b = render_grey(out, n);
    let at = |dx: i32, dy: i32| -> Option<f64> {
        let (moved, valid) = shifted(&b, &out.alpha, mask, side, dx, dy);
        Some(local_evidence(
            &GreyPair {
                side,
                a: &a,
                b: &moved,
                valid: &valid,
            },
            radius,
        ))
    };
    // Every 2 pixels, then the best's neighbours (every pixel where `shift` is under 2).
    let shift = shift as i32;
    let step = if shift >= 2 { 2 } else { 1 };
    let k = shift / step;
    let grid = (-k..=k).flat_map(|i| (-k..=k).map(move |j| (i * step, j * step)));
    crate::recentre::search(grid, step, shift, at).map(|s| s.iou)
}

/// A render's grey levels moved by (dx, dy) pixels (pixel (x, y) takes the render's
/// (x − dx, y − dy)), and the pixels of `mask` it then covers.
fn shifted(
    grey: &[f32],
    alpha: &[f32],
    mask: &[bool],
    side: usize,
    dx: i32,
    dy: i32,
) -> (Vec<f32>, Vec<bool>) {
    let n = side * side;
    let (mut moved, mut valid) = (vec![0.0f32; n], vec![false; n]);
    for y in 0..side {
        for x in 0..side {
            let (sx, sy) = (x as i32 - dx, y as i32 - dy);
            if sx < 0 || sy < 0 || sx >= side as i32 || sy >= side as i32 {
                continue;
            }
            let (i, j) = (y * side + x, sy as usize * side + sx as usize);
            moved[i] = grey[j];
            valid[i] = mask[i] && alpha[j] >= MIN_ALPHA;
        }
    }
    (moved, valid)
}

/// [`local_structure`] of two renders over the pixels both cover: how alike their textures
/// are (the symmetry test's second look).
pub fn renders_structure(
    a: &x0_kernels::splat::RenderOutput,
    b: &x0_kernels::splat::RenderOutput,
    side: usize,
    radius: usize,
) -> Option<f64> {
    let n = side * side;
    let valid: Vec<bool> = (0..n)
        .map(|i| a.alpha[i] >= MIN_ALPHA && b.alpha[i] >= MIN_ALPHA)
        .collect();
    let (ga, gb) = (render_grey(a, n), render_grey(b, n));
    local_structure(
        &GreyPair {
            side,
            a: &ga,
            b: &gb,
            valid: &valid,
        },
        radius,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 32² image of stripes (period 6 px) along x, or along y when `turned`.
    fn stripes(turned: bool, gain: f32, offset: f32) -> Vec<f32> {
        (0..32 * 32)
            .map(|i| {
                let (x, y) = (i % 32, i / 32);
                let u = if turned { y } else { x };
                offset + gain * ((u as f32 * std::f32::consts::TAU / 6.0).sin() * 0.5 + 0.5)
            })
            .collect()
    }

    fn score(a: &[f32], b: &[f32]) -> Option<f64> {
        let valid = vec![true; 32 * 32];
        local_structure(
            &GreyPair {
                side: 32,
                a,
                b,
                valid: &valid,
            },
            3,
        )
    }

    #[test]
    fn the_same_texture_under_other_lighting_correlates_fully() {
        let s = score(&stripes(false, 1.0, 0.0), &stripes(false, 0.5, 0.3)).unwrap();
        // Gain and offset are ignored; only the contrast mismatch costs (2·0.5/(1+0.25)).
        assert!(s > 0.79, "{s}");
    }

    #[test]
    fn a_turned_texture_does_not_correlate() {
        let s = score(&stripes(false, 1.0, 0.0), &stripes(true, 1.0, 0.0)).unwrap();
        assert!(s.abs() < 0.1, "{s}");
    }

    #[test]
    fn flat_images_have_nothing_to_compare_and_flat_against_texture_scores_zero() {
        let flat = vec![0.5f32; 32 * 32];
        assert_eq!(score(&flat, &flat), None);
        let s = score(&flat, &stripes(false, 1.0, 0.0)).unwrap();
        assert!(s.abs() < 1e-9, "{s}");
    }

    /// A 48² render of a print (four blobs in one quadrant) on a disc, the print turned by a
    /// half-turn about the image centre where `turned`.
    fn print_render(turned: bool) -> x0_kernels::splat::RenderOutput {
        let side = 48usize;
        let print = print_grey(side, (0.0, 0.0), turned);
        let alpha: Vec<f32> = (0..side * side)
            .map(|i| {
                let (x, y) = ((i % side) as f32 - 23.5, (i / side) as f32 - 23.5);
                ((x * x + y * y).sqrt() < 20.0) as u8 as f32
            })
            .collect();
        let color = (0..side * side * 3)
            .map(|k| print[k / 3] * alpha[k / 3])
            .collect();
        x0_kernels::splat::RenderOutput {
            width: side as u32,
            height: side as u32,
            color,
            alpha,
            depth: vec![0.0; side * side],
            visible: 0,
            intersections: 0,
        }
    }

    /// Grey levels of the print, moved by `by` pixels.
    fn print_grey(side: usize, by: (f32, f32), turned: bool) -> Vec<f32> {
        const BLOBS: [(f32, f32); 4] = [(12.0, 13.0), (19.0, 9.0), (9.0, 21.0), (17.0, 18.0)];
        (0..side * side)
            .map(|i| {
                let (mut x, mut y) = ((i % side) as f32 - by.0, (i / side) as f32 - by.1);
                if turned {
                    (x, y) = (side as f32 - 1.0 - x, side as f32 - 1.0 - y);
                }
                let ink: f32 = BLOBS
                    .iter()
                    .map(|&(bx, by)| (-((x - bx).powi(2) + (y - by).powi(2)) / 8.0).exp())
                    .sum();
                0.2 + 0.6 * ink.min(1.0)
            })
            .collect()
    }

    /// A render that covers the whole 32² crop with the grey levels `grey`.
    fn covering(grey: &[f32]) -> x0_kernels::splat::RenderOutput {
        x0_kernels::splat::RenderOutput {
            width: 32,
            height: 32,
            color: grey.iter().flat_map(|&g| [g; 3]).collect(),
            alpha: vec![1.0; grey.len()],
            depth: vec![0.0; grey.len()],
            visible: 0,
            intersections: 0,
        }
    }

    #[test]
    fn a_blank_render_does_not_pass_for_a_match_against_a_faintly_shaded_crop() {
        // The crop's faces are shaded faintly (window variance about 1.5 × flatness); the
        // right pose's render shows that shading strongly, a wrong one shows a blank face.
        // Pooled, the blank render and the faint crop are below flatness together, which
        // once made the structure term undefined for it alone and so cost it nothing.
        let crop: Vec<f32> = stripes(false, 0.05, 0.475)
            .iter()
            .flat_map(|&g| [g; 3])
            .collect();
        let mask = vec![true; 32 * 32];
        let structure =
            |render: &[f32]| render_structure(&covering(render), &crop, &mask, 32, 3, 0);
        let right = structure(&stripes(false, 0.4, 0.3)).unwrap();
        let blank = structure(&[0.5; 32 * 32]).unwrap();
        assert!(blank.abs() < 1e-6, "{blank}");
        assert!(right > 0.1 + blank, "{right} {blank}");
        // A crop without texture leaves the term out for every render alike.
        let flat = vec![0.5f32; 32 * 32 * 3];
        for render in [stripes(false, 0.4, 0.3), vec![0.5; 32 * 32]] {
            assert_eq!(
                render_structure(&covering(&render), &flat, &mask, 32, 3, 0),
                None
            );
        }
    }

    #[test]
    fn a_print_placed_three_pixels_off_is_compared_where_it_lies_and_its_half_turn_is_not() {
        let side = 48;
        let crop_grey = print_grey(side, (3.0, -2.0), false);
        let crop: Vec<f32> = crop_grey.iter().flat_map(|&g| [g; 3]).collect();
        let mask = vec![true; side * side];
        let structure = |turned: bool, shift: usize| {
            render_structure(&print_render(turned), &crop, &mask, side, 4, shift).unwrap()
        };
        let (off, aligned) = (structure(false, 0), structure(false, 3));
        let (turn_off, turn_aligned) = (structure(true, 0), structure(true, 3));
        assert!(aligned > 0.95, "{aligned}");
        assert!(off < 0.6, "{off}");
        assert!(turn_aligned < 0.6, "{turn_aligned}");
        // Without the shift the right pose barely beats its half-turn; with it, by far.
        assert!(
            aligned - turn_aligned > 2.0 * (off - turn_off).max(0.1),
            "{aligned} {turn_aligned} {off} {turn_off}"
        );
    }
}
