//! The last steps of `evaluate`: which GTs count, then per error type and threshold the
//! toolkit's matching of estimates to GTs, and from the matches the bop19 recall or the bop24
//! AP, pooled into the error type's [`ErrorScores`] and the toolkit's final keys.

use crate::errors::RawErrors;
use crate::load::Loaded;
use crate::score::{self, EstErrors};
use crate::{ErrorKind, ErrorScores, EvalError, Task, fraction_thresholds};
use crate::{mspd_thresholds, mssd_mm_thresholds};
use std::collections::{BTreeMap, HashMap, HashSet};
use x0_bop::BopError;

/// Per target image (scene, image): per GT instance.
pub(crate) struct GtStatus {
    /// The GT counts as a target (bop19: the `inst_count` most visible of each target object).
    pub valid: HashMap<(u32, u32), Vec<bool>>,
    /// Its visible fraction (bop24 ignores GTs under 10%).
    pub visib: HashMap<(u32, u32), Vec<f64>>,
}

pub(crate) fn gt_status(l: &Loaded, task: Task) -> Result<GtStatus, EvalError> {
    let mut valid = HashMap::new();
    let mut visib = HashMap::new();
    for t in &l.ordered {
        let a = &l.scenes[&t.scene_id];
        let gts = &a.gt[&t.im_id];
        let info = a
            .gt_info
            .as_ref()
            .expect("checked when the scenes were loaded")
            .get(&t.im_id)
            .ok_or_else(|| {
                BopError::invalid(
                    &l.scenes[&t.scene_id].files.scene_gt_info(),
                    format!("image {} has no entry", t.im_id),
                )
            })?;
        let vf: Vec<f64> = info.iter().map(|i| i.visib_fract).collect();
        let mut v = vec![true; gts.len()];
        if task == Task::Bop19 {
            // The inst_count most visible instances of each target object (visib_gt_min = -1).
            let mut order: Vec<usize> = (0..gts.len()).collect();
            order.sort_by(|&x, &y| vf[y].total_cmp(&vf[x]));
            let mut to_add: HashMap<u32, u32> = t.objects.iter().copied().collect();
            for g in order {
                let o = gts[g].obj_id;
                match to_add.get_mut(&o) {
                    Some(n) if *n > 0 => {
                        v[g] = true;
                        *n -= 1;
                    }
                    _ => v[g] = false,
                }
            }
        }
        valid.insert((t.scene_id, t.im_id), v);
        visib.insert((t.scene_id, t.im_id), vf);
    }
    Ok(GtStatus { valid, visib })
}

/// One error's normalisation: the normalised error of estimate `r` against its `i`-th GT.
type Norm<'a> = Box<dyn Fn(&RawErrors, usize) -> f64 + Sync + 'a>;

/// What is scored for one error type: its name, thresholds and normalisations (VSD: one per τ).
struct Plan<'a> {
    name: &'static str,
    thresholds: Vec<f64>,
    norms: Vec<Norm<'a>>,
}

fn plans<'a>(l: &'a Loaded, task: Task) -> Vec<Plan<'a>> {
    let width_factor = 640.0 / l.im_size.0 as f64;
    let mut plans = Vec::new();
    for &k in &l.kinds {
        match k {
            ErrorKind::Mssd => {
                let m = &l.models;
                plans.push(Plan {
                    name: "mssd",
                    thresholds: fraction_thresholds(),
                    norms: vec![Box::new(move |r: &RawErrors, i: usize| {
                        r.gts[i].1 / m[&r.obj_id].diameter
                    })],
                });
                if task == Task::Bop24 {
                    plans.push(Plan {
                        name: "mssd_mm",
                        thresholds: mssd_mm_thresholds(),
                        norms: vec![Box::new(|r: &RawErrors, i: usize| r.gts[i].1)],
                    });
                }
            }
            ErrorKind::Mspd => plans.push(Plan {
                name: "mspd",
                thresholds: mspd_thresholds(),
                norms: vec![Box::new(move |r: &RawErrors, i: usize| {
                    width_factor * r.gts[i].2
                })],
            }),
            ErrorKind::Vsd => plans.push(Plan {
                name: "vsd",
                thresholds: fraction_thresholds(),
                norms: (0..l.taus.len())
                    .map(|ti| Box::new(move |r: &RawErrors, i: usize| r.gts[i].3[ti]) as Norm)
                    .collect(),
            }),
        }
    }
    plans
}

/// Per error type, its scores.
pub(crate) fn error_scores(
    l: &Loaded,
    task: Task,
    raw: &[&RawErrors],
    gt: &GtStatus,
) -> Vec<ErrorScores> {
    plans(l, task)
        .iter()
        .map(|plan| score_plan(l, task, raw, gt, plan))
        .collect()
}

/// Accumulated over the (τ,) θ of one error type.
#[derive(Default)]
struct Acc {
    per_threshold: Vec<f64>,
    obj: BTreeMap<u32, Vec<f64>>,
    scene: BTreeMap<u32, Vec<f64>>,
    targets_per_object: BTreeMap<u32, usize>,
}

fn score_plan(
    l: &Loaded,
    task: Task,
    raw: &[&RawErrors],
    gt: &GtStatus,
    plan: &Plan,
) -> ErrorScores {
    let mut acc = Acc::default();
    for norm in &plan.norms {
        for &th in &plan.thresholds {
            // Errors normalised for this (τ,) θ.
            let recs: Vec<EstErrors> = raw
                .iter()
                .map(|r| EstErrors {
                    scene_id: r.scene_id,
                    im_id: r.im_id,
                    obj_id: r.obj_id,
                    est_id: r.est_id,
                    score: r.score,
                    errors: (0..r.gts.len()).map(|i| (r.gts[i].0, norm(r, i))).collect(),
                })
                .collect();
            let gt_match = match_all(&recs, th, gt);
            match task {
                Task::Bop19 => score_bop19(l, gt, &gt_match, &mut acc),
                Task::Bop24 => score_bop24(l, gt, &recs, &gt_match, &mut acc),
            }
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let per_object: BTreeMap<u32, f64> = acc.obj.iter().map(|(k, v)| (*k, mean(v))).collect();
    let average = match task {
        Task::Bop19 => mean(&acc.per_threshold),
        // mean over objects of the mean AP over thresholds.
        Task::Bop24 => {
            if per_object.is_empty() {
                f64::NAN
            } else {
                mean(&per_object.values().copied().collect::<Vec<_>>())
            }
        }
    };
    ErrorScores {
        error: plan.name.to_string(),
        thresholds: plan.thresholds.clone(),
        vsd_taus: if plan.name == "vsd" {
            l.taus.clone()
        } else {
            Vec::new()
        },
        per_threshold: acc.per_threshold,
        average,
        per_object,
        per_scene: acc
            .scene
            .iter()
            .filter(|(k, _)| l.scene_order.contains(k))
            .map(|(k, v)| (*k, mean(v)))
            .collect(),
        targets_per_object: acc.targets_per_object,
    }
}

/// The toolkit's matching per (image, object): (scene, image, gt_id) → index into `recs`.
fn match_all(recs: &[EstErrors], th: f64, gt: &GtStatus) -> HashMap<(u32, u32, usize), usize> {
    let mut by_group: BTreeMap<(u32, u32, u32), Vec<usize>> = BTreeMap::new();
    for (i, r) in recs.iter().enumerate() {
        by_group
            .entry((r.scene_id, r.im_id, r.obj_id))
            .or_default()
            .push(i);
    }
    let mut gt_match: HashMap<(u32, u32, usize), usize> = HashMap::new();
    for ((s, im, _), idx) in &by_group {
        let errs: Vec<&EstErrors> = idx.iter().map(|&i| &recs[i]).collect();
        for (ei, g) in score::match_poses(&errs, th, &gt.valid[&(*s, *im)]) {
            gt_match.insert((*s, *im, g), idx[ei]);
        }
    }
    gt_match
}

/// bop19 at one threshold: recall pooled over the dataset, and per object and scene.
fn score_bop19(
    l: &Loaded,
    gt: &GtStatus,
    gt_match: &HashMap<(u32, u32, usize), usize>,
    acc: &mut Acc,
) {
    let (mut tars, mut tps) = (0usize, 0usize);
    let mut ot: BTreeMap<u32, (usize, usize)> = BTreeMap::new();
    let mut st: BTreeMap<u32, (usize, usize)> = BTreeMap::new();
    for t in &l.ordered {
        let gts = &l.scenes[&t.scene_id].gt[&t.im_id];
        for (g, gti) in gts.iter().enumerate() {
            if !gt.valid[&(t.scene_id, t.im_id)][g] {
                continue;
            }
            let hit = gt_match.contains_key(&(t.scene_id, t.im_id, g)) as usize;
            tars += 1;
            tps += hit;
            let o = ot.entry(gti.obj_id).or_default();
            o.0 += 1;
            o.1 += hit;
            let s = st.entry(t.scene_id).or_default();
            s.0 += 1;
            s.1 += hit;
        }
    }
    acc.per_threshold.push(if tars == 0 {
        0.0
    } else {
        tps as f64 / tars as f64
    });
    for (o, (n, h)) in ot {
        acc.obj.entry(o).or_default().push(h as f64 / n as f64);
        acc.targets_per_object.insert(o, n);
    }
    for (s, (n, h)) in st {
        acc.scene.entry(s).or_default().push(h as f64 / n as f64);
    }
}

/// bop24 at one threshold: AP per object over the GTs at least 10% visible (matches to less
/// visible GTs are ignored), and their mean.
fn score_bop24(
    l: &Loaded,
    gt: &GtStatus,
    recs: &[EstErrors],
    gt_match: &HashMap<(u32, u32, usize), usize>,
    acc: &mut Acc,
) {
    let mut aps = Vec::new();
    for &obj in &l.obj_ids {
        let mut n_gt = 0usize;
        let mut matched = HashSet::new();
        let mut ignored = HashSet::new();
        for t in &l.ordered {
            let gts = &l.scenes[&t.scene_id].gt[&t.im_id];
            for (g, gti) in gts.iter().enumerate() {
                if gti.obj_id != obj {
                    continue;
                }
                let m = gt_match.get(&(t.scene_id, t.im_id, g));
                if gt.visib[&(t.scene_id, t.im_id)][g] >= 0.1 {
                    n_gt += 1;
                    if let Some(&ei) = m {
                        matched.insert(ei);
                    }
                } else if let Some(&ei) = m {
                    ignored.insert(ei);
                }
            }
        }
        acc.targets_per_object.insert(obj, n_gt);
        if n_gt == 0 {
            continue;
        }
        let mut mine: Vec<usize> = (0..recs.len())
            .filter(|&i| recs[i].obj_id == obj && !ignored.contains(&i))
            .collect();
        mine.sort_by(|&a, &b| recs[b].score.total_cmp(&recs[a].score));
        let tp: Vec<bool> = mine.iter().map(|i| matched.contains(i)).collect();
        let ap = score::ap_from_tp(&tp, n_gt);
        acc.obj.entry(obj).or_default().push(ap);
        aps.push(ap);
    }
    acc.per_threshold.push(if aps.is_empty() {
        f64::NAN
    } else {
        aps.iter().sum::<f64>() / aps.len() as f64
    });
}

/// The toolkit's final keys (`scores_bop19.json` / `scores_bop24.json`).
pub(crate) fn final_scores(
    task: Task,
    error_scores: &[ErrorScores],
    average_time: f64,
) -> BTreeMap<String, f64> {
    let mut scores = BTreeMap::new();
    let get = |n: &str| {
        error_scores
            .iter()
            .find(|e| e.error == n)
            .map(|e| e.average)
    };
    match task {
        Task::Bop19 => {
            for e in error_scores {
                scores.insert(format!("bop19_average_recall_{}", e.error), e.average);
            }
            if let (Some(v), Some(m), Some(p)) = (get("vsd"), get("mssd"), get("mspd")) {
                scores.insert("bop19_average_recall".into(), (v + m + p) / 3.0);
            }
            scores.insert("bop19_average_time_per_image".into(), average_time);
        }
        Task::Bop24 => {
            for e in error_scores {
                scores.insert(format!("bop24_mAP_{}", e.error), e.average);
            }
            if let (Some(m), Some(p)) = (get("mssd"), get("mspd")) {
                scores.insert("bop24_mAP".into(), (m + p) / 2.0);
            }
            if let Some(m) = get("mssd") {
                scores.insert("bop25_mAP".into(), m);
            }
            if let Some(m) = get("mssd_mm") {
                scores.insert("bop25_mAP_mm".into(), m);
            }
            scores.insert("bop24_average_time_per_image".into(), average_time);
        }
    }
    scores
}
