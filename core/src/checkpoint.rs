//! Checkpoints a job leaves behind so that its next attempt resumes where this one stopped.
//!
//! A job's checkpoints live under one folder (`RUN/checkpoints/<area>/<key>/`), one subfolder
//! per attempt (`attempt-N/`), so that two attempts of a job (a stale one and its successor)
//! never write the same file. A resuming attempt reads every attempt's files and takes the
//! newest that is whole and was made from the same inputs.
//!
//! Each file is sealed: `X0CK`, the format version, the 32-byte fingerprint of the inputs it
//! was made from, the payload's length, the payload, and the SHA-256 of all that. A file is
//! refused (never trusted, never a panic) when it is short, claims another length than it has,
//! fails its checksum or carries another fingerprint.

use std::io;
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 4] = b"X0CK";
const VERSION: u32 = 1;
/// Magic, version, fingerprint, payload length.
const HEADER: usize = 4 + 4 + 32 + 8;
const DIGEST: usize = 32;

/// The inputs a checkpoint was made from, as a SHA-256 digest.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fingerprint(pub [u8; 32]);

impl Fingerprint {
    /// The digest of `parts`, each length-prefixed (so that `["ab", "c"]` ≠ `["a", "bc"]`).
    pub fn of(parts: &[&[u8]]) -> Fingerprint {
        use sha2::Digest;
        let mut h = sha2::Sha256::new();
        for p in parts {
            h.update((p.len() as u64).to_le_bytes());
            h.update(p);
        }
        Fingerprint(h.finalize().into())
    }
}

/// Why a checkpoint file was refused.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum CheckpointError {
    #[error("{len} bytes: shorter than a checkpoint's header and checksum")]
    Short { len: usize },
    #[error("not an x0 checkpoint (no X0CK magic)")]
    Magic,
    #[error("format version {found}, expected {VERSION}")]
    Version { found: u32 },
    #[error("claims a {claimed}-byte payload but holds {held} bytes")]
    Length { claimed: u64, held: usize },
    #[error("checksum mismatch (a torn or altered file)")]
    Checksum,
    #[error("made from other inputs (parameters, views or artifacts changed)")]
    OtherInputs,
}

/// `payload` sealed with `fingerprint`.
pub fn seal(fingerprint: &Fingerprint, payload: &[u8]) -> Vec<u8> {
    use sha2::Digest;
    let mut out = Vec::with_capacity(HEADER + payload.len() + DIGEST);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&fingerprint.0);
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(payload);
    let digest: [u8; 32] = sha2::Sha256::digest(&out).into();
    out.extend_from_slice(&digest);
    out
}

/// The payload of a sealed file, if it is whole and made from `fingerprint`'s inputs.
pub fn unseal<'a>(bytes: &'a [u8], fingerprint: &Fingerprint) -> Result<&'a [u8], CheckpointError> {
    use sha2::Digest;
    if bytes.len() < HEADER + DIGEST {
        return Err(CheckpointError::Short { len: bytes.len() });
    }
    if &bytes[..4] != MAGIC {
        return Err(CheckpointError::Magic);
    }
    let found = u32::from_le_bytes(bytes[4..8].try_into().expect("4 bytes"));
    if found != VERSION {
        return Err(CheckpointError::Version { found });
    }
    let claimed = u64::from_le_bytes(bytes[40..48].try_into().expect("8 bytes"));
    let held = bytes.len() - HEADER - DIGEST;
    if claimed != held as u64 {
        return Err(CheckpointError::Length { claimed, held });
    }
    let (body, digest) = bytes.split_at(bytes.len() - DIGEST);
    if sha2::Sha256::digest(body).as_slice() != digest {
        return Err(CheckpointError::Checksum);
    }
    if bytes[8..40] != fingerprint.0 {
        return Err(CheckpointError::OtherInputs);
    }
    Ok(&body[HEADER..])
}

/// One job's checkpoint folder, as seen by one of its attempts.
#[derive(Clone, Debug)]
pub struct Checkpoints {
    /// The job's folder (`RUN/checkpoints/<area>/<key>`), shared by its attempts.
    pub root: PathBuf,
    /// This attempt's number: it writes into `root/attempt-N/` alone.
    pub attempt: i64,
}

impl Checkpoints {
    /// This attempt's own folder.
    pub fn own_dir(&self) -> PathBuf {
        self.root.join(format!("attempt-{}", self.attempt))
    }

    /// Seal `payload` and write it atomically as `name` in this attempt's folder.
    pub fn write(&self, name: &str, fingerprint: &Fingerprint, payload: &[u8]) -> io::Result<()> {
        let dir = self.own_dir();
        std::fs::create_dir_all(&dir)?;
        crate::fsutil::atomic_write(&dir.join(name), &seal(fingerprint, payload))
    }

    /// Every attempt's file called `name`, newest attempt first.
    pub fn find(&self, name: &str) -> Vec<PathBuf> {
        self.attempt_dirs()
            .into_iter()
            .map(|d| d.join(name))
            .filter(|p| p.is_file())
            .collect()
    }

    /// Every attempt's files whose names start with `prefix`, as (name, path), names
    /// descending, and within a name the newest attempt first.
    pub fn list(&self, prefix: &str) -> Vec<(String, PathBuf)> {
        let mut out = Vec::new();
        for d in self.attempt_dirs() {
            let Ok(entries) = std::fs::read_dir(&d) else {
                continue;
            };
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if name.starts_with(prefix) && !name.ends_with(".tmp") {
                    out.push((name, e.path()));
                }
            }
        }
        // Stable: equal names keep the attempts' newest-first order.
        out.sort_by(|a, b| b.0.cmp(&a.0));
        out
    }

    /// Remove this attempt's files called `prefix…` other than `keep`.
    pub fn prune(&self, prefix: &str, keep: &str) {
        let Ok(entries) = std::fs::read_dir(self.own_dir()) else {
            return;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with(prefix) && name != keep {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }

    /// The attempts' folders, newest attempt first.
    fn attempt_dirs(&self) -> Vec<PathBuf> {
        let Ok(entries) = std::fs::read_dir(&self.root) else {
            return Vec::new();
        };
        let mut dirs: Vec<(i64, PathBuf)> = entries
            .flatten()
            .filter_map(|e| {
                let n = e.file_name().to_string_lossy().into_owned();
                let a = n.strip_prefix("attempt-")?.parse().ok()?;
                Some((a, e.path()))
            })
            .collect();
        dirs.sort_by_key(|d| std::cmp::Reverse(d.0));
        dirs.into_iter().map(|(_, p)| p).collect()
    }
}

/// Read and unseal `path`: the payload, or why it was refused (an unreadable file included).
pub fn read(path: &Path, fingerprint: &Fingerprint) -> Result<Vec<u8>, String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    unseal(&bytes, fingerprint)
        .map(<[u8]>::to_vec)
        .map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sealed_payload_comes_back_and_every_damage_is_refused() {
        let fp = Fingerprint::of(&[b"params", b"views"]);
        let sealed = seal(&fp, b"the state");
        assert_eq!(unseal(&sealed, &fp), Ok(&b"the state"[..]));
        // Other inputs, even with the same bytes concatenated differently.
        let other = Fingerprint::of(&[b"param", b"sviews"]);
        assert_ne!(fp, other);
        assert_eq!(unseal(&sealed, &other), Err(CheckpointError::OtherInputs));
        // A flipped payload byte, a cut file, a file that claims more than it holds.
        let mut flipped = sealed.clone();
        flipped[HEADER + 2] ^= 1;
        assert_eq!(unseal(&flipped, &fp), Err(CheckpointError::Checksum));
        assert_eq!(
            unseal(&sealed[..sealed.len() - 1], &fp),
            Err(CheckpointError::Length {
                claimed: 9,
                held: 8
            })
        );
        let mut huge = sealed.clone();
        huge[40..48].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(matches!(
            unseal(&huge, &fp),
            Err(CheckpointError::Length { .. })
        ));
        assert_eq!(
            unseal(&sealed[..10], &fp),
            Err(CheckpointError::Short { len: 10 })
        );
        let mut magic = sealed.clone();
        magic[0] = b'Y';
        assert_eq!(unseal(&magic, &fp), Err(CheckpointError::Magic));
    }

    #[test]
    fn files_are_found_across_attempts_newest_first_and_pruned_in_ones_own_folder() {
        let tmp = tempfile::tempdir().unwrap();
        let fp = Fingerprint::of(&[b"x"]);
        let first = Checkpoints {
            root: tmp.path().join("job"),
            attempt: 1,
        };
        let second = Checkpoints {
            attempt: 2,
            ..first.clone()
        };
        first.write("fit-00000100", &fp, b"a").unwrap();
        first.write("fit-00000200", &fp, b"b").unwrap();
        second.write("fit-00000200", &fp, b"c").unwrap();
        second.write("img-000001", &fp, b"d").unwrap();
        let names: Vec<String> = second.list("fit-").into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, ["fit-00000200", "fit-00000200", "fit-00000100"]);
        // Of two files of one name, the newer attempt's comes first.
        let newest = &second.list("fit-")[0].1;
        assert_eq!(read(newest, &fp).unwrap(), b"c");
        assert_eq!(second.find("fit-00000100").len(), 1);
        first.prune("fit-", "fit-00000200");
        assert_eq!(second.list("fit-").len(), 2);
        assert_eq!(second.list("img-").len(), 1);
    }
}
