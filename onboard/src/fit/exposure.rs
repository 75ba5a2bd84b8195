//! Per-view exposure: a gain per colour channel for every training view, learnt with the
//! model.
//!
//! Onboarding images are taken with automatic exposure and white balance: the same surface
//! is brighter in one frame than in the next, and bluer or redder. A static model cannot
//! reproduce that, so without a correction the fit spends its view-dependent colour (the SH
//! bands) and its splats on imitating each frame's exposure, and renders the blotches of
//! that compromise in every other view (a plain white face then looks mottled). With
//! [`ExposureMode::PerView`] (opt-in: see there), each training view's render is scaled by its own gain before
//! the loss — the object's light only, the background it is composited on stays as it is —
//! and the gains are learnt by Adam alongside the Gaussians. Their log mean over the
//! training views is held at zero, so the model itself renders the views' average exposure;
//! held-out views are rendered without a gain.

use serde::{Deserialize, Serialize};

/// Whether the fit learns an exposure per training view.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum ExposureMode {
    /// Every view is taken at the same exposure (a render is compared as it is).
    #[default]
    Off,
    /// A gain per colour channel for each training view (automatic exposure and white
    /// balance). Not the default: where the light moves with the camera (a ring light, or
    /// `x0 synth`'s), the gains also take up the shading that changes with the view, and
    /// the model fits held-out views worse.
    PerView,
}

/// Adam's step on a log gain.
const LR: f32 = 1e-2;

/// The training views' log gains with their Adam moments.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Exposures {
    /// Per training view, the natural log of its gain per channel.
    pub log_gain: Vec<[f32; 3]>,
    /// Adam's first and second moments per view.
    m: Vec<[f32; 3]>,
    v: Vec<[f32; 3]>,
    /// Adam steps taken per view (a view is updated only when it is drawn).
    steps: Vec<u32>,
}

impl Exposures {
    /// Unit gains for `views` training views.
    pub fn new(views: usize) -> Self {
        Exposures {
            log_gain: vec![[0.0; 3]; views],
            m: vec![[0.0; 3]; views],
            v: vec![[0.0; 3]; views],
            steps: vec![0; views],
        }
    }

    /// The gain of view `i`.
    pub fn gain(&self, i: usize) -> [f32; 3] {
        self.log_gain[i].map(f32::exp)
    }

    /// Whether the state describes `views` views.
    pub fn fits(&self, views: usize) -> bool {
        [
            self.log_gain.len(),
            self.m.len(),
            self.v.len(),
            self.steps.len(),
        ]
        .iter()
        .all(|&n| n == views)
    }

    /// One Adam step on view `i`'s log gain from the loss's gradient with respect to it,
    /// then the log mean over all views moved back to zero.
    pub fn update(&mut self, i: usize, grad: [f32; 3]) {
        self.steps[i] += 1;
        super::adam_step(
            &mut self.log_gain[i],
            &grad,
            &mut self.m[i],
            &mut self.v[i],
            self.steps[i],
            |_| LR,
        );
        let n = self.log_gain.len() as f32;
        for c in 0..3 {
            let mean = self.log_gain.iter().map(|l| l[c]).sum::<f32>() / n;
            for l in &mut self.log_gain {
                l[c] -= mean;
            }
        }
    }
}

/// A render seen at exposure `gain`: the object's light (`color − (1 − alpha)·bg`) scaled
/// per channel, the background left as it is. Interleaved RGB.
pub fn apply(color: &[f32], alpha: &[f32], bg: [f32; 3], gain: [f32; 3]) -> Vec<f32> {
    let mut out = color.to_vec();
    for (i, a) in alpha.iter().enumerate() {
        for c in 0..3 {
            let back = (1.0 - a) * bg[c];
            out[i * 3 + c] = gain[c] * (color[i * 3 + c] - back) + back;
        }
    }
    out
}

/// The gradients of a loss through [`apply`]: from `d_out` (the loss's gradient with respect
/// to the gained render) to the render's colour and alpha (added into `d_alpha`), and to
/// the log gain.
pub fn backward(
    color: &[f32],
    alpha: &[f32],
    bg: [f32; 3],
    gain: [f32; 3],
    d_out: &[f32],
    d_alpha: &mut [f32],
) -> (Vec<f32>, [f32; 3]) {
    let mut d_color = vec![0.0; color.len()];
    let mut d_log_gain = [0.0f64; 3];
    for (i, a) in alpha.iter().enumerate() {
        for c in 0..3 {
            let j = i * 3 + c;
            let back = (1.0 - a) * bg[c];
            d_color[j] = gain[c] * d_out[j];
            // out = g·color + (1 − g)·(1 − a)·bg
            d_alpha[i] -= (1.0 - gain[c]) * bg[c] * d_out[j];
            d_log_gain[c] += (d_out[j] * gain[c] * (color[j] - back)) as f64;
        }
    }
    (d_color, d_log_gain.map(|g| g as f32))
}

/// The gain per channel that brings `render` closest (least squares) to `target` over the
/// pixels where either has light (both on black): how far a held-out view's exposure is
/// from the model's.
pub fn best_gain(render: &[f32], target: &[f32]) -> [f32; 3] {
    let mut num = [0.0f64; 3];
    let mut den = [0.0f64; 3];
    for (r, t) in render.chunks_exact(3).zip(target.chunks_exact(3)) {
        for c in 0..3 {
            num[c] += (r[c] * t[c]) as f64;
            den[c] += (r[c] * r[c]) as f64;
        }
    }
    std::array::from_fn(|c| {
        if den[c] > 0.0 {
            (num[c] / den[c]) as f32
        } else {
            1.0
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A loss's gradients through `apply` match finite differences, for colour, alpha and
    /// the log gain.
    #[test]
    fn the_gain_backward_matches_finite_differences() {
        let color = vec![0.2, 0.5, 0.7, 0.9, 0.1, 0.4];
        let alpha = vec![0.6, 0.3];
        let bg = [0.3, 0.8, 0.1];
        let log_gain = [0.2f32, -0.3, 0.1];
        let w = [0.7, -1.1, 0.4, 0.9, 0.3, -0.5];
        let loss = |color: &[f32], alpha: &[f32], lg: [f32; 3]| -> f64 {
            let out = apply(color, alpha, bg, lg.map(f32::exp));
            out.iter().zip(&w).map(|(o, w)| (o * w) as f64).sum()
        };
        let mut d_alpha = vec![0.0; 2];
        let (d_color, d_lg) =
            backward(&color, &alpha, bg, log_gain.map(f32::exp), &w, &mut d_alpha);
        check("colour", &d_color, |j, h| {
            let mut c = color.clone();
            c[j] += h;
            loss(&c, &alpha, log_gain)
        });
        check("alpha", &d_alpha, |i, h| {
            let mut a = alpha.clone();
            a[i] += h;
            loss(&color, &a, log_gain)
        });
        check("log gain", &d_lg, |c, h| {
            let mut g = log_gain;
            g[c] += h;
            loss(&color, &alpha, g)
        });
    }

    /// Each of `analytic` against the central difference of `loss(element, step)`.
    fn check(name: &str, analytic: &[f32], loss: impl Fn(usize, f32) -> f64) {
        let h = 1e-3f32;
        for (j, &d) in analytic.iter().enumerate() {
            let fd = (loss(j, h) - loss(j, -h)) / (2.0 * h as f64);
            assert!((fd - d as f64).abs() < 1e-3, "{name} {j}: {fd} vs {d}");
        }
    }

    /// The gains keep a log mean of zero, and a view whose image is brighter than its render
    /// learns a gain above one.
    #[test]
    fn a_brighter_view_learns_a_larger_gain_and_the_mean_stays_one() {
        let mut e = Exposures::new(3);
        for _ in 0..50 {
            // A loss that falls as view 0's gain rises.
            e.update(0, [-1.0, -1.0, -1.0]);
        }
        assert!(e.gain(0)[0] > 1.2, "{:?}", e.gain(0));
        for c in 0..3 {
            let mean: f32 = e.log_gain.iter().map(|l| l[c]).sum::<f32>() / 3.0;
            assert!(mean.abs() < 1e-6);
        }
        assert!(e.fits(3) && !e.fits(4));
    }

    /// A plain grey sphere seen at a known exposure per view: the fit's learnt gains follow
    /// them (relative to their mean, which is the model's), channel by channel.
    #[test]
    fn a_fit_learns_each_views_exposure() {
        use crate::fit::{FitConfig, fit};
        let applied = |a: usize| -> [f64; 3] {
            let a = a as f64;
            [
                0.18 * a.sin(),
                0.15 * (1.3 * a).cos(),
                -0.12 * (0.7 * a).sin(),
            ]
        };
        let mut views = crate::hull::tests::sphere_views();
        for (a, v) in views.iter_mut().enumerate() {
            let lg = applied(a);
            for (i, px) in v.rgb.iter_mut().enumerate() {
                *px = (150.0 * lg[i % 3].exp()).round() as u8;
            }
        }
        let cfg = FitConfig {
            exposure: ExposureMode::PerView,
            iterations: 400,
            sh_degree: 0,
            hull_resolution: 20,
            densify_from: 1000,
            ..FitConfig::default()
        };
        let h = crate::hull::carve(&views, cfg.hull_resolution);
        let init = crate::hull::init_gaussians(&h, cfg.sh_degree);
        let engine = x0_kernels::engine::Engine::cpu("test");
        let fitted = fit(
            &engine,
            &views,
            init.clone(),
            h.half,
            &cfg,
            &mut |_| true,
            None,
        )
        .unwrap();
        let train: Vec<usize> = (0..views.len()).filter(|&i| i % 8 != 4).collect();
        let gains = &fitted.report.train_gains;
        assert_eq!(gains.len(), train.len());
        for c in 0..3 {
            let mean: f64 = train.iter().map(|&a| applied(a)[c]).sum::<f64>() / train.len() as f64;
            for (g, &a) in gains.iter().zip(&train) {
                let (learnt, want) = ((g[c] as f64).ln(), applied(a)[c] - mean);
                assert!(
                    (learnt - want).abs() < 0.05,
                    "view {a} channel {c}: log gain {learnt:.3}, applied {want:.3}"
                );
            }
        }
        let off = FitConfig {
            exposure: ExposureMode::Off,
            ..cfg
        };
        let plain = fit(&engine, &views, init, h.half, &off, &mut |_| true, None).unwrap();
        assert!(plain.report.train_gains.is_empty());
    }

    #[test]
    fn the_best_gain_undoes_a_scaled_exposure() {
        let render = vec![0.1, 0.2, 0.3, 0.5, 0.4, 0.0];
        let target: Vec<f32> = (render.chunks(3))
            .flat_map(|p| [p[0] * 1.3, p[1] * 0.8, p[2]])
            .collect();
        let g = best_gain(&render, &target);
        assert!(
            (g[0] - 1.3).abs() < 1e-5 && (g[1] - 0.8).abs() < 1e-5 && (g[2] - 1.0).abs() < 1e-5
        );
    }
}
