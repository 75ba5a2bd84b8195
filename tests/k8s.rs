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

/// Each image's Dockerfile and Apptainer definition, as the tools that build them parse them
/// (`dockerfile-parse`, `spython`): the same runtime base and cargo features in both, the
/// binary copied from the build stage, x0 as the entry point, COLMAP in every worker image
/// (dynamic onboarding runs it), and the ROCm image on the HIP backend.
#[test]
fn dockerfiles_and_apptainer_definitions_agree_image_by_image() {
    let Some(python) = std::env::var_os("X0_PYTHON") else {
        common::missing_dependency(
            "X0_PYTHON (a Python with spython and dockerfile-parse)",
            "set X0_PYTHON to a Python with spython and dockerfile-parse installed",
        );
        return;
    };
    let script = r#"
import sys, json
from dockerfile_parse import DockerfileParser
from spython.main.parse.parsers import SingularityParser
d = DockerfileParser(fileobj=open(sys.argv[1], 'rb'))
stages, args = [], {}
for i in d.structure:
    ins, val = i['instruction'], i['value']
    if ins == 'ARG' and '=' in val and not stages:
        k, v = val.split('=', 1); args[k] = v
    if ins == 'FROM':
        base = val.split()[0]
        for k, v in args.items():
            base = base.replace('${' + k + '}', v)
        stages.append({'from': base, 'run': [], 'copy': [], 'env': [], 'entrypoint': None, 'args': []})
    elif stages:
        s = stages[-1]
        if ins == 'RUN': s['run'].append(val)
        if ins == 'COPY': s['copy'].append(val)
        if ins == 'ENV': s['env'].append(val)
        if ins == 'ENTRYPOINT': s['entrypoint'] = json.loads(val)
        if ins == 'ARG': s['args'].append(val)
r = SingularityParser(sys.argv[2]).recipe
a = {name: {'from': s.fromHeader, 'post': s.install, 'env': s.environ,
            'runscript': s.cmd, 'files_from': s.layer_files} for name, s in r.items()}
print(json.dumps({'docker': stages, 'apptainer': a}))
"#;
    let dir = root().parent().unwrap().join("containers");
    for (image, feature, colmap) in [
        ("coordinator", None, false),
        ("worker-cuda", Some("cuda"), true),
        ("worker-rocm", Some("hip"), true),
        ("worker-wgpu", Some("wgpu"), true),
    ] {
        let o = Command::new(&python)
            .arg("-c")
            .arg(script)
            .arg(dir.join(format!("docker/Dockerfile.{image}")))
            .arg(dir.join(format!("apptainer/x0-{image}.def")))
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{image}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let (docker, app) = (&v["docker"], &v["apptainer"]);
        let (d_build, d_final) = (&docker[0], &docker[docker.as_array().unwrap().len() - 1]);
        let (a_build, a_final) = (&app["build"], &app["final"]);
        assert_eq!(
            a_final["from"], d_final["from"],
            "{image}: runtime bases differ"
        );
        assert_eq!(
            a_build["from"], d_build["from"],
            "{image}: build bases differ"
        );
        // The build: the locked release binary, with the image's backend feature.
        let cargo = |lines: &serde_json::Value| {
            lines
                .as_array()
                .unwrap()
                .iter()
                .filter_map(|l| l.as_str())
                .find(|l| l.contains("cargo build"))
                .map(String::from)
        };
        let a_cargo = cargo(&a_build["post"]).unwrap_or_else(|| panic!("{image}: no cargo build"));
        let d_cargo = cargo(&d_build["run"]).unwrap_or_else(|| panic!("{image}: no cargo build"));
        for c in [&a_cargo, &d_cargo] {
            assert!(c.contains("--release --locked --bin x0"), "{image}: {c}");
        }
        match feature {
            Some(f) => {
                assert!(
                    a_cargo.contains(&format!("--features {f}")),
                    "{image}: {a_cargo}"
                );
                let arg = format!("X0_FEATURES={f}");
                assert!(
                    d_build["args"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .any(|a| a == &arg),
                    "{image}: {d_build}"
                );
            }
            None => assert!(!a_cargo.contains("--features"), "{image}: {a_cargo}"),
        }
        // The binary from the build stage, and x0 as what the image runs.
        assert_eq!(
            a_final["files_from"]["build"][0], "/src/target/release/x0 /usr/local/bin/x0",
            "{image}"
        );
        assert!(
            d_final["copy"]
                .as_array()
                .unwrap()
                .iter()
                .any(|c| c == "--from=build /src/target/release/x0 /usr/local/bin/x0"),
            "{image}: {d_final}"
        );
        assert_eq!(d_final["entrypoint"], serde_json::json!(["x0"]), "{image}");
        assert_eq!(
            a_final["runscript"], "exec /usr/local/bin/x0 \"$@\"",
            "{image}"
        );
        // COLMAP where dynamic onboarding may run.
        let installs = |lines: &serde_json::Value| {
            let lines = lines.as_array().unwrap().iter().filter_map(|l| l.as_str());
            lines
                .into_iter()
                .any(|l| l.contains("apt-get install") && l.contains(" colmap"))
        };
        assert_eq!(installs(&a_final["post"]), colmap, "{image}: {a_final}");
        assert_eq!(installs(&d_final["run"]), colmap, "{image}: {d_final}");
        if feature == Some("hip") {
            assert!(
                a_final["env"].to_string().contains("X0_BACKEND=hip"),
                "{a_final}"
            );
            assert!(
                d_final["env"].to_string().contains("X0_BACKEND=hip"),
                "{d_final}"
            );
        }
    }
}
