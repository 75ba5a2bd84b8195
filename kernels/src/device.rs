//! Which device a worker uses: an explicit `--device` (UUID, PCI bus id or
//! ordinal) wins; else the scheduler's assignment from CUDA_VISIBLE_DEVICES /
//! NVIDIA_VISIBLE_DEVICES / ROCR_VISIBLE_DEVICES / HIP_VISIBLE_DEVICES and SLURM_LOCALID. An
//! assigned device that is not found is an error, never a silent fallback to device 0; a
//! software (CPU-type) Vulkan device is refused unless allowed; with no GPU at all the CPU
//! reference backend is chosen, and the reason says so.
//!
//! This module holds the rules only; the backends fill in [`DeviceInfo`] lists.

use std::fmt;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// wgpu on Vulkan: the runtime does not honour CUDA_VISIBLE_DEVICES.
    Vulkan,
    /// CUDA: the runtime already filtered by CUDA_VISIBLE_DEVICES.
    Cuda,
    /// HIP: the runtime already filtered by ROCR_VISIBLE_DEVICES and HIP_VISIBLE_DEVICES.
    Hip,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceKind {
    Discrete,
    Integrated,
    Virtual,
    /// A software rasterizer such as Mesa lavapipe.
    Cpu,
}

#[derive(Clone, Debug, PartialEq)]
pub struct DeviceInfo {
    pub backend: Backend,
    /// Position in the backend's own enumeration.
    pub ordinal: usize,
    pub name: String,
    pub kind: DeviceKind,
    /// Lower-case hex without dashes or a `GPU-` prefix.
    pub uuid: Option<String>,
    /// `dddd:bb:dd.f`, lower case.
    pub pci_bus_id: Option<String>,
    pub memory_bytes: Option<u64>,
    /// The device's index in the CUDA/ROCm numbering that the scheduler's variables use,
    /// when known (Vulkan devices are matched to it through the PCI bus id).
    pub physical_index: Option<usize>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Selection<'a> {
    Device {
        device: &'a DeviceInfo,
        reason: String,
    },
    CpuReference {
        reason: String,
    },
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeviceError {
    #[error(
        "{origin} assigns device {token:?}, which is not among the {backend:?} devices found ({found}); check the binding (srun --gpus-per-task, the pod's GPU limit) or pass --device"
    )]
    NotFound {
        token: String,
        origin: String,
        backend: Backend,
        found: String,
    },
    #[error("{origin} = {value:?} assigns no GPU")]
    NoneAssigned { origin: String, value: String },
    #[error(
        "{name} is a software (CPU) device; a worker refuses it unless software devices are allowed (tests only)"
    )]
    SoftwareDevice { name: String },
    #[error("{token:?} is a MIG instance; MIG devices are not supported")]
    Mig { token: String },
}

/// A device named by a user or a scheduler variable.
#[derive(Debug, Clone, PartialEq)]
enum Token {
    Uuid(String),
    Pci(String),
    Index(usize),
}

fn parse_token(s: &str) -> Result<Token, DeviceError> {
    let t = s.trim();
    if t.starts_with("MIG-") {
        return Err(DeviceError::Mig { token: t.into() });
    }
    if let Ok(i) = t.parse::<usize>() {
        return Ok(Token::Index(i));
    }
    let lower = t.to_ascii_lowercase();
    // PCI bus id: [domain:]bus:device.function
    let parts: Vec<&str> = lower.split(':').collect();
    if (parts.len() == 2 || parts.len() == 3) && parts.last().is_some_and(|p| p.contains('.')) {
        return Ok(Token::Pci(normalise_pci(&lower)));
    }
    Ok(Token::Uuid(normalise_uuid(&lower)))
}

/// `GPU-8f6e...-...` or dashed/undashed hex → lower-case hex without dashes.
pub fn normalise_uuid(s: &str) -> String {
    s.trim()
        .trim_start_matches("GPU-")
        .trim_start_matches("gpu-")
        .replace('-', "")
        .to_ascii_lowercase()
}

/// `3B:00.0` or `00000000:3b:00.0` → `0000:3b:00.0`.
pub fn normalise_pci(s: &str) -> String {
    let l = s.trim().to_ascii_lowercase();
    let p: Vec<&str> = l.split(':').collect();
    match p.as_slice() {
        [bus, devfn] => format!("0000:{:0>2}:{devfn}", bus),
        [dom, bus, devfn] => {
            let d = dom.trim_start_matches('0');
            format!(
                "{:0>4}:{:0>2}:{devfn}",
                if d.is_empty() { "0" } else { d },
                bus
            )
        }
        _ => l,
    }
}

fn matches(d: &DeviceInfo, t: &Token, by_physical: bool) -> bool {
    match t {
        Token::Uuid(u) => d.uuid.as_deref() == Some(u.as_str()),
        Token::Pci(p) => d.pci_bus_id.as_deref().map(normalise_pci).as_deref() == Some(p.as_str()),
        Token::Index(i) => {
            if by_physical {
                d.physical_index == Some(*i)
            } else {
                d.ordinal == *i
            }
        }
    }
}

fn found_list(devices: &[DeviceInfo]) -> String {
    if devices.is_empty() {
        return "none".into();
    }
    devices
        .iter()
        .map(|d| {
            format!(
                "#{} {} uuid={} pci={}",
                d.ordinal,
                d.name,
                d.uuid.as_deref().unwrap_or("?"),
                d.pci_bus_id.as_deref().unwrap_or("?")
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// The variables that name GPUs, in the order they are consulted for each backend.
fn assignment_vars(backend: Backend) -> &'static [&'static str] {
    match backend {
        // Vulkan ignores these; they still say what the scheduler assigned.
        Backend::Vulkan => &[
            "CUDA_VISIBLE_DEVICES",
            "NVIDIA_VISIBLE_DEVICES",
            "ROCR_VISIBLE_DEVICES",
        ],
        Backend::Cuda => &["CUDA_VISIBLE_DEVICES", "NVIDIA_VISIBLE_DEVICES"],
        Backend::Hip => &["ROCR_VISIBLE_DEVICES", "HIP_VISIBLE_DEVICES"],
    }
}

fn local_id(env: &dyn Fn(&str) -> Option<String>) -> Option<usize> {
    env("SLURM_LOCALID").and_then(|v| v.trim().parse().ok())
}

/// Choose the device for a worker among `devices` (all of one backend, as enumerated).
pub fn select<'a>(
    backend: Backend,
    devices: &'a [DeviceInfo],
    explicit: Option<&str>,
    env: &dyn Fn(&str) -> Option<String>,
    allow_software: bool,
) -> Result<Selection<'a>, DeviceError> {
    let check = |d: &'a DeviceInfo, reason: String| -> Result<Selection<'a>, DeviceError> {
        if d.kind == DeviceKind::Cpu && !allow_software {
            return Err(DeviceError::SoftwareDevice {
                name: d.name.clone(),
            });
        }
        Ok(Selection::Device { device: d, reason })
    };
    let not_found = |token: &str, source: &str| DeviceError::NotFound {
        token: token.into(),
        origin: source.into(),
        backend,
        found: found_list(devices),
    };
    if let Some(spec) = explicit {
        let t = parse_token(spec)?;
        let d = devices
            .iter()
            .find(|d| matches(d, &t, false))
            .ok_or_else(|| not_found(spec, "--device"))?;
        return check(d, format!("--device {spec}"));
    }
    for var in assignment_vars(backend) {
        let Some(value) = env(var) else { continue };
        let v = value.trim();
        if v.eq_ignore_ascii_case("all") {
            break;
        }
        if v.is_empty()
            || v.eq_ignore_ascii_case("none")
            || v.eq_ignore_ascii_case("void")
            || v == "-1"
        {
            return Err(DeviceError::NoneAssigned {
                origin: var.to_string(),
                value: value.clone(),
            });
        }
        let tokens: Vec<&str> = v
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .collect();
        // One task per GPU gives one entry; several entries: this task's share is SLURM_LOCALID.
        let pick = if tokens.len() == 1 {
            0
        } else {
            local_id(env).unwrap_or(0)
        };
        let Some(tok) = tokens.get(pick) else {
            return Err(not_found(&format!("entry {pick} of {v}"), var));
        };
        let t = parse_token(tok)?;
        let d = match backend {
            // The runtime already applied the filter: entry k is ordinal k.
            Backend::Cuda | Backend::Hip => match t {
                Token::Index(_) => devices.get(pick),
                _ => devices.iter().find(|d| matches(d, &t, false)),
            },
            Backend::Vulkan => devices.iter().find(|d| matches(d, &t, true)),
        }
        .ok_or_else(|| not_found(tok, var))?;
        return check(
            d,
            format!(
                "{var}={v}{}",
                if tokens.len() > 1 {
                    format!(" entry {pick} (SLURM_LOCALID)")
                } else {
                    String::new()
                }
            ),
        );
    }
    let usable: Vec<&DeviceInfo> = devices
        .iter()
        .filter(|d| allow_software || d.kind != DeviceKind::Cpu)
        .collect();
    if usable.is_empty() {
        let why = if devices.is_empty() {
            "no GPU found".to_string()
        } else {
            format!("only software devices found ({})", found_list(devices))
        };
        return Ok(Selection::CpuReference {
            reason: format!("{why}: using the CPU reference backend"),
        });
    }
    match local_id(env) {
        Some(i) if usable.len() > 1 => {
            let d = usable
                .get(i)
                .ok_or_else(|| not_found(&format!("SLURM_LOCALID={i}"), "SLURM_LOCALID"))?;
            check(
                d,
                format!("SLURM_LOCALID={i} of {} visible devices", usable.len()),
            )
        }
        _ => check(
            usable[0],
            if usable.len() > 1 {
                format!(
                    "no assignment; the first of {} visible devices",
                    usable.len()
                )
            } else {
                "the only device".into()
            },
        ),
    }
}

/// On AMD nodes Slurm's gres plugin exports the same index in ROCR_VISIBLE_DEVICES and
/// CUDA_VISIBLE_DEVICES; HIP applies CUDA/HIP_VISIBLE_DEVICES *within* the ROCR-filtered
/// list, so "1" twice leaves no device. Returns the variables to remove before HIP starts.
pub fn normalise_amd_env(env: &dyn Fn(&str) -> Option<String>) -> Vec<&'static str> {
    let Some(rocr) = env("ROCR_VISIBLE_DEVICES") else {
        return vec![];
    };
    let mut remove = Vec::new();
    for var in ["CUDA_VISIBLE_DEVICES", "HIP_VISIBLE_DEVICES"] {
        if let Some(v) = env(var) {
            let n = rocr.split(',').filter(|s| !s.trim().is_empty()).count();
            // Keep only a rebased list that indexes within ROCR's selection.
            let rebased = v
                .split(',')
                .all(|t| t.trim().parse::<usize>().is_ok_and(|i| i < n));
            if !rebased || v == rocr {
                remove.push(var);
            }
        }
    }
    remove
}

impl fmt::Display for Selection<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Selection::Device { device, reason } => write!(
                f,
                "{:?} device #{} {} ({reason})",
                device.backend, device.ordinal, device.name
            ),
            Selection::CpuReference { reason } => write!(f, "{reason}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn dev(
        backend: Backend,
        ordinal: usize,
        kind: DeviceKind,
        uuid: &str,
        pci: &str,
        phys: Option<usize>,
    ) -> DeviceInfo {
        DeviceInfo {
            backend,
            ordinal,
            name: format!("gpu{ordinal}"),
            kind,
            uuid: Some(normalise_uuid(uuid)),
            pci_bus_id: Some(pci.into()),
            memory_bytes: None,
            physical_index: phys,
        }
    }

    fn env(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let m: HashMap<String, String> = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k| m.get(k).cloned()
    }

    fn vulkan4() -> Vec<DeviceInfo> {
        (0..4)
            .map(|i| {
                dev(
                    Backend::Vulkan,
                    i,
                    DeviceKind::Discrete,
                    &format!("GPU-0000000{i}-aaaa-bbbb-cccc-dddddddddddd"),
                    &format!("0000:{:02x}:00.0", 0x3b + i),
                    Some(3 - i),
                )
            })
            .collect()
    }

    fn picked<'a>(s: &Selection<'a>) -> usize {
        match s {
            Selection::Device { device, .. } => device.ordinal,
            Selection::CpuReference { .. } => usize::MAX,
        }
    }

    #[test]
    fn explicit_device_wins_by_uuid_pci_or_ordinal() {
        let d = vulkan4();
        let e = env(&[("CUDA_VISIBLE_DEVICES", "0")]);
        assert_eq!(
            picked(
                &select(
                    Backend::Vulkan,
                    &d,
                    Some("GPU-00000002-aaaa-bbbb-cccc-dddddddddddd"),
                    &e,
                    false
                )
                .unwrap()
            ),
            2
        );
        assert_eq!(
            picked(&select(Backend::Vulkan, &d, Some("3D:00.0"), &e, false).unwrap()),
            2
        );
        assert_eq!(
            picked(&select(Backend::Vulkan, &d, Some("00000000:3e:00.0"), &e, false).unwrap()),
            3
        );
        assert_eq!(
            picked(&select(Backend::Vulkan, &d, Some("1"), &e, false).unwrap()),
            1
        );
        let err = select(Backend::Vulkan, &d, Some("GPU-deadbeef"), &e, false).unwrap_err();
        assert!(
            matches!(err, DeviceError::NotFound { .. }) && err.to_string().contains("--device"),
            "{err}"
        );
        assert!(matches!(
            select(Backend::Vulkan, &d, Some("MIG-1234"), &e, false),
            Err(DeviceError::Mig { .. })
        ));
    }

    #[test]
    fn vulkan_matches_the_scheduler_index_through_the_physical_numbering() {
        let d = vulkan4();
        // CUDA index 0 is the Vulkan device whose physical index is 0: ordinal 3 here.
        assert_eq!(
            picked(
                &select(
                    Backend::Vulkan,
                    &d,
                    None,
                    &env(&[("CUDA_VISIBLE_DEVICES", "0")]),
                    false
                )
                .unwrap()
            ),
            3
        );
        // A UUID from NVIDIA_VISIBLE_DEVICES (containers).
        assert_eq!(
            picked(
                &select(
                    Backend::Vulkan,
                    &d,
                    None,
                    &env(&[(
                        "NVIDIA_VISIBLE_DEVICES",
                        "GPU-00000001-aaaa-bbbb-cccc-dddddddddddd"
                    )]),
                    false
                )
                .unwrap()
            ),
            1
        );
        // Several entries: this task's is SLURM_LOCALID.
        let e = env(&[("CUDA_VISIBLE_DEVICES", "0,1,2,3"), ("SLURM_LOCALID", "2")]);
        assert_eq!(
            picked(&select(Backend::Vulkan, &d, None, &e, false).unwrap()),
            1
        );
        // An assigned device that does not exist fails loudly.
        let err = select(
            Backend::Vulkan,
            &d,
            None,
            &env(&[("CUDA_VISIBLE_DEVICES", "7")]),
            false,
        )
        .unwrap_err();
        assert!(
            err.to_string().contains("CUDA_VISIBLE_DEVICES")
                && err.to_string().contains("not among"),
            "{err}"
        );
        assert!(matches!(
            select(
                Backend::Vulkan,
                &d,
                None,
                &env(&[("CUDA_VISIBLE_DEVICES", "")]),
                false
            ),
            Err(DeviceError::NoneAssigned { .. })
        ));
        assert!(matches!(
            select(
                Backend::Vulkan,
                &d,
                None,
                &env(&[("NVIDIA_VISIBLE_DEVICES", "void")]),
                false
            ),
            Err(DeviceError::NoneAssigned { .. })
        ));
        // "all" restricts nothing; SLURM_LOCALID then picks among the visible devices.
        assert_eq!(
            picked(
                &select(
                    Backend::Vulkan,
                    &d,
                    None,
                    &env(&[("NVIDIA_VISIBLE_DEVICES", "all"), ("SLURM_LOCALID", "1")]),
                    false
                )
                .unwrap()
            ),
            1
        );
    }

    #[test]
    fn cuda_and_hip_see_the_filtered_list() {
        let cuda: Vec<DeviceInfo> = (0..1)
            .map(|i| {
                dev(
                    Backend::Cuda,
                    i,
                    DeviceKind::Discrete,
                    "GPU-11111111-2222-3333-4444-555555555555",
                    "0000:3b:00.0",
                    None,
                )
            })
            .collect();
        // CUDA_VISIBLE_DEVICES=5: the runtime shows it as ordinal 0.
        assert_eq!(
            picked(
                &select(
                    Backend::Cuda,
                    &cuda,
                    None,
                    &env(&[("CUDA_VISIBLE_DEVICES", "5")]),
                    false
                )
                .unwrap()
            ),
            0
        );
        let hip: Vec<DeviceInfo> = (0..2)
            .map(|i| {
                dev(
                    Backend::Hip,
                    i,
                    DeviceKind::Discrete,
                    &format!("{i}"),
                    &format!("0000:0{i}:00.0"),
                    None,
                )
            })
            .collect();
        let e = env(&[("ROCR_VISIBLE_DEVICES", "2,3"), ("SLURM_LOCALID", "1")]);
        assert_eq!(
            picked(&select(Backend::Hip, &hip, None, &e, false).unwrap()),
            1
        );
        // Nothing found although one was assigned: an error, not the CPU backend.
        assert!(
            select(
                Backend::Cuda,
                &[],
                None,
                &env(&[("CUDA_VISIBLE_DEVICES", "0")]),
                false
            )
            .is_err()
        );
    }

    #[test]
    fn software_devices_and_the_cpu_fallback() {
        let lavapipe = vec![dev(
            Backend::Vulkan,
            0,
            DeviceKind::Cpu,
            "0",
            "0000:00:00.0",
            None,
        )];
        assert!(matches!(
            select(Backend::Vulkan, &lavapipe, Some("0"), &env(&[]), false),
            Err(DeviceError::SoftwareDevice { .. })
        ));
        assert_eq!(
            picked(&select(Backend::Vulkan, &lavapipe, None, &env(&[]), true).unwrap()),
            0
        );
        // No assignment and only a software device: the CPU reference backend, with the reason.
        match select(Backend::Vulkan, &lavapipe, None, &env(&[]), false).unwrap() {
            Selection::CpuReference { reason } => assert!(reason.contains("software"), "{reason}"),
            s => panic!("{s}"),
        }
        match select(Backend::Vulkan, &[], None, &env(&[]), false).unwrap() {
            Selection::CpuReference { reason } => assert!(reason.contains("no GPU found")),
            s => panic!("{s}"),
        }
    }

    #[test]
    fn amd_env_normalisation() {
        // Slurm's gres plugin on a node without cgroups: the same index twice.
        assert_eq!(
            normalise_amd_env(&env(&[
                ("ROCR_VISIBLE_DEVICES", "1"),
                ("CUDA_VISIBLE_DEVICES", "1")
            ])),
            vec!["CUDA_VISIBLE_DEVICES"]
        );
        // A rebased index within ROCR's list is kept.
        assert!(
            normalise_amd_env(&env(&[
                ("ROCR_VISIBLE_DEVICES", "2,3"),
                ("HIP_VISIBLE_DEVICES", "0")
            ]))
            .is_empty()
        );
        assert_eq!(
            normalise_amd_env(&env(&[
                ("ROCR_VISIBLE_DEVICES", "2,3"),
                ("HIP_VISIBLE_DEVICES", "3")
            ])),
            vec!["HIP_VISIBLE_DEVICES"]
        );
        assert!(normalise_amd_env(&env(&[("CUDA_VISIBLE_DEVICES", "1")])).is_empty());
    }

    #[test]
    fn token_normalisation() {
        assert_eq!(
            normalise_uuid("GPU-8F6E1234-0000-1111-2222-333344445555"),
            "8f6e1234000011112222333344445555"
        );
        assert_eq!(normalise_pci("3B:00.0"), "0000:3b:00.0");
        assert_eq!(normalise_pci("00000000:3b:00.0"), "0000:3b:00.0");
    }
}
