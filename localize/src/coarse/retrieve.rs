//! Template retrieval: the detection's crop at each in-plane angle (templates keep the object's
//! z up, test views do not) is described, and the engine's cosine top-k over the bank votes for
//! the templates whose patches it matches best.

use super::{CoarseConfig, Detection};
use x0_kernels::engine::{Engine, SearchIndex};
use x0_onboard::bank::{CropFrame, FeatureBank, FeatureExtractor, Image};

/// The crop at one in-plane angle: its valid patches' descriptors and the image pixel of each
/// patch centre.
pub(super) struct InPlaneCrop {
    /// `dim` floats per valid patch (empty when fewer than 4 patches were valid).
    pub queries: Vec<f32>,
    /// The image pixel of each valid patch's centre.
    pub q_px: Vec<[f64; 2]>,
    /// The descriptor grid's stride (crop pixels).
    pub stride: u32,
}

/// A vote for one template seen at one in-plane angle.
#[derive(Clone, Copy, Debug)]
pub(super) struct Vote {
    /// Summed cosine similarity of the crop's patches whose top-k hit the template.
    pub score: f64,
    /// Index into [`Retrieval::crops`] (the in-plane angle).
    pub angle: usize,
    /// Index into the bank's templates.
    pub template: usize,
}

/// What retrieval found for one detection.
pub(super) struct Retrieval {
    /// One per in-plane angle, `angle = TAU · i / in_plane_steps`.
    pub crops: Vec<InPlaneCrop>,
    /// The best votes, best first (at most `top_templates`).
    pub votes: Vec<Vote>,
    /// Mean NLL of the upright crop's descriptors under the bank's mixture (novelty S).
    pub novelty: f64,
}

/// One in-plane crop of a detection, resampled to the template size.
struct Sampled {
    frame: CropFrame,
    rgb: Vec<f32>,
    mask: Vec<bool>,
}

/// The detection's crops at the coarse stage's in-plane angles (`upright`: the one at 0,
/// already sampled).
fn sample_crops(
    det: &Detection,
    size: u32,
    cfg: &CoarseConfig,
    upright: (&[f32], &[bool]),
) -> Vec<Sampled> {
    let steps = cfg.in_plane_steps.max(1);
    (0..steps)
        .map(|a| {
            let frame = CropFrame::around(
                det.bbox,
                size,
                cfg.crop_fill,
                std::f64::consts::TAU * a as f64 / steps as f64,
            );
            let (rgb, mask) = if a == 0 {
                (upright.0.to_vec(), upright.1.to_vec())
            } else {
                frame.sample(det.rgb, det.mask, det.width, det.height)
            };
            Sampled { frame, rgb, mask }
        })
        .collect()
}

/// The in-plane crops and the template votes; `None` when the upright crop has too few valid
/// patches to say anything.
pub(super) fn retrieve(
    engine: &Engine,
    (bank, index): (&FeatureBank, &SearchIndex),
    extractor: &dyn FeatureExtractor,
    det: &Detection,
    cfg: &CoarseConfig,
    upright: (&[f32], &[bool]),
) -> Result<Option<Retrieval>, String> {
    let steps = cfg.in_plane_steps.max(1);
    let mut crops = Vec::with_capacity(steps);
    let mut votes: Vec<Vote> = Vec::new();
    let mut novelty = f64::NAN;
    // Every in-plane crop sampled first, then described together (a batching extractor
    // sends them through its network in one pass).
    let sampled = sample_crops(det, bank.template_size, cfg, upright);
    let images: Vec<Image> = sampled
        .iter()
        .map(|s| Image {
            width: bank.template_size,
            height: bank.template_size,
            rgb: &s.rgb,
        })
        .collect();
    let masks: Vec<&[bool]> = sampled.iter().map(|s| s.mask.as_slice()).collect();
    let described = extractor
        .describe_many(&images, &masks)
        .map_err(|e| e.to_string())?;
    for (a, (Sampled { frame, .. }, d)) in sampled.iter().zip(described).enumerate() {
        let q_idx: Vec<usize> = (0..d.valid.len()).filter(|&i| d.valid[i]).collect();
        if q_idx.len() < 4 {
            crops.push(InPlaneCrop {
                queries: vec![],
                q_px: vec![],
                stride: d.stride,
            });
            continue;
        }
        let dim = bank.dim;
        let queries: Vec<f32> = q_idx
            .iter()
            .flat_map(|&i| d.desc[i * dim..(i + 1) * dim].iter().copied())
            .collect();
        if a == 0 {
            novelty = bank.gmm.mean_nll(&queries);
        }
        let q_px: Vec<[f64; 2]> = q_idx
            .iter()
            .map(|&i| {
                let (u, v) = d.centre(i);
                frame.to_image(u, v)
            })
            .collect();
        let per_template = template_votes(engine, (bank, index), &queries, q_idx.len(), cfg)?;
        votes.extend(
            per_template
                .iter()
                .enumerate()
                .map(|(template, &score)| Vote {
                    score,
                    angle: a,
                    template,
                }),
        );
        crops.push(InPlaneCrop {
            queries,
            q_px,
            stride: d.stride,
        });
    }
    if !novelty.is_finite() {
        return Ok(None);
    }
    votes.sort_by(|x, y| y.score.total_cmp(&x.score));
    votes.truncate(cfg.top_templates.max(1));
    Ok(Some(Retrieval {
        crops,
        votes,
        novelty,
    }))
}

/// Each template's vote from `nq` query descriptors: the sum, over the queries, of the best
/// non-negative similarity among the query's top-k bank patches that belong to the template.
fn template_votes(
    engine: &Engine,
    (bank, index): (&FeatureBank, &SearchIndex),
    queries: &[f32],
    nq: usize,
    cfg: &CoarseConfig,
) -> Result<Vec<f64>, String> {
    let nt = bank.templates.len();
    let k = cfg.vote_k.clamp(1, 64).min(bank.len());
    let top = engine
        .search(index, queries, k)
        .map_err(|e| e.to_string())?;
    let mut v = vec![0f64; nt];
    for q in 0..nq {
        let mut seen = vec![false; nt];
        for j in 0..k {
            let (b, s) = (
                top.indices[q * k + j] as usize,
                top.scores[q * k + j] as f64,
            );
            let t = bank.template_of[b] as usize;
            if !seen[t] {
                seen[t] = true;
                v[t] += s.max(0.0);
            }
        }
    }
    Ok(v)
}
