//! The fit's checkpoints: its whole state ([`FitState`]: the Gaussians, Adam's moments, the
//! density statistics, the PRNG, the curve) sealed with the fingerprint of its inputs (the
//! fit's configuration and every view: intrinsics, pose, pixels, mask), as
//! `fit-ITERATION.x0ck` in the attempt's checkpoint folder.
//!
//! The payload: a little-endian `u64` length, a JSON header ([`Meta`]) and then the f32
//! arrays in [`FitState`]'s order, each as long as the header's counts say.

use serde::{Deserialize, Serialize};
use x0_core::checkpoint::{Checkpoints, Fingerprint};
use x0_kernels::optim::DensifyStats;
use x0_kernels::splat::{Gaussians, SplitMix, sh_coeffs};

use super::{CurvePoint, Exposures, FitConfig, FitState, Optim};
use crate::hull::View;

/// Where a fit keeps its checkpoints, and where it says what it resumed from.
pub struct Resume<'a> {
    pub store: &'a Checkpoints,
    /// One line for the job's log.
    pub log: &'a dyn Fn(&str),
}

const PREFIX: &str = "fit-";

/// The fit's inputs: its configuration (but the checkpoint interval) and every view.
pub(super) fn fingerprint(cfg: &FitConfig, views: &[View]) -> Fingerprint {
    let cfg = FitConfig {
        checkpoint_every: 0,
        ..cfg.clone()
    };
    let json = serde_json::to_vec(&cfg).expect("a config serialises");
    let mut parts: Vec<Vec<u8>> = vec![b"x0 fit state v2".to_vec(), json];
    for v in views {
        let mut head = Vec::new();
        for x in v.k.iter().chain(v.pose.r.iter().flatten()).chain(&v.pose.t) {
            head.extend_from_slice(&x.to_le_bytes());
        }
        head.extend_from_slice(&v.width.to_le_bytes());
        head.extend_from_slice(&v.height.to_le_bytes());
        parts.push(head);
        parts.push(v.rgb.clone());
        parts.push(v.mask.iter().map(|&m| m as u8).collect());
    }
    let refs: Vec<&[u8]> = parts.iter().map(Vec::as_slice).collect();
    Fingerprint::of(&refs)
}

/// The scalars of the state and the arrays' counts.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Meta {
    iteration: usize,
    gaussians: usize,
    gaussians_initial: usize,
    sh_degree: u32,
    rng: u64,
    adam_t: u32,
    curve: Vec<CurvePoint>,
    loss_acc: f64,
    psnr_acc: f64,
    acc_n: usize,
    exposures: Exposures,
}

/// Save `st` (best effort: a failed write is logged, the fit goes on).
pub(super) fn save(r: &Resume, fp: &Fingerprint, st: &FitState) {
    let name = format!("{PREFIX}{:08}.x0ck", st.iteration);
    match r.store.write(&name, fp, &encode(st)) {
        Ok(()) => r.store.prune(PREFIX, &name),
        Err(e) => (r.log)(&format!(
            "could not save the fit's checkpoint {name} in {}: {e}",
            r.store.own_dir().display()
        )),
    }
}

/// The newest checkpoint of these inputs that reads back whole, if any; refused ones are
/// named in the log.
pub(super) fn newest(r: &Resume, fp: &Fingerprint, iterations: usize) -> Option<FitState> {
    for (name, path) in r.store.list(PREFIX) {
        let decoded = x0_core::checkpoint::read(&path, fp)
            .and_then(|b| decode(&b))
            .and_then(|st| st.gaussians.check().map(|()| st));
        match decoded {
            Ok(st) if st.iteration <= iterations => {
                (r.log)(&format!(
                    "resuming the fit at iteration {} of {iterations} from {}",
                    st.iteration,
                    path.display()
                ));
                return Some(st);
            }
            Ok(st) => (r.log)(&format!(
                "checkpoint {name} is past the fit's end ({} > {iterations}); not used",
                st.iteration
            )),
            Err(e) => (r.log)(&format!("checkpoint {} not used: {e}", path.display())),
        }
    }
    None
}

fn encode(st: &FitState) -> Vec<u8> {
    let g = &st.gaussians;
    let meta = Meta {
        iteration: st.iteration,
        gaussians: g.len(),
        gaussians_initial: st.gaussians_initial,
        sh_degree: g.sh_degree,
        rng: st.rng.0,
        adam_t: st.adam_t,
        curve: st.curve.clone(),
        loss_acc: st.loss_acc,
        psnr_acc: st.psnr_acc,
        acc_n: st.acc_n,
        exposures: st.exposures.clone(),
    };
    let json = serde_json::to_vec(&meta).expect("the header serialises");
    let mut out = (json.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&json);
    let o = &st.optim;
    let s = &st.stats;
    let arrays: [&[f32]; 18] = [
        g.means.as_flattened(),
        g.log_scales.as_flattened(),
        g.quats.as_flattened(),
        &g.opacity_logits,
        &g.sh,
        &o.means.0,
        &o.means.1,
        &o.scales.0,
        &o.scales.1,
        &o.quats.0,
        &o.quats.1,
        &o.opacity.0,
        &o.opacity.1,
        &o.sh.0,
        &o.sh.1,
        &s.grad_sum,
        &s.views,
        &s.max_radius,
    ];
    for a in arrays {
        for x in a {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
    out
}

/// Floats per Gaussian of each array, in [`encode`]'s order.
fn widths(k: usize) -> [usize; 18] {
    [
        3,
        3,
        4,
        1,
        3 * k,
        3,
        3,
        3,
        3,
        4,
        4,
        1,
        1,
        3 * k,
        3 * k,
        1,
        1,
        1,
    ]
}

fn decode(bytes: &[u8]) -> Result<FitState, String> {
    let n_json = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
        .ok_or("no header length")?;
    let json = usize::try_from(n_json)
        .ok()
        .and_then(|n| bytes.get(8..8usize.checked_add(n)?))
        .ok_or("the header is longer than the file")?;
    let meta: Meta = serde_json::from_slice(json).map_err(|e| format!("header: {e}"))?;
    if meta.sh_degree > 3 {
        return Err(format!("SH degree {} (at most 3)", meta.sh_degree));
    }
    let k = sh_coeffs(meta.sh_degree);
    let (n, body) = (meta.gaussians, &bytes[8 + json.len()..]);
    let floats: usize = widths(k).iter().sum();
    if n.checked_mul(floats).and_then(|f| f.checked_mul(4)) != Some(body.len()) {
        return Err(format!(
            "{} bytes of arrays for {n} Gaussians of {k} SH coefficients",
            body.len()
        ));
    }
    let mut at = 0;
    let mut next = |w: usize| -> Vec<f32> {
        let len = n * w * 4;
        let v = body[at..at + len]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        at += len;
        v
    };
    let w = widths(k);
    let gaussians = Gaussians {
        means: next(w[0]).chunks(3).map(|c| [c[0], c[1], c[2]]).collect(),
        log_scales: next(w[1]).chunks(3).map(|c| [c[0], c[1], c[2]]).collect(),
        quats: next(w[2])
            .chunks(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect(),
        opacity_logits: next(w[3]),
        sh: next(w[4]),
        sh_degree: meta.sh_degree,
    };
    let optim = Optim {
        means: (next(w[5]), next(w[6])),
        scales: (next(w[7]), next(w[8])),
        quats: (next(w[9]), next(w[10])),
        opacity: (next(w[11]), next(w[12])),
        sh: (next(w[13]), next(w[14])),
    };
    let stats = DensifyStats {
        grad_sum: next(w[15]),
        views: next(w[16]),
        max_radius: next(w[17]),
    };
    Ok(FitState {
        iteration: meta.iteration,
        gaussians,
        gaussians_initial: meta.gaussians_initial,
        optim,
        stats,
        rng: SplitMix(meta.rng),
        adam_t: meta.adam_t,
        curve: meta.curve,
        loss_acc: meta.loss_acc,
        psnr_acc: meta.psnr_acc,
        acc_n: meta.acc_n,
        exposures: meta.exposures,
    })
}

#[cfg(test)]
mod tests {
    use super::super::{FitConfig, FitError, fit};
    use super::*;
    use crate::hull;
    use std::cell::RefCell;

    fn small() -> FitConfig {
        FitConfig {
            iterations: 60,
            sh_degree: 1,
            sh_interval: 20,
            hull_resolution: 20,
            densify_from: 10,
            densify_every: 15,
            densify_until: 0.8,
            densify_grad: 1e-6,
            checkpoint_every: 25,
            // The views' exposures are part of what is saved and resumed.
            exposure: super::super::ExposureMode::PerView,
            ..Default::default()
        }
    }

    /// Another attempt of `first`'s job.
    fn attempt(first: &Checkpoints, attempt: i64) -> Checkpoints {
        Checkpoints {
            attempt,
            ..first.clone()
        }
    }

    /// A fit of the test sphere; `stop_at`: the iteration a drain stops it at.
    fn run(
        cfg: &FitConfig,
        store: Option<&Checkpoints>,
        stop_at: Option<usize>,
        log: &RefCell<Vec<String>>,
    ) -> Result<(Gaussians, super::super::FitReport), FitError> {
        let views = hull::tests::sphere_views();
        let h = hull::carve(&views, cfg.hull_resolution);
        let init = hull::init_gaussians(&h, cfg.sh_degree);
        let engine = x0_kernels::engine::Engine::cpu("test");
        let log = |l: &str| log.borrow_mut().push(l.to_string());
        let resume = store.map(|store| Resume { store, log: &log });
        let mut progress = |it: usize| Some(it) != stop_at;
        fit(
            &engine,
            &views,
            init,
            h.half,
            cfg,
            &mut progress,
            resume.as_ref(),
        )
        .map(|f| (f.gaussians, f.report))
    }

    #[test]
    fn a_fit_stopped_by_a_drain_resumes_where_it_stopped_and_ends_as_if_never_stopped() {
        let cfg = small();
        let log = RefCell::new(Vec::new());
        let (whole, whole_report) = run(&cfg, None, None, &log).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let first = Checkpoints {
            root: tmp.path().join("obj"),
            attempt: 1,
        };
        // Attempt 1 saves at 25, then at 47 where the drain stops it (and drops the older one).
        let stopped = run(&cfg, Some(&first), Some(47), &log);
        assert!(matches!(stopped, Err(FitError::Cancelled)));
        let names: Vec<String> = first.list(PREFIX).into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, ["fit-00000047.x0ck"]);
        // Attempt 2 resumes at 47 and ends with the same model and curve, bit for bit.
        let second = attempt(&first, 2);
        let (resumed, report) = run(&cfg, Some(&second), None, &log).unwrap();
        assert_eq!(report.resumed_from, Some(47));
        assert!(
            log.borrow()
                .iter()
                .any(|l| l.contains("resuming the fit at iteration 47 of 60"))
        );
        assert_eq!(resumed.means, whole.means);
        assert_eq!(resumed.sh, whole.sh);
        assert_eq!(resumed.opacity_logits, whole.opacity_logits);
        assert_eq!(report.gaussians_initial, whole_report.gaussians_initial);
        // The views' exposures are part of the state: learnt, and resumed bit for bit.
        assert_eq!(report.train_gains, whole_report.train_gains);
        assert!(whole_report.train_gains.iter().flatten().any(|&g| g != 1.0));
        let curve = |r: &super::super::FitReport| {
            r.curve
                .iter()
                .map(|c| (c.iteration, c.loss.to_bits(), c.gaussians))
                .collect::<Vec<_>>()
        };
        assert_eq!(curve(&report), curve(&whole_report));
        assert!(whole_report.resumed_from.is_none());
    }

    #[test]
    fn a_checkpoint_of_other_inputs_or_a_damaged_one_is_not_resumed_from() {
        let cfg = small();
        let log = RefCell::new(Vec::new());
        let tmp = tempfile::tempdir().unwrap();
        let first = Checkpoints {
            root: tmp.path().join("obj"),
            attempt: 1,
        };
        assert!(run(&cfg, Some(&first), Some(30), &log).is_err());
        // Another seed: other parameters, so the fit starts over and says why.
        let other = FitConfig {
            seed: 7,
            ..cfg.clone()
        };
        let second = attempt(&first, 2);
        let (_, report) = run(&other, Some(&second), None, &log).unwrap();
        assert_eq!(report.resumed_from, None);
        assert!(
            log.borrow()
                .iter()
                .any(|l| l.contains("made from other inputs")),
            "{:?}",
            log.borrow()
        );
        // Another checkpoint interval is the same inputs: it resumes.
        let third = attempt(&first, 3);
        let every = FitConfig {
            checkpoint_every: 0,
            ..cfg.clone()
        };
        assert_eq!(
            run(&every, Some(&third), None, &log)
                .unwrap()
                .1
                .resumed_from,
            Some(30)
        );
        // A flipped byte: refused by its checksum, never a panic.
        let path = first.own_dir().join("fit-00000030.x0ck");
        let mut bytes = std::fs::read(&path).unwrap();
        let at = bytes.len() / 2;
        bytes[at] ^= 0x40;
        std::fs::write(&path, bytes).unwrap();
        let fourth = attempt(&first, 4);
        log.borrow_mut().clear();
        assert_eq!(
            run(&cfg, Some(&fourth), None, &log).unwrap().1.resumed_from,
            None
        );
        assert!(
            log.borrow().iter().any(|l| l.contains("checksum")),
            "{:?}",
            log.borrow()
        );
    }
}
