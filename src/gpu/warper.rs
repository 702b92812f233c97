//! `shaders/warp.wgsl` on the device: [`Warper`] warps one frame and reads
//! it back; [`WarpStage`] is the stream's warp inside
//! [`super::GpuStacker`], writing each band's frame slot in place of the
//! upload (`Stacker::push_warped`). Both run the integer arithmetic of
//! [`crate::align::warp`] on its very tables, so their pixels equal the CPU
//! warp's bit for bit (CPU twin: `src/gpu/twin/warp.rs`).

use std::sync::{mpsc, Arc};

use super::layout::*;
use super::shader;
use super::stacker::{bind_group, pipeline, scoped, WORKGROUP};
use super::GpuContext;
use crate::align::warp::Tables;
use crate::error::{Error, Result};
use crate::frame::{Frame, FrameView};

/// The `warp.wgsl` pipeline.
pub(super) fn warp_pipeline(device: &wgpu::Device) -> wgpu::ComputePipeline {
    pipeline(device, "warp", shader::source(shader::WARP, &[]), "main")
}

/// Checks a buffer of `bytes` for `what` against the device's binding size.
fn fits(ctx: &GpuContext, what: &str, bytes: u64) -> Result<()> {
    let limit = ctx
        .limits
        .max_storage_buffer_binding_size
        .min(ctx.limits.max_buffer_size);
    if bytes > limit {
        return Err(Error::DeviceLimit {
            what: what.to_string(),
            bytes,
            limit,
        });
    }
    Ok(())
}

/// Checks a dispatch of `band` against the device's workgroup counts.
fn dispatchable(ctx: &GpuContext, band: &WarpBand) -> Result<()> {
    let max = ctx.limits.max_compute_workgroups_per_dimension;
    if band.row_words.div_ceil(WORKGROUP) > max || band.rows > max {
        return Err(Error::DeviceLimit {
            what: format!("a warp of {} rows of {} words", band.rows, band.row_words),
            bytes: band.rows.max(band.row_words) as u64,
            limit: max as u64,
        });
    }
    Ok(())
}

fn storage(device: &wgpu::Device, label: &str, bytes: u64) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(16).div_ceil(4) * 4,
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

fn uniform(device: &wgpu::Device, label: &str, bytes: &[u8], queue: &wgpu::Queue) -> wgpu::Buffer {
    let b = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: (bytes.len() as u64).max(16),
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    queue.write_buffer(&b, 0, bytes);
    b
}

/// Warps frames on the GPU (`shaders/warp.wgsl`): the same pixels as
/// [`crate::align::warp::warp_into`], bit for bit, in every format.
pub struct Warper {
    ctx: Arc<GpuContext>,
    pipeline: wgpu::ComputePipeline,
}

impl Warper {
    /// The warp pipeline on `ctx`'s device (compiled once here).
    pub fn new(ctx: Arc<GpuContext>) -> Result<Self> {
        let device = ctx.device.clone();
        let pipeline = scoped(&device, "creating the GPU warp", || warp_pipeline(&device))?;
        Ok(Warper { ctx, pipeline })
    }

    /// `frame` (`tables.params.src_width`×`src_height`) resampled by
    /// `tables` into a new `width`×`height` frame of its format.
    pub fn warp<'a>(&self, frame: impl Into<FrameView<'a>>, tables: &Tables) -> Result<Frame> {
        let frame = frame.into();
        tables.check_frame(&frame)?;
        let ctx = &self.ctx;
        let params = tables.params;
        let band = WarpBand::whole(&params, frame.format());
        let out_bytes = band.rows as u64 * band.row_words as u64 * 4;
        let src = warp_source(frame);
        let coords = warp_coords(tables);
        fits(ctx, "a frame to warp", src.len() as u64)?;
        fits(ctx, "a warped frame", out_bytes)?;
        dispatchable(ctx, &band)?;
        let (device, queue) = (&ctx.device, &ctx.queue);
        let (staging, index) = scoped(device, "warping a frame", || {
            let params_buf = uniform(device, "warp params", bytemuck::bytes_of(&params), queue);
            let band_buf = uniform(device, "warp band", bytemuck::bytes_of(&band), queue);
            let src_buf = storage(device, "warp src", src.len() as u64);
            queue.write_buffer(&src_buf, 0, &src);
            let coords_buf = storage(device, "warp coords", coords.len() as u64 * 4);
            queue.write_buffer(&coords_buf, 0, bytemuck::cast_slice(&coords));
            let out = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("warped"),
                size: out_bytes.max(16),
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let staging = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("warp readback"),
                size: out_bytes.max(16),
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let group = bind_group(
                device,
                &self.pipeline,
                &[
                    params_buf.as_entire_binding(),
                    band_buf.as_entire_binding(),
                    src_buf.as_entire_binding(),
                    coords_buf.as_entire_binding(),
                    out.as_entire_binding(),
                ],
            );
            let mut enc = device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &group, &[]);
                pass.dispatch_workgroups(band.row_words.div_ceil(WORKGROUP), band.rows, 1);
            }
            enc.copy_buffer_to_buffer(&out, 0, &staging, 0, out_bytes.max(16));
            (staging, queue.submit([enc.finish()]))
        })?;
        let slice = staging.slice(..);
        let (tx, rx) = mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(index),
                timeout: None,
            })
            .map_err(|e| Error::Gpu(format!("waiting for the warp: {e}")))?;
        rx.recv()
            .map_err(|_| Error::Gpu("warp readback callback was dropped".into()))?
            .map_err(|e| Error::Gpu(format!("mapping the warp readback: {e}")))?;
        let words: Vec<u32> = match slice.get_mapped_range() {
            Ok(view) => bytemuck::pod_collect_to_vec(&view[..out_bytes as usize]),
            Err(e) => return Err(Error::Gpu(format!("reading the warp readback: {e}"))),
        };
        staging.unmap();
        unpack_warped(&words, &params, frame.format())
    }
}

/// The stream's warp in [`super::GpuStacker`]: made at the first warped
/// push, its source buffer grown when a larger frame comes.
pub(super) struct WarpStage {
    pipeline: wgpu::ComputePipeline,
    params: wgpu::Buffer,
    coords: wgpu::Buffer,
    src: wgpu::Buffer,
    src_bytes: u64,
    bands: Vec<StageBand>,
}

/// One band of the stacker as the warp writes it.
struct StageBand {
    band: WarpBand,
    uniform: wgpu::Buffer,
    /// The band's frame slots, `slot_bytes` each.
    frames: wgpu::Buffer,
    slot_bytes: u64,
    /// One per frame slot, writing that slot.
    groups: Vec<wgpu::BindGroup>,
}

impl WarpStage {
    /// The stage for `plan`, whose bands' frame slots are `frames`, its
    /// source buffer `src_bytes` long.
    pub(super) fn new(
        ctx: &GpuContext,
        plan: &Plan,
        frames: &[&wgpu::Buffer],
        src_bytes: u64,
    ) -> Result<Self> {
        let (device, queue) = (&ctx.device, &ctx.queue);
        let bands = plan
            .bands
            .iter()
            .zip(frames)
            .map(|(b, &frames)| {
                let band = plan.warp_band(b);
                dispatchable(ctx, &band)?;
                Ok(StageBand {
                    band,
                    uniform: uniform(device, "warp band", bytemuck::bytes_of(&band), queue),
                    frames: frames.clone(),
                    slot_bytes: b.slot_words as u64 * 4,
                    groups: Vec::new(),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        fits(ctx, "a frame to warp", src_bytes)?;
        let (w, h) = (plan.sweep.width as u64, plan.sweep.height as u64);
        let mut stage = WarpStage {
            pipeline: warp_pipeline(device),
            params: uniform(device, "warp params", &[0; 16], queue),
            // The coordinate tables and the 256 × 4 cubic weights.
            coords: storage(device, "warp coords", (2 * (w + h) + 1024) * 4),
            src: storage(device, "warp src", src_bytes),
            src_bytes,
            bands,
        };
        stage.bind(device);
        Ok(stage)
    }

    /// The bind groups of every band's slots.
    fn bind(&mut self, device: &wgpu::Device) {
        for b in &mut self.bands {
            b.groups = (0..BATCH as u64)
                .map(|k| {
                    bind_group(
                        device,
                        &self.pipeline,
                        &[
                            self.params.as_entire_binding(),
                            b.uniform.as_entire_binding(),
                            self.src.as_entire_binding(),
                            self.coords.as_entire_binding(),
                            wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                                buffer: &b.frames,
                                offset: k * b.slot_bytes,
                                size: std::num::NonZeroU64::new(b.slot_bytes),
                            }),
                        ],
                    )
                })
                .collect();
        }
    }

    /// Uploads `frame` and `tables` (checked by the caller against the
    /// sweep) and records the warp of every band into frame slot `slot`.
    pub(super) fn record(
        &mut self,
        ctx: &GpuContext,
        frame: FrameView<'_>,
        tables: &Tables,
        slot: u32,
        enc: &mut wgpu::CommandEncoder,
    ) -> Result<()> {
        let (device, queue) = (&ctx.device, &ctx.queue);
        let src = warp_source(frame);
        let bytes = src.len() as u64;
        if bytes > self.src_bytes {
            fits(ctx, "a frame to warp", bytes)?;
            self.src = storage(device, "warp src", bytes);
            self.src_bytes = bytes;
            self.bind(device);
        }
        queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&tables.params));
        queue.write_buffer(&self.coords, 0, bytemuck::cast_slice(&warp_coords(tables)));
        queue.write_buffer(&self.src, 0, &src);
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&self.pipeline);
        for b in &self.bands {
            pass.set_bind_group(0, &b.groups[slot as usize], &[]);
            pass.dispatch_workgroups(b.band.row_words.div_ceil(WORKGROUP), b.band.rows, 1);
        }
        Ok(())
    }
}
