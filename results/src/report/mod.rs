//! `x0 report`: a run's numbers as a self-contained `index.html` (inline SVG plots drawn with
//! plotters, no network needed), `report.json` and `per_scene.csv`. Everything comes from the
//! run's records (attempts, workers), the recorded artifacts of its jobs (eval `stats.json`,
//! onboard `train.json`) and `x0 eval`'s outputs under `RUN/scores/` ([`quality`]); the
//! scaling plot from a `x0 bench scaling --out` file when there is one.

pub mod gallery;
pub mod quality;

use crate::records::AttemptRecord;
use crate::records::{RecordsError, RunRecords};
use plotters::coord::ranged1d::SegmentValue;
use plotters::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use x0_protocol::artifacts::SceneStats;

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(transparent)]
    Records(#[from] RecordsError),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {message}", path.display())]
    Invalid { path: PathBuf, message: String },
    #[error("drawing the {0} plot: {1}")]
    Plot(&'static str, String),
}

/// One scene's row of `per_scene.csv`.
#[derive(Clone, Debug, Serialize)]
pub struct SceneRow {
    pub scene_id: String,
    pub state: String,
    /// Attempts recorded (retries, expiries and preemptions included).
    pub attempts: i64,
    pub worker: Option<String>,
    /// The device of that worker, as it registered.
    pub device: Option<String>,
    pub images: usize,
    pub detections: usize,
    pub estimates: usize,
    /// Wall time of the accepted attempt.
    pub job_s: f64,
    pub seconds_per_image: f64,
    pub images_per_s: f64,
    pub queue_wait_s: f64,
    /// Seconds per image by stage (`other` = the rest of the image time).
    pub stage_s_per_image: BTreeMap<String, f64>,
    pub routes: BTreeMap<String, usize>,
    pub error: Option<String>,
}

#[derive(Clone, Debug, Serialize)]
pub struct WorkerRow {
    pub worker_id: String,
    pub host: String,
    pub device: String,
    pub attempts: usize,
    pub jobs_done: usize,
    pub busy_s: f64,
    /// busy / (its last end − its first start).
    pub utilisation: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub jobs: usize,
    pub jobs_by_state: BTreeMap<String, usize>,
    pub jobs_by_kind: BTreeMap<String, usize>,
    pub attempts: usize,
    /// Attempts after the first of a job that had failed or expired.
    pub retries: usize,
    /// Attempts released by a drain (preemption, time limit, Ctrl-C).
    pub preemptions: usize,
    /// Attempts whose lease ran out (a lost worker).
    pub expired: usize,
    pub failed_attempts: usize,
    pub workers: usize,
    /// First attempt start to last attempt end.
    pub makespan_s: f64,
    /// Sum of attempt durations / (workers × makespan).
    pub efficiency: f64,
    pub images: usize,
    pub images_per_s: f64,
    pub queue_wait_p50_s: f64,
    pub queue_wait_p90_s: f64,
    pub queue_wait_max_s: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub run: String,
    pub database: String,
    pub summary: Summary,
    pub per_scene: Vec<SceneRow>,
    pub workers: Vec<WorkerRow>,
    /// The merge's sidecar JSON, when `x0 merge` has run.
    pub merge: Option<serde_json::Value>,
    /// `x0 bench scaling --out` numbers, when given or found in the run folder.
    pub scaling: Option<serde_json::Value>,
    /// BOP scores of the run's results, where `x0 eval` has scored them.
    pub accuracy: Vec<quality::Accuracy>,
    /// Each object's onboarding quality.
    pub onboarding: Vec<quality::ObjectRow>,
    /// The pose gallery's images (their pixels only in the HTML).
    pub gallery: Vec<gallery::GalleryImage>,
}

/// Where the files went.
pub struct Written {
    pub html: PathBuf,
    pub json: PathBuf,
    pub csv: PathBuf,
    pub report: Report,
}

fn secs(ms: i64) -> f64 {
    ms as f64 / 1000.0
}

/// Seconds an attempt waited in the queue (planned or re-queued → leased).
fn queue_wait(a: &AttemptRecord) -> Option<f64> {
    a.queued_at.map(|q| secs((a.started_at - q).max(0)))
}

/// Per attempt (in record order): does it follow a failed or expired attempt of its job?
fn retry_flags(attempts: &[AttemptRecord]) -> Vec<bool> {
    let mut last: BTreeMap<(&str, &str), &str> = BTreeMap::new();
    attempts
        .iter()
        .map(|a| {
            let k = (a.kind.as_str(), a.key.as_str());
            let retry = matches!(last.get(&k), Some(&"failed") | Some(&"expired"));
            last.insert(k, a.outcome.as_deref().unwrap_or("running"));
            retry
        })
        .collect()
}

/// An axis label formatter for categories on a segmented axis: at most about `max` labels.
fn category_labels(names: &[String], max: usize) -> impl Fn(&SegmentValue<u32>) -> String + '_ {
    let every = (names.len() / max.max(1)).max(1);
    move |v| match v {
        SegmentValue::CenterOf(i) if (*i as usize).is_multiple_of(every) => {
            names.get(*i as usize).cloned().unwrap_or_default()
        }
        _ => String::new(),
    }
}

fn percentile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, ReportError> {
    let text = std::fs::read_to_string(path).map_err(|source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| ReportError::Invalid {
        path: path.to_path_buf(),
        message: format!("{e}"),
    })
}

/// A `DeviceInfo` as a worker registered it or a job recorded it: "name (backend)"; `device`
/// names it (`name` in older runs); "-" where neither is there.
fn device_label(info: &serde_json::Value) -> String {
    let name = info.get("device").or_else(|| info.get("name"));
    match (
        name.and_then(|v| v.as_str()),
        info.get("backend").and_then(|v| v.as_str()),
    ) {
        (Some(n), Some(b)) => format!("{n} ({b})"),
        (Some(n), None) => n.to_string(),
        (None, _) => "-".into(),
    }
}

/// Build the report's numbers from a run's records.
pub fn build(records: &RunRecords, scaling: Option<&Path>) -> Result<Report, ReportError> {
    let attempts = &records.attempts;
    let t0 = attempts.iter().map(|a| a.started_at).min().unwrap_or(0);
    let t1 = attempts
        .iter()
        .filter_map(|a| a.ended_at)
        .max()
        .unwrap_or(t0);
    let makespan_s = secs(t1 - t0);
    let waits: Vec<f64> = attempts.iter().filter_map(queue_wait).collect();

    let mut workers = Vec::new();
    for w in &records.workers {
        let mine: Vec<_> = attempts.iter().filter(|a| a.worker_id == w.id).collect();
        let busy: i64 = mine
            .iter()
            .map(|a| a.ended_at.unwrap_or(t1) - a.started_at)
            .sum();
        let span = mine.iter().filter_map(|a| a.ended_at).max().unwrap_or(0)
            - mine.iter().map(|a| a.started_at).min().unwrap_or(0);
        let device = device_label(&w.device);
        workers.push(WorkerRow {
            worker_id: w.id.clone(),
            host: w.host.clone(),
            device,
            attempts: mine.len(),
            jobs_done: mine
                .iter()
                .filter(|a| a.outcome.as_deref() == Some("done"))
                .count(),
            busy_s: secs(busy),
            utilisation: if span > 0 {
                busy as f64 / span as f64
            } else {
                0.0
            },
        });
    }
    let busy_total: f64 = workers.iter().map(|w| w.busy_s).sum();

    let mut per_scene = Vec::new();
    for job in records.jobs.iter().filter(|j| j.kind == "eval") {
        let stats: SceneStats = match records.artifact("eval", &job.key, "stats.json") {
            Some(a) => read_json(&records.artifact_path(a))?,
            None => SceneStats::default(),
        };
        let done = attempts.iter().rfind(|a| {
            a.key == job.key && a.kind == "eval" && a.outcome.as_deref() == Some("done")
        });
        let job_s = done
            .and_then(|a| a.ended_at.map(|e| secs(e - a.started_at)))
            .unwrap_or(0.0);
        let images = stats.images;
        let mut stage: BTreeMap<String, f64> = stats
            .stage_ms
            .iter()
            .map(|(k, v)| (k.clone(), v / 1000.0 / images.max(1) as f64))
            .collect();
        let staged: f64 = stage.values().sum();
        if images > 0 && stats.seconds_per_image > staged {
            stage.insert("other".into(), stats.seconds_per_image - staged);
        }
        per_scene.push(SceneRow {
            scene_id: job.key.clone(),
            state: job.state.clone(),
            attempts: attempts
                .iter()
                .filter(|a| a.kind == "eval" && a.key == job.key)
                .count() as i64,
            worker: done.map(|a| a.worker_id.clone()),
            device: done.and_then(|a| {
                let w = workers.iter().find(|w| w.worker_id == a.worker_id)?;
                Some(w.device.clone())
            }),
            images,
            detections: stats.detections,
            estimates: stats.estimates,
            job_s,
            seconds_per_image: stats.seconds_per_image,
            images_per_s: if job_s > 0.0 {
                images as f64 / job_s
            } else {
                0.0
            },
            queue_wait_s: done.and_then(queue_wait).unwrap_or(0.0),
            stage_s_per_image: stage,
            routes: stats.routes,
            error: job
                .error_message
                .as_ref()
                .map(|m| format!("{}: {m}", job.error_class.as_deref().unwrap_or("error"))),
        });
    }

    let mut jobs_by_state = BTreeMap::new();
    let mut jobs_by_kind = BTreeMap::new();
    for j in &records.jobs {
        *jobs_by_state.entry(j.state.clone()).or_insert(0) += 1;
        *jobs_by_kind.entry(j.kind.clone()).or_insert(0) += 1;
    }
    let outcome = |o: &str| {
        attempts
            .iter()
            .filter(|a| a.outcome.as_deref() == Some(o))
            .count()
    };
    let images: usize = per_scene.iter().map(|s| s.images).sum();
    let summary = Summary {
        jobs: records.jobs.len(),
        jobs_by_state,
        jobs_by_kind,
        attempts: attempts.len(),
        retries: retry_flags(attempts).iter().filter(|&&r| r).count(),
        preemptions: outcome("released"),
        expired: outcome("expired"),
        failed_attempts: outcome("failed"),
        workers: records.workers.len(),
        makespan_s,
        efficiency: if makespan_s > 0.0 && !workers.is_empty() {
            busy_total / (workers.len() as f64 * makespan_s)
        } else {
            0.0
        },
        images,
        images_per_s: if makespan_s > 0.0 {
            images as f64 / makespan_s
        } else {
            0.0
        },
        queue_wait_p50_s: percentile(&waits, 0.5),
        queue_wait_p90_s: percentile(&waits, 0.9),
        queue_wait_max_s: waits.iter().copied().fold(0.0, f64::max),
    };

    let merge = std::fs::read_dir(records.run.join("results"))
        .ok()
        .and_then(|rd| {
            let mut v: Vec<PathBuf> = rd
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e == "csv"))
                .collect();
            v.sort();
            v.into_iter().next()
        })
        .map(|csv| {
            crate::merge::read_sidecar(&csv).map_err(|e| ReportError::Invalid {
                path: csv.clone(),
                message: e.to_string(),
            })
        })
        .transpose()?;
    let scaling_path = scaling
        .map(Path::to_path_buf)
        .or_else(|| Some(records.run.join("scaling.json")).filter(|p| p.is_file()));
    let scaling = scaling_path
        .map(|p| read_json::<serde_json::Value>(&p))
        .transpose()?;

    Ok(Report {
        run: records.run.display().to_string(),
        database: records.source.display().to_string(),
        summary,
        per_scene,
        workers,
        merge,
        scaling,
        accuracy: quality::accuracy(&records.run)?,
        onboarding: quality::onboarding(records)?,
        gallery: gallery::gallery(records)?,
    })
}

const STAGE_COLOURS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

fn colour(i: usize) -> RGBColor {
    STAGE_COLOURS[i % STAGE_COLOURS.len()]
}

fn route_colour(route: &str) -> RGBColor {
    match route {
        "fast" => RGBColor(44, 160, 44),
        "refine" => RGBColor(31, 119, 180),
        "flag" => RGBColor(255, 127, 14),
        _ => RGBColor(127, 127, 127),
    }
}

fn outcome_colour(kind: &str, outcome: Option<&str>) -> RGBColor {
    match (outcome, kind) {
        (Some("done"), "onboard") => RGBColor(148, 103, 189),
        (Some("done"), "eval") => RGBColor(31, 119, 180),
        (Some("done"), _) => RGBColor(44, 160, 44),
        (Some("failed"), _) => RGBColor(214, 39, 40),
        (Some("expired"), _) => RGBColor(255, 127, 14),
        (Some("released"), _) => RGBColor(127, 127, 127),
        _ => RGBColor(23, 190, 207),
    }
}

type PlotResult = Result<(), Box<dyn std::error::Error>>;

/// A legend in its own area beside the plot, so that it never hides data.
fn side_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    entries: &[(String, RGBColor)],
) -> PlotResult
where
    DB::ErrorType: 'static,
{
    for (i, (name, c)) in entries.iter().enumerate() {
        let y = 44 + 20 * i as i32;
        area.draw(&Rectangle::new([(6, y - 6), (18, y + 6)], c.filled()))?;
        area.draw(&Text::new(
            name.clone(),
            (24, y - 6),
            ("sans-serif", 13).into_font(),
        ))?;
    }
    Ok(())
}

/// Stacked bars, one per category: `values[c][s]` of series `s`.
fn stacked_bars(
    title: &str,
    y_desc: &str,
    categories: &[String],
    series: &[(String, RGBColor)],
    values: &[Vec<f64>],
) -> Result<String, Box<dyn std::error::Error>> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 360)).into_drawing_area();
        root.fill(&WHITE)?;
        let (plot, side) = root.split_horizontally(740);
        side_legend(&side, series)?;
        // Integer ranges are inclusive in plotters: 0..n gives n + 1 segments, so that the
        // last category's bar ends on a segment boundary too (on 0..n-1 it ended outside the
        // range and drew with a negative width).
        let n = categories.len().max(1) as u32;
        let ymax = values
            .iter()
            .map(|v| v.iter().sum::<f64>())
            .fold(0.0, f64::max)
            .max(1e-9)
            * 1.15;
        let mut chart = ChartBuilder::on(&plot)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((0u32..n).into_segmented(), 0f64..ymax)?;
        let labels = category_labels(categories, 24);
        chart
            .configure_mesh()
            .disable_x_mesh()
            .y_desc(y_desc)
            .x_desc("scene")
            .x_labels(categories.len().min(48))
            .x_label_formatter(&labels)
            .draw()?;
        for (s, (_, c)) in series.iter().enumerate() {
            let c = *c;
            chart.draw_series(values.iter().enumerate().map(|(i, v)| {
                let base: f64 = v[..s].iter().sum();
                let mut r = Rectangle::new(
                    [
                        (SegmentValue::Exact(i as u32), base),
                        (SegmentValue::Exact(i as u32 + 1), base + v[s]),
                    ],
                    c.filled(),
                );
                r.set_margin(0, 0, 3, 3);
                r
            }))?;
        }
        root.present()?;
    }
    Ok(svg)
}

fn gantt(records: &RunRecords) -> Result<String, Box<dyn std::error::Error>> {
    let mut svg = String::new();
    let t0 = records
        .attempts
        .iter()
        .map(|a| a.started_at)
        .min()
        .unwrap_or(0);
    let t1 = records
        .attempts
        .iter()
        .filter_map(|a| a.ended_at)
        .max()
        .unwrap_or(t0);
    let index: BTreeMap<&str, u32> = records
        .workers
        .iter()
        .enumerate()
        .map(|(i, w)| (w.id.as_str(), i as u32))
        .collect();
    let n = records.workers.len().max(1) as u32 - 1;
    {
        let height = (140 + 26 * n).clamp(200, 1400);
        let root = SVGBackend::with_string(&mut svg, (900, height)).into_drawing_area();
        root.fill(&WHITE)?;
        let (plot, side) = root.split_horizontally(700);
        let legend: Vec<(String, RGBColor)> = [
            ("onboard done", "onboard", Some("done")),
            ("eval done", "eval", Some("done")),
            ("compute done", "compute", Some("done")),
            ("failed", "", Some("failed")),
            ("expired (lost worker)", "", Some("expired")),
            ("released (preempted)", "", Some("released")),
            ("running", "", None),
        ]
        .iter()
        .map(|(l, k, o)| (l.to_string(), outcome_colour(k, *o)))
        .collect();
        side_legend(&side, &legend)?;
        let mut chart = ChartBuilder::on(&plot)
            .caption("Workers over time (× marks a retry)", ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(150)
            .build_cartesian_2d(
                0f64..secs(t1 - t0).max(1e-3) * 1.02,
                (0u32..n).into_segmented(),
            )?;
        let names: Vec<String> = records
            .workers
            .iter()
            .map(|w| w.id.chars().take(22).collect())
            .collect();
        let labels = category_labels(&names, 40);
        chart
            .configure_mesh()
            .disable_y_mesh()
            .x_desc("seconds since the first attempt")
            .y_labels(names.len().min(60))
            .y_label_formatter(&labels)
            .draw()?;
        let retry = retry_flags(&records.attempts);
        let mut retry_marks = Vec::new();
        let bars: Vec<_> = records
            .attempts
            .iter()
            .zip(&retry)
            .filter_map(|(a, &is_retry)| {
                let w = *index.get(a.worker_id.as_str())?;
                let x0 = secs(a.started_at - t0);
                if is_retry {
                    retry_marks.push((x0, w));
                }
                let x1 = secs(a.ended_at.unwrap_or(t1) - t0).max(x0 + 1e-3);
                let mut r = Rectangle::new(
                    [
                        (x0, SegmentValue::Exact(w)),
                        (x1, SegmentValue::Exact(w + 1)),
                    ],
                    outcome_colour(&a.kind, a.outcome.as_deref()).filled(),
                );
                r.set_margin(3, 3, 1, 1);
                Some(r)
            })
            .collect();
        chart.draw_series(bars)?;
        chart.draw_series(
            retry_marks
                .into_iter()
                .map(|(x, w)| Cross::new((x, SegmentValue::CenterOf(w)), 5, BLACK.stroke_width(2))),
        )?;
        root.present()?;
    }
    Ok(svg)
}

fn histogram(
    title: &str,
    x_desc: &str,
    values: &[f64],
) -> Result<String, Box<dyn std::error::Error>> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 320)).into_drawing_area();
        root.fill(&WHITE)?;
        let max = values.iter().copied().fold(0.0, f64::max).max(1e-3);
        let bins = 30usize;
        let w = max / bins as f64;
        let mut counts = vec![0usize; bins];
        for &v in values {
            counts[((v / w) as usize).min(bins - 1)] += 1;
        }
        let cmax = counts.iter().copied().max().unwrap_or(1).max(1);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..max * 1.0001, 0usize..cmax + cmax / 10 + 1)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_desc(x_desc)
            .y_desc("attempts")
            .draw()?;
        chart.draw_series(counts.iter().enumerate().map(|(i, &c)| {
            Rectangle::new(
                [(i as f64 * w, 0), ((i + 1) as f64 * w, c)],
                colour(0).filled(),
            )
        }))?;
        root.present()?;
    }
    Ok(svg)
}

/// Throughput and efficiency against the worker count, from `x0 bench scaling` numbers.
fn scaling_plot(v: &serde_json::Value) -> Result<String, Box<dyn std::error::Error>> {
    let get = |r: &serde_json::Value, k: &str| r.get(k).and_then(|x| x.as_f64()).unwrap_or(0.0);
    let jobs = get(v, "jobs");
    let real: Vec<(f64, f64, f64)> = v["runs"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|r| {
            let span = get(r, "makespan_s");
            (
                get(r, "workers"),
                if span > 0.0 { jobs / span } else { 0.0 },
                get(r, "efficiency"),
            )
        })
        .collect();
    let sim: Vec<(f64, f64, f64)> = v["simulated"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|r| {
            (
                get(r, "workers"),
                get(r, "jobs_per_s"),
                get(r, "efficiency"),
            )
        })
        .collect();
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 340)).into_drawing_area();
        root.fill(&WHITE)?;
        let (left, right) = root.split_horizontally(450);
        let xmax = real.iter().chain(&sim).map(|p| p.0).fold(1.0, f64::max) * 1.5;
        let tmax = real.iter().chain(&sim).map(|p| p.1).fold(1e-3, f64::max) * 1.5;
        let tmin = real
            .iter()
            .chain(&sim)
            .map(|p| p.1)
            .filter(|&t| t > 0.0)
            .fold(tmax, f64::min)
            / 2.0;
        for (area, title, pick, ymin, ymax, ydesc) in [
            (&left, "Throughput", 1usize, tmin, tmax, "jobs/s"),
            (&right, "Efficiency", 2usize, 0.0, 1.1, "speedup / workers"),
        ] {
            let sel = |p: &(f64, f64, f64)| if pick == 1 { p.1 } else { p.2 };
            if pick == 1 {
                let mut chart = ChartBuilder::on(area)
                    .caption(title, ("sans-serif", 18))
                    .margin(12)
                    .x_label_area_size(40)
                    .y_label_area_size(60)
                    .build_cartesian_2d((0.8f64..xmax).log_scale(), (ymin..ymax).log_scale())?;
                chart
                    .configure_mesh()
                    .x_desc("workers")
                    .y_desc(ydesc)
                    .draw()?;
                draw_lines(&mut chart, &real, &sim, sel)?;
            } else {
                let mut chart = ChartBuilder::on(area)
                    .caption(title, ("sans-serif", 18))
                    .margin(12)
                    .x_label_area_size(40)
                    .y_label_area_size(60)
                    .build_cartesian_2d((0.8f64..xmax).log_scale(), ymin..ymax)?;
                chart
                    .configure_mesh()
                    .x_desc("workers")
                    .y_desc(ydesc)
                    .draw()?;
                draw_lines(&mut chart, &real, &sim, sel)?;
            }
        }
        root.present()?;
    }
    Ok(svg)
}

/// The scaling plot of `x0 bench scaling` numbers, as an SVG document.
pub fn scaling_svg(v: &serde_json::Value) -> Result<String, ReportError> {
    scaling_plot(v).map_err(plot_err("scaling"))
}

fn draw_lines<'a, DB: DrawingBackend + 'a, CT: plotters::coord::CoordTranslate<From = (f64, f64)>>(
    chart: &mut ChartContext<'a, DB, CT>,
    real: &[(f64, f64, f64)],
    sim: &[(f64, f64, f64)],
    sel: impl Fn(&(f64, f64, f64)) -> f64,
) -> PlotResult
where
    DB::ErrorType: 'static,
{
    for (pts, name, c) in [
        (real, "worker processes", colour(0)),
        (sim, "simulated workers", colour(1)),
    ] {
        if pts.is_empty() {
            continue;
        }
        let xy: Vec<(f64, f64)> = pts.iter().map(|p| (p.0, sel(p))).collect();
        chart
            .draw_series(LineSeries::new(xy.clone(), c.stroke_width(2)))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 14, y)], c.stroke_width(2)));
        chart.draw_series(xy.into_iter().map(|p| Circle::new(p, 4, c.filled())))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn plot_err(name: &'static str) -> impl FnOnce(Box<dyn std::error::Error>) -> ReportError {
    move |e| ReportError::Plot(name, e.to_string())
}

/// Every plot of the report, as (heading, inline SVG).
fn plots(records: &RunRecords, r: &Report) -> Result<Vec<(String, String)>, ReportError> {
    let mut out = Vec::new();
    let scenes: Vec<&SceneRow> = r.per_scene.iter().filter(|s| s.images > 0).collect();
    if !scenes.is_empty() {
        let names: Vec<String> = scenes.iter().map(|s| s.scene_id.clone()).collect();
        let mut stages: Vec<String> = scenes
            .iter()
            .flat_map(|s| s.stage_s_per_image.keys().cloned())
            .collect();
        stages.sort();
        stages.dedup();
        let series: Vec<(String, RGBColor)> = stages
            .iter()
            .enumerate()
            .map(|(i, s)| (s.clone(), colour(i)))
            .collect();
        let values: Vec<Vec<f64>> = scenes
            .iter()
            .map(|s| {
                stages
                    .iter()
                    .map(|k| s.stage_s_per_image.get(k).copied().unwrap_or(0.0))
                    .collect()
            })
            .collect();
        out.push((
            "Time per image by stage".to_string(),
            stacked_bars(
                "Seconds per image, by stage",
                "s / image",
                &names,
                &series,
                &values,
            )
            .map_err(plot_err("stage"))?,
        ));
        let ips: Vec<Vec<f64>> = scenes.iter().map(|s| vec![s.images_per_s]).collect();
        out.push((
            "Images per second".to_string(),
            stacked_bars(
                "Images per second (accepted attempt's wall time)",
                "images / s",
                &names,
                &[("images/s".to_string(), colour(0))],
                &ips,
            )
            .map_err(plot_err("images/s"))?,
        ));
        let routes = ["fast", "refine", "flag", "none"];
        let series: Vec<(String, RGBColor)> = routes
            .iter()
            .map(|s| (s.to_string(), route_colour(s)))
            .collect();
        let values: Vec<Vec<f64>> = scenes
            .iter()
            .map(|s| {
                routes
                    .iter()
                    .map(|k| s.routes.get(*k).copied().unwrap_or(0) as f64)
                    .collect()
            })
            .collect();
        out.push((
            "Routes".to_string(),
            stacked_bars(
                "Routes taken per scene (detections)",
                "detections",
                &names,
                &series,
                &values,
            )
            .map_err(plot_err("routes"))?,
        ));
    }
    if !records.attempts.is_empty() {
        out.push((
            "Worker timeline".to_string(),
            gantt(records).map_err(plot_err("timeline"))?,
        ));
        let waits: Vec<f64> = records.attempts.iter().filter_map(queue_wait).collect();
        out.push((
            "Queue wait".to_string(),
            histogram(
                "Queue wait: planned or re-queued → leased (includes waiting for dependencies)",
                "seconds",
                &waits,
            )
            .map_err(plot_err("queue wait"))?,
        ));
    }
    if r.onboarding.iter().any(|o| !o.curve.is_empty()) {
        out.push((
            "Onboarding curves".to_string(),
            quality::psnr_curves(&r.onboarding).map_err(plot_err("onboarding"))?,
        ));
    }
    if let Some(s) = &r.scaling {
        out.push((
            "Scaling".to_string(),
            scaling_plot(s).map_err(plot_err("scaling"))?,
        ));
    }
    Ok(out)
}

fn html(r: &Report, plots: &[(String, String)]) -> String {
    let s = &r.summary;
    let mut h = String::new();
    h.push_str("<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\n");
    h.push_str(&format!("<title>x0 report: {}</title>\n", esc(&r.run)));
    h.push_str("<style>body{font-family:sans-serif;max-width:960px;margin:2em auto;color:#222}table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f3f3f3}td.l,th.l{text-align:left}svg{max-width:100%;height:auto}.bad{color:#b00}</style>\n</head><body>\n");
    h.push_str(&format!(
        "<h1>x0 run report</h1>\n<p>Run <code>{}</code>, read from <code>{}</code>.</p>\n",
        esc(&r.run),
        esc(&r.database)
    ));
    h.push_str("<h2>Summary</h2>\n<table>\n");
    let state = |k: &str| s.jobs_by_state.get(k).copied().unwrap_or(0);
    let rows: Vec<(&str, String)> = vec![
        (
            "jobs",
            format!(
                "{} ({} done, {} failed, {} cancelled, {} pending, {} leased)",
                s.jobs,
                state("done"),
                state("failed"),
                state("cancelled"),
                state("pending"),
                state("leased")
            ),
        ),
        (
            "jobs by kind",
            s.jobs_by_kind
                .iter()
                .map(|(k, n)| format!("{k} {n}"))
                .collect::<Vec<_>>()
                .join(", "),
        ),
        (
            "attempts",
            format!(
                "{} ({} retries, {} preempted/drained, {} expired, {} failed)",
                s.attempts, s.retries, s.preemptions, s.expired, s.failed_attempts
            ),
        ),
        ("workers", s.workers.to_string()),
        ("makespan", format!("{:.1} s", s.makespan_s)),
        (
            "worker efficiency (busy / workers × makespan)",
            format!("{:.3}", s.efficiency),
        ),
        (
            "images",
            format!(
                "{} ({:.2} images/s over the makespan)",
                s.images, s.images_per_s
            ),
        ),
        (
            "queue wait p50 / p90 / max",
            format!(
                "{:.2} / {:.2} / {:.2} s",
                s.queue_wait_p50_s, s.queue_wait_p90_s, s.queue_wait_max_s
            ),
        ),
    ];
    for (k, v) in rows {
        h.push_str(&format!(
            "<tr><th class=\"l\">{}</th><td class=\"l\">{}</td></tr>\n",
            esc(k),
            esc(&v)
        ));
    }
    if let Some(m) = &r.merge {
        let f = |k: &str| m.get(k).map(|v| v.to_string()).unwrap_or_default();
        h.push_str(&format!(
            "<tr><th class=\"l\">merged results</th><td class=\"l\">{} ({} rows, coverage {:.1}%{})</td></tr>\n",
            esc(f("file").trim_matches('"')),
            esc(&f("rows")),
            100.0 * m.get("coverage").and_then(|v| v.as_f64()).unwrap_or(0.0),
            if m.get("partial").and_then(|v| v.as_bool()).unwrap_or(false) { ", PARTIAL" } else { "" }
        ));
    }
    h.push_str("</table>\n");
    if !r.accuracy.is_empty() {
        h.push_str("<h2>Accuracy (BOP metrics, from <code>x0 eval</code>)</h2>\n");
        h.push_str(&quality::accuracy_html(&r.accuracy));
    }
    if !r.onboarding.is_empty() {
        h.push_str("<h2>Onboarding</h2>\n");
        h.push_str(&quality::onboarding_html(&r.onboarding));
    }
    if !r.gallery.is_empty() {
        h.push_str(&gallery_html(&r.gallery));
    }
    for (title, svg) in plots {
        h.push_str(&format!("<h2>{}</h2>\n", esc(title)));
        // plotters writes an XML declaration-free <svg> element; inline it as is.
        h.push_str(svg);
        h.push('\n');
    }
    if !r.per_scene.is_empty() {
        h.push_str("<h2>Scenes</h2>\n<table>\n<tr><th class=\"l\">scene</th><th class=\"l\">state</th><th>attempts</th><th>images</th><th>detections</th><th>estimates</th><th>s/image</th><th>images/s</th><th>queue wait s</th><th class=\"l\">routes</th><th class=\"l\">device</th><th class=\"l\">error</th></tr>\n");
        for sc in &r.per_scene {
            let routes = sc
                .routes
                .iter()
                .map(|(k, n)| format!("{k} {n}"))
                .collect::<Vec<_>>()
                .join(", ");
            h.push_str(&format!(
                "<tr><td class=\"l\">{}</td><td class=\"l{}\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.3}</td><td>{:.3}</td><td>{:.2}</td><td class=\"l\">{}</td><td class=\"l\">{}</td><td class=\"l\">{}</td></tr>\n",
                esc(&sc.scene_id),
                if sc.state == "done" { "" } else { " bad" },
                esc(&sc.state), sc.attempts, sc.images, sc.detections, sc.estimates, sc.seconds_per_image, sc.images_per_s, sc.queue_wait_s,
                esc(&routes), esc(sc.device.as_deref().unwrap_or("-")), esc(sc.error.as_deref().unwrap_or(""))
            ));
        }
        h.push_str("</table>\n");
    }
    h.push_str("<h2>Workers</h2>\n<table>\n<tr><th class=\"l\">worker</th><th class=\"l\">host</th><th class=\"l\">device</th><th>attempts</th><th>jobs done</th><th>busy s</th><th>utilisation</th></tr>\n");
    for w in &r.workers {
        h.push_str(&format!(
            "<tr><td class=\"l\">{}</td><td class=\"l\">{}</td><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{:.1}</td><td>{:.3}</td></tr>\n",
            esc(&w.worker_id), esc(&w.host), esc(&w.device), w.attempts, w.jobs_done, w.busy_s, w.utilisation
        ));
    }
    h.push_str("</table>\n<p>The same numbers are in <code>report.json</code> and <code>per_scene.csv</code> next to this file.</p>\n</body></html>\n");
    h
}

/// The gallery section: a legend of the outline colours, then each image with its caption.
fn gallery_html(images: &[gallery::GalleryImage]) -> String {
    let swatch = |c: RGBColor, name: &str| {
        format!(
            "<span style=\"display:inline-block;width:12px;height:12px;background:rgb({},{},{});border:1px solid #888\"></span> {name} ",
            c.0, c.1, c.2
        )
    };
    let mut h = String::from(
        "<h2>Pose gallery</h2>\n<p>Estimated poses as their model's outline, by route: ",
    );
    for route in ["fast", "refine", "flag", "none"] {
        h.push_str(&swatch(route_colour(route), route));
    }
    h.push_str(&swatch(RGBColor(255, 255, 255), "ground truth"));
    h.push_str("</p>\n");
    for g in images {
        h.push_str(&format!(
            "<figure style=\"display:inline-block;margin:4px\"><img alt=\"scene {} image {}\" src=\"data:image/png;base64,{}\"><figcaption>scene {}, image {}: {} estimates{}</figcaption></figure>\n",
            esc(&g.scene), g.im_id, g.png_base64, esc(&g.scene), g.im_id, g.estimates,
            if g.gt { ", GT in white" } else { "" }
        ));
    }
    h
}

fn csv(r: &Report) -> String {
    let mut stages: Vec<String> = r
        .per_scene
        .iter()
        .flat_map(|s| s.stage_s_per_image.keys().cloned())
        .collect();
    stages.sort();
    stages.dedup();
    let routes = ["fast", "refine", "flag", "none"];
    let mut out = String::from(
        "scene_id,state,attempts,worker,images,detections,estimates,job_s,seconds_per_image,images_per_s,queue_wait_s",
    );
    for s in &stages {
        out.push_str(&format!(",stage_{s}_s_per_image"));
    }
    for k in routes {
        out.push_str(&format!(",route_{k}"));
    }
    out.push_str(",device,error\n");
    let q = |s: &str| {
        if s.contains([',', '"', '\n']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s.to_string()
        }
    };
    for sc in &r.per_scene {
        out.push_str(&format!(
            "{},{},{},{},{},{},{},{:.3},{:.4},{:.4},{:.3}",
            sc.scene_id,
            sc.state,
            sc.attempts,
            q(sc.worker.as_deref().unwrap_or("")),
            sc.images,
            sc.detections,
            sc.estimates,
            sc.job_s,
            sc.seconds_per_image,
            sc.images_per_s,
            sc.queue_wait_s
        ));
        for s in &stages {
            out.push_str(&format!(
                ",{:.4}",
                sc.stage_s_per_image.get(s).copied().unwrap_or(0.0)
            ));
        }
        for k in routes {
            out.push_str(&format!(",{}", sc.routes.get(k).copied().unwrap_or(0)));
        }
        out.push_str(&format!(
            ",{},{}\n",
            q(sc.device.as_deref().unwrap_or("")),
            q(sc.error.as_deref().unwrap_or(""))
        ));
    }
    out
}

/// Build and write the report into `out` (default `RUN/report/`).
pub async fn write(
    run: &Path,
    out: Option<&Path>,
    scaling: Option<&Path>,
) -> Result<Written, ReportError> {
    let records = RunRecords::load(run).await?;
    let report = build(&records, scaling)?;
    let plots = plots(&records, &report)?;
    let dir = out
        .map(Path::to_path_buf)
        .unwrap_or_else(|| run.join("report"));
    let w = |p: PathBuf, bytes: &[u8]| {
        x0_core::fsutil::atomic_write(&p, bytes)
            .map(|_| p.clone())
            .map_err(|source| ReportError::Io { path: p, source })
    };
    let html_path = w(dir.join("index.html"), html(&report, &plots).as_bytes())?;
    let mut json = serde_json::to_string_pretty(&report).expect("serialisable");
    json.push('\n');
    let json_path = w(dir.join("report.json"), json.as_bytes())?;
    let csv_path = w(dir.join("per_scene.csv"), csv(&report).as_bytes())?;
    Ok(Written {
        html: html_path,
        json: json_path,
        csv: csv_path,
        report,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_bar_has_a_width_however_many_categories() {
        for n in [1usize, 3] {
            let names: Vec<String> = (1..=n).map(|i| format!("{i:06}")).collect();
            let values: Vec<Vec<f64>> = (0..n).map(|i| vec![1.0 + i as f64, 0.5]).collect();
            let series = [("a".to_string(), colour(0)), ("b".to_string(), colour(1))];
            let svg = stacked_bars("t", "s", &names, &series, &values).unwrap();
            assert!(
                !svg.contains("width=\"-"),
                "a negative width with {n} categories"
            );
            let drawn = svg.matches(&format!("fill=\"{}\"", "#1F77B4")).count();
            assert!(drawn >= n, "{n} bars of the first series, {drawn} drawn");
        }
    }
}
