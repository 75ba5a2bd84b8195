//! Exact cosine-similarity top-k: queries × bank, for banks up to millions of vectors.
//!
//! GPU: rows are L2-normalised on the device, then for each bank chunk (sized to the binding
//! limit) a tiled kernel computes the similarity block and a second kernel keeps the top `k`
//! of each segment of 1024 columns per query; the host merges the few segment winners.
//! CPU reference: the same blocks through `matrixmultiply`'s SGEMM, bank chunks in parallel.

use cubecl::prelude::*;
use cubecl::server::Handle;
use rayon::prelude::*;

use crate::gpu::{Gpu, GpuError, arg};
use crate::splat::gpu::{grid, linear_id};

/// Largest `k` the GPU kernel keeps per segment.
pub const K_MAX: usize = 64;
const SEGMENT: usize = 1024;

/// Top-k result: for query `q`, `scores[q*k..(q+1)*k]` descending, `indices` likewise.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TopK {
    pub k: usize,
    pub scores: Vec<f32>,
    pub indices: Vec<u32>,
}

#[derive(Debug, thiserror::Error)]
pub enum RetrievalError {
    #[error("dimension {d} does not divide the {what} buffer of {len} floats")]
    Shape {
        what: &'static str,
        d: usize,
        len: usize,
    },
    #[error("k = {k} is out of range 1..={max}")]
    K { k: usize, max: usize },
    #[error(transparent)]
    Gpu(#[from] GpuError),
    #[error("the search index was made on another engine than the one searching it")]
    OtherEngine,
}

fn check(
    queries: &[f32],
    bank: &[f32],
    d: usize,
    k: usize,
) -> Result<(usize, usize), RetrievalError> {
    if d == 0 || !queries.len().is_multiple_of(d) {
        return Err(RetrievalError::Shape {
            what: "query",
            d,
            len: queries.len(),
        });
    }
    if !bank.len().is_multiple_of(d) {
        return Err(RetrievalError::Shape {
            what: "bank",
            d,
            len: bank.len(),
        });
    }
    if k == 0 || k > K_MAX {
        return Err(RetrievalError::K { k, max: K_MAX });
    }
    Ok((queries.len() / d, bank.len() / d))
}

/// L2-normalises each row of `x` (rows of `d`); zero rows stay zero.
pub fn normalize_rows(x: &mut [f32], d: usize) {
    x.par_chunks_mut(d).for_each(|r| {
        let n = r.iter().map(|v| v * v).sum::<f32>().sqrt();
        if n > 0.0 {
            r.iter_mut().for_each(|v| *v /= n);
        }
    });
}

/// Keeps the best `k` (score desc, index asc) in `best`.
fn push(best: &mut Vec<(f32, u32)>, k: usize, s: f32, i: u32) {
    if best.len() == k {
        let w = best[k - 1];
        if s < w.0 || (s == w.0 && i > w.1) {
            return;
        }
        best.pop();
    }
    let pos = best
        .iter()
        .position(|b| s > b.0 || (s == b.0 && i < b.1))
        .unwrap_or(best.len());
    best.insert(pos, (s, i));
}

fn finish(per_query: Vec<Vec<(f32, u32)>>, k: usize) -> TopK {
    let mut out = TopK {
        k,
        scores: Vec::with_capacity(per_query.len() * k),
        indices: Vec::with_capacity(per_query.len() * k),
    };
    for best in per_query {
        for j in 0..k {
            let (s, i) = best
                .get(j)
                .copied()
                .unwrap_or((f32::NEG_INFINITY, u32::MAX));
            out.scores.push(s);
            out.indices.push(i);
        }
    }
    out
}

/// A bank normalised once for the CPU reference.
pub struct CpuBank {
    pub d: usize,
    pub rows: usize,
    data: Vec<f32>,
}

impl CpuBank {
    pub fn new(bank: &[f32], d: usize) -> Result<Self, RetrievalError> {
        if d == 0 || !bank.len().is_multiple_of(d) {
            return Err(RetrievalError::Shape {
                what: "bank",
                d,
                len: bank.len(),
            });
        }
        let mut data = bank.to_vec();
        normalize_rows(&mut data, d);
        Ok(CpuBank {
            d,
            rows: bank.len() / d,
            data,
        })
    }

    /// Exact top-k: SGEMM blocks of 2048 bank rows in parallel, a running top-k per query.
    pub fn search(&self, queries: &[f32], k: usize) -> Result<TopK, RetrievalError> {
        let d = self.d;
        let (nq, nb) = check(queries, &self.data, d, k)?;
        let mut q = queries.to_vec();
        normalize_rows(&mut q, d);
        const CHUNK: usize = 2048;
        let partial: Vec<Vec<Vec<(f32, u32)>>> = (0..nb.div_ceil(CHUNK))
            .into_par_iter()
            .map(|c| {
                let b0 = c * CHUNK;
                let rows = CHUNK.min(nb - b0);
                let b = &self.data[b0 * d..(b0 + rows) * d];
                let mut sims = vec![0.0f32; nq * rows];
                // SAFETY: the pointers and strides describe the row-major buffers above.
                unsafe {
                    matrixmultiply::sgemm(
                        nq,
                        d,
                        rows,
                        1.0,
                        q.as_ptr(),
                        d as isize,
                        1,
                        b.as_ptr(),
                        1,
                        d as isize,
                        0.0,
                        sims.as_mut_ptr(),
                        rows as isize,
                        1,
                    );
                }
                sims.chunks(rows.max(1))
                    .map(|row| {
                        let mut best: Vec<(f32, u32)> = Vec::with_capacity(k + 1);
                        for (j, &s) in row.iter().enumerate() {
                            push(&mut best, k, s, (b0 + j) as u32);
                        }
                        best
                    })
                    .collect()
            })
            .collect();
        let mut per_query = vec![Vec::with_capacity(k + 1); nq];
        for chunk in partial {
            for (qi, best) in chunk.into_iter().enumerate() {
                for (s, i) in best {
                    push(&mut per_query[qi], k, s, i);
                }
            }
        }
        Ok(finish(per_query, k))
    }
}

/// CPU reference: exact cosine top-k.
pub fn topk_cpu(queries: &[f32], bank: &[f32], d: usize, k: usize) -> Result<TopK, RetrievalError> {
    check(queries, bank, d, k)?;
    CpuBank::new(bank, d)?.search(queries, k)
}

#[cube(launch)]
pub fn normalize_rows_kernel(x: &mut Array<f32>, rows: u32, d: u32) {
    let r = linear_id();
    if r < rows as usize {
        let base = r * d as usize;
        let mut s = 0.0f32;
        for j in 0..d as usize {
            s += x[base + j] * x[base + j];
        }
        if s > 0.0 {
            let inv = 1.0 / s.sqrt();
            for j in 0..d as usize {
                x[base + j] *= inv;
            }
        }
    }
}

/// `sims[q, b] = ⟨queries[q], bank[b]⟩` for a 16×16 block per cube, staged through shared
/// memory 16 dimensions at a time.
#[cube(launch)]
#[allow(clippy::manual_div_ceil)] // plain arithmetic inside #[cube]
pub fn similarity_tile(
    queries: &Array<f32>,
    bank: &Array<f32>,
    sims: &mut Array<f32>,
    nq: u32,
    nb: u32,
    d: u32,
) {
    let mut sq = SharedMemory::<f32>::new(256usize);
    let mut sb = SharedMemory::<f32>::new(256usize);
    let tx = UNIT_POS_X;
    let ty = UNIT_POS_Y;
    let q = CUBE_POS_Y * 16 + ty;
    let b = CUBE_POS_X * 16 + tx;
    let qb = CUBE_POS_Y * 16 + tx;
    let mut acc = 0.0f32;
    let steps = (d + 15) / 16;
    for s in 0..steps {
        let j = s * 16 + ty;
        // queries tile: row q' = CUBE_POS_Y*16 + tx, column j; bank tile: row b, column j'
        let mut vq = 0.0f32;
        if qb < nq && j < d {
            vq = queries[(qb * d + j) as usize];
        }
        sq[(ty * 16 + tx) as usize] = vq;
        let jb = s * 16 + ty;
        let mut vb = 0.0f32;
        if b < nb && jb < d {
            vb = bank[(b * d + jb) as usize];
        }
        sb[(ty * 16 + tx) as usize] = vb;
        sync_cube();
        for t in 0..16u32 {
            acc += sq[(t * 16 + ty) as usize] * sb[(t * 16 + tx) as usize];
        }
        sync_cube();
    }
    if q < nq && b < nb {
        sims[(q as usize) * nb as usize + b as usize] = acc;
    }
}

/// One unit per (query, segment of 1024 columns): the segment's best `k` by insertion.
#[cube(launch)]
#[allow(clippy::too_many_arguments)]
pub fn topk_segments(
    sims: &Array<f32>,
    out_score: &mut Array<f32>,
    out_index: &mut Array<u32>,
    nq: u32,
    nb: u32,
    nseg: u32,
    base: u32,
    #[comptime] k: usize,
) {
    let id = linear_id() as u32;
    if id < nq * nseg {
        let q = id / nseg;
        let seg = id % nseg;
        let mut bs = Array::<f32>::new(k);
        let mut bi = Array::<u32>::new(k);
        for j in 0..k {
            bs[j] = f32::new(-3.0e38);
            bi[j] = u32::MAX;
        }
        let start = seg * SEGMENT as u32;
        let mut end = start + SEGMENT as u32;
        if end > nb {
            end = nb;
        }
        for c in start..end {
            let s = sims[q as usize * nb as usize + c as usize];
            if s > bs[k - 1] {
                // insertion: shift down from the end
                // `pos` must be a runtime variable (k is comptime).
                let mut pos = 0u32;
                pos += (k - 1) as u32;
                let mut moving = true;
                while moving {
                    if pos > 0 && s > bs[(pos - 1) as usize] {
                        bs[pos as usize] = bs[(pos - 1) as usize];
                        bi[pos as usize] = bi[(pos - 1) as usize];
                        pos -= 1;
                    } else {
                        moving = false;
                    }
                }
                bs[pos as usize] = s;
                bi[pos as usize] = base + c;
            }
        }
        let o = id as usize * k;
        for j in 0..k {
            out_score[o + j] = bs[j];
            out_index[o + j] = bi[j];
        }
    }
}

/// A bank resident on the device, normalised, in chunks that fit the binding limit.
pub struct DeviceBank {
    pub d: usize,
    pub rows: usize,
    pub chunks: Vec<(Handle, usize, usize)>,
}

impl DeviceBank {
    /// Uploads and normalises `bank` (rows of `d`), `chunk_rows` rows per chunk at most.
    pub fn upload<R: Runtime>(
        gpu: &Gpu<R>,
        bank: &[f32],
        d: usize,
        chunk_rows: usize,
    ) -> Result<Self, RetrievalError> {
        if d == 0 || !bank.len().is_multiple_of(d) {
            return Err(RetrievalError::Shape {
                what: "bank",
                d,
                len: bank.len(),
            });
        }
        let rows = bank.len() / d;
        let by_limit = (gpu.max_binding as usize / (d * 4)).max(1);
        let per = chunk_rows.min(by_limit).max(1);
        let mut chunks = Vec::new();
        let mut b0 = 0;
        while b0 < rows {
            let r = per.min(rows - b0);
            let h = gpu.upload_f32(&bank[b0 * d..(b0 + r) * d]);
            gpu.launched();
            normalize_rows_kernel::launch::<R>(
                &gpu.client,
                grid(r, 256),
                CubeDim::new_1d(256),
                arg(&h, r * d),
                r as u32,
                d as u32,
            );
            chunks.push((h, b0, r));
            b0 += r;
        }
        Ok(DeviceBank { d, rows, chunks })
    }

    /// Exact top-k of every query against the whole bank.
    pub fn search<R: Runtime>(
        &self,
        gpu: &Gpu<R>,
        queries: &[f32],
        k: usize,
    ) -> Result<TopK, RetrievalError> {
        let d = self.d;
        let (nq, _) = check(queries, &[], d, k)?;
        let mut per_query: Vec<Vec<(f32, u32)>> = vec![Vec::with_capacity(k + 1); nq];
        if nq == 0 {
            return Ok(finish(per_query, k));
        }
        // Query blocks so that one similarity block stays within the binding limit.
        let max_chunk = self.chunks.iter().map(|c| c.2).max().unwrap_or(1);
        let q_per = ((gpu.max_binding as usize / 4) / max_chunk).clamp(1, nq);
        for q0 in (0..nq).step_by(q_per) {
            let qn = q_per.min(nq - q0);
            let qh = gpu.upload_f32(&queries[q0 * d..(q0 + qn) * d]);
            gpu.launched();
            normalize_rows_kernel::launch::<R>(
                &gpu.client,
                grid(qn, 256),
                CubeDim::new_1d(256),
                arg(&qh, qn * d),
                qn as u32,
                d as u32,
            );
            let mut pending = Vec::new();
            for (bh, b0, rows) in &self.chunks {
                let sims = gpu.client.empty(qn * rows * 4);
                gpu.launched();
                similarity_tile::launch::<R>(
                    &gpu.client,
                    CubeCount::Static(rows.div_ceil(16) as u32, qn.div_ceil(16) as u32, 1),
                    CubeDim::new_2d(16, 16),
                    arg(&qh, qn * d),
                    arg(bh, rows * d),
                    arg(&sims, qn * rows),
                    qn as u32,
                    *rows as u32,
                    d as u32,
                );
                let nseg = rows.div_ceil(SEGMENT);
                let os = gpu.client.empty(qn * nseg * k * 4);
                let oi = gpu.client.empty(qn * nseg * k * 4);
                gpu.launched();
                topk_segments::launch::<R>(
                    &gpu.client,
                    grid(qn * nseg, 64),
                    CubeDim::new_1d(64),
                    arg(&sims, qn * rows),
                    arg(&os, qn * nseg * k),
                    arg(&oi, qn * nseg * k),
                    qn as u32,
                    *rows as u32,
                    nseg as u32,
                    *b0 as u32,
                    k,
                );
                pending.push((os, oi, nseg));
            }
            for (os, oi, nseg) in pending {
                let s = gpu.read_f32(&os, qn * nseg * k)?;
                let ix = gpu.read_u32(&oi, qn * nseg * k)?;
                for q in 0..qn {
                    for j in 0..nseg * k {
                        let at = q * nseg * k + j;
                        if ix[at] != u32::MAX {
                            push(&mut per_query[q0 + q], k, s[at], ix[at]);
                        }
                    }
                }
            }
        }
        Ok(finish(per_query, k))
    }
}

/// Uploads a bank and searches it once (tests and one-off calls).
pub fn topk_gpu<R: Runtime>(
    gpu: &Gpu<R>,
    queries: &[f32],
    bank: &[f32],
    d: usize,
    k: usize,
) -> Result<TopK, RetrievalError> {
    check(queries, bank, d, k)?;
    let b = DeviceBank::upload(gpu, bank, d, 1 << 16)?;
    b.search(gpu, queries, k)
}
