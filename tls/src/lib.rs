//! TLS for the coordinator's HTTP API, so that the bearer token and the job traffic never cross
//! a cluster network in cleartext.
//!
//! Trust is by pinning, not by a certificate authority: each run has one self-signed
//! certificate (`RUN/tls/cert.pem`, its key `RUN/tls/key.pem` readable by the owner only),
//! generated beside the token. The coordinator serves it; every client (worker, `x0 status`,
//! `x0 retry`) accepts exactly that certificate, byte for byte, and nothing else, whatever host
//! name it was reached by. On Kubernetes the pair comes from a Secret instead of the run folder.
//!
//! One crypto provider (ring) for the server, the clients and certificate generation;
//! [`http_client`] builds every HTTP client x0 uses, so none is built without it.

#![forbid(unsafe_code)]

use rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
use rustls::crypto::{CryptoProvider, WebPkiSupportedAlgorithms};
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer, ServerName, UnixTime};
use rustls::{DigitallySignedStruct, SignatureScheme};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// A PEM file larger than this is refused before it is read whole.
const MAX_PEM_BYTES: u64 = 1 << 20;

#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {message}", path.display())]
    Pem { path: PathBuf, message: String },
    #[error("generating the run's TLS certificate: {0}")]
    Generate(String),
    #[error("TLS configuration: {0}")]
    Config(String),
    #[error(
        "the coordinator at {url} serves HTTPS but no certificate to pin was given: pass --tls-cert (the coordinator's cert.pem), or run where RUN/tls/cert.pem is readable"
    )]
    NoPin { url: String },
    #[error("building the HTTP client: {0}")]
    Client(String),
}

pub type Result<T> = std::result::Result<T, TlsError>;

/// Where a certificate and its private key are (PEM).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Identity {
    pub cert: PathBuf,
    pub key: PathBuf,
}

impl Identity {
    /// `DIR/cert.pem` and `DIR/key.pem` (the run's pair is in `RUN/tls/`).
    pub fn in_dir(dir: &Path) -> Self {
        Identity {
            cert: dir.join("cert.pem"),
            key: dir.join("key.pem"),
        }
    }

    /// Generate a new self-signed pair here unless both files exist; `hosts` become its
    /// subject alternative names (for tools like curl that check names; x0's clients pin the
    /// certificate itself). The key is written with mode 0600 before the certificate, so a
    /// certificate on disk always has its key.
    pub fn ensure(&self, hosts: &[String]) -> Result<&Self> {
        if self.cert.exists() && self.key.exists() {
            return Ok(self);
        }
        let mut names: Vec<String> = hosts.to_vec();
        for n in ["localhost", "127.0.0.1"] {
            if !names.iter().any(|h| h == n) {
                names.push(n.to_string());
            }
        }
        let made = rcgen::generate_simple_self_signed(names)
            .map_err(|e| TlsError::Generate(e.to_string()))?;
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| TlsError::Io { path, source }
        };
        x0_core::fsutil::atomic_write_private(
            &self.key,
            made.signing_key.serialize_pem().as_bytes(),
        )
        .map_err(io(&self.key))?;
        x0_core::fsutil::atomic_write(&self.cert, made.cert.pem().as_bytes())
            .map_err(io(&self.cert))?;
        Ok(self)
    }
}

/// The crypto provider of every TLS use in x0: ring. rustls deprecates it (since 0.23.48) for
/// lacking post-quantum key exchange; aws-lc-rs has it but needs a C toolchain build several
/// times longer. The traffic is a run's job queue inside one cluster, whose token lives for the
/// run: classical ECDHE is what it needs.
#[allow(deprecated)]
pub fn provider() -> Arc<CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// Read a PEM file of at most [`MAX_PEM_BYTES`].
fn read_pem(path: &Path) -> Result<Vec<u8>> {
    let io = |source| TlsError::Io {
        path: path.to_path_buf(),
        source,
    };
    let f = std::fs::File::open(path).map_err(io)?;
    let mut bytes = Vec::new();
    f.take(MAX_PEM_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() as u64 > MAX_PEM_BYTES {
        return Err(TlsError::Pem {
            path: path.to_path_buf(),
            message: format!(
                "larger than {MAX_PEM_BYTES} bytes; expected one PEM certificate or key"
            ),
        });
    }
    Ok(bytes)
}

/// The first certificate of a PEM file.
pub fn load_cert(path: &Path) -> Result<CertificateDer<'static>> {
    let bytes = read_pem(path)?;
    CertificateDer::pem_slice_iter(&bytes)
        .next()
        .ok_or_else(|| TlsError::Pem {
            path: path.to_path_buf(),
            message: "no CERTIFICATE block; expected the coordinator's cert.pem".into(),
        })?
        .map_err(|e| TlsError::Pem {
            path: path.to_path_buf(),
            message: format!("{e}; expected the coordinator's cert.pem"),
        })
}

fn load_key(path: &Path) -> Result<PrivateKeyDer<'static>> {
    let bytes = read_pem(path)?;
    PrivateKeyDer::from_pem_slice(&bytes).map_err(|e| TlsError::Pem {
        path: path.to_path_buf(),
        message: format!("{e}; expected the coordinator's key.pem (a PEM private key)"),
    })
}

/// The coordinator's server configuration: this certificate and key, HTTP/1.1.
pub fn server_config(id: &Identity) -> Result<Arc<rustls::ServerConfig>> {
    let cert = load_cert(&id.cert)?;
    let key = load_key(&id.key)?;
    let mut cfg = rustls::ServerConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| TlsError::Config(e.to_string()))?
        .with_no_client_auth()
        .with_single_cert(vec![cert], key)
        .map_err(|e| {
            TlsError::Config(format!(
                "{} with {}: {e}",
                id.cert.display(),
                id.key.display()
            ))
        })?;
    cfg.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(Arc::new(cfg))
}

/// Accepts exactly one certificate (byte for byte) and checks the handshake's signatures
/// against it; host names, dates and chains do not matter, since nothing else is trusted.
#[derive(Debug)]
struct Pinned {
    cert: CertificateDer<'static>,
    algorithms: WebPkiSupportedAlgorithms,
}

impl ServerCertVerifier for Pinned {
    fn verify_server_cert(
        &self,
        end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _server_name: &ServerName<'_>,
        _ocsp_response: &[u8],
        _now: UnixTime,
    ) -> std::result::Result<ServerCertVerified, rustls::Error> {
        if end_entity.as_ref() == self.cert.as_ref() {
            Ok(ServerCertVerified::assertion())
        } else {
            Err(rustls::Error::General(
                "the server's certificate is not the pinned one (another run's coordinator, or someone else)".into(),
            ))
        }
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> std::result::Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls12_signature(message, cert, dss, &self.algorithms)
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> std::result::Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls13_signature(message, cert, dss, &self.algorithms)
    }

    fn supported_verify_schemes(&self) -> Vec<SignatureScheme> {
        self.algorithms.supported_schemes()
    }
}

/// A client configuration of `provider`'s safe default protocol versions, its trust still to
/// be chosen.
fn client_builder(
    provider: Arc<CryptoProvider>,
) -> Result<rustls::ConfigBuilder<rustls::ClientConfig, rustls::WantsVerifier>> {
    rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| TlsError::Config(e.to_string()))
}

/// A client configuration that trusts the certificate in `pin` and nothing else.
pub fn pinned_client_config(pin: &Path) -> Result<rustls::ClientConfig> {
    let provider = provider();
    let verifier = Pinned {
        cert: load_cert(pin)?,
        algorithms: provider.signature_verification_algorithms,
    };
    let mut cfg = client_builder(provider)?
        .dangerous()
        .with_custom_certificate_verifier(Arc::new(verifier))
        .with_no_client_auth();
    cfg.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(cfg)
}

/// Every HTTP client x0 builds: plain HTTP, or HTTPS to the coordinator whose certificate is
/// `pin`. An `https://` URL without a pin is refused ([`TlsError::NoPin`]); a pin is only
/// read when the URL is `https://`.
pub fn http_client(
    url: &str,
    pin: Option<&Path>,
    timeout: Option<Duration>,
) -> Result<reqwest::Client> {
    let https = url.starts_with("https://");
    let mut b = reqwest::Client::builder();
    if let Some(t) = timeout {
        b = b.timeout(t);
    }
    let tls = match (https, pin) {
        (true, Some(p)) => pinned_client_config(p)?,
        (true, None) => return Err(TlsError::NoPin { url: url.into() }),
        // Plain HTTP: a configuration is still needed to build the client; it trusts nothing.
        (false, _) => client_builder(provider())?
            .with_root_certificates(rustls::RootCertStore::empty())
            .with_no_client_auth(),
    };
    b.tls_backend_preconfigured(tls)
        .build()
        .map_err(|e| TlsError::Client(e.to_string()))
}

/// `e` and its causes, outermost first. An `io::Error`'s `source` skips the error it wraps
/// (which may be another `io::Error`, as hyper's connector nests them), so that one is
/// followed instead.
pub fn causes<'a>(
    e: &'a (dyn std::error::Error + 'static),
) -> impl Iterator<Item = &'a (dyn std::error::Error + 'static)> {
    std::iter::successors(Some(e), |err| {
        let wrapped = err
            .downcast_ref::<std::io::Error>()
            .and_then(|io| io.get_ref())
            .map(|inner| inner as &(dyn std::error::Error + 'static));
        wrapped.or_else(|| err.source())
    })
}

/// Whether `e` (an HTTP client error, say) failed because the server's certificate is not the
/// pinned one: a configuration error that no retry mends.
pub fn is_untrusted(e: &(dyn std::error::Error + 'static)) -> bool {
    causes(e).any(|c| {
        matches!(
            c.downcast_ref::<rustls::Error>(),
            Some(rustls::Error::InvalidCertificate(_) | rustls::Error::General(_))
        )
    })
}

/// Whether nothing listened where `e` tried to connect.
pub fn is_refused(e: &(dyn std::error::Error + 'static)) -> bool {
    causes(e).any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::ConnectionRefused)
    })
}

/// An error with its causes, `a: b: c` (reqwest's own message leaves them out).
pub fn chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = String::new();
    for c in causes(e) {
        let s = c.to_string();
        if !out.contains(&s) {
            if !out.is_empty() {
                out.push_str(": ");
            }
            out.push_str(&s);
        }
    }
    out
}

/// The server side of a connection: a `TlsAcceptor` for [`server_config`].
pub fn acceptor(cfg: Arc<rustls::ServerConfig>) -> tokio_rustls::TlsAcceptor {
    tokio_rustls::TlsAcceptor::from(cfg)
}

pub use rustls::{ClientConfig, ServerConfig};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pair_is_generated_once_with_a_private_key() {
        let dir = tempfile::tempdir().unwrap();
        let id = Identity::in_dir(&dir.path().join("tls"));
        id.ensure(&["node17".into()]).unwrap();
        let first = std::fs::read(&id.cert).unwrap();
        id.ensure(&["other".into()]).unwrap();
        assert_eq!(std::fs::read(&id.cert).unwrap(), first, "regenerated");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&id.key).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600);
        }
        server_config(&id).unwrap();
        pinned_client_config(&id.cert).unwrap();
    }

    #[test]
    fn bad_pem_files_are_named_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("cert.pem");
        std::fs::write(&p, "not a certificate").unwrap();
        let e = load_cert(&p).unwrap_err().to_string();
        assert!(e.contains("cert.pem") && e.contains("CERTIFICATE"), "{e}");
        std::fs::write(&p, vec![b'A'; (MAX_PEM_BYTES + 10) as usize]).unwrap();
        let e = load_cert(&p).unwrap_err().to_string();
        assert!(e.contains("larger than"), "{e}");
        let e = load_cert(&dir.path().join("missing.pem"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.pem"), "{e}");
        let id = Identity {
            cert: dir.path().join("c.pem"),
            key: p.clone(),
        };
        Identity::in_dir(dir.path()).ensure(&[]).unwrap();
        std::fs::copy(dir.path().join("cert.pem"), &id.cert).unwrap();
        std::fs::write(&p, "junk").unwrap();
        assert!(server_config(&id).is_err());
    }

    #[test]
    fn an_https_url_needs_a_pin() {
        let e = http_client("https://node:1", None, None).unwrap_err();
        assert!(matches!(e, TlsError::NoPin { .. }), "{e}");
        http_client("http://node:1", None, None).unwrap();
    }
}

#[cfg(test)]
mod handshake {
    use super::*;

    /// An HTTPS server with `id` that answers one request per connection.
    async fn server(id: &Identity) -> String {
        let acc = acceptor(server_config(id).unwrap());
        let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = l.local_addr().unwrap().port();
        tokio::spawn(async move {
            loop {
                let (s, _) = l.accept().await.unwrap();
                let acc = acc.clone();
                tokio::spawn(async move {
                    use tokio::io::{AsyncReadExt, AsyncWriteExt};
                    let Ok(mut t) = acc.accept(s).await else {
                        return;
                    };
                    let mut buf = [0u8; 1024];
                    let _ = t.read(&mut buf).await;
                    let _ = t
                        .write_all(
                            b"HTTP/1.1 200 OK\r\ncontent-length: 2\r\nconnection: close\r\n\r\nok",
                        )
                        .await;
                    let _ = t.shutdown().await;
                });
            }
        });
        format!("https://127.0.0.1:{port}")
    }

    #[tokio::test]
    async fn only_the_pinned_certificate_is_trusted() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (
            Identity::in_dir(&dir.path().join("a")),
            Identity::in_dir(&dir.path().join("b")),
        );
        a.ensure(&[]).unwrap();
        b.ensure(&[]).unwrap();
        let url = server(&a).await;
        let ok = http_client(&url, Some(&a.cert), None).unwrap();
        assert_eq!(
            ok.get(&url).send().await.unwrap().text().await.unwrap(),
            "ok"
        );
        let bad = http_client(&url, Some(&b.cert), None).unwrap();
        let e = bad.get(&url).send().await.unwrap_err();
        assert!(is_untrusted(&e), "{}", chain(&e));
        assert!(chain(&e).contains("not the pinned one"), "{}", chain(&e));
        // Nothing listening is not a matter of trust.
        let closed = http_client("https://127.0.0.1:9", Some(&a.cert), None).unwrap();
        let e = closed.get("https://127.0.0.1:9").send().await.unwrap_err();
        assert!(!is_untrusted(&e), "{}", chain(&e));
        assert!(is_refused(&e), "{}", chain(&e));
    }
}
