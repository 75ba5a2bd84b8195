//! The run folder on shared storage: `run.toml`, `token` (0600), `tls/` (certificate and key),
//! `coordinator.json` (rendezvous), `snapshots/`, job artifacts and logs. The database itself
//! lives on the coordinator's local disk (`run.toml` says where).

use serde::{Deserialize, Serialize};
use std::io::Read;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {message}", path.display())]
    Invalid { path: PathBuf, message: String },
}

type Result<T> = std::result::Result<T, RunDirError>;

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RunDirError + '_ {
    move |source| RunDirError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// `run.toml`: what the run is.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunConfig {
    pub dataset: Option<String>,
    pub split: Option<String>,
    pub task: Option<String>,
    /// The queue database on the coordinator's local disk.
    pub db_path: PathBuf,
    pub created_at_ms: i64,
    /// The descriptor of templates and crops (`gradient`, `dinov2`), as planned.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features: Option<String>,
    /// The DINOv2 weight file, absolute.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<PathBuf>,
    /// The DINOv2 block used (default: the last).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layer: Option<usize>,
    /// DINOv2's descriptor grid (`shifted`; absent: one per patch).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grid: Option<String>,
    /// The banks' PCA width (absent: the full width).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pca: Option<usize>,
    /// The banks' template edge, pixels (absent: the default).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub template_size: Option<u32>,
}

/// `coordinator.json`: how workers find the coordinator.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Rendezvous {
    pub url: String,
    pub host: String,
    pub port: u16,
    pub pid: u32,
    pub started_at_ms: i64,
    /// The coordinator stopped with nothing pending or leased: a worker that finds this exits
    /// 0 at once (an array task that starts late) instead of waiting for it.
    #[serde(default)]
    pub finished: bool,
}

#[derive(Clone, Debug)]
pub struct RunDir {
    pub root: PathBuf,
}

pub fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "localhost".into())
}

impl RunDir {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        RunDir { root: root.into() }
    }
    pub fn token_path(&self) -> PathBuf {
        self.root.join("token")
    }
    pub fn rendezvous_path(&self) -> PathBuf {
        self.root.join("coordinator.json")
    }
    pub fn config_path(&self) -> PathBuf {
        self.root.join("run.toml")
    }
    pub fn snapshots_dir(&self) -> PathBuf {
        self.root.join("snapshots")
    }
    /// `tls/`: the run's self-signed certificate (`cert.pem`) and its key (`key.pem`, 0600),
    /// made by `x0 plan` with the token (or by a coordinator that finds none); clients pin
    /// `cert.pem`.
    pub fn tls_dir(&self) -> PathBuf {
        self.root.join("tls")
    }

    /// The default database location: node-local `$TMPDIR/x0-queue-<hash of the run path>/`.
    pub fn default_db_path(&self) -> PathBuf {
        use sha2::Digest;
        let canon = self
            .root
            .canonicalize()
            .unwrap_or_else(|_| self.root.clone());
        let h = sha2::Sha256::digest(canon.to_string_lossy().as_bytes());
        let hex: String = h.iter().take(6).map(|b| format!("{b:02x}")).collect();
        std::env::temp_dir()
            .join(format!("x0-queue-{hex}"))
            .join("queue.db")
    }

    /// Create the token (32 random bytes, hex, mode 0600) unless it exists.
    pub fn ensure_token(&self) -> Result<String> {
        let p = self.token_path();
        if p.exists() {
            return self.read_token();
        }
        let token = random_hex(32).map_err(io(Path::new("/dev/urandom")))?;
        std::fs::create_dir_all(&self.root).map_err(io(&self.root))?;
        {
            use std::io::Write;
            use std::os::unix::fs::OpenOptionsExt;
            let mut f = std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .mode(0o600)
                .open(&p)
                .map_err(io(&p))?;
            f.write_all(token.as_bytes()).map_err(io(&p))?;
        }
        Ok(token)
    }

    pub fn read_token(&self) -> Result<String> {
        read_token_file(&self.token_path())
    }

    pub fn write_config(&self, c: &RunConfig) -> Result<()> {
        let p = self.config_path();
        let text = toml::to_string(c).map_err(|e| RunDirError::Invalid {
            path: p.clone(),
            message: e.to_string(),
        })?;
        x0_core::fsutil::atomic_write(&p, text.as_bytes()).map_err(io(&p))
    }

    /// `coordinator.epoch`: how many times a coordinator has started on this run. It lives in
    /// the run folder (shared storage on a cluster), not in the database, so that it survives a
    /// database restored from an older snapshot.
    pub fn epoch_path(&self) -> PathBuf {
        self.root.join("coordinator.epoch")
    }

    /// Count one more coordinator start and return its epoch (1 for the first start).
    pub fn next_epoch(&self) -> Result<u64> {
        let p = self.epoch_path();
        let last = match std::fs::read_to_string(&p) {
            Ok(t) => t.trim().parse::<u64>().map_err(|e| RunDirError::Invalid {
                path: p.clone(),
                message: format!("{e}; expected the number of coordinator starts"),
            })?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
            Err(e) => return Err(io(&p)(e)),
        };
        let next = last + 1;
        x0_core::fsutil::atomic_write(&p, format!("{next}\n").as_bytes()).map_err(io(&p))?;
        Ok(next)
    }

    pub fn read_config(&self) -> Result<RunConfig> {
        let p = self.config_path();
        let text = std::fs::read_to_string(&p).map_err(io(&p))?;
        toml::from_str(&text).map_err(|e| RunDirError::Invalid {
            path: p.clone(),
            message: format!("{e}; expected the run.toml that `x0 plan` writes"),
        })
    }

    pub fn write_rendezvous(&self, r: &Rendezvous) -> Result<()> {
        let p = self.rendezvous_path();
        let text = serde_json::to_string_pretty(r).expect("serialisable");
        x0_core::fsutil::atomic_write(&p, text.as_bytes()).map_err(io(&p))
    }

    pub fn read_rendezvous(&self) -> Result<Rendezvous> {
        let p = self.rendezvous_path();
        let text = std::fs::read_to_string(&p).map_err(io(&p))?;
        serde_json::from_str(&text).map_err(|e| RunDirError::Invalid {
            path: p.clone(),
            message: e.to_string(),
        })
    }

    /// The newest `snapshots/queue-*.db`.
    pub fn newest_snapshot(&self) -> Option<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(self.snapshots_dir())
            .ok()?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().is_some_and(|e| e == "db")
                    && p.file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with("queue-"))
            })
            .collect();
        v.sort();
        v.pop()
    }
}

pub fn read_token_file(p: &Path) -> Result<String> {
    let t = std::fs::read_to_string(p)
        .map_err(io(p))?
        .trim()
        .to_string();
    if t.is_empty() {
        return Err(RunDirError::Invalid {
            path: p.to_path_buf(),
            message: "the token file is empty".into(),
        });
    }
    Ok(t)
}

/// `n` random bytes from the kernel, as hex: the token, lease secrets (one per lease, so
/// `/dev/urandom` is opened once per process, not per call).
pub fn random_hex(n: usize) -> std::io::Result<String> {
    static URANDOM: std::sync::OnceLock<std::fs::File> = std::sync::OnceLock::new();
    let f = match URANDOM.get() {
        Some(f) => f,
        None => {
            let opened = std::fs::File::open("/dev/urandom")?;
            URANDOM.get_or_init(|| opened)
        }
    };
    let mut bytes = vec![0u8; n];
    (&*f).read_exact(&mut bytes)?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Constant-time comparison of two secrets.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}
