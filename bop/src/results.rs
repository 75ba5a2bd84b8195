//! The BOP pose-results CSV (`scene_id,im_id,obj_id,score,R,t,time`; file name
//! `METHOD_DATASET-SPLIT[-TYPE].csv`): reader, writer and file-name parser,
//! matching the toolkit's `load_bop_results` / `save_bop_results` line for line.

use super::{BopError, Result};
use std::collections::BTreeMap;
use std::path::Path;

pub const HEADER: &str = "scene_id,im_id,obj_id,score,R,t,time";

/// One pose estimate (one CSV row). R row-major, t in mm, time in seconds (-1 = unknown).
#[derive(Clone, Debug, PartialEq)]
pub struct Estimate {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    pub score: f64,
    pub r: [f64; 9],
    pub t: [f64; 3],
    pub time: f64,
}

impl Estimate {
    /// The estimated object-to-camera pose.
    pub fn pose(&self) -> x0_core::geom::Pose {
        x0_core::geom::Pose::from_bop(&self.r, &self.t)
    }
}

/// A row that could not be read, as the toolkit would refuse it.
#[derive(Clone, Debug, PartialEq)]
pub struct RowError {
    /// 1-based line number.
    pub line: usize,
    pub kind: RowErrorKind,
    pub message: String,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RowErrorKind {
    FieldCount,
    Parse,
}

/// Everything read from a results file: the rows that parsed (with their line numbers) and
/// the lines that did not.
#[derive(Clone, Debug, Default)]
pub struct ParsedResults {
    pub has_header: bool,
    pub rows: Vec<(usize, Estimate)>,
    pub errors: Vec<RowError>,
}

/// Python's universal-newline line iteration: `\r\n`, `\r` and `\n` end a line; a final
/// newline does not start an empty line.
fn python_lines(text: &str) -> Vec<&str> {
    let mut lines = Vec::new();
    let bytes = text.as_bytes();
    let mut start = 0;
    let mut i = 0;
    while i < bytes.len() {
        match bytes[i] {
            b'\n' => {
                lines.push(&text[start..i]);
                start = i + 1;
            }
            b'\r' => {
                lines.push(&text[start..i]);
                if bytes.get(i + 1) == Some(&b'\n') {
                    i += 1;
                }
                start = i + 1;
            }
            _ => {}
        }
        i += 1;
    }
    if start < bytes.len() {
        lines.push(&text[start..]);
    }
    lines
}

fn parse_id(field: &str, name: &str) -> std::result::Result<u32, String> {
    let s = field.trim();
    s.parse::<u32>()
        .map_err(|_| format!("{name}: expected a non-negative integer, got {s:?}"))
}

fn parse_float(field: &str, name: &str) -> std::result::Result<f64, String> {
    let s = field.trim();
    s.parse::<f64>()
        .map_err(|_| format!("{name}: expected a number, got {s:?}"))
}

fn parse_floats<const N: usize>(field: &str, name: &str) -> std::result::Result<[f64; N], String> {
    let vals: Vec<&str> = field.split_whitespace().collect();
    if vals.len() != N {
        return Err(format!(
            "{name}: expected {N} whitespace-separated numbers, got {}",
            vals.len()
        ));
    }
    let mut out = [0.0; N];
    for (k, v) in vals.iter().enumerate() {
        out[k] = v
            .parse::<f64>()
            .map_err(|_| format!("{name}[{k}]: expected a number, got {v:?}"))?;
    }
    Ok(out)
}

fn perr(m: String) -> (RowErrorKind, String) {
    (RowErrorKind::Parse, m)
}

fn parse_row(line: &str) -> std::result::Result<Estimate, (RowErrorKind, String)> {
    let f: Vec<&str> = line.split(',').collect();
    if f.len() != 7 {
        return Err((
            RowErrorKind::FieldCount,
            format!(
                "expected 7 comma-separated fields (scene_id,im_id,obj_id,score,R,t,time), got {}",
                f.len()
            ),
        ));
    }
    Ok(Estimate {
        scene_id: parse_id(f[0], "scene_id").map_err(perr)?,
        im_id: parse_id(f[1], "im_id").map_err(perr)?,
        obj_id: parse_id(f[2], "obj_id").map_err(perr)?,
        score: parse_float(f[3], "score").map_err(perr)?,
        r: parse_floats::<9>(f[4], "R").map_err(perr)?,
        t: parse_floats::<3>(f[5], "t").map_err(perr)?,
        time: parse_float(f[6], "time").map_err(perr)?,
    })
}

/// Parse results text, keeping every row's line number and every bad line.
pub fn parse_results(text: &str) -> ParsedResults {
    let mut out = ParsedResults::default();
    for (i, line) in python_lines(text).into_iter().enumerate() {
        let line_no = i + 1;
        if line_no == 1 && line.contains(HEADER) {
            out.has_header = true;
            continue;
        }
        match parse_row(line) {
            Ok(e) => out.rows.push((line_no, e)),
            Err((kind, message)) => out.errors.push(RowError {
                line: line_no,
                kind,
                message,
            }),
        }
    }
    out
}

/// Read a results file, failing on the first bad line.
pub fn read_results(path: &Path) -> Result<Vec<Estimate>> {
    let text = std::fs::read_to_string(path).map_err(|e| BopError::io(path, e))?;
    let parsed = parse_results(&text);
    if let Some(e) = parsed.errors.first() {
        return Err(BopError::Line {
            path: path.to_path_buf(),
            line: e.line,
            message: e.message.clone(),
        });
    }
    Ok(parsed.rows.into_iter().map(|(_, e)| e).collect())
}

/// Shortest round-trip representation (Python `repr`-like: `1.0`, `1e-7`).
fn num(x: f64) -> String {
    format!("{x:?}")
}

/// The toolkit's layout: header, one row per estimate, `\n` separators, no trailing newline.
pub fn format_results(rows: &[Estimate]) -> String {
    let mut lines = Vec::with_capacity(rows.len() + 1);
    lines.push(HEADER.to_string());
    for e in rows {
        let r: Vec<String> = e.r.iter().map(|&x| num(x)).collect();
        let t: Vec<String> = e.t.iter().map(|&x| num(x)).collect();
        lines.push(format!(
            "{},{},{},{},{},{},{}",
            e.scene_id,
            e.im_id,
            e.obj_id,
            num(e.score),
            r.join(" "),
            t.join(" "),
            num(e.time)
        ));
    }
    lines.join("\n")
}

/// Write a results file atomically. Refuses rows whose image carries two different times:
/// the time is per image and must be the same on all its rows.
pub fn write_results(path: &Path, rows: &[Estimate]) -> Result<()> {
    let mut times: BTreeMap<(u32, u32), f64> = BTreeMap::new();
    for e in rows {
        let t = *times.entry((e.scene_id, e.im_id)).or_insert(e.time);
        if t.to_bits() != e.time.to_bits() {
            return Err(BopError::invalid(
                path,
                format!(
                    "scene {} image {}: rows carry times {t} and {}; expected one time per image",
                    e.scene_id, e.im_id, e.time
                ),
            ));
        }
    }
    x0_core::fsutil::atomic_write(path, format_results(rows).as_bytes())
        .map_err(|e| BopError::io(path, e))
}

/// `METHOD_DATASET-SPLIT[-SPLITTYPE][_ID].EXT` as the toolkit's `parse_result_filename` reads it.
#[derive(Clone, Debug, PartialEq)]
pub struct ResultFileName {
    pub method: String,
    pub dataset: String,
    pub split: String,
    pub split_type: Option<String>,
    pub id: Option<String>,
    pub extension: String,
}

impl ResultFileName {
    pub fn parse(file_name: &str) -> std::result::Result<Self, String> {
        let expected = "expected METHOD_DATASET-SPLIT[-SPLITTYPE][_ID].csv with no `_` in METHOD";
        let (stem, ext) = file_name
            .split_once('.')
            .ok_or_else(|| format!("{file_name:?} has no extension; {expected}"))?;
        let parts: Vec<&str> = stem.split('_').collect();
        if parts.len() < 2 || parts[0].is_empty() {
            return Err(format!("{file_name:?}: {expected}"));
        }
        let ds: Vec<&str> = parts[1].split('-').collect();
        if !(2..=3).contains(&ds.len()) || ds.iter().any(|s| s.is_empty()) {
            return Err(format!(
                "{file_name:?}: the part after the method, {:?}, must be DATASET-SPLIT or DATASET-SPLIT-SPLITTYPE",
                parts[1]
            ));
        }
        let id = (parts.len() > 2).then(|| parts[2..].join("_"));
        Ok(ResultFileName {
            method: parts[0].to_string(),
            dataset: ds[0].to_string(),
            split: ds[1].to_string(),
            split_type: ds.get(2).map(|s| s.to_string()),
            id,
            extension: ext.to_string(),
        })
    }

    /// `METHOD_DATASET-SPLIT[-TYPE].csv`; the method must not contain `_`.
    pub fn format(method: &str, dataset: &str, split: &str, split_type: Option<&str>) -> String {
        let method = method.replace('_', "-");
        match split_type {
            Some(t) => format!("{method}_{dataset}-{split}-{t}.csv"),
            None => format!("{method}_{dataset}-{split}.csv"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn est(scene: u32, im: u32, obj: u32, time: f64) -> Estimate {
        Estimate {
            scene_id: scene,
            im_id: im,
            obj_id: obj,
            score: 0.5,
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            t: [1.5, -2.0, 1e-7],
            time,
        }
    }

    #[test]
    fn round_trip_is_exact() {
        let rows = vec![est(1, 2, 3, 0.25), est(1, 2, 4, 0.25), est(2, 0, 1, -1.0)];
        let text = format_results(&rows);
        assert!(text.starts_with(HEADER) && !text.ends_with('\n'));
        let back = parse_results(&text);
        assert!(back.has_header && back.errors.is_empty());
        let got: Vec<Estimate> = back.rows.into_iter().map(|(_, e)| e).collect();
        assert_eq!(got, rows);
    }

    #[test]
    fn toolkit_tolerances() {
        // CRLF, spaces around fields, a trailing newline, no header.
        let text =
            " 1 , 2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 100,-1\r\n1,2,4,nan,1 0 0 0 1 0 0 0 1,0 0 1,-1\r\n";
        let p = parse_results(text);
        assert!(!p.has_header);
        assert!(p.errors.is_empty(), "{:?}", p.errors);
        assert_eq!(p.rows.len(), 2);
        assert!(p.rows[1].1.score.is_nan());
        // A blank line is an error, as in the toolkit.
        let p = parse_results("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 1,1\n\n");
        assert_eq!(p.errors.len(), 1);
        assert_eq!(p.errors[0].line, 2);
        assert_eq!(p.errors[0].kind, RowErrorKind::FieldCount);
    }

    #[test]
    fn writer_refuses_two_times_per_image() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x_y-test.csv");
        let err = write_results(&p, &[est(1, 2, 3, 0.25), est(1, 2, 4, 0.5)]).unwrap_err();
        assert!(err.to_string().contains("one time per image"));
        assert!(!p.exists());
    }

    #[test]
    fn file_names() {
        let n = ResultFileName::parse("cnos-fastsammegapose_lmo-test_16ab01bd.csv").unwrap();
        assert_eq!(
            (n.method.as_str(), n.dataset.as_str(), n.split.as_str()),
            ("cnos-fastsammegapose", "lmo", "test")
        );
        assert_eq!(n.id.as_deref(), Some("16ab01bd"));
        let n = ResultFileName::parse("m_tless-test-primesense.csv").unwrap();
        assert_eq!(n.split_type.as_deref(), Some("primesense"));
        assert!(ResultFileName::parse("results.csv").is_err());
        assert!(ResultFileName::parse("m_lmo.csv").is_err());
        assert_eq!(
            ResultFileName::format("my_method", "ycbv", "test", None),
            "my-method_ycbv-test.csv"
        );
    }
}
