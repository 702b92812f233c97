//! The C ABI of the acquisition pipeline ([`crate::acquire`]), for C and C++
//! acquisition software. The header `include/allfocus.h` is generated from
//! this file by cbindgen (`ALLFOCUS_BLESS=1 cargo test --test ffi` rewrites
//! it); `examples/c/acquisition.c` shows a whole loop.
//!
//! Conventions:
//! - Every function returns an `int32_t` status: `AF_OK` (0), a positive
//!   non-error outcome (`AF_DROPPED`, `AF_NO_RESULT`) or a negative `AF_ERR_*`
//!   code. After a negative code, `af_last_error()` gives a message for the
//!   calling thread.
//! - No Rust panic crosses the boundary: a panic becomes `AF_ERR_PANIC`.
//! - Null pointers are rejected with `AF_ERR_NULL`.
//! - `AfPipeline` is opaque. `af_pipeline_push`, `af_pipeline_end_sweep` and
//!   `af_pipeline_close` may run on one thread (the camera's) while
//!   `af_pipeline_poll`, `af_pipeline_wait` and `af_pipeline_stats` run on
//!   another; `af_pipeline_destroy` must not overlap any other call on the
//!   same handle.
//! - A result's pixel pointers are borrowed: they stay valid until the next
//!   `af_pipeline_poll` / `af_pipeline_wait` on the same handle, or its
//!   destruction. Copy what you keep.

use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::acquire::{
    AcquireConfig, BackPressure, Duplicates, MaxLatency, OnClose, OutOfRange, Pipeline, Pushed,
    Results, StridedFrame, SweepDirection, SweepEnd, SweepResult,
};
use crate::align::table::AlignTable;
use crate::error::Error;
use crate::focus::FocusParams;
use crate::frame::{PixelFormat, Pixels};
use crate::stack::{Backend, StackConfig};

/// Success.
pub const AF_OK: i32 = 0;
/// `af_pipeline_push`: the frame was not queued — dropped by back-pressure,
/// a duplicate plane or z out of range (see `AfStats`). Not an error.
pub const AF_DROPPED: i32 = 1;
/// `af_pipeline_poll` / `af_pipeline_wait`: no result is ready.
pub const AF_NO_RESULT: i32 = 2;
/// A required pointer was null.
pub const AF_ERR_NULL: i32 = -1;
/// An invalid argument or configuration.
pub const AF_ERR_INVALID: i32 = -2;
/// A frame buffer of the wrong size, stride or format.
pub const AF_ERR_SIZE: i32 = -3;
/// The pipeline is closed (or its worker ended); no results are left.
pub const AF_ERR_STOPPED: i32 = -4;
/// The GPU backend failed or is missing.
pub const AF_ERR_BACKEND: i32 = -5;
/// A bug: a panic was caught at the boundary.
pub const AF_ERR_PANIC: i32 = -6;
/// Any other failure.
pub const AF_ERR_OTHER: i32 = -7;

/// `AfConfig::format`: 8-bit grey.
pub const AF_FORMAT_GRAY8: u32 = 0;
/// 16-bit grey, native-endian `uint16_t` samples.
pub const AF_FORMAT_GRAY16: u32 = 1;
/// 8-bit interleaved RGB.
pub const AF_FORMAT_RGB8: u32 = 2;

/// `AfConfig::backend`: the CPU path.
pub const AF_BACKEND_CPU: u32 = 0;
/// A hardware GPU when there is one, else the CPU.
pub const AF_BACKEND_AUTO: u32 = 1;
/// The wgpu adapter, software or not.
pub const AF_BACKEND_GPU: u32 = 2;

/// `AfConfig::back_pressure`: `push` waits for a free buffer.
pub const AF_BLOCK: u32 = 0;
/// Drop the oldest sweep in the ring (results are always whole sweeps).
pub const AF_DROP_OLDEST_SWEEP: u32 = 1;
/// Drop the frame being pushed.
pub const AF_DROP_NEWEST_FRAME: u32 = 2;

/// `AfConfig::duplicates`: of frames on one plane in a row, stack the sharper.
pub const AF_KEEP_SHARPER: u32 = 0;
/// Stack the first frame on a plane, drop later ones.
pub const AF_KEEP_FIRST: u32 = 1;

/// `AfConfig::out_of_range`: drop the frame; the sweep in progress ends.
pub const AF_OUT_OF_RANGE_DROP: u32 = 0;
/// Count the frame as taken at the nearest end plane.
pub const AF_OUT_OF_RANGE_CLAMP: u32 = 1;

/// `AfConfig::on_close`: emit the sweep in progress as a result.
pub const AF_ON_CLOSE_EMIT: u32 = 0;
/// Discard the sweep in progress.
pub const AF_ON_CLOSE_DISCARD: u32 = 1;

/// `af_pipeline_set_max_latency_ms`: two sweep periods, measured (the default).
pub const AF_MAX_LATENCY_TWO_SWEEPS: u32 = u32::MAX;
/// `af_pipeline_set_max_latency_ms`: no bound.
pub const AF_MAX_LATENCY_NONE: u32 = 0;

/// `AfResult::direction`.
pub const AF_DIRECTION_UNKNOWN: u32 = 0;
pub const AF_DIRECTION_UP: u32 = 1;
pub const AF_DIRECTION_DOWN: u32 = 2;

/// `AfResult::end`: why the sweep ended.
pub const AF_END_COMPLETE: u32 = 0;
pub const AF_END_END_PLANE: u32 = 1;
pub const AF_END_REVERSAL: u32 = 2;
pub const AF_END_LEFT_RANGE: u32 = 3;
pub const AF_END_FORCED: u32 = 4;
pub const AF_END_CLOSED: u32 = 5;

/// A pipeline's configuration; fill it with `af_config_default`, then change
/// what you need.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct AfConfig {
    /// Frame width and height, px.
    pub width: u32,
    pub height: u32,
    /// `AF_FORMAT_*`.
    pub format: u32,
    /// N, planes per sweep (paper B: 30·FRAME).
    pub planes: u32,
    /// SWING, µm.
    pub swing_um: f32,
    /// z of the lower edge of plane 0, µm; plane k covers
    /// [z0 + k·d, z0 + (k+1)·d), d = SWING/N.
    pub z0_um: f32,
    /// How far z must turn back to count as a reversal, µm; negative for the
    /// default d/2.
    pub hysteresis_um: f32,
    /// IQM radii (paper A Eq. 1), default 1 and 2.
    pub dispersion_radius: u32,
    pub area_radius: u32,
    /// `AF_BACKEND_*`.
    pub backend: u32,
    /// `AF_BLOCK`, `AF_DROP_OLDEST_SWEEP` (default) or `AF_DROP_NEWEST_FRAME`.
    pub back_pressure: u32,
    /// `AF_KEEP_SHARPER` (default) or `AF_KEEP_FIRST`.
    pub duplicates: u32,
    /// `AF_OUT_OF_RANGE_DROP` (default) or `AF_OUT_OF_RANGE_CLAMP`.
    pub out_of_range: u32,
    /// `AF_ON_CLOSE_EMIT` (default) or `AF_ON_CLOSE_DISCARD`.
    pub on_close: u32,
    /// Preallocated frame buffers, at least 4 (default: four sweeps, at most
    /// 64 MiB of frames, at least 16).
    pub ring_frames: u32,
    /// Results kept for polling before the oldest is dropped (default 4).
    pub result_queue: u32,
    /// Sweeps with fewer planes are discarded (default 1).
    pub min_planes: u32,
}

/// One sweep's result. The pointers are borrowed from the pipeline: valid
/// until the next poll/wait on the same handle, or its destruction.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct AfResult {
    /// Sweep number, from 0.
    pub sweep: u64,
    /// `AF_DIRECTION_*`.
    pub direction: u32,
    /// `AF_END_*`.
    pub end: u32,
    pub width: u32,
    pub height: u32,
    /// `AF_FORMAT_*` of the AIF image.
    pub format: u32,
    /// N, and the planes actually stacked.
    pub planes: u32,
    pub planes_pushed: u32,
    pub swing_um: f32,
    /// From the sweep's last frame pushed to its result ready, µs.
    pub latency_us: f64,
    /// The All-In-Focus image, rows packed, in the input's format.
    pub aif: *const u8,
    pub aif_bytes: usize,
    /// k*, the best plane per pixel (width·height values).
    pub index: *const u16,
    /// HEIGHT of paper B Eq. (1), floor(256·k* / N); z = HEIGHT·SWING / 256 µm.
    pub height_map: *const u8,
    /// Sub-plane depth above plane 0, µm.
    pub depth_um: *const f32,
    /// Confidence in [0, 1).
    pub confidence: *const f32,
    /// Peak IQM per pixel.
    pub peak: *const u32,
}

/// The pipeline's counters (see `allfocus::acquire::Stats`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct AfStats {
    pub frames_in: u64,
    pub frames_queued: u64,
    pub frames_stacked: u64,
    /// Frames dropped by back-pressure.
    pub dropped_frames: u64,
    pub sweeps_dropped: u64,
    pub duplicates_dropped: u64,
    pub duplicates_replaced: u64,
    pub out_of_range: u64,
    pub discarded_frames: u64,
    pub sweeps_out: u64,
    pub sweeps_discarded: u64,
    pub results_dropped: u64,
    pub blocked_pushes: u64,
    pub blocked_us: u64,
    pub worker_errors: u64,
    pub ring_high_water: u64,
}

/// An acquisition pipeline (opaque).
pub struct AfPipeline {
    producer: Mutex<Pipeline>,
    consumer: Mutex<Consumer>,
}

struct Consumer {
    results: Results,
    /// The result whose buffers the last `AfResult` points into.
    current: Option<SweepResult>,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(message: &str) {
    let text = CString::new(message.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = text);
}

fn code_of(e: &Error) -> i32 {
    match e {
        Error::SizeMismatch { .. }
        | Error::FormatMismatch { .. }
        | Error::ZeroSize { .. }
        | Error::BufferLength { .. } => AF_ERR_SIZE,
        Error::InvalidParameter(_)
        | Error::EmptyStack
        | Error::PlaneOutOfRange { .. }
        | Error::DuplicatePlane(_)
        | Error::IncompleteSweep { .. } => AF_ERR_INVALID,
        Error::Stopped(_) => AF_ERR_STOPPED,
        Error::NoAdapter(_) | Error::Gpu(_) | Error::DeviceLimit { .. } => AF_ERR_BACKEND,
        _ => AF_ERR_OTHER,
    }
}

/// Runs `f`, turning errors and panics into codes and the thread's last
/// error message.
fn guard(f: impl FnOnce() -> Result<i32, (i32, String)>) -> i32 {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(code)) => code,
        Ok(Err((code, message))) => {
            set_last_error(&message);
            code
        }
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            set_last_error(&format!("internal error (panic): {what}"));
            AF_ERR_PANIC
        }
    }
}

fn fail(e: Error) -> (i32, String) {
    (code_of(&e), e.to_string())
}

fn null(what: &str) -> (i32, String) {
    (AF_ERR_NULL, format!("{what} is a null pointer"))
}

fn invalid(message: String) -> (i32, String) {
    (AF_ERR_INVALID, message)
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn format_of(code: u32) -> Result<PixelFormat, (i32, String)> {
    match code {
        AF_FORMAT_GRAY8 => Ok(PixelFormat::Gray8),
        AF_FORMAT_GRAY16 => Ok(PixelFormat::Gray16),
        AF_FORMAT_RGB8 => Ok(PixelFormat::Rgb8),
        _ => Err(invalid(format!("unknown pixel format {code}"))),
    }
}

fn pick<T: Copy>(what: &str, code: u32, values: &[T]) -> Result<T, (i32, String)> {
    values
        .get(code as usize)
        .copied()
        .ok_or_else(|| invalid(format!("unknown {what} {code}")))
}

fn acquire_config(c: &AfConfig) -> Result<AcquireConfig, (i32, String)> {
    let format = format_of(c.format)?;
    let stack = StackConfig::new(c.width, c.height, format, c.planes as usize)
        .with_swing(c.swing_um)
        .with_focus(FocusParams {
            dispersion_radius: c.dispersion_radius,
            area_radius: c.area_radius,
        });
    let mut a = AcquireConfig::new(stack);
    a.backend = pick(
        "backend",
        c.backend,
        &[Backend::Cpu, Backend::Auto, Backend::Gpu],
    )?;
    a.back_pressure = pick(
        "back-pressure policy",
        c.back_pressure,
        &[
            BackPressure::Block,
            BackPressure::DropOldestSweep,
            BackPressure::DropNewestFrame,
        ],
    )?;
    a.duplicates = pick(
        "duplicate policy",
        c.duplicates,
        &[Duplicates::KeepSharper, Duplicates::KeepFirst],
    )?;
    a.out_of_range = pick(
        "out-of-range policy",
        c.out_of_range,
        &[OutOfRange::Drop, OutOfRange::Clamp],
    )?;
    a.on_close = pick(
        "close policy",
        c.on_close,
        &[OnClose::Emit, OnClose::Discard],
    )?;
    a.z0_um = c.z0_um;
    // Negative: the default; NaN is kept, for validation to reject.
    a.hysteresis_um = if c.hysteresis_um < 0.0 {
        None
    } else {
        Some(c.hysteresis_um)
    };
    a.ring_frames = c.ring_frames as usize;
    a.result_queue = c.result_queue as usize;
    a.min_planes = c.min_planes as usize;
    Ok(a)
}

/// Fills `config` with the defaults for frames of `width`×`height` in
/// `format` (`AF_FORMAT_*`), `planes` planes over `swing_um` µm.
///
/// # Safety
/// `config` must be null or point to writable memory for an `AfConfig`.
#[no_mangle]
pub unsafe extern "C" fn af_config_default(
    config: *mut AfConfig,
    width: u32,
    height: u32,
    format: u32,
    planes: u32,
    swing_um: f32,
) -> i32 {
    guard(|| {
        if config.is_null() {
            return Err(null("config"));
        }
        let focus = FocusParams::default();
        let format_code = format_of(format).unwrap_or(PixelFormat::Gray8);
        let defaults = AcquireConfig::new(StackConfig::new(
            width,
            height,
            format_code,
            planes as usize,
        ));
        // SAFETY: checked non-null; the caller guarantees it is writable.
        unsafe {
            config.write(AfConfig {
                width,
                height,
                format,
                planes,
                swing_um,
                z0_um: 0.0,
                hysteresis_um: -1.0,
                dispersion_radius: focus.dispersion_radius,
                area_radius: focus.area_radius,
                backend: AF_BACKEND_CPU,
                back_pressure: AF_DROP_OLDEST_SWEEP,
                duplicates: AF_KEEP_SHARPER,
                out_of_range: AF_OUT_OF_RANGE_DROP,
                on_close: AF_ON_CLOSE_EMIT,
                ring_frames: defaults.ring_frames as u32,
                result_queue: defaults.result_queue as u32,
                min_planes: defaults.min_planes as u32,
            })
        };
        Ok(AF_OK)
    })
}

/// Creates a pipeline and starts its worker thread; `*out` receives the
/// handle (null on failure).
///
/// # Safety
/// `config` must be null or point to an `AfConfig`; `out` must be null or
/// point to writable memory for a pointer.
#[no_mangle]
pub unsafe extern "C" fn af_pipeline_create(
    config: *const AfConfig,
    out: *mut *mut AfPipeline,
) -> i32 {
    // SAFETY: forwarded contract.
    guard(|| unsafe { create(config, None, out) })
}

/// As `af_pipeline_create`, with every frame warped by its plane's transform
/// from the alignment table at `table_path` (a UTF-8 path to the JSON that
/// `allfocus align --calibrate` writes) before it is stacked: the correction
/// of a focus breathing calibrated once. Output pixels a plane's frame does
/// not cover repeat the frame's border. Errors: `AF_ERR_OTHER` when the file
/// cannot be read or is not a valid table, `AF_ERR_INVALID` when its N or
/// frame size differ from `config`'s.
///
/// # Safety
/// As `af_pipeline_create`; `table_path` must be null or a NUL-terminated
/// string.
#[no_mangle]
pub unsafe extern "C" fn af_pipeline_create_with_align_table(
    config: *const AfConfig,
    table_path: *const c_char,
    out: *mut *mut AfPipeline,
) -> i32 {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        // SAFETY: checked non-null; the caller guarantees it is writable.
        unsafe { out.write(std::ptr::null_mut()) };
        if table_path.is_null() {
            return Err(null("table_path"));
        }
        // SAFETY: the caller guarantees a NUL-terminated string.
        let path = unsafe { CStr::from_ptr(table_path) }.to_str();
        let path = path.map_err(|_| invalid("table_path is not UTF-8".into()))?;
        let table = AlignTable::load(path).map_err(fail)?;
        // SAFETY: forwarded contract.
        unsafe { create(config, Some(Arc::new(table)), out) }
    })
}

/// # Safety
/// As `af_pipeline_create`.
unsafe fn create(
    config: *const AfConfig,
    table: Option<Arc<AlignTable>>,
    out: *mut *mut AfPipeline,
) -> Result<i32, (i32, String)> {
    if out.is_null() {
        return Err(null("out"));
    }
    // SAFETY: checked non-null; the caller guarantees it is writable.
    unsafe { out.write(std::ptr::null_mut()) };
    // SAFETY: the caller guarantees a non-null config is valid.
    let config = unsafe { config.as_ref() }.ok_or_else(|| null("config"))?;
    let mut acquire = acquire_config(config)?;
    acquire.align_table = table;
    let pipeline = Pipeline::new(acquire).map_err(fail)?;
    let handle = Box::new(AfPipeline {
        consumer: Mutex::new(Consumer {
            results: pipeline.results(),
            current: None,
        }),
        producer: Mutex::new(pipeline),
    });
    // SAFETY: as above.
    unsafe { out.write(Box::into_raw(handle)) };
    Ok(AF_OK)
}

/// Closes the pipeline (see `af_pipeline_close`) and frees it. Null is
/// ignored.
///
/// # Safety
/// `pipeline` must be null or a handle from `af_pipeline_create` not yet
/// destroyed, with no other call on it in progress.
#[no_mangle]
pub unsafe extern "C" fn af_pipeline_destroy(pipeline: *mut AfPipeline) {
    guard(|| {
        if !pipeline.is_null() {
            // SAFETY: the caller hands back ownership of a live handle.
            drop(unsafe { Box::from_raw(pipeline) });
        }
        Ok(AF_OK)
    });
}

/// # Safety
/// `pipeline` must be null or a live handle.
unsafe fn handle<'a>(pipeline: *const AfPipeline) -> Result<&'a AfPipeline, (i32, String)> {
    // SAFETY: the caller guarantees a non-null handle is live.
    unsafe { pipeline.as_ref() }.ok_or_else(|| null("pipeline"))
}

/// Pushes the frame taken at focal `z_um`: `data` holds `height` rows of
/// `width` pixels, `stride` bytes apart (at least one row; the last row may
/// end at its last pixel), `len` bytes in all. The pixels are copied before
/// this returns. Returns `AF_OK` when queued, `AF_DROPPED` when not (by
/// back-pressure, as a duplicate or out of range: see the stats).
///
/// # Safety
/// `pipeline` must be null or a live handle; `data` must be null or point to
/// `len` readable bytes.
#[no_mangle]
pub unsafe extern "C" fn af_pipeline_push(
    pipeline: *mut AfPipeline,
    data: *const u8,
    len: usize,
    stride: usize,
    z_um: f32,
) -> i32 {
    guard(|| {
        // SAFETY: see the function's contract.
        let p = unsafe { handle(pipeline) }?;
        if data.is_null() {
            return Err(null("data"));
        }
        // SAFETY: the caller guarantees `len` readable bytes at `data`.
        let bytes = unsafe { std::slice::from_raw_parts(data, len) };
        let mut producer = lock(&p.producer);
        let s = producer.config().stack;
        let frame = StridedFrame::new(bytes, s.width, s.height, stride, s.format).map_err(fail)?;
        match producer.push(frame, z_um).map_err(fail)? {
            Pushed::Queued { .. } => Ok(AF_OK),
            Pushed::Skipped(_) | Pushed::Dropped => Ok(AF_DROPPED),
        }
    })
}

/// Ends the sweep in progress now (a trigger from the piezo controller, say).
///
/// # Safety
/// `pipeline` must be null or a live handle.
#[no_mangle]
pub unsafe extern "C" fn af_pipeline_end_sweep(pipeline: *mut AfPipeline) -> i32 {
    guard(|| {
        // SAFETY: see the function's contract.
        let p = unsafe { handle(pipeline) }?;
        lock(&p.producer).end_sweep();
        Ok(AF_OK)
    })
}

/// Stops accepting frames, processes those queued, ends the sweep in
/// progress by `AfConfig::on_close` and joins the worker. Results stay
/// available to poll/wait until `AF_ERR_STOPPED`. Idempotent.
///
/// # Safety
/// `pipeline` must be null or a live handle.
#[no_mangle]
pub unsafe extern "C" fn af_pipeline_close(pipeline: *mut AfPipeline) -> i32 {
    guard(|| {
        // SAFETY: see the function's contract.
        let p = unsafe { handle(pipeline) }?;
        lock(&p.producer).shutdown().map_err(fail)?;
        Ok(AF_OK)
    })
}

fn direction_code(d: SweepDirection) -> u32 {
    match d {
        SweepDirection::Unknown => AF_DIRECTION_UNKNOWN,
        SweepDirection::Up => AF_DIRECTION_UP,
        SweepDirection::Down => AF_DIRECTION_DOWN,
    }
}

fn end_code(e: SweepEnd) -> u32 {
    match e {
        SweepEnd::Complete => AF_END_COMPLETE,
        SweepEnd::EndPlane => AF_END_END_PLANE,
        SweepEnd::Reversal => AF_END_REVERSAL,
        SweepEnd::LeftRange => AF_END_LEFT_RANGE,
        SweepEnd::Forced => AF_END_FORCED,
        SweepEnd::Closed => AF_END_CLOSED,
    }
}

fn describe(r: &SweepResult) -> AfResult {
    let s = &r.result;
    let (aif, aif_bytes): (*const u8, usize) = match s.aif.pixels() {
        Pixels::Gray8(v) | Pixels::Rgb8(v) => (v.as_ptr(), v.len()),
        Pixels::Gray16(v) => (v.as_ptr().cast(), v.len() * 2),
    };
    AfResult {
        sweep: r.sweep,
        direction: direction_code(r.direction),
        end: end_code(r.end),
        width: s.width,
        height: s.height,
        format: s.aif.format().code(),
        planes: s.planes,
        planes_pushed: s.planes_pushed,
        swing_um: s.swing_um,
        latency_us: r.latency().as_secs_f64() * 1e6,
        aif,
        aif_bytes,
        index: s.index.as_ptr(),
        height_map: s.height_map.as_ptr(),
        depth_um: s.depth_um.as_ptr(),
        confidence: s.confidence.as_ptr(),
        peak: s.peak.as_ptr(),
    }
}

/// # Safety
/// `pipeline` must be null or a live handle; `out` null or writable.
unsafe fn next_result(
    pipeline: *mut AfPipeline,
    out: *mut AfResult,
    timeout: Option<Duration>,
) -> Result<i32, (i32, String)> {
    // SAFETY: see the contract.
    let p = unsafe { handle(pipeline) }?;
    if out.is_null() {
        return Err(null("out"));
    }
    let mut consumer = lock(&p.consumer);
    let next = match timeout {
        None => consumer.results.poll(),
        Some(t) => consumer.results.recv_timeout(t),
    };
    let Some(next) = next.map_err(fail)? else {
        return Ok(AF_NO_RESULT);
    };
    let described = describe(&next);
    if let Some(old) = consumer.current.replace(next) {
        consumer.results.recycle(old.result);
    }
    // SAFETY: checked non-null; the caller guarantees it is writable.
    unsafe { out.write(described) };
    Ok(AF_OK)
}

/// Takes the next result if one is ready: `AF_OK` (and `*out` filled),
/// `AF_NO_RESULT`, or `AF_ERR_STOPPED` once closed with none left. The
/// previous result's pointers become invalid.
///
/// # Safety
/// `pipeline` must be null or a live handle; `out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn af_pipeline_poll(pipeline: *mut AfPipeline, out: *mut AfResult) -> i32 {
    // SAFETY: forwarded contract.
    guard(|| unsafe { next_result(pipeline, out, None) })
}

/// As `af_pipeline_poll`, waiting up to `timeout_ms` for a result.
///
/// # Safety
/// `pipeline` must be null or a live handle; `out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn af_pipeline_wait(
    pipeline: *mut AfPipeline,
    timeout_ms: u32,
    out: *mut AfResult,
) -> i32 {
    let timeout = Duration::from_millis(timeout_ms as u64);
    // SAFETY: forwarded contract.
    guard(|| unsafe { next_result(pipeline, out, Some(timeout)) })
}

/// Copies the counters into `*out`.
///
/// # Safety
/// `pipeline` must be null or a live handle; `out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn af_pipeline_stats(pipeline: *mut AfPipeline, out: *mut AfStats) -> i32 {
    guard(|| {
        // SAFETY: see the contract.
        let p = unsafe { handle(pipeline) }?;
        if out.is_null() {
            return Err(null("out"));
        }
        let s = lock(&p.consumer).results.stats();
        let stats = AfStats {
            frames_in: s.frames_in,
            frames_queued: s.frames_queued,
            frames_stacked: s.frames_stacked,
            dropped_frames: s.dropped_frames,
            sweeps_dropped: s.sweeps_dropped,
            duplicates_dropped: s.duplicates_dropped,
            duplicates_replaced: s.duplicates_replaced,
            out_of_range: s.out_of_range,
            discarded_frames: s.discarded_frames,
            sweeps_out: s.sweeps_out,
            sweeps_discarded: s.sweeps_discarded,
            results_dropped: s.results_dropped,
            blocked_pushes: s.blocked_pushes,
            blocked_us: s.blocked_us,
            worker_errors: s.worker_errors,
            ring_high_water: s.ring_high_water,
        };
        // SAFETY: checked non-null; the caller guarantees it is writable.
        unsafe { out.write(stats) };
        Ok(AF_OK)
    })
}

/// Bounds every result's latency (from the sweep's last frame pushed to the
/// result ready) to `ms` milliseconds: a sweep the worker predicts later is
/// shed whole, early (counted in `sweeps_dropped` and by
/// `af_pipeline_shed_sweeps`). `AF_MAX_LATENCY_NONE` (0): no bound;
/// `AF_MAX_LATENCY_TWO_SWEEPS`: two sweep periods, measured from the push
/// times (the default of every pipeline). No bound applies under `AF_BLOCK`.
/// Takes effect from the next frame the worker takes; waits for a push in
/// progress on another thread.
///
/// # Safety
/// `pipeline` must be null or a live handle.
#[no_mangle]
pub unsafe extern "C" fn af_pipeline_set_max_latency_ms(pipeline: *mut AfPipeline, ms: u32) -> i32 {
    guard(|| {
        // SAFETY: see the function's contract.
        let p = unsafe { handle(pipeline) }?;
        let max = match ms {
            AF_MAX_LATENCY_TWO_SWEEPS => MaxLatency::TwoSweeps,
            ms => MaxLatency::from_ms(ms as f64).map_err(fail)?,
        };
        lock(&p.producer).set_max_latency(max).map_err(fail)?;
        Ok(AF_OK)
    })
}

/// Copies into `*out` how many sweeps were shed to keep within the latency
/// bound (`af_pipeline_set_max_latency_ms`; also counted in
/// `AfStats::sweeps_dropped`, their frames in `dropped_frames`).
///
/// # Safety
/// `pipeline` must be null or a live handle; `out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn af_pipeline_shed_sweeps(pipeline: *mut AfPipeline, out: *mut u64) -> i32 {
    guard(|| {
        // SAFETY: see the contract.
        let p = unsafe { handle(pipeline) }?;
        if out.is_null() {
            return Err(null("out"));
        }
        let shed = lock(&p.consumer).results.stats().shed_sweeps;
        // SAFETY: checked non-null; the caller guarantees it is writable.
        unsafe { out.write(shed) };
        Ok(AF_OK)
    })
}

/// The message of the last failed call on this thread ("" if none). The
/// string stays valid until the next failing call on this thread.
#[no_mangle]
pub extern "C" fn af_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// The library version, e.g. "0.1.0".
#[no_mangle]
pub extern "C" fn af_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}
