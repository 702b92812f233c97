//! The GPU backend (WGSL compute shaders in `shaders/`, through wgpu).
//! STUB: being implemented.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::frame::FrameView;
use crate::stack::{Neighbour, StackConfig, StackResult, SweepEngine};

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

impl GpuContext {
    pub fn new() -> Result<Self> {
        Err(Error::NoAdapter(" (GPU backend not built yet)".into()))
    }
    pub fn adapter_name(&self) -> String {
        self.info.name.clone()
    }
}

/// What `Backend::Auto` found.
pub enum AutoPick {
    Hardware(GpuContext),
    Cpu(String),
}

pub fn auto_adapter() -> AutoPick {
    AutoPick::Cpu("auto: no hardware GPU".into())
}

pub struct GpuStacker {}

impl GpuStacker {
    pub fn new(_ctx: Arc<GpuContext>, _config: &StackConfig, _options: GpuOptions) -> Result<Self> {
        Err(Error::NoAdapter(String::new()))
    }
}

impl SweepEngine for GpuStacker {
    fn push(&mut self, _frame: FrameView<'_>, _plane: u32, _nb: Neighbour) -> Result<()> {
        Err(Error::NoAdapter(String::new()))
    }
    fn finish(&mut self, _planes_pushed: u32) -> Result<StackResult> {
        Err(Error::NoAdapter(String::new()))
    }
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
    Vec::new()
}
