//! An attempt's files: the manifest of its artifacts (path, size, SHA-256) sent with the
//! completion, and the tail of its log sent with a failure.

use std::path::Path;
use x0_protocol::wire::ArtifactEntry;

/// The artifacts under `dir`, sorted by path, each with its size and SHA-256.
pub(crate) fn manifest(dir: &Path) -> std::io::Result<Vec<ArtifactEntry>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d)? {
            let p = e?.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p
                    .strip_prefix(dir)
                    .expect("inside")
                    .to_string_lossy()
                    .into_owned();
                out.push(ArtifactEntry {
                    size: std::fs::metadata(&p)?.len(),
                    sha256: x0_core::fsutil::sha256_file(&p)?,
                    path: rel,
                });
            }
        }
    }
    out.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(out)
}

/// The last `max` bytes of the log at `p` (empty when it cannot be read).
pub(crate) fn log_tail(p: &Path, max: u64) -> String {
    use std::io::{Read, Seek, SeekFrom};
    let Ok(mut f) = std::fs::File::open(p) else {
        return String::new();
    };
    let len = f.metadata().map(|m| m.len()).unwrap_or(0);
    let _ = f.seek(SeekFrom::Start(len.saturating_sub(max)));
    let mut buf = Vec::new();
    let _ = f.read_to_end(&mut buf);
    String::from_utf8_lossy(&buf).into_owned()
}
