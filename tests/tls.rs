//! HTTPS between the coordinator and its clients, with real processes: the run's own
//! certificate (Slurm: through the run folder) and one made by openssl as k8s/README.md says
//! (Kubernetes: through a Secret), pinned by the workers; a certificate that is not the pinned
//! one is a configuration error (exit 3), and plain HTTP gets nothing from an HTTPS port.

mod common;

use common::procs::*;
use common::*;
use std::path::Path;
use std::time::Duration;
use x0_protocol::rundir::RunDir;

fn mode(p: &Path) -> u32 {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(p).unwrap().permissions().mode() & 0o777
}

/// `GET /v1/status` with a client pinning `pin` (status code, or the error's chain).
fn get_status(url: &str, pin: Option<&Path>, token: &str) -> Result<u16, String> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let http = x0_tls::http_client(url, pin, Some(Duration::from_secs(5)))
            .map_err(|e| e.to_string())?;
        http.get(format!("{url}/v1/status"))
            .bearer_auth(token)
            .send()
            .await
            .map(|r| r.status().as_u16())
            .map_err(|e| x0_tls::chain(&e))
    })
}

#[test]
fn off_loopback_the_coordinator_serves_https_and_workers_pin_the_runs_certificate() {
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 4, 20);
    // Bound beyond loopback: HTTPS by default (--tls auto).
    let coord = start_coordinator(&run, &["--bind", "0.0.0.0"]);
    let rd = RunDir::new(&run);
    let rv = rd.read_rendezvous().unwrap();
    assert!(rv.url.starts_with("https://"), "{}", rv.url);
    let tls = rd.tls_dir();
    // Made by `x0 plan`, with the token.
    assert_eq!(mode(&tls.join("key.pem")), 0o600);
    let cert = tls.join("cert.pem");
    let token = rd.read_token().unwrap();
    let local = format!("https://127.0.0.1:{}", rv.port);
    assert_eq!(get_status(&local, Some(&cert), &token), Ok(200));
    // Plain HTTP on the HTTPS port: no answer, so the token was never read in cleartext.
    let plain = format!("http://127.0.0.1:{}", rv.port);
    assert!(get_status(&plain, None, &token).is_err());
    // Another run's certificate is refused, whatever the host name.
    let other = tmp.path().join("other");
    x0_tls::Identity::in_dir(&other).ensure(&[]).unwrap();
    let e = get_status(&local, Some(&other.join("cert.pem")), &token).unwrap_err();
    assert!(e.contains("not the pinned one"), "{e}");

    // The rendezvous names this host, which need not resolve here: reach it on loopback,
    // pinning RUN/tls/cert.pem as given.
    let w = worker_at(&run, &local, &["--tls-cert", cert.to_str().unwrap()]);
    assert_eq!(w.status.code(), Some(0), "{}", stderr(&w));
    assert_eq!(count(&status(&run), "done"), 4);
    // The same worker pinning the other certificate: exit 3 at once, not a retry loop.
    let w = worker_at(
        &run,
        &local,
        &["--tls-cert", other.join("cert.pem").to_str().unwrap()],
    );
    assert_eq!(w.status.code(), Some(3), "{}", stderr(&w));
    assert!(stderr(&w).contains("--tls-cert"), "{}", stderr(&w));
    stop_coordinator(coord);

    // A restart serves the same certificate: workers that pinned it keep working.
    let first = std::fs::read(&cert).unwrap();
    let coord = start_coordinator(&run, &["--tls", "on"]);
    assert_eq!(std::fs::read(&cert).unwrap(), first);
    let rv = rd.read_rendezvous().unwrap();
    assert!(rv.url.starts_with("https://127.0.0.1:"), "{}", rv.url);
    // `x0 retry` and `x0 status` reach it over HTTPS too (not through the database), and a
    // worker from the run folder pins RUN/tls/cert.pem.
    let o = run_x0(&[
        "retry",
        run.to_str().unwrap(),
        "--job",
        "c000001",
        "--force",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("pending again"), "{}", stdout(&o));
    assert!(!stderr(&o).contains("did not answer"), "{}", stderr(&o));
    let o = run_x0(&["status", run.to_str().unwrap()]);
    assert!(!stderr(&o).contains("did not answer"), "{}", stderr(&o));
    assert_eq!(count(&status(&run), "pending"), 1);
    let w = run_x0(&["worker", "--run", run.to_str().unwrap()]);
    assert_eq!(w.status.code(), Some(0), "{}", stderr(&w));
    assert_eq!(count(&status(&run), "done"), 4);
    stop_coordinator(coord);
}

#[test]
fn a_certificate_made_by_openssl_is_served_and_pinned_as_on_kubernetes() {
    if !require_program("openssl", "apt-get install openssl") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 2, 20);
    // The Secret's files, made by the command in k8s/README.md.
    let secret = tmp.path().join("x0-secret");
    std::fs::create_dir_all(&secret).unwrap();
    let o = std::process::Command::new("openssl")
        .current_dir(&secret)
        .args([
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-days",
            "3650",
            "-subj",
            "/CN=x0-coordinator",
            "-addext",
            "subjectAltName=DNS:x0-coordinator",
            "-keyout",
            "key.pem",
            "-out",
            "cert.pem",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let (cert, key) = (secret.join("cert.pem"), secret.join("key.pem"));
    let coord = start_coordinator(
        &run,
        &[
            "--bind",
            "0.0.0.0",
            "--tls-cert",
            cert.to_str().unwrap(),
            "--tls-key",
            key.to_str().unwrap(),
        ],
    );
    let rd = RunDir::new(&run);
    let url = format!("https://127.0.0.1:{}", rd.read_rendezvous().unwrap().port);
    // The Secret's pair is served, not the run's own (which `x0 plan` made with the token).
    let token = rd.read_token().unwrap();
    assert_eq!(get_status(&url, Some(&cert), &token), Ok(200));
    let e = get_status(&url, Some(&rd.tls_dir().join("cert.pem")), &token).unwrap_err();
    assert!(e.contains("not the pinned one"), "{e}");
    let w = worker_at(&run, &url, &["--tls-cert", cert.to_str().unwrap()]);
    assert_eq!(w.status.code(), Some(0), "{}", stderr(&w));
    // An https:// URL without a certificate to pin is a configuration error.
    let w = worker_at(&run, &url, &[]);
    assert_eq!(w.status.code(), Some(3), "{}", stderr(&w));
    assert!(stderr(&w).contains("--tls-cert"), "{}", stderr(&w));
    stop_coordinator(coord);
    assert_eq!(count(&status(&run), "done"), 2);
}
