//! [`GpuStacker`]: pipelines, buffers and bind groups made once in `new` and
//! reused by every sweep; each push uploads one frame and computes its IQM,
//! every [`BATCH`] pushes one selection pass folds the batch into the state,
//! and `finish` finalises, reads back once and clears the state on the device.

use std::num::NonZeroU64;
use std::sync::{mpsc, Arc};

use super::layout::*;
use super::shader;
use super::warper::WarpStage;
use super::{GpuContext, GpuOptions};
use crate::align::warp::Tables;
use crate::error::{Error, Result};
use crate::frame::{Frame, FrameView};
use crate::stack::{Cover, Neighbour, StackConfig, StackResult, SweepEngine};

/// Pushes that may be queued on the device before `push` waits for the oldest.
const IN_FLIGHT: usize = BATCH;

/// Invocations per workgroup (x) in all five shaders.
pub(super) const WORKGROUP: u32 = 64;

/// Runs `f` inside error scopes and turns any wgpu error it caused into
/// [`Error::Gpu`].
pub(super) fn scoped<T>(device: &wgpu::Device, what: &str, f: impl FnOnce() -> T) -> Result<T> {
    let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let internal = device.push_error_scope(wgpu::ErrorFilter::Internal);
    let t = f();
    let errors = [internal.pop(), validation.pop(), oom.pop()];
    for e in errors {
        if let Some(e) = pollster::block_on(e) {
            return Err(Error::Gpu(format!("{what}: {e}")));
        }
    }
    Ok(t)
}

/// The compute pipeline of `entry` in the WGSL `src`.
pub(super) fn pipeline(
    device: &wgpu::Device,
    name: &str,
    src: String,
    entry: &str,
) -> wgpu::ComputePipeline {
    // Bounds checks stay on; only the loop-bounding counter wgpu adds
    // to every loop is dropped: it hides the constant trip counts, so
    // nothing unrolls and lavapipe runs the IQM kernel ~10x slower.
    let mut checks = wgpu::ShaderRuntimeChecks::checked();
    checks.force_loop_bounding = false;
    let desc = wgpu::ShaderModuleDescriptor {
        label: Some(name),
        source: wgpu::ShaderSource::Wgsl(src.into()),
    };
    // SAFETY: every loop in the shaders runs a number of times bounded by
    // constants or uniforms (radii, rows, batch size, 2 or 4 samples a
    // word), so none can run forever, which is all that loop bounding guards.
    let module = unsafe { device.create_shader_module_trusted(desc, checks) };
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(name),
        layout: None,
        module: &module,
        entry_point: Some(entry),
        compilation_options: wgpu::PipelineCompilationOptions {
            constants: &[],
            zero_initialize_workgroup_memory: false,
        },
        cache: None,
    })
}

/// A bind group of `pipe`'s group 0: `res[i]` at binding i.
pub(super) fn bind_group(
    device: &wgpu::Device,
    pipe: &wgpu::ComputePipeline,
    res: &[wgpu::BindingResource<'_>],
) -> wgpu::BindGroup {
    let res: Vec<_> = (0u32..).zip(res.iter().cloned()).collect();
    bind_group_at(device, pipe, &res)
}

/// A bind group of `pipe`'s group 0: each resource at its binding.
pub(super) fn bind_group_at(
    device: &wgpu::Device,
    pipe: &wgpu::ComputePipeline,
    res: &[(u32, wgpu::BindingResource<'_>)],
) -> wgpu::BindGroup {
    let entries: Vec<_> = res
        .iter()
        .map(|(i, r)| wgpu::BindGroupEntry {
            binding: *i,
            resource: r.clone(),
        })
        .collect();
    device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout: &pipe.get_bind_group_layout(0),
        entries: &entries,
    })
}

fn whole(b: &wgpu::Buffer) -> wgpu::BindingResource<'_> {
    b.as_entire_binding()
}

fn part(b: &wgpu::Buffer, offset: u64, size: u64) -> wgpu::BindingResource<'_> {
    wgpu::BindingResource::Buffer(wgpu::BufferBinding {
        buffer: b,
        offset,
        size: NonZeroU64::new(size),
    })
}

/// One band's buffers and bind groups.
struct GpuBand {
    params: BandParams,
    frames: wgpu::Buffer,
    state: wgpu::Buffer,
    out: wgpu::Buffer,
    /// `select.wgsl`'s `cover`: per frame slot, the band's rows' spans.
    cover: wgpu::Buffer,
    /// One per frame slot: `iqm.wgsl`'s, or for the other measures
    /// `measure.wgsl`'s point pass.
    iqm_groups: Vec<wgpu::BindGroup>,
    /// One per frame slot: `measure.wgsl`'s area pass (empty for IQM).
    area_groups: Vec<wgpu::BindGroup>,
    select_group: wgpu::BindGroup,
    finalize_group: wgpu::BindGroup,
}

/// The GPU sweep engine (see the module docs of [`crate::gpu`]).
///
/// Integer outputs (index, HEIGHT, peak, AIF) are bit-exact with the CPU
/// path. `depth_um` and `confidence` use the same f32 formulas, `fast_ln`
/// included (on lavapipe they come out bit-identical), but a device may round
/// a division or fuse a multiply-add differently, so the stated tolerance is
/// `|Δdepth| ≤ 1e-3·d` µm (d = SWING/N) and `|Δconfidence| ≤ 1e-5`; where the
/// 3-point fit is ill-conditioned (its denominator `ln l − 2 ln c + ln r`
/// within rounding of 0) the offset may differ by up to the ±½-plane clamp.
pub struct GpuStacker {
    ctx: Arc<GpuContext>,
    plan: Plan,
    swing_um: f32,
    /// `iqm.wgsl`, or `measure.wgsl`'s point pass for the other measures.
    iqm: wgpu::ComputePipeline,
    /// `measure.wgsl`'s area pass (measures other than IQM).
    area: Option<wgpu::ComputePipeline>,
    select: wgpu::ComputePipeline,
    finalize: wgpu::ComputePipeline,
    bands: Vec<GpuBand>,
    batch_buf: wgpu::Buffer,
    batch: BatchParams,
    staging: wgpu::Buffer,
    /// Host copy of a band's frame rows when they need padding.
    scratch: Vec<u8>,
    in_flight: std::collections::VecDeque<wgpu::SubmissionIndex>,
    /// `warp.wgsl` for warped pushes, made at the first.
    warp: Option<WarpStage>,
    /// The frame slots whose `cover` is not [`FULL_SPAN`] everywhere.
    covered: [bool; BATCH],
}

impl GpuStacker {
    pub fn new(ctx: Arc<GpuContext>, config: &StackConfig, options: GpuOptions) -> Result<Self> {
        config.validate()?;
        let l = &ctx.limits;
        let mut max_binding = l
            .max_storage_buffer_binding_size
            .min(l.max_buffer_size)
            .min(u32::MAX as u64);
        if let Some(m) = options.max_binding_bytes {
            max_binding = max_binding.min(m);
        }
        let limits = PlanLimits {
            max_binding,
            max_buffer: l.max_buffer_size,
            offset_align: l.min_storage_buffer_offset_alignment,
            max_workgroups: l.max_compute_workgroups_per_dimension,
            // Long column walks on CPU adapters (few, long invocations), short
            // ones on GPUs (many invocations).
            seg_rows: if ctx.is_software() {
                config.height.div_ceil(8).max(32)
            } else {
                16
            },
        };
        let plan = Plan::new(config, &limits)?;
        let groups_x = plan.bands[0].stride.div_ceil(4 * WORKGROUP);
        if groups_x > limits.max_workgroups {
            return Err(Error::DeviceLimit {
                what: format!("a {}-pixel-wide frame", config.width),
                bytes: config.width as u64,
                limit: limits.max_workgroups as u64 * 4 * WORKGROUP as u64,
            });
        }
        let device = ctx.device.clone();
        scoped(&device, "creating the GPU stacker", || {
            Self::build(ctx, config, plan)
        })
    }

    /// Bands of rows the frame is cut into (1 unless a binding limit forces more).
    pub fn band_count(&self) -> usize {
        self.bands.len()
    }

    /// Pipelines, buffers and bind groups, all made once.
    fn build(ctx: Arc<GpuContext>, config: &StackConfig, plan: Plan) -> Self {
        let (device, queue) = (&ctx.device, &ctx.queue);
        let sweep = plan.sweep;
        let narrow = plan.narrow;
        let pipeline = |name: &str, src: String, entry: &str| pipeline(device, name, src, entry);
        let point_pass = uses_point_pass(&sweep);
        let measure = shader::source(shader::MEASURE, &shader::measure_constants(&sweep, narrow));
        let (iqm, area) = if point_pass {
            (
                pipeline("point", measure.clone(), "point"),
                Some(pipeline("area", measure, "main")),
            )
        } else {
            let src = shader::source(shader::IQM, &shader::iqm_constants(&sweep, narrow));
            let iqm = pipeline("iqm", src, "main");
            (iqm, None)
        };
        let select = shader::source(shader::SELECT, &shader::select_constants(narrow));
        let select = pipeline("select", select, "main");
        let finalize = pipeline("finalize", shader::source(shader::FINALIZE, &[]), "main");

        let buffer = |label: &str, size: u64, usage: wgpu::BufferUsages| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: size.max(16),
                usage,
                mapped_at_creation: false,
            })
        };
        let uniform = wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST;
        let storage = wgpu::BufferUsages::STORAGE;
        let sweep_buf = buffer("sweep", 32, uniform);
        queue.write_buffer(&sweep_buf, 0, bytemuck::bytes_of(&sweep));
        let batch_buf = buffer("batch", std::mem::size_of::<BatchParams>() as u64, uniform);
        let staging = buffer(
            "readback",
            plan.readback_bytes(),
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        );
        let group_at = |pipe: &wgpu::ComputePipeline, res: &[(u32, wgpu::BindingResource<'_>)]| {
            bind_group_at(device, pipe, res)
        };
        let group = |pipe: &wgpu::ComputePipeline, res: &[wgpu::BindingResource<'_>]| {
            let res: Vec<_> = (0u32..).zip(res.iter().cloned()).collect();
            group_at(pipe, &res)
        };
        let bands = plan
            .bands
            .iter()
            .map(|&params| {
                let s = plan.sizes(&params);
                let band_buf = buffer("band", 32, uniform);
                queue.write_buffer(&band_buf, 0, bytemuck::bytes_of(&params));
                let frames = buffer("frames", s.frames, storage | wgpu::BufferUsages::COPY_DST);
                let iqm_buf = buffer("iqm", s.iqm, storage);
                let state = buffer("state", s.state, storage | wgpu::BufferUsages::COPY_DST);
                let out = buffer("out", s.out, storage | wgpu::BufferUsages::COPY_SRC);
                let full = vec![FULL_SPAN; BATCH * params.rows as usize];
                let cover = buffer(
                    "cover",
                    full.len() as u64 * 8,
                    storage | wgpu::BufferUsages::COPY_DST,
                );
                queue.write_buffer(&cover, 0, bytemuck::cast_slice(&full));
                let (slot_bytes, iqm_bytes) =
                    (params.slot_words as u64 * 4, params.iqm_words as u64 * 4);
                let point_buf = buffer("point", s.point, storage);
                let iqm_groups = (0..BATCH as u64)
                    .map(|k| {
                        let frame = part(&frames, k * slot_bytes, slot_bytes);
                        if point_pass {
                            group_at(
                                &iqm,
                                &[
                                    (0, whole(&sweep_buf)),
                                    (1, whole(&band_buf)),
                                    (2, frame),
                                    (3, whole(&point_buf)),
                                ],
                            )
                        } else {
                            group(
                                &iqm,
                                &[
                                    whole(&sweep_buf),
                                    whole(&band_buf),
                                    frame,
                                    part(&iqm_buf, k * iqm_bytes, iqm_bytes),
                                ],
                            )
                        }
                    })
                    .collect();
                let area_groups = match &area {
                    Some(area) => (0..BATCH as u64)
                        .map(|k| {
                            group_at(
                                area,
                                &[
                                    (0, whole(&sweep_buf)),
                                    (1, whole(&band_buf)),
                                    (4, whole(&point_buf)),
                                    (5, part(&iqm_buf, k * iqm_bytes, iqm_bytes)),
                                ],
                            )
                        })
                        .collect(),
                    None => Vec::new(),
                };
                let select_group = group(
                    &select,
                    &[
                        whole(&sweep_buf),
                        whole(&band_buf),
                        whole(&batch_buf),
                        whole(&frames),
                        whole(&iqm_buf),
                        whole(&state),
                        whole(&cover),
                    ],
                );
                let finalize_group = group(
                    &finalize,
                    &[
                        whole(&sweep_buf),
                        whole(&band_buf),
                        whole(&state),
                        whole(&out),
                    ],
                );
                GpuBand {
                    params,
                    frames,
                    state,
                    out,
                    cover,
                    iqm_groups,
                    area_groups,
                    select_group,
                    finalize_group,
                }
            })
            .collect();
        GpuStacker {
            swing_um: config.swing_um,
            iqm,
            area,
            select,
            finalize,
            bands,
            batch_buf,
            batch: BatchParams::default(),
            staging,
            scratch: Vec::new(),
            in_flight: Default::default(),
            warp: None,
            covered: [false; BATCH],
            plan,
            ctx,
        }
    }

    /// Writes the next frame slot's `cover` in every band; a frame without
    /// one costs nothing unless the slot's last frame had one.
    fn write_cover(&mut self, cover: &Cover) {
        let slot = self.batch.count as usize;
        if cover.is_empty() && !self.covered[slot] {
            return;
        }
        for b in &self.bands {
            let rows = b.params.rows as u64;
            let spans = band_cover(cover, &b.params);
            self.ctx.queue.write_buffer(
                &b.cover,
                slot as u64 * rows * 8,
                bytemuck::cast_slice(&spans),
            );
        }
        self.covered[slot] = !cover.is_empty();
    }

    /// Records the selection pass over the pending batch.
    fn record_select(&mut self, pass: &mut wgpu::ComputePass<'_>) {
        self.ctx
            .queue
            .write_buffer(&self.batch_buf, 0, bytemuck::bytes_of(&self.batch));
        pass.set_pipeline(&self.select);
        for b in &self.bands {
            pass.set_bind_group(0, &b.select_group, &[]);
            pass.dispatch_workgroups(b.params.stride.div_ceil(4 * WORKGROUP), b.params.rows, 1);
        }
        self.batch.count = 0;
    }

    fn push_inner(
        &mut self,
        frame: FrameView<'_>,
        plane: u32,
        neighbour: Neighbour,
        cover: &Cover,
    ) {
        self.write_cover(cover);
        let queue = &self.ctx.queue;
        let slot = self.batch.count;
        for b in &self.bands {
            let offset = slot as u64 * b.params.slot_words as u64 * 4;
            let size = self.plan.frame_bytes(&b.params) as usize;
            match self.plan.band_bytes(&b.params, frame) {
                Some(bytes) => queue.write_buffer(&b.frames, offset, bytes),
                None => {
                    self.scratch.resize(size, 0);
                    self.plan.pack_band(&b.params, frame, &mut self.scratch);
                    queue.write_buffer(&b.frames, offset, &self.scratch);
                }
            }
        }
        let enc = self.ctx.device.create_command_encoder(&Default::default());
        self.measure(enc, plane, neighbour);
    }

    /// [`SweepEngine::push_warped`]: the warp writes the frame slot of
    /// every band (`warp.wgsl`), then the push goes on as
    /// [`GpuStacker::push_inner`]'s.
    fn push_warped_inner(
        &mut self,
        frame: FrameView<'_>,
        tables: &Tables,
        cover: &Cover,
        plane: u32,
        neighbour: Neighbour,
    ) -> Result<()> {
        self.write_cover(cover);
        let ctx = self.ctx.clone();
        let stage = match &mut self.warp {
            Some(stage) => stage,
            None => {
                let frames: Vec<&wgpu::Buffer> = self.bands.iter().map(|b| &b.frames).collect();
                let src_bytes = warp_source(frame).len() as u64;
                self.warp
                    .insert(WarpStage::new(&ctx, &self.plan, &frames, src_bytes)?)
            }
        };
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        stage.record(&ctx, frame, tables, self.batch.count, &mut enc)?;
        self.measure(enc, plane, neighbour);
        Ok(())
    }

    /// Records the focus measure of the frame in the next slot (already
    /// uploaded, or written by commands `enc` holds), the selection pass when
    /// the batch is full, and submits.
    fn measure(&mut self, mut enc: wgpu::CommandEncoder, plane: u32, neighbour: Neighbour) {
        let slot = self.batch.count;
        self.batch.frames[slot as usize] = PushParams {
            plane,
            inv_plane: 0xFFFF - plane,
            neighbour: neighbour as u32,
            slot,
        };
        self.batch.count += 1;
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.iqm);
            match &self.area {
                None => {
                    for b in &self.bands {
                        let p = &b.params;
                        pass.set_bind_group(0, &b.iqm_groups[slot as usize], &[]);
                        pass.dispatch_workgroups(
                            p.stride.div_ceil(4 * WORKGROUP),
                            p.rows.div_ceil(p.seg_rows),
                            1,
                        );
                    }
                }
                Some(area) => {
                    // Per-pixel values (one invocation per pixel), then the
                    // area sums (one per quad) into the frame's IQM slot.
                    for b in &self.bands {
                        let p = &b.params;
                        pass.set_bind_group(0, &b.iqm_groups[slot as usize], &[]);
                        pass.dispatch_workgroups(
                            p.stride.div_ceil(WORKGROUP),
                            point_rows(&self.plan.sweep, p),
                            1,
                        );
                    }
                    pass.set_pipeline(area);
                    for b in &self.bands {
                        let p = &b.params;
                        pass.set_bind_group(0, &b.area_groups[slot as usize], &[]);
                        pass.dispatch_workgroups(p.stride.div_ceil(4 * WORKGROUP), p.rows, 1);
                    }
                }
            }
            if self.batch.count as usize == BATCH {
                self.record_select(&mut pass);
            }
        }
        let index = self.ctx.queue.submit([enc.finish()]);
        // Back-pressure: a bounded number of pushes in flight.
        self.in_flight.push_back(index);
        if self.in_flight.len() > IN_FLIGHT {
            let oldest = self.in_flight.pop_front();
            let _ = self.ctx.device.poll(wgpu::PollType::Wait {
                submission_index: oldest,
                timeout: None,
            });
        }
    }

    fn finish_inner(&mut self) -> wgpu::SubmissionIndex {
        let device = &self.ctx.device;
        let mut enc = device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            if self.batch.count > 0 {
                self.record_select(&mut pass);
            }
            pass.set_pipeline(&self.finalize);
            for b in &self.bands {
                pass.set_bind_group(0, &b.finalize_group, &[]);
                pass.dispatch_workgroups(b.params.stride.div_ceil(4 * WORKGROUP), b.params.rows, 1);
            }
        }
        let mut offset = 0;
        for b in &self.bands {
            let size = Plan::out_bytes(&b.params);
            enc.copy_buffer_to_buffer(&b.out, 0, &self.staging, offset, size);
            offset += size;
            // The next sweep starts from zero keys and sums.
            let reset = RESET_FIELDS as u64 * b.params.quads() as u64 * 16;
            enc.clear_buffer(&b.state, 0, Some(reset));
        }
        self.ctx.queue.submit([enc.finish()])
    }

    /// Maps the readback buffer once and unpacks it.
    fn read_back(
        &mut self,
        index: wgpu::SubmissionIndex,
        planes_pushed: u32,
    ) -> Result<StackResult> {
        let slice = self.staging.slice(..);
        let (tx, rx) = mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.ctx
            .device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(index),
                timeout: None,
            })
            .map_err(|e| Error::Gpu(format!("waiting for the sweep: {e}")))?;
        rx.recv()
            .map_err(|_| Error::Gpu("readback callback was dropped".into()))?
            .map_err(|e| Error::Gpu(format!("mapping the readback buffer: {e}")))?;
        let result = match slice.get_mapped_range() {
            Ok(view) => {
                let bytes = &view[..self.plan.readback_bytes() as usize];

                match bytemuck::try_cast_slice::<u8, u32>(bytes) {
                    Ok(words) => self.plan.unpack(words, self.swing_um, planes_pushed),
                    Err(_) => {
                        let words: Vec<u32> = bytemuck::pod_collect_to_vec(bytes);
                        self.plan.unpack(&words, self.swing_um, planes_pushed)
                    }
                }
            }
            Err(e) => Err(Error::Gpu(format!("reading the readback buffer: {e}"))),
        };
        self.staging.unmap();
        result
    }
}

impl SweepEngine for GpuStacker {
    fn push_covered(
        &mut self,
        frame: FrameView<'_>,
        plane: u32,
        neighbour: Neighbour,
        cover: &Cover,
    ) -> Result<()> {
        let ctx = self.ctx.clone();
        scoped(&ctx.device, "pushing a frame", || {
            self.push_inner(frame, plane, neighbour, cover)
        })
    }

    fn push_warped(
        &mut self,
        frame: FrameView<'_>,
        tables: &Tables,
        cover: &Cover,
        plane: u32,
        neighbour: Neighbour,
        _scratch: &mut Frame,
    ) -> Result<()> {
        let ctx = self.ctx.clone();
        scoped(&ctx.device, "pushing a warped frame", || {
            self.push_warped_inner(frame, tables, cover, plane, neighbour)
        })?
    }

    fn finish(&mut self, planes_pushed: u32) -> Result<StackResult> {
        let ctx = self.ctx.clone();
        let index = scoped(&ctx.device, "finishing a sweep", || self.finish_inner())?;
        self.in_flight.clear();
        scoped(&ctx.device, "reading a sweep back", || {
            self.read_back(index, planes_pushed)
        })?
    }
}
