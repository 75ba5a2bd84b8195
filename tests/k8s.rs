//! The Kubernetes files: every manifest and every rendered overlay validates strictly against
//! current Kubernetes schemas (offline, `kubernetes-validate`), and the invariants the design
//! relies on hold (one GPU per worker pod, Indexed Job with per-index retries, the failure
//! policy, a single coordinator that never overlaps with itself).

mod common;

use serde_yaml_ng::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

const K8S_VERSIONS: [&str; 2] = ["1.33.0", "1.37.0"];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("k8s")
}

/// A tool from the environment or PATH. Under CI a missing tool fails the test.
fn tool(env: &str, name: &str) -> Option<PathBuf> {
    if let Ok(p) = std::env::var(env) {
        return Some(PathBuf::from(p));
    }
    let found = std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|d| d.join(name))
            .find(|p| p.is_file())
    });
    if found.is_none() {
        common::missing_dependency(name, &format!("put it on PATH or set {env}"));
    }
    found
}

fn kustomize(dir: &Path) -> Option<String> {
    let kubectl = tool("X0_KUBECTL", "kubectl")?;
    let o = Command::new(kubectl)
        .arg("kustomize")
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "kubectl kustomize {}: {}",
        dir.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    Some(String::from_utf8(o.stdout).unwrap())
}

fn docs(yaml: &str) -> Vec<Value> {
    serde_yaml_ng::Deserializer::from_str(yaml)
        .map(|d| serde::Deserialize::deserialize(d).unwrap())
        .collect()
}

fn find<'a>(docs: &'a [Value], kind: &str, name: &str) -> &'a Value {
    docs.iter()
        .find(|d| d["kind"] == kind && d["metadata"]["name"] == name)
        .unwrap_or_else(|| panic!("no {kind} {name}"))
}

#[test]
fn manifests_and_overlays_validate_strictly() {
    let Some(kv) = tool("X0_KUBERNETES_VALIDATE", "kubernetes-validate") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let mut files: Vec<PathBuf> = std::fs::read_dir(root().join("base"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.extension().is_some_and(|e| e == "yaml") && !p.ends_with("kustomization.yaml")
        })
        .collect();
    for o in ["base", "overlays/nvidia", "overlays/amd"] {
        let Some(text) = kustomize(&root().join(o)) else {
            return;
        };
        let p = tmp.path().join(format!("{}.yaml", o.replace('/', "-")));
        std::fs::write(&p, text).unwrap();
        files.push(p);
    }
    for v in K8S_VERSIONS {
        let o = Command::new(&kv)
            .args(["--strict", "-k", v])
            .args(&files)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "kubernetes-validate --strict -k {v}:\n{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
    }
    // The validator can fail: a misspelt field is rejected in strict mode.
    let bad = tmp.path().join("bad.yaml");
    std::fs::write(
        &bad,
        std::fs::read_to_string(root().join("base/workers.yaml"))
            .unwrap()
            .replace("backoffLimitPerIndex", "backoffLimitPerIndx"),
    )
    .unwrap();
    let o = Command::new(&kv)
        .args(["--strict", "-k", K8S_VERSIONS[0]])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!o.status.success(), "a typo must not validate");
}

#[test]
fn rendered_overlays_keep_the_invariants() {
    for (overlay, gpu) in [
        ("overlays/nvidia", "nvidia.com/gpu"),
        ("overlays/amd", "amd.com/gpu"),
    ] {
        let Some(text) = kustomize(&root().join(overlay)) else {
            return;
        };
        let d = docs(&text);
        let job = find(&d, "Job", "x0-workers");
        let spec = &job["spec"];
        assert_eq!(spec["completionMode"], "Indexed");
        assert_eq!(
            spec["parallelism"], spec["completions"],
            "{overlay}: parallelism = completions = GPUs"
        );
        assert!(spec["backoffLimitPerIndex"].as_u64().is_some());
        let pod = &spec["template"]["spec"];
        assert_eq!(pod["restartPolicy"], "Never");
        let containers = pod["containers"].as_sequence().unwrap();
        assert_eq!(containers.len(), 1);
        let limits = containers[0]["resources"]["limits"].as_mapping().unwrap();
        let gpus: Vec<_> = limits
            .iter()
            .filter(|(k, _)| k.as_str().is_some_and(|k| k.ends_with("/gpu")))
            .collect();
        assert_eq!(gpus.len(), 1, "{overlay}: exactly one GPU resource");
        assert_eq!(gpus[0].0.as_str(), Some(gpu));
        assert_eq!(gpus[0].1.as_u64(), Some(1), "{overlay}: one GPU per pod");
        let rules = spec["podFailurePolicy"]["rules"].as_sequence().unwrap();
        assert!(
            rules.iter().any(|r| r["action"] == "Ignore"
                && r["onPodConditions"]
                    .as_sequence()
                    .unwrap()
                    .iter()
                    .any(|c| c["type"] == "DisruptionTarget")),
            "{overlay}: ignore disruptions"
        );
        let fail = rules
            .iter()
            .find(|r| r["action"] == "FailIndex")
            .expect("FailIndex rule");
        assert_eq!(fail["onExitCodes"]["containerName"], containers[0]["name"]);
        let codes: Vec<u64> = fail["onExitCodes"]["values"]
            .as_sequence()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(
            codes,
            vec![x0_worker::exit::CONFIG as u64],
            "{overlay}: the worker's configuration-error exit code"
        );
        let env: Vec<(String, String)> = containers[0]["env"]
            .as_sequence()
            .map(|e| {
                e.iter()
                    .map(|x| {
                        (
                            x["name"].as_str().unwrap().to_string(),
                            x["value"].as_str().unwrap_or("").to_string(),
                        )
                    })
                    .collect()
            })
            .unwrap_or_default();
        if gpu.starts_with("nvidia") {
            assert!(
                env.contains(&(
                    "NVIDIA_DRIVER_CAPABILITIES".into(),
                    "compute,utility,graphics".into()
                )),
                "{overlay}: Vulkan needs the graphics capability"
            );
        } else {
            assert!(
                containers[0]["image"].as_str().unwrap().contains("rocm"),
                "{overlay}: AMD Instinct has no Vulkan: the HIP image"
            );
        }
        let dep = find(&d, "Deployment", "x0-coordinator");
        assert_eq!(dep["spec"]["replicas"], 1);
        assert_eq!(
            dep["spec"]["strategy"]["type"], "Recreate",
            "never two coordinators on one database"
        );
        let q = find(&d, "PersistentVolumeClaim", "x0-queue");
        assert_eq!(
            q["spec"]["accessModes"]
                .as_sequence()
                .unwrap()
                .iter()
                .map(|v| v.as_str().unwrap())
                .collect::<Vec<_>>(),
            vec!["ReadWriteOnce"]
        );
        let svc = find(&d, "Service", "x0-coordinator");
        assert_eq!(
            svc["metadata"]["annotations"]["prometheus.io/scrape"],
            "true"
        );
        assert_eq!(
            svc["metadata"]["annotations"]["prometheus.io/scheme"],
            "https"
        );
        // HTTPS with the Secret's pair: the coordinator serves it, the probe speaks HTTPS.
        let coord = &dep["spec"]["template"]["spec"]["containers"][0];
        let script = coord["args"][0].as_str().unwrap();
        assert!(
            script
                .contains("--tls on --tls-cert /secrets/x0/cert.pem --tls-key /secrets/x0/key.pem"),
            "{script}"
        );
        assert_eq!(coord["readinessProbe"]["httpGet"]["scheme"], "HTTPS");
        assert!(
            script.contains("--metrics-token-file /secrets/x0/metrics-token"),
            "{script}"
        );
        // The worker finds the coordinator through the Service, the token through the Secret,
        // and pins the Secret's certificate.
        let cmd: Vec<&str> = containers[0]["command"]
            .as_sequence()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        assert!(
            cmd.windows(2)
                .any(|w| w == ["--coordinator", "https://x0-coordinator:8080"])
        );
        assert!(
            cmd.windows(2)
                .any(|w| w == ["--tls-cert", "/secrets/x0/cert.pem"])
        );
        assert!(
            pod["volumes"]
                .as_sequence()
                .unwrap()
                .iter()
                .any(|v| v["secret"]["secretName"] == "x0-token")
        );
    }
}
