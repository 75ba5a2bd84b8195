//! Template retrieval: the detection's crop at each in-plane angle (templates keep the object's
//! z up, test views do not) is described, and the engine's cosine top-k over the bank votes for
//! the templates whose patches it matches best.

use std::collections::BTreeMap;

use super::{CoarseConfig, Detection};
use x0_kernels::engine::{Engine, SearchIndex};
use x0_kernels::features::DenseDescriptors;
use x0_onboard::bank::{CropFrame, FeatureBank, FeatureExtractor, Image};
use x0_onboard::features::Extractor;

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

/// A detection's crops at the coarse stage's in-plane angles, described as its bank's crops
/// are (at its stride, through its PCA).
pub struct DescribedCrops {
    frames: Vec<CropFrame>,
    desc: Vec<DenseDescriptors>,
}

/// The detection's crops at the coarse stage's in-plane angles, at the templates' `size` (the
/// one at 0 is the upright square crop).
fn sample_crops(det: &Detection, size: u32, cfg: &CoarseConfig) -> Vec<Sampled> {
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
                let (rgb, mask, _) = det.square_crop(size, cfg.crop_fill);
                (rgb, mask)
            } else {
                frame.sample(det.rgb, det.mask, det.width, det.height)
            };
            Sampled { frame, rgb, mask }
        })
        .collect()
}

/// The in-plane crops of several detections, each against its object's bank, described
/// together: those of one template size and stride go through the extractor in one call (a
/// batching extractor fills its forward passes across detections), then each is projected
/// with its own bank's PCA.
pub fn describe_crops(
    extractor: &Extractor,
    items: &[(Detection, &FeatureBank)],
    cfg: &CoarseConfig,
) -> Result<Vec<DescribedCrops>, String> {
    let sampled: Vec<Vec<Sampled>> = items
        .iter()
        .map(|(det, bank)| sample_crops(det, bank.template_size, cfg))
        .collect();
    let mut groups: BTreeMap<(u32, u32), Vec<usize>> = BTreeMap::new();
    for (i, (_, bank)) in items.iter().enumerate() {
        groups
            .entry((bank.template_size, bank.stride))
            .or_default()
            .push(i);
    }
    let mut described: Vec<Option<Vec<DenseDescriptors>>> = items.iter().map(|_| None).collect();
    for ((size, stride), members) in groups {
        let crops: Vec<&Sampled> = members.iter().flat_map(|&i| &sampled[i]).collect();
        let images: Vec<Image> = crops
            .iter()
            .map(|s| Image {
                width: size,
                height: size,
                rgb: &s.rgb,
            })
            .collect();
        let masks: Vec<&[bool]> = crops.iter().map(|s| s.mask.as_slice()).collect();
        let mut all = extractor
            .at_stride(stride)
            .describe_many(&images, &masks)
            .map_err(|e| e.to_string())?
            .into_iter();
        for i in members {
            let own: Vec<DenseDescriptors> = all.by_ref().take(sampled[i].len()).collect();
            described[i] = Some(extractor.for_bank(items[i].1).projected(own));
        }
    }
    Ok(sampled
        .into_iter()
        .zip(described)
        .map(|(s, d)| DescribedCrops {
            frames: s.into_iter().map(|s| s.frame).collect(),
            desc: d.expect("every detection is in one group"),
        })
        .collect())
}

/// The in-plane crops and the template votes; `None` when the upright crop has too few valid
/// patches to say anything.
pub(super) fn retrieve(
    engine: &Engine,
    (bank, index): (&FeatureBank, &SearchIndex),
    described: &DescribedCrops,
    cfg: &CoarseConfig,
) -> Result<Option<Retrieval>, String> {
    let mut crops = Vec::with_capacity(described.desc.len());
    let mut votes: Vec<Vote> = Vec::new();
    let mut novelty = f64::NAN;
    for (a, (frame, d)) in described.frames.iter().zip(&described.desc).enumerate() {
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

#[cfg(test)]
mod tests {
    use super::*;
    use x0_onboard::features::{FeatureSpec, Features};
    use x0_onboard::pca::Pca;

    fn bank(template_size: u32, pca: Option<Pca>) -> FeatureBank {
        let dim = pca.as_ref().map_or(32, Pca::k);
        crate::testutil::bare_bank(template_size, dim, pca)
    }

    /// A textured 160 × 120 image with two objects' masks (boxes).
    fn image() -> (Vec<u8>, [Vec<bool>; 2]) {
        let (w, h) = (160usize, 120usize);
        let rgb = (0..w * h * 3)
            .map(|i| (128.0 + 100.0 * ((i % 977) as f32 * 0.37).sin()) as u8)
            .collect();
        let boxed = |x0: usize, y0: usize, s: usize| {
            (0..w * h)
                .map(|i| (x0..x0 + s).contains(&(i % w)) && (y0..y0 + s).contains(&(i / w)))
                .collect()
        };
        (rgb, [boxed(20, 30, 50), boxed(90, 40, 40)])
    }

    /// The crops of an image's detections described in one call are those each gets alone
    /// (batching changes no descriptor), at each bank's size, through each bank's own PCA.
    #[test]
    fn crops_described_together_are_those_described_one_by_one() {
        let engine = Engine::cpu("test");
        let weights = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../dino/tests/fixtures/tiny/hf/model.safetensors"
        );
        let spec = FeatureSpec {
            features: Features::Dinov2,
            weights: Some(weights.into()),
            ..Default::default()
        };
        let ex = Extractor::open(&spec, &engine).unwrap();
        let mut rng = x0_core::rng::Rng::new(3);
        let rows: Vec<f32> = (0..64 * 32).map(|_| rng.normal() as f32).collect();
        let pca = Pca::fit(&rows, 32, 6).unwrap();
        let (rgb, masks) = image();
        let det = |m: usize, bbox| Detection {
            rgb: &rgb,
            width: 160,
            height: 120,
            k: [200.0, 0.0, 80.0, 0.0, 200.0, 60.0, 0.0, 0.0, 1.0],
            mask: &masks[m],
            bbox,
            depth: None,
        };
        let banks = [bank(56, None), bank(56, Some(pca.clone())), bank(70, None)];
        let items = [
            (det(0, [20.0, 30.0, 50.0, 50.0]), &banks[0]),
            (det(0, [20.0, 30.0, 50.0, 50.0]), &banks[1]),
            (det(1, [90.0, 40.0, 40.0, 40.0]), &banks[2]),
        ];
        let cfg = CoarseConfig::default();
        let together = describe_crops(&ex, &items, &cfg).unwrap();
        assert_eq!(together.len(), 3);
        for (i, t) in together.iter().enumerate() {
            let alone = describe_crops(&ex, &items[i..=i], &cfg).unwrap().remove(0);
            assert_eq!(t.desc.len(), cfg.in_plane_steps);
            for (a, b) in t.desc.iter().zip(&alone.desc) {
                assert_eq!((a.grid_w, a.valid.clone()), (b.grid_w, b.valid.clone()));
                let diff = a.desc.iter().zip(&b.desc).map(|(x, y)| (x - y).abs());
                assert!(diff.fold(0f32, f32::max) < 1e-5, "detection {i}");
            }
        }
        // 56 px: 4 × 4 patches, 32 wide, or 6 through the PCA; 70 px: 5 × 5.
        assert_eq!(together[0].desc[0].desc.len(), 16 * 32);
        assert_eq!(together[1].desc[0].desc.len(), 16 * 6);
        assert_eq!(together[2].desc[0].desc.len(), 25 * 32);
        for (full, reduced) in together[0].desc.iter().zip(&together[1].desc) {
            assert_eq!(&pca.project(full), reduced);
        }
        assert!(together[0].desc[0].valid.iter().any(|v| *v));
    }
}
