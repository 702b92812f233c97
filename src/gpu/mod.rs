//! The GPU backend: the streaming stacker as WGSL compute shaders (top-level
//! `shaders/`) on wgpu, bit-exact with the CPU path on every integer output.
//!
//! Five kernels, each with a CPU twin in [`twin`] on the same parameter
//! structs ([`crate::stack::SweepParams`] plus [`BandParams`] /
//! [`BatchParams`]; [`crate::align::warp::WarpParams`] plus [`WarpBand`]
//! for the warp):
//! - `warp.wgsl`: the align stage's warp (docs/design.md), bicubic in
//!   fixed point on the tables of [`crate::align::warp::Tables`], so its
//!   pixels equal the CPU warp's bit for bit; one invocation per output
//!   word. [`Warper`] warps one frame; `Stacker::push_warped` warps in the
//!   stream, straight into each band's frame slot before the focus measure;
//! - `iqm.wgsl`: paper A Eq. (1), D and the (2a+1)² area sum of one frame.
//!   One invocation walks a segment of rows for a quad of 4 columns with a
//!   sliding window in registers (no shared memory, no barriers);
//! - `measure.wgsl`: the other focus measures (MLAP, Tenengrad, variance) in
//!   two passes, the per-pixel values of the band's rows and a rows of halo
//!   (one invocation per pixel), then their (2a+1)² area sums (one per quad),
//!   written to the frame's IQM slot in `iqm.wgsl`'s layout; IQM itself keeps
//!   its fused kernel;
//! - `select.wgsl`: the running max-focus selection (greater IQM wins, ties go
//!   to the lower plane) with the neighbour values and the focus sum, over a
//!   batch of up to [`layout::BATCH`] frames, so the per-pixel state is read
//!   and written once per batch;
//! - `finalize.wgsl`: HEIGHT of paper B Eq. (1), depth in µm and confidence,
//!   the twin of [`crate::stack::finalize_pixel`].
//!
//! Frames too large for one storage binding are cut into bands of rows, each
//! with its own buffers and a halo of max(r, 1) + a rows ([`layout::Plan`],
//! [`layout::halo`]).
//!
//! On lavapipe (2 cores) a 512×512 Gray8 sweep runs at about 6 ns per pixel
//! and frame (`examples/gpu_probe.rs`). Two things matter there: a memory
//! access costs as much as dozens of ALU operations, and loops must unroll so
//! the windows live in registers (hence constant trip counts through
//! the specialisation constants `shader` prepends to each shader, and no wgpu
//! loop-bounding counter).

pub mod layout;
mod shader;
mod shared;
mod stacker;
pub mod twin;
mod warper;

use crate::error::{Error, Result};

pub use layout::WarpBand;
pub use layout::{BandParams, BatchParams, PushParams};
pub use shared::{auto_context, select_adapter, selected_adapter, shared_context};
pub use stacker::GpuStacker;
pub use warper::Warper;

/// Options of the GPU backend.
#[derive(Debug, Clone, Copy, Default)]
pub struct GpuOptions {
    /// Caps the storage-binding size below the adapter's limit (tests use it to
    /// force the banded path).
    pub max_binding_bytes: Option<u64>,
}

/// A wgpu device and queue, with the adapter they came from.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
}

fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
    wgpu::Instance::new(desc)
}

/// Every adapter of the compiled-in backends (never GL).
fn adapters() -> Vec<wgpu::Adapter> {
    let inst = instance();
    pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()))
        .into_iter()
        .filter(|a| {
            matches!(
                a.get_info().backend,
                wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12
            )
        })
        .collect()
}

/// Preference order: discrete, integrated, virtual, other, then software.
fn rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

fn best_adapter() -> Option<wgpu::Adapter> {
    best_of(adapters())
}

/// The preferred adapter of `adapters` ([`rank`]).
fn best_of(adapters: Vec<wgpu::Adapter>) -> Option<wgpu::Adapter> {
    adapters
        .into_iter()
        .min_by_key(|a| rank(a.get_info().device_type))
}

/// Whether `query` is a case-insensitive substring of the adapter name
/// `name` (as `allfocus info` lists it).
fn name_matches(name: &str, query: &str) -> bool {
    name.to_lowercase().contains(&query.to_lowercase())
}

/// Every adapter ([`adapters`]) whose name `selected` matches, or all of them.
fn matching(selected: Option<&str>) -> Vec<wgpu::Adapter> {
    let mut all = adapters();
    if let Some(query) = selected {
        all.retain(|a| name_matches(&a.get_info().name, query));
    }
    all
}

impl GpuContext {
    /// Opens the best adapter: a hardware GPU (discrete, then integrated, then
    /// virtual) or else a software Vulkan one such as lavapipe.
    pub fn new() -> Result<Self> {
        let adapter =
            best_adapter().ok_or_else(|| Error::NoAdapter(" (Vulkan, Metal or DX12)".into()))?;
        Self::open(&adapter)
    }

    fn open(adapter: &wgpu::Adapter) -> Result<Self> {
        let desc = wgpu::DeviceDescriptor {
            label: Some("allfocus"),
            required_features: wgpu::Features::empty(),
            required_limits: adapter.limits(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&desc))
            .map_err(|e| Error::Gpu(format!("request_device: {e}")))?;
        Ok(Self::from_device(device, queue, adapter.get_info()))
    }

    /// Wraps a device and queue the caller already has; limits are read from
    /// the device.
    pub fn from_device(device: wgpu::Device, queue: wgpu::Queue, info: wgpu::AdapterInfo) -> Self {
        let limits = device.limits();
        GpuContext {
            device,
            queue,
            info,
            limits,
        }
    }

    pub fn adapter_name(&self) -> String {
        self.info.name.clone()
    }

    /// Whether the adapter is a software rasteriser (lavapipe, WARP, ...).
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }
}

/// What `Backend::Auto` found.
#[allow(clippy::large_enum_variant)] // made once per stacker; the context is moved on
pub enum AutoPick {
    Hardware(GpuContext),
    /// No hardware GPU: run on the CPU, for this reason.
    Cpu(String),
}

/// Picks a hardware GPU when there is one (among the adapters
/// [`select_adapter`] selected, if it was called); a software adapter is
/// slower than the CPU path on the same cores, so it yields
/// [`AutoPick::Cpu`]. It opens a context of its own each time; stackers use
/// [`auto_context`], which probes once per process.
///
/// On Linux a machine without a GPU device node (see [`gpu_device_nodes`])
/// has no hardware adapter to find: the answer is the CPU, without loading
/// the Vulkan drivers (that probe took 30 of the 56 ms of a whole 512²
/// `allfocus stack` on a server with only lavapipe). `ALLFOCUS_PROBE_GPU`
/// set in the environment probes all the same (a GPU behind a device node
/// not listed there).
pub fn auto_adapter() -> AutoPick {
    let selected = shared::selected_adapter();
    match auto_candidate(selected.as_deref()) {
        Ok(adapter) => match GpuContext::open(&adapter) {
            Ok(ctx) => AutoPick::Hardware(ctx),
            Err(e) => AutoPick::Cpu(format!(
                "auto: {} could not be opened: {e}",
                adapter.get_info().name
            )),
        },
        Err(reason) => AutoPick::Cpu(reason),
    }
}

/// The adapter `Auto` opens, among those `selected` names (see
/// [`select_adapter`]), or why it runs on the CPU (see [`auto_adapter`]).
fn auto_candidate(selected: Option<&str>) -> std::result::Result<wgpu::Adapter, String> {
    let probe_anyway = std::env::var_os("ALLFOCUS_PROBE_GPU").is_some();
    if cfg!(target_os = "linux") && !probe_anyway && gpu_device_nodes().is_empty() {
        return Err(
            "auto: no GPU device node on this machine, no /dev/dri/renderD*, /dev/nvidia* or /dev/dxg"
                .into(),
        );
    }
    let Some(adapter) = best_of(matching(selected)) else {
        return Err(match selected {
            Some(name) => format!("auto: no GPU adapter matches \"{name}\""),
            None => "auto: no GPU adapter found".into(),
        });
    };
    let info = adapter.get_info();
    if info.device_type == wgpu::DeviceType::Cpu {
        return Err(format!(
            "auto: only a software adapter ({}, {:?}) was found; the CPU path is about 14x faster on the same cores",
            info.name, info.backend
        ));
    }
    Ok(adapter)
}

/// The device nodes through which a Linux process reaches a hardware GPU:
/// DRM render nodes (`/dev/dri/renderD*`: AMD, Intel, virtio and the
/// other Mesa drivers), NVIDIA's `/dev/nvidia0`…, WSL's `/dev/dxg`, and the
/// vendor drivers of ARM boards (`/dev/mali0`, Qualcomm's `/dev/kgsl-3d0`).
/// Every hardware Vulkan or GL driver opens one of them; a software
/// rasteriser (lavapipe, llvmpipe) needs none.
pub fn gpu_device_nodes() -> Vec<std::path::PathBuf> {
    gpu_device_nodes_under(std::path::Path::new("/dev"))
}

/// [`gpu_device_nodes`] of a `/dev` at `dev`.
fn gpu_device_nodes_under(dev: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut nodes: Vec<std::path::PathBuf> = [dev.join("dri"), dev.to_path_buf()]
        .iter()
        .filter_map(|dir| std::fs::read_dir(dir).ok())
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            let nvidia = name
                .strip_prefix("nvidia")
                .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()));
            let arm = name.starts_with("mali") || name.starts_with("kgsl");
            name.starts_with("renderD") || nvidia || arm || name == "dxg"
        })
        .collect();
    nodes.sort();
    nodes
}

/// One adapter wgpu sees, for `allfocus info`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub max_storage_buffer_binding_size: u64,
    pub max_buffer_size: u64,
    pub max_compute_workgroup_size_x: u32,
    pub max_compute_invocations_per_workgroup: u32,
}

/// Every adapter wgpu sees (Vulkan, Metal, DX12), in enumeration order.
pub fn list_adapters() -> Vec<AdapterSummary> {
    adapters()
        .iter()
        .map(|a| {
            let info = a.get_info();
            let l = a.limits();
            AdapterSummary {
                name: info.name,
                backend: format!("{:?}", info.backend),
                device_type: format!("{:?}", info.device_type),
                driver: format!("{} {}", info.driver, info.driver_info)
                    .trim()
                    .to_string(),
                max_storage_buffer_binding_size: l.max_storage_buffer_binding_size,
                max_buffer_size: l.max_buffer_size,
                max_compute_workgroup_size_x: l.max_compute_workgroup_size_x,
                max_compute_invocations_per_workgroup: l.max_compute_invocations_per_workgroup,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::gpu_device_nodes_under;

    #[test]
    fn gpu_device_nodes_are_render_nodes_nvidia_cards_and_dxg() {
        let dev = tempfile::tempdir().unwrap();
        let touch = |p: &str| std::fs::write(dev.path().join(p), b"").unwrap();
        std::fs::create_dir(dev.path().join("dri")).unwrap();
        for p in [
            "null",
            "card0",
            "dri/card1",
            "nvidiactl",
            "nvidia-uvm",
            "nvidia",
            "tty0",
        ] {
            touch(p); // no GPU reachable through any of these alone
        }
        assert!(gpu_device_nodes_under(dev.path()).is_empty());
        for p in [
            "dri/renderD128",
            "nvidia0",
            "nvidia12",
            "dxg",
            "mali0",
            "kgsl-3d0",
        ] {
            touch(p);
        }
        let names: Vec<_> = gpu_device_nodes_under(dev.path())
            .iter()
            .map(|p| p.strip_prefix(dev.path()).unwrap().display().to_string())
            .collect();
        assert_eq!(
            names,
            [
                "dri/renderD128",
                "dxg",
                "kgsl-3d0",
                "mali0",
                "nvidia0",
                "nvidia12"
            ]
        );
        // No /dev at all: none.
        assert!(gpu_device_nodes_under(&dev.path().join("missing")).is_empty());
    }
}
