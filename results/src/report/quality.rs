//! What a run reached, beside how it ran: the BOP scores `x0 eval` wrote for the run's
//! results (overall, per object, per scene) and each object's onboarding quality (held-out
//! PSNR/SSIM, Gaussians, speed, device, the training curve).

use super::{ReportError, colour, esc, read_json};
use crate::records::RunRecords;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// One object's onboarding, from its onboard job's recorded `train.json`.
#[derive(Clone, Debug, Serialize)]
pub struct ObjectRow {
    /// The onboard job's key (the object id).
    pub obj: String,
    pub heldout_psnr: f64,
    /// The held-out PSNR with each render at its view's own exposure (newer `train.json`).
    pub heldout_psnr_gain_aligned: Option<f64>,
    pub heldout_ssim: f64,
    pub views_train: usize,
    pub views_heldout: usize,
    pub gaussians: usize,
    pub iterations: usize,
    pub iterations_per_s: f64,
    /// The device the fit ran on, as the job recorded it.
    pub device: String,
    /// (iteration, training PSNR) along the fit.
    pub curve: Vec<(usize, f64)>,
    /// The job's `heldout.png` (image | render | difference per held-out view), reduced to
    /// at most [`SHEET_WIDTH`] pixels across, as base64 PNG (left out of `report.json`).
    #[serde(skip)]
    pub heldout_sheet: Option<String>,
}

/// The widest a held-out sheet is shown.
const SHEET_WIDTH: u32 = 720;

/// The part of `train.json` the report shows; the rest is ignored.
#[derive(Deserialize)]
struct TrainJson {
    heldout_psnr: f64,
    #[serde(default)]
    heldout_psnr_gain_aligned: Option<f64>,
    heldout_ssim: f64,
    #[serde(default)]
    views_train: usize,
    #[serde(default)]
    views_heldout: usize,
    #[serde(default)]
    gaussians_final: usize,
    #[serde(default)]
    iterations_per_s: f64,
    #[serde(default)]
    config: serde_json::Value,
    #[serde(default)]
    device: serde_json::Value,
    #[serde(default)]
    curve: Vec<CurvePoint>,
}

#[derive(Deserialize)]
struct CurvePoint {
    iteration: usize,
    psnr: f64,
}

/// The onboarding rows of every onboard job that recorded a `train.json`, by object.
pub fn onboarding(records: &RunRecords) -> Result<Vec<ObjectRow>, ReportError> {
    let mut rows = Vec::new();
    for job in records.jobs.iter().filter(|j| j.kind == "onboard") {
        let Some(a) = records.artifact("onboard", &job.key, "train.json") else {
            continue;
        };
        let t: TrainJson = read_json(&records.artifact_path(a))?;
        let sheet = records.artifact("onboard", &job.key, "heldout.png");
        rows.push(ObjectRow {
            obj: job.key.clone(),
            heldout_psnr: t.heldout_psnr,
            heldout_psnr_gain_aligned: t.heldout_psnr_gain_aligned,
            heldout_ssim: t.heldout_ssim,
            views_train: t.views_train,
            views_heldout: t.views_heldout,
            gaussians: t.gaussians_final,
            iterations: t
                .config
                .get("iterations")
                .and_then(|v| v.as_u64())
                .unwrap_or(0) as usize,
            iterations_per_s: t.iterations_per_s,
            device: super::device_label(&t.device),
            curve: t.curve.iter().map(|p| (p.iteration, p.psnr)).collect(),
            heldout_sheet: sheet.and_then(|a| reduced_sheet(&records.artifact_path(a))),
        });
    }
    rows.sort_by_key(|r| r.obj.parse::<u64>().unwrap_or(u64::MAX));
    Ok(rows)
}

/// A held-out sheet shrunk by a whole factor (box average) to at most [`SHEET_WIDTH`]
/// across, as base64 PNG; `None` (the report goes on without it) where it does not read.
fn reduced_sheet(path: &Path) -> Option<String> {
    let img = x0_bop::image::RgbImage::read_png(path).ok()?;
    let small = super::gallery::shrink(&img, img.width.div_ceil(SHEET_WIDTH));
    Some(super::gallery::base64_encode(&small.png_bytes()?))
}

/// The scores of one results file, as `x0 eval` wrote them (`x0_eval.json`).
#[derive(Clone, Debug, Serialize)]
pub struct Accuracy {
    /// The results file's name (METHOD_DATASET-SPLIT).
    pub result_name: String,
    /// bop19 (recall, AR) or bop24 (AP).
    pub task: String,
    /// The final scores (`bop19_average_recall`, …).
    pub scores: BTreeMap<String, f64>,
    /// Per error (vsd, mssd, mspd): its average and its value per object and per scene.
    pub errors: Vec<ErrorScores>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ErrorScores {
    pub error: String,
    pub average: f64,
    #[serde(default)]
    pub per_object: BTreeMap<String, f64>,
    #[serde(default)]
    pub per_scene: BTreeMap<String, f64>,
}

#[derive(Deserialize)]
struct EvalJson {
    result_name: String,
    task: String,
    scores: BTreeMap<String, f64>,
    #[serde(default)]
    errors: Vec<ErrorScores>,
}

/// Every `x0 eval` output in the run's `scores/` folder (where `x0 eval` writes for a results
/// file under `RUN/results/`), by name.
pub fn accuracy(run: &Path) -> Result<Vec<Accuracy>, ReportError> {
    let dir = run.join("scores");
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(Vec::new());
    };
    let mut paths: Vec<_> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path().join("x0_eval.json"))
        .filter(|p| p.is_file())
        .collect();
    paths.sort();
    paths
        .iter()
        .map(|p| {
            let e: EvalJson = read_json(p)?;
            Ok(Accuracy {
                result_name: e.result_name,
                task: e.task,
                scores: e.scores,
                errors: e.errors,
            })
        })
        .collect()
}

/// Training PSNR against iteration, a line per object.
pub(super) fn psnr_curves(rows: &[ObjectRow]) -> Result<String, Box<dyn std::error::Error>> {
    let pts = rows.iter().flat_map(|r| r.curve.iter());
    let (xmax, ymin, ymax) = pts.fold((1.0f64, f64::MAX, f64::MIN), |(x, lo, hi), p| {
        (x.max(p.0 as f64), lo.min(p.1), hi.max(p.1))
    });
    let (ymin, ymax) = if ymin <= ymax {
        (ymin - 1.0, ymax + 1.0)
    } else {
        (0.0, 40.0)
    };
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 320)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("Onboarding: training PSNR", ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..xmax, ymin..ymax)?;
        chart
            .configure_mesh()
            .x_desc("iteration")
            .y_desc("PSNR (dB)")
            .draw()?;
        for (i, r) in rows.iter().enumerate() {
            let c = colour(i);
            let xy: Vec<(f64, f64)> = r.curve.iter().map(|p| (p.0 as f64, p.1)).collect();
            chart
                .draw_series(LineSeries::new(xy, c.stroke_width(2)))?
                .label(format!("object {}", r.obj))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 14, y)], c.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
    }
    Ok(svg)
}

/// The accuracy tables: the final scores, then each error's value per object and per scene.
pub(super) fn accuracy_html(all: &[Accuracy]) -> String {
    let mut h = String::new();
    for a in all {
        h.push_str(&format!(
            "<h3>{} ({})</h3>\n<table>\n",
            esc(&a.result_name),
            esc(&a.task)
        ));
        for (k, v) in &a.scores {
            h.push_str(&format!(
                "<tr><th class=\"l\">{}</th><td>{v:.4}</td></tr>\n",
                esc(k)
            ));
        }
        h.push_str("</table>\n");
        h.push_str(&breakdown(a, "object", |e| &e.per_object));
        h.push_str(&breakdown(a, "scene", |e| &e.per_scene));
    }
    h
}

/// One table: a row per object (or scene), a column per error, and their mean.
fn breakdown(
    a: &Accuracy,
    what: &str,
    map: impl Fn(&ErrorScores) -> &BTreeMap<String, f64>,
) -> String {
    let mut ids: Vec<&String> = a.errors.iter().flat_map(|e| map(e).keys()).collect();
    ids.sort_by_key(|k| k.parse::<u64>().unwrap_or(u64::MAX));
    ids.dedup();
    if ids.is_empty() {
        return String::new();
    }
    let mut h = format!("<table>\n<tr><th class=\"l\">{what}</th>");
    for e in &a.errors {
        h.push_str(&format!("<th>{}</th>", esc(&e.error)));
    }
    h.push_str("<th>mean</th></tr>\n");
    for id in ids {
        let vals: Vec<Option<f64>> = a.errors.iter().map(|e| map(e).get(id).copied()).collect();
        h.push_str(&format!("<tr><td class=\"l\">{}</td>", esc(id)));
        for v in &vals {
            match v {
                Some(v) => h.push_str(&format!("<td>{v:.3}</td>")),
                None => h.push_str("<td>-</td>"),
            }
        }
        let known: Vec<f64> = vals.iter().flatten().copied().collect();
        let mean = known.iter().sum::<f64>() / known.len().max(1) as f64;
        h.push_str(&format!("<td>{mean:.3}</td></tr>\n"));
    }
    h.push_str("</table>\n");
    h
}

/// The onboarding table.
pub(super) fn onboarding_html(rows: &[ObjectRow]) -> String {
    let mut h = String::from(
        "<table>\n<tr><th class=\"l\">object</th><th>held-out PSNR dB</th><th>at the view's exposure</th><th>SSIM</th><th>views train / held out</th><th>Gaussians</th><th>iterations</th><th>it/s</th><th class=\"l\">device</th></tr>\n",
    );
    for r in rows {
        h.push_str(&format!(
            "<tr><td class=\"l\">{}</td><td>{:.2}</td><td>{}</td><td>{:.4}</td><td>{} / {}</td><td>{}</td><td>{}</td><td>{:.2}</td><td class=\"l\">{}</td></tr>\n",
            esc(&r.obj), r.heldout_psnr,
            r.heldout_psnr_gain_aligned.map_or("-".to_string(), |p| format!("{p:.2}")),
            r.heldout_ssim, r.views_train, r.views_heldout,
            r.gaussians, r.iterations, r.iterations_per_s, esc(&r.device)
        ));
    }
    h.push_str("</table>\n");
    for r in rows {
        if let Some(png) = &r.heldout_sheet {
            h.push_str(&format!(
                "<figure><img alt=\"{0} held-out views\" src=\"data:image/png;base64,{png}\"><figcaption>{0}: each held-out view, its render and their difference ×4</figcaption></figure>\n",
                esc(&r.obj)
            ));
        }
    }
    h
}
