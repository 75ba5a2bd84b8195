//! Front-to-back compositing per tile: colour, alpha and depth over a background.

use cubecl::prelude::*;

use super::*;

/// One 16×16 cube per tile and view (the grid's z is the view of the batch), one unit per
/// pixel; splats are staged through shared memory in batches of 256. View `v`'s images start
/// at pixel `v · width · height`.
#[cube(launch)]
#[allow(clippy::too_many_arguments, clippy::manual_div_ceil)]
pub fn rasterize(
    ranges: &Array<u32>,
    key_gid: &Array<u32>,
    proj: &Array<f32>,
    cams: &Array<f32>,
    out_color: &mut Array<f32>,
    out_alpha: &mut Array<f32>,
    out_depth: &mut Array<f32>,
    out_final_t: &mut Array<f32>,
    out_last: &mut Array<u32>,
    width: u32,
    height: u32,
    tiles_x: u32,
    ntiles: u32,
) {
    let view = CUBE_POS_Z;
    let px = CUBE_POS_X * TILE + UNIT_POS_X;
    let py = CUBE_POS_Y * TILE + UNIT_POS_Y;
    let inside = px < width && py < height;
    let tile = view * ntiles + CUBE_POS_Y * tiles_x + CUBE_POS_X;
    let bg = view as usize * CAM + CAM_BACKGROUND;
    let start = ranges[(tile * 2) as usize];
    let end = ranges[(tile * 2 + 1) as usize];
    let mut stage = SharedMemory::<f32>::new(256usize * 10usize);
    let fx = f32::cast_from(px) + 0.5;
    let fy = f32::cast_from(py) + 0.5;
    let mut tr = 1.0f32;
    let mut r = 0.0f32;
    let mut g = 0.0f32;
    let mut b = 0.0f32;
    let mut d = 0.0f32;
    let mut last = 0u32;
    let mut done = !inside;
    let total = end - start;
    let batches = (total + 255) / 256;
    for batch in 0..batches {
        sync_cube();
        let idx = start + batch * 256 + UNIT_POS;
        if idx < end {
            let gid = key_gid[idx as usize] as usize;
            for c in 0..10usize {
                stage[UNIT_POS as usize * 10 + c] = proj[gid * PROJ + c];
            }
        }
        sync_cube();
        let mut cnt = total - batch * 256;
        if cnt > 256 {
            cnt = 256;
        }
        for jj in 0..cnt {
            if !done {
                let base = jj as usize * 10;
                let dx = fx - stage[base];
                let dy = fy - stage[base + 1];
                let power = -0.5 * (stage[base + 2] * dx * dx + stage[base + 4] * dy * dy)
                    - stage[base + 3] * dx * dy;
                if power <= 0.0 {
                    let mut alpha = stage[base + 8] * power.exp();
                    if alpha > ALPHA_MAX as f32 {
                        alpha = ALPHA_MAX as f32;
                    }
                    if alpha >= ALPHA_MIN as f32 {
                        let next = tr * (1.0 - alpha);
                        if next < T_MIN as f32 {
                            done = true;
                        } else {
                            let w = alpha * tr;
                            r += w * stage[base + 5];
                            g += w * stage[base + 6];
                            b += w * stage[base + 7];
                            d += w * stage[base + 9];
                            tr = next;
                            last = batch * 256 + jj + 1;
                        }
                    }
                }
            }
        }
    }
    if inside {
        let pix = (view * width * height + py * width + px) as usize;
        out_color[pix * 3] = r + tr * cams[bg];
        out_color[pix * 3 + 1] = g + tr * cams[bg + 1];
        out_color[pix * 3 + 2] = b + tr * cams[bg + 2];
        out_alpha[pix] = 1.0 - tr;
        out_depth[pix] = d;
        out_final_t[pix] = tr;
        out_last[pix] = last;
    }
}
