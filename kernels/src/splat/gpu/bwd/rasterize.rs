//! The rasterizer's backward: per pixel, back to front, the gradients of each splat, summed
//! per splat with float atomics (native `f32` add, or a compare-and-swap loop where the device
//! has none).

use cubecl::prelude::*;

use super::super::*;

/// A float atomic add into an array of atomics: how the backward sums each splat's gradient.
#[cube]
pub trait FloatAtomicAdd: 'static + Send + Sync {
    /// What the array's atomics hold: `f32` itself, or its bits.
    type Bits: Numeric;

    fn add(buf: &mut Array<Atomic<Self::Bits>>, i: usize, v: f32);
}

/// Native `Atomic<f32>` addition.
pub struct NativeAdd;

#[cube]
impl FloatAtomicAdd for NativeAdd {
    type Bits = f32;

    fn add(buf: &mut Array<Atomic<f32>>, i: usize, v: f32) {
        buf[i].fetch_add(v);
    }
}

/// A compare-and-swap loop on the bits, for devices without float atomics.
pub struct CasAdd;

#[cube]
impl FloatAtomicAdd for CasAdd {
    type Bits = u32;

    fn add(buf: &mut Array<Atomic<u32>>, i: usize, v: f32) {
        let mut old = buf[i].load();
        let mut go = true;
        while go {
            let new = u32::reinterpret(f32::reinterpret(old) + v);
            let prev = buf[i].compare_exchange_weak(old, new);
            if prev == old {
                go = false;
            } else {
                old = prev;
            }
        }
    }
}

/// One unit per pixel, back to front over the pixel's contributors, accumulating each
/// splat's screen-space gradient with float atomics.
#[cube(launch)]
#[allow(clippy::too_many_arguments)]
pub fn rasterize_backward<A: FloatAtomicAdd>(
    ranges: &Array<u32>,
    key_gid: &Array<u32>,
    proj: &Array<f32>,
    cam: &Array<f32>,
    final_t: &Array<f32>,
    last: &Array<u32>,
    dl_color: &Array<f32>,
    dl_alpha: &Array<f32>,
    dl_depth: &Array<f32>,
    sgrad: &mut Array<Atomic<A::Bits>>,
    width: u32,
    height: u32,
    tiles_x: u32,
) {
    let px = CUBE_POS_X * TILE + UNIT_POS_X;
    let py = CUBE_POS_Y * TILE + UNIT_POS_Y;
    if px < width && py < height {
        let tile = CUBE_POS_Y * tiles_x + CUBE_POS_X;
        let start = ranges[(tile * 2) as usize];
        let pix = (py * width + px) as usize;
        let fx = f32::cast_from(px) + 0.5;
        let fy = f32::cast_from(py) + 0.5;
        let dcr = dl_color[pix * 3];
        let dcg = dl_color[pix * 3 + 1];
        let dcb = dl_color[pix * 3 + 2];
        let da = dl_alpha[pix];
        let dd = dl_depth[pix];
        let mut bcr = cam[CAM_BACKGROUND];
        let mut bcg = cam[CAM_BACKGROUND + 1];
        let mut bcb = cam[CAM_BACKGROUND + 2];
        let mut ba = 0.0f32;
        let mut bd = 0.0f32;
        let mut t_after = final_t[pix];
        let n_last = last[pix];
        for jj in 0..n_last {
            let idx = start + n_last - 1 - jj;
            let gid = key_gid[idx as usize] as usize;
            let base = gid * PROJ;
            let dx = fx - proj[base];
            let dy = fy - proj[base + 1];
            let ca = proj[base + 2];
            let cb = proj[base + 3];
            let cc = proj[base + 4];
            let power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
            if power <= 0.0 {
                let gauss = power.exp();
                let op = proj[base + 8];
                let raw = op * gauss;
                let mut alpha = raw;
                if alpha > ALPHA_MAX as f32 {
                    alpha = ALPHA_MAX as f32;
                }
                if alpha >= ALPHA_MIN as f32 {
                    let t_here = t_after / (1.0 - alpha);
                    let w = alpha * t_here;
                    let cr = proj[base + 5];
                    let cg = proj[base + 6];
                    let cbl = proj[base + 7];
                    let z = proj[base + 9];
                    let o = gid * SGRAD;
                    A::add(sgrad, o + 5, w * dcr);
                    A::add(sgrad, o + 6, w * dcg);
                    A::add(sgrad, o + 7, w * dcb);
                    A::add(sgrad, o + 9, w * dd);
                    let dalpha = t_here
                        * ((cr - bcr) * dcr
                            + (cg - bcg) * dcg
                            + (cbl - bcb) * dcb
                            + (1.0 - ba) * da
                            + (z - bd) * dd);
                    bcr = alpha * cr + (1.0 - alpha) * bcr;
                    bcg = alpha * cg + (1.0 - alpha) * bcg;
                    bcb = alpha * cbl + (1.0 - alpha) * bcb;
                    ba = alpha + (1.0 - alpha) * ba;
                    bd = alpha * z + (1.0 - alpha) * bd;
                    t_after = t_here;
                    if raw <= ALPHA_MAX as f32 {
                        let dg = dalpha * op * gauss;
                        A::add(sgrad, o + 8, dalpha * gauss);
                        A::add(sgrad, o, dg * (ca * dx + cb * dy));
                        A::add(sgrad, o + 1, dg * (cc * dy + cb * dx));
                        A::add(sgrad, o + 2, dg * (-0.5 * dx * dx));
                        A::add(sgrad, o + 3, dg * (-dx * dy));
                        A::add(sgrad, o + 4, dg * (-0.5 * dy * dy));
                    }
                }
            }
        }
    }
}
