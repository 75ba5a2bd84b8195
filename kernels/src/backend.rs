//! Device discovery per backend and opening a compute context on the chosen device.
//!
//! - Vulkan: wgpu's own instance (Vulkan backend only, so no silent OpenGL fallback); each
//!   physical device is queried through `ash` on that instance (deviceUUID from
//!   `VkPhysicalDeviceIDProperties`, PCI bus id from `VK_EXT_pci_bus_info`, device-local memory)
//!   and matched to the wgpu adapter by its `VkPhysicalDevice`. Pinning opens exactly that adapter.
//! - CUDA / HIP: the vendor runtime, after probing that its library can be loaded (a missing
//!   library is an error value here, never the panic or abort the runtimes would produce).

// Built without any GPU runtime (e.g. `cargo test -p x0-jobs`) only the CPU path remains.
#![cfg_attr(
    not(any(feature = "wgpu", feature = "cuda", feature = "hip")),
    allow(unused)
)]

use serde::Serialize;

use crate::device::{Backend, DeviceInfo, DeviceKind};

/// One device as `x0 devices` reports it.
#[derive(Clone, Debug, Serialize)]
pub struct DeviceReport {
    pub backend: &'static str,
    pub ordinal: usize,
    pub name: String,
    pub vendor: String,
    pub device_type: &'static str,
    pub uuid: Option<String>,
    pub pci_bus_id: Option<String>,
    pub memory_bytes: Option<u64>,
    /// Whether x0 can run kernels on it through this backend.
    pub usable: bool,
    pub note: Option<String>,
}

/// What one backend found (or why it found nothing).
#[derive(Clone, Debug, Serialize)]
pub struct BackendReport {
    pub backend: &'static str,
    /// Compiled into this binary.
    pub compiled: bool,
    pub devices: Vec<DeviceReport>,
    pub error: Option<String>,
}

pub fn backend_name(b: Backend) -> &'static str {
    match b {
        Backend::Vulkan => "vulkan",
        Backend::Cuda => "cuda",
        Backend::Hip => "hip",
    }
}

pub fn kind_name(k: DeviceKind) -> &'static str {
    match k {
        DeviceKind::Discrete => "discrete",
        DeviceKind::Integrated => "integrated",
        DeviceKind::Virtual => "virtual",
        DeviceKind::Cpu => "cpu",
    }
}

fn vendor_name(id: u32) -> String {
    match id {
        0x10de => "NVIDIA".into(),
        0x1002 => "AMD".into(),
        0x8086 => "Intel".into(),
        0x10005 => "Mesa".into(),
        0x13b5 => "ARM".into(),
        0x106b => "Apple".into(),
        other => format!("0x{other:04x}"),
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Enumerates every compiled backend.
pub fn enumerate_all() -> Vec<BackendReport> {
    let mut out = Vec::new();
    for b in [Backend::Cuda, Backend::Hip, Backend::Vulkan] {
        out.push(enumerate(b));
    }
    out
}

/// Enumerates one backend.
pub fn enumerate(b: Backend) -> BackendReport {
    let (compiled, found) = match b {
        Backend::Vulkan => vulkan_enumerate(),
        Backend::Cuda => cuda_enumerate(),
        Backend::Hip => hip_enumerate(),
    };
    let (devices, error) = match found {
        Ok(d) => (d, None),
        Err(e) => (Vec::new(), Some(e)),
    };
    BackendReport {
        backend: backend_name(b),
        compiled,
        devices,
        error,
    }
}

/// The selection-rule view of a backend's devices (only the usable ones, numbered as the
/// backend numbers them).
pub fn device_infos(report: &BackendReport, backend: Backend) -> Vec<DeviceInfo> {
    report
        .devices
        .iter()
        .filter(|d| d.usable)
        .map(|d| DeviceInfo {
            backend,
            ordinal: d.ordinal,
            name: d.name.clone(),
            kind: match d.device_type {
                "discrete" => DeviceKind::Discrete,
                "integrated" => DeviceKind::Integrated,
                "virtual" => DeviceKind::Virtual,
                _ => DeviceKind::Cpu,
            },
            uuid: d.uuid.clone(),
            pci_bus_id: d.pci_bus_id.clone(),
            memory_bytes: d.memory_bytes,
            physical_index: None,
        })
        .collect()
}

// ---------------------------------------------------------------- Vulkan (wgpu + ash)

#[cfg(feature = "wgpu")]
pub(crate) mod vk {
    use super::*;
    use ash::vk;
    use wgpu::hal::api::Vulkan;

    pub fn instance() -> wgpu::Instance {
        wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::VULKAN,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        })
    }

    /// Every Vulkan physical device, with the wgpu adapter that wraps it where wgpu exposes it.
    pub fn list(
        instance: &wgpu::Instance,
    ) -> Result<Vec<(DeviceReport, Option<wgpu::Adapter>)>, String> {
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN));
        // SAFETY: we only read properties through wgpu's own live instance.
        let hal = unsafe { instance.as_hal::<Vulkan>() }
            .ok_or("wgpu has no Vulkan instance (is libvulkan1 installed?)")?;
        let raw: &ash::Instance = hal.shared_instance().raw_instance();
        let pds = unsafe { raw.enumerate_physical_devices() }
            .map_err(|e| format!("vkEnumeratePhysicalDevices failed: {e}"))?;
        let mut raw_of: Vec<(vk::PhysicalDevice, wgpu::Adapter)> = Vec::new();
        for a in adapters {
            // SAFETY: the adapter belongs to `instance`.
            let pd = unsafe { a.as_hal::<Vulkan>() }.map(|h| h.raw_physical_device());
            if let Some(pd) = pd {
                raw_of.push((pd, a));
            }
        }
        let mut out = Vec::new();
        for (ordinal, pd) in pds.into_iter().enumerate() {
            let exts = unsafe { raw.enumerate_device_extension_properties(pd) }.unwrap_or_default();
            let has_pci = exts
                .iter()
                .any(|e| e.extension_name_as_c_str().ok() == Some(ash::ext::pci_bus_info::NAME));
            let mut id = vk::PhysicalDeviceIDProperties::default();
            let mut pci = vk::PhysicalDevicePCIBusInfoPropertiesEXT::default();
            let mut p2 = vk::PhysicalDeviceProperties2::default().push_next(&mut id);
            if has_pci {
                p2 = p2.push_next(&mut pci);
            }
            unsafe { raw.get_physical_device_properties2(pd, &mut p2) };
            let props = p2.properties;
            let name = props
                .device_name_as_c_str()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let kind = match props.device_type {
                vk::PhysicalDeviceType::DISCRETE_GPU => DeviceKind::Discrete,
                vk::PhysicalDeviceType::INTEGRATED_GPU => DeviceKind::Integrated,
                vk::PhysicalDeviceType::VIRTUAL_GPU => DeviceKind::Virtual,
                _ => DeviceKind::Cpu,
            };
            let mem = unsafe { raw.get_physical_device_memory_properties(pd) };
            let local: u64 = mem.memory_heaps[..mem.memory_heap_count as usize]
                .iter()
                .filter(|h| h.flags.contains(vk::MemoryHeapFlags::DEVICE_LOCAL))
                .map(|h| h.size)
                .sum();
            let adapter = raw_of
                .iter()
                .position(|(p, _)| *p == pd)
                .map(|i| raw_of.remove(i).1);
            let usable = adapter.is_some();
            out.push((
                DeviceReport {
                    backend: "vulkan",
                    ordinal,
                    name,
                    vendor: vendor_name(props.vendor_id),
                    device_type: kind_name(kind),
                    uuid: Some(hex(&id.device_uuid)),
                    pci_bus_id: has_pci.then(|| {
                        format!(
                            "{:04x}:{:02x}:{:02x}.{:x}",
                            pci.pci_domain, pci.pci_bus, pci.pci_device, pci.pci_function
                        )
                    }),
                    memory_bytes: Some(local),
                    usable,
                    note: (!usable).then(|| "wgpu does not expose this device".to_string()),
                },
                adapter,
            ));
        }
        Ok(out)
    }
}

#[cfg(feature = "wgpu")]
fn vulkan_enumerate() -> (bool, Result<Vec<DeviceReport>, String>) {
    let inst = vk::instance();
    (
        true,
        vk::list(&inst).map(|v| v.into_iter().map(|d| d.0).collect()),
    )
}

#[cfg(not(feature = "wgpu"))]
fn vulkan_enumerate() -> (bool, Result<Vec<DeviceReport>, String>) {
    (false, Err("not compiled in (cargo feature `wgpu`)".into()))
}

// ---------------------------------------------------------------- CUDA

/// Whether the CUDA driver library and NVRTC can be loaded, tried under the names cudarc
/// itself tries (checked before any cudarc call, which would panic otherwise).
#[cfg(feature = "cuda")]
pub fn cuda_available() -> Result<(), String> {
    for lib in ["cuda", "nvrtc"] {
        let names = cudarc::get_lib_name_candidates(lib);
        // SAFETY: loading the vendor library runs its initialisers only.
        let found = names
            .iter()
            .any(|n| unsafe { libloading::Library::new(n) }.is_ok());
        if !found {
            return Err(format!(
                "the CUDA library {lib} cannot be loaded (tried {}); install the NVIDIA driver and the CUDA runtime (NVRTC), or set LD_LIBRARY_PATH",
                names.join(", ")
            ));
        }
    }
    Ok(())
}

#[cfg(feature = "cuda")]
fn cuda_enumerate() -> (bool, Result<Vec<DeviceReport>, String>) {
    use cudarc::driver::{result, sys};
    let run = || -> Result<Vec<DeviceReport>, String> {
        cuda_available()?;
        result::init().map_err(|e| format!("cuInit failed: {e:?}"))?;
        let n = result::device::get_count().map_err(|e| format!("{e:?}"))?;
        let mut out = Vec::new();
        for i in 0..n {
            let dev = result::device::get(i).map_err(|e| format!("{e:?}"))?;
            let name = result::device::get_name(dev).unwrap_or_default();
            let uuid = result::device::get_uuid(dev)
                .ok()
                .map(|u| hex(&u.bytes.map(|b| b as u8)));
            let mem = unsafe { result::device::total_mem(dev) }
                .ok()
                .map(|m| m as u64);
            let attr = |a| unsafe { result::device::get_attribute(dev, a) }.ok();
            let pci = match (
                attr(sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_PCI_DOMAIN_ID),
                attr(sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_PCI_BUS_ID),
                attr(sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_PCI_DEVICE_ID),
            ) {
                (Some(d), Some(b), Some(s)) => Some(format!("{d:04x}:{b:02x}:{s:02x}.0")),
                _ => None,
            };
            out.push(DeviceReport {
                backend: "cuda",
                ordinal: i as usize,
                name,
                vendor: "NVIDIA".into(),
                device_type: "discrete",
                uuid,
                pci_bus_id: pci,
                memory_bytes: mem,
                usable: true,
                note: None,
            });
        }
        Ok(out)
    };
    (true, run())
}

#[cfg(not(feature = "cuda"))]
fn cuda_enumerate() -> (bool, Result<Vec<DeviceReport>, String>) {
    (false, Err("not compiled in (cargo feature `cuda`)".into()))
}

// ---------------------------------------------------------------- HIP

#[cfg(feature = "hip")]
pub fn hip_available() -> Result<(), String> {
    if cubecl_hip_sys::is_available() {
        Ok(())
    } else {
        Err("the HIP runtime (libamdhip64.so, libhiprtc.so) cannot be loaded; set ROCM_PATH".into())
    }
}

#[cfg(feature = "hip")]
fn hip_enumerate() -> (bool, Result<Vec<DeviceReport>, String>) {
    use cubecl_hip_sys as h;
    use std::ffi::{CStr, c_char};
    let run = || -> Result<Vec<DeviceReport>, String> {
        hip_available()?;
        let mut n = 0;
        // SAFETY: plain HIP queries into local buffers of the stated sizes.
        let rc = unsafe { h::hipGetDeviceCount(&mut n) };
        if rc != h::HIP_SUCCESS {
            return Err(format!("hipGetDeviceCount failed with code {rc}"));
        }
        let mut out = Vec::new();
        for i in 0..n {
            let mut name = [0 as c_char; 256];
            let mut pci = [0 as c_char; 64];
            let mut mem = 0usize;
            let mut uuid = h::hipUUID { bytes: [0; 16] };
            unsafe {
                h::hipDeviceGetName(name.as_mut_ptr(), 256, i);
                h::hipDeviceGetPCIBusId(pci.as_mut_ptr(), 64, i);
                h::hipDeviceTotalMem(&mut mem, i);
                h::hipDeviceGetUuid(&mut uuid, i);
            }
            let s = |b: &[c_char]| {
                unsafe { CStr::from_ptr(b.as_ptr()) }
                    .to_string_lossy()
                    .into_owned()
            };
            out.push(DeviceReport {
                backend: "hip",
                ordinal: i as usize,
                name: s(&name),
                vendor: "AMD".into(),
                device_type: "discrete",
                uuid: Some(hex(&uuid.bytes.map(|b| b as u8))),
                pci_bus_id: Some(crate::device::normalise_pci(&s(&pci))),
                memory_bytes: Some(mem as u64),
                usable: true,
                note: None,
            });
        }
        Ok(out)
    };
    (true, run())
}

#[cfg(not(feature = "hip"))]
fn hip_enumerate() -> (bool, Result<Vec<DeviceReport>, String>) {
    (false, Err("not compiled in (cargo feature `hip`)".into()))
}
