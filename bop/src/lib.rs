//! Typed readers and writers for the BOP formats, as the official toolkit (thodan/bop_toolkit)
//! reads and writes them. Every malformed file gives a [`BopError`] that names the file, the
//! JSON path or line, and what was expected; nothing here panics on bad input.

#![forbid(unsafe_code)]

pub mod detections;
pub mod gt_results;
pub mod image;
pub mod layout;
pub mod models;
pub mod ply;
pub mod registry;
pub mod results;
pub mod scene;
#[cfg(any(test, feature = "test-data"))]
pub mod test_data;
pub mod validate;

use serde::Serialize;
use serde::de::DeserializeOwned;
use std::path::{Path, PathBuf};

pub use layout::DatasetLayout;

/// The most pixels an image or mask read from a file may claim (16384², 268 M): a size a file
/// states is checked against this before anything is allocated for it.
pub const MAX_PIXELS: u64 = 1 << 28;

/// A BOP Challenge task: which targets file a run, an evaluation or a score reads.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Task {
    /// 6D localization: recall and AR over `test_targets_bop19.json`.
    #[default]
    Bop19,
    /// 6D detection: AP over `test_targets_bop24.json`.
    Bop24,
}

impl Task {
    pub fn as_str(self) -> &'static str {
        match self {
            Task::Bop19 => "bop19",
            Task::Bop24 => "bop24",
        }
    }

    /// The task's targets file in a dataset.
    pub fn targets_path(self, layout: &DatasetLayout) -> PathBuf {
        match self {
            Task::Bop19 => layout.targets_bop19_path(),
            Task::Bop24 => layout.targets_bop24_path(),
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Task {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "bop19" => Ok(Task::Bop19),
            "bop24" => Ok(Task::Bop24),
            other => Err(format!("task `{other}`: expected bop19 or bop24")),
        }
    }
}

/// An error reading or writing a BOP file.
#[derive(Debug, thiserror::Error)]
pub enum BopError {
    #[error("cannot access {}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: at JSON path `{json_path}`: {message}", path.display())]
    Json {
        path: PathBuf,
        json_path: String,
        message: String,
    },
    #[error("{}: line {line}: {message}", path.display())]
    Line {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{}: {message}", path.display())]
    Invalid { path: PathBuf, message: String },
}

/// Whether an I/O error is the storage's, not the file's: a full disk or quota, a stale NFS
/// handle, a device I/O error, a timeout or an interrupted call. Retrying may succeed; a file
/// that is missing, unreadable by permission or malformed will not change.
pub fn io_is_transient(e: &std::io::Error) -> bool {
    use std::io::ErrorKind::*;
    /// EIO on Linux and the BSDs; the standard library leaves it uncategorised.
    const EIO: i32 = 5;
    matches!(
        e.kind(),
        StorageFull
            | QuotaExceeded
            | StaleNetworkFileHandle
            | TimedOut
            | Interrupted
            | WouldBlock
            | ResourceBusy
            | NetworkDown
            | NetworkUnreachable
            | HostUnreachable
            | ConnectionReset
            | ConnectionAborted
    ) || (cfg!(unix) && e.raw_os_error() == Some(EIO))
}

impl BopError {
    /// Whether retrying could succeed ([`io_is_transient`]); content errors never are.
    pub fn is_transient(&self) -> bool {
        match self {
            BopError::Io { source, .. } => io_is_transient(source),
            _ => false,
        }
    }

    pub fn io(path: &Path, source: std::io::Error) -> Self {
        BopError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub fn invalid(path: &Path, message: impl Into<String>) -> Self {
        BopError::Invalid {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }

    pub fn json(path: &Path, json_path: impl Into<String>, message: impl Into<String>) -> Self {
        BopError::Json {
            path: path.to_path_buf(),
            json_path: json_path.into(),
            message: message.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, BopError>;

/// Read and deserialise a JSON file; errors name the file, the JSON path (e.g. `3[0].cam_R_m2c`)
/// and serde's description with line and column.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let bytes = std::fs::read(path).map_err(|e| BopError::io(path, e))?;
    parse_json(path, &bytes)
}

/// Deserialise JSON bytes that came from `path` (used for error messages only).
pub fn parse_json<T: DeserializeOwned>(path: &Path, bytes: &[u8]) -> Result<T> {
    let de = &mut serde_json::Deserializer::from_slice(bytes);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let json_path = e.path().to_string();
        let inner = e.into_inner();
        BopError::json(path, json_path, inner.to_string())
    })
}

/// Serialise in the toolkit's layout (`inout.save_json`): a top-level object or list with one
/// compact entry per line. Written atomically.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = to_bop_json_string(value).map_err(|e| BopError::invalid(path, e.to_string()))?;
    x0_core::fsutil::atomic_write(path, text.as_bytes()).map_err(|e| BopError::io(path, e))
}

/// The toolkit's JSON layout as a string.
pub fn to_bop_json_string<T: Serialize>(value: &T) -> serde_json::Result<String> {
    let v = serde_json::to_value(value)?;
    let mut out = String::new();
    match &v {
        serde_json::Value::Object(map) => {
            out.push_str("{\n");
            let n = map.len();
            for (i, (k, val)) in map.iter().enumerate() {
                out.push_str(&format!("  {}: {}", serde_json::to_string(k)?, val));
                if i + 1 != n {
                    out.push(',');
                }
                out.push('\n');
            }
            out.push('}');
        }
        serde_json::Value::Array(items) => {
            out.push_str("[\n");
            let n = items.len();
            for (i, val) in items.iter().enumerate() {
                out.push_str(&format!("  {val}"));
                if i + 1 != n {
                    out.push(',');
                }
                out.push('\n');
            }
            out.push(']');
        }
        other => out.push_str(&other.to_string()),
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    #[test]
    fn storage_errors_are_transient_and_content_errors_are_not() {
        let p = std::path::Path::new("scene_gt.json");
        let io = |code: i32| super::BopError::io(p, std::io::Error::from_raw_os_error(code));
        // ENOSPC, EDQUOT, ESTALE, EIO, ETIMEDOUT on Linux.
        for code in [28, 122, 116, 5, 110] {
            assert!(io(code).is_transient(), "errno {code}");
        }
        // ENOENT, EACCES, EISDIR: the file, not the storage.
        for code in [2, 13, 21] {
            assert!(!io(code).is_transient(), "errno {code}");
        }
        assert!(!super::BopError::invalid(p, "bad").is_transient());
    }

    #[test]
    fn json_errors_name_file_and_path() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.json");
        std::fs::write(&p, br#"{"1": {"a": [1, 2, "x"]}}"#).unwrap();
        let err = read_json::<BTreeMap<u32, BTreeMap<String, Vec<f64>>>>(&p).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("x.json"), "{msg}");
        assert!(msg.contains("1.a[2]"), "{msg}");
        assert!(msg.contains("expected f64"), "{msg}");
    }

    #[test]
    fn numeric_keys_sort_numerically_in_output() {
        let mut m = BTreeMap::new();
        m.insert(10u32, 1);
        m.insert(2u32, 2);
        let s = to_bop_json_string(&m).unwrap();
        // serde_json's map keeps insertion order of the BTreeMap (numeric).
        assert_eq!(s, "{\n  \"2\": 2,\n  \"10\": 1\n}");
    }
}
