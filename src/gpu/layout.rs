//! Buffer layout shared by the GPU engine and its CPU twin: the uniform structs
//! the shaders read, how a frame is cut into bands of rows, how a band's frame
//! rows are packed for upload and how the readback becomes a [`StackResult`].
//!
//! Every kernel works on *quads*, 4 adjacent pixels of a row (one `vec4<u32>`).
//! Rows are padded to a multiple of 4 pixels (`stride`), so a quad's samples
//! start on a word boundary in every format (1, 2 or 3 bytes per pixel).

use std::borrow::Cow;

use crate::align::warp::{Tables, WarpParams};
use crate::error::{Error, Result};
use crate::focus::FocusMeasure;
use crate::frame::{Frame, FrameView, PixelFormat, PixelSlice, Pixels};
use crate::stack::{StackConfig, StackResult, SweepParams};

/// Frames buffered on the device before one selection pass reads them all, so
/// the per-pixel state is read and written once per batch, not once per frame.
pub const BATCH: usize = 16;

/// Pixels per quad (one invocation, one `vec4<u32>`).
pub const QUAD: u32 = 4;

/// Fields of the per-band state buffer, each `quads` vec4s long (SoA). The
/// first [`RESET_FIELDS`] are cleared between sweeps; the others are always
/// overwritten before they are read.
pub const F_BEST_IQM: u32 = 0;
pub const F_BEST_INV: u32 = 1;
pub const F_SUM_LO: u32 = 2;
pub const F_SUM_HI: u32 = 3;
pub const F_AIF: u32 = 4;
pub const F_LEFT: u32 = 5;
pub const F_RIGHT: u32 = 6;
pub const F_PREV: u32 = 7;
pub const STATE_FIELDS: u32 = 8;
pub const RESET_FIELDS: u32 = 4;

/// Fields of the per-band output buffer written by `finalize.wgsl`;
/// `O_META` holds `k* | HEIGHT << 16`.
pub const O_META: u32 = 0;
pub const O_PEAK: u32 = 1;
pub const O_DEPTH: u32 = 2;
pub const O_CONF: u32 = 3;
pub const O_AIF: u32 = 4;
pub const OUT_FIELDS: u32 = 5;

/// Marks "no plane of this batch won" in `select.wgsl`.
pub const NO_SLOT: u32 = u32::MAX;

/// The span of `select.wgsl`'s `cover` that takes in every pixel (a frame
/// pushed without a [`crate::stack::Cover`]).
pub const FULL_SPAN: [u32; 2] = [0, u32::MAX];

/// A frame slot's part of `select.wgsl`'s `cover` for `band`: the band's
/// rows of `cover`, [`FULL_SPAN`] each when it is empty.
pub fn band_cover<'a>(
    cover: &'a crate::stack::Cover,
    band: &BandParams,
) -> std::borrow::Cow<'a, [[u32; 2]]> {
    let rows = band.y0 as usize..(band.y0 + band.rows) as usize;
    match cover.get(rows) {
        Some(spans) if !cover.is_empty() => std::borrow::Cow::Borrowed(spans),
        _ => std::borrow::Cow::Owned(vec![FULL_SPAN; band.rows as usize]),
    }
}

/// One band of rows as the shaders see it (uniform `band`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BandParams {
    /// First image row the band outputs.
    pub y0: u32,
    /// Rows it outputs.
    pub rows: u32,
    /// First image row held in its frame slots (y0 − [`halo`], clamped).
    pub py0: u32,
    /// Rows one IQM invocation walks.
    pub seg_rows: u32,
    /// Padded row length in pixels, a multiple of 4.
    pub stride: u32,
    /// u32 words per padded frame row.
    pub row_words: u32,
    /// u32 words per frame slot.
    pub slot_words: u32,
    /// u32 words per IQM slot (2 per quad when IQM fits 16 bits, else 4).
    pub iqm_words: u32,
}
const _: () = assert!(std::mem::size_of::<BandParams>() == 32);

impl BandParams {
    /// Quads the band outputs (the length of each state field).
    pub fn quads(&self) -> u32 {
        self.stride / QUAD * self.rows
    }
}

/// One pushed frame inside a batch.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PushParams {
    /// k, the focal plane.
    pub plane: u32,
    /// 0xFFFF − k: "greater key wins" then means "lower plane wins ties".
    pub inv_plane: u32,
    /// [`crate::stack::Neighbour`] as u32.
    pub neighbour: u32,
    /// Frame and IQM slot of the batch holding it.
    pub slot: u32,
}
const _: () = assert!(std::mem::size_of::<PushParams>() == 16);

/// The frames of one selection pass, in push order (uniform `batch`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BatchParams {
    pub count: u32,
    pub _pad: [u32; 3],
    pub frames: [PushParams; BATCH],
}
const _: () = assert!(std::mem::size_of::<BatchParams>() == 16 + 16 * BATCH);

/// The output rows one `warp.wgsl` dispatch writes (uniform `band`), beside
/// the warp's [`WarpParams`]: rows `y0 .. y0 + rows` of the output, each
/// `row_words` words long (a band's frame slot: [`Plan::warp_band`]; a whole
/// frame: [`WarpBand::whole`]).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct WarpBand {
    pub y0: u32,
    pub rows: u32,
    pub row_words: u32,
    /// [`PixelFormat::code`].
    pub format: u32,
}
const _: () = assert!(std::mem::size_of::<WarpBand>() == 16);

impl WarpBand {
    /// Every row of a `params.width`-pixel-wide output, each padded to whole
    /// words.
    pub fn whole(params: &WarpParams, format: PixelFormat) -> WarpBand {
        WarpBand {
            y0: 0,
            rows: params.height,
            row_words: (params.width * bytes_per_pixel(format)).div_ceil(4),
            format: format.code(),
        }
    }
}

/// `warp.wgsl`'s `coords`: the tables' `col_u`, `col_v`, `row_u`, `row_v`
/// one after the other.
pub fn warp_coords(t: &Tables) -> Vec<i32> {
    [&t.col_u, &t.col_v, &t.row_u, &t.row_v]
        .into_iter()
        .flatten()
        .copied()
        .chain(
            crate::align::warp::cubic_weights()
                .iter()
                .flatten()
                .copied(),
        )
        .collect()
}

/// The frame's bytes as `warp.wgsl`'s `src` reads them: rows unpadded,
/// Gray16 little-endian, zeros up to a whole number of words; borrowed when
/// that is the frame's own memory.
pub fn warp_source<'a>(frame: FrameView<'a>) -> Cow<'a, [u8]> {
    let bytes: Cow<'a, [u8]> = match frame.pixels() {
        PixelSlice::Gray8(s) | PixelSlice::Rgb8(s) => Cow::Borrowed(s),
        PixelSlice::Gray16(s) if cfg!(target_endian = "little") => {
            Cow::Borrowed(bytemuck::cast_slice(s))
        }
        PixelSlice::Gray16(s) => Cow::Owned(s.iter().flat_map(|v| v.to_le_bytes()).collect()),
    };
    if bytes.len().is_multiple_of(4) {
        return bytes;
    }
    let mut v = bytes.into_owned();
    v.resize(v.len().div_ceil(4) * 4, 0);
    Cow::Owned(v)
}

/// A frame from `warp.wgsl`'s output words of a [`WarpBand::whole`] band.
pub fn unpack_warped(words: &[u32], params: &WarpParams, format: PixelFormat) -> Result<Frame> {
    let band = WarpBand::whole(params, format);
    let bytes: &[u8] = bytemuck::cast_slice(words);
    let (w, h) = (params.width as usize, params.height as usize);
    let (row_bytes, wb) = (band.row_words as usize * 4, w * format.bytes_per_pixel());
    let rows = bytes.chunks_exact(row_bytes).take(h).map(|r| &r[..wb]);
    let pixels = match format {
        PixelFormat::Gray8 => Pixels::Gray8(rows.flatten().copied().collect()),
        PixelFormat::Rgb8 => Pixels::Rgb8(rows.flatten().copied().collect()),
        PixelFormat::Gray16 => Pixels::Gray16(
            rows.flat_map(|r| r.chunks_exact(2))
                .map(|b| u16::from_le_bytes([b[0], b[1]]))
                .collect(),
        ),
    };
    Frame::new(params.width, params.height, pixels)
}

/// Whether every focus value fits 16 bits, so that the IQM (focus) slots hold
/// two per word (for IQM the CPU path's u16 lanes use the same test).
pub fn narrow(config: &StackConfig) -> bool {
    config
        .measure
        .max_value(&config.focus, config.format.max_value())
        < u16::MAX as u64
}

/// Rows of halo a band's frame slot holds above and below its rows: the area
/// radius a plus the rows one per-pixel value reads (r for IQM and MLAP, 1
/// for the Sobel operator, 0 for the variance), so max(r, 1) + a covers all.
pub fn halo(sweep: &SweepParams) -> u32 {
    sweep.dispersion_radius.max(1) + sweep.area_radius
}

/// Whether the sweep's measure runs through `measure.wgsl` (all but IQM).
pub fn uses_point_pass(sweep: &SweepParams) -> bool {
    sweep.measure != FocusMeasure::Iqm.code()
}

/// Rows of per-pixel values `measure.wgsl` keeps for a band: its rows plus a
/// above and below, clamped to the image; 0 for IQM.
pub fn point_rows(sweep: &SweepParams, band: &BandParams) -> u32 {
    if !uses_point_pass(sweep) {
        return 0;
    }
    let a = sweep.area_radius;
    (band.y0 + band.rows).saturating_add(a).min(sweep.height) - (band.y0 - band.y0.min(a))
}

/// Bytes per pixel of a packed frame row.
pub fn bytes_per_pixel(format: PixelFormat) -> u32 {
    format.bytes_per_pixel() as u32
}

/// Bytes per pixel of a [`PixelFormat::code`] (`SweepParams::format`); 3 for
/// a code of no format, as the shaders read it.
pub(crate) fn bytes_per_pixel_code(code: u32) -> u32 {
    PixelFormat::from_code(code).map_or(3, PixelFormat::bytes_per_pixel) as u32
}

fn round_up(v: u64, m: u64) -> u64 {
    v.div_ceil(m) * m
}

/// How a sweep is laid out on the device.
#[derive(Debug, Clone)]
pub struct Plan {
    pub sweep: SweepParams,
    pub format: PixelFormat,
    /// See [`narrow`].
    pub narrow: bool,
    pub bands: Vec<BandParams>,
}

/// Device limits a plan must respect.
#[derive(Debug, Clone, Copy)]
pub struct PlanLimits {
    /// Largest buffer binding (and buffer) allowed, in bytes.
    pub max_binding: u64,
    /// Largest buffer (the readback buffer is never bound).
    pub max_buffer: u64,
    /// Alignment of storage-binding offsets (slots are bound one by one).
    pub offset_align: u32,
    /// Most workgroups per dispatch dimension.
    pub max_workgroups: u32,
    /// Rows one IQM invocation walks (long on CPU adapters, short on GPUs).
    pub seg_rows: u32,
}

/// Sizes in bytes of one band's buffers.
#[derive(Debug, Clone, Copy)]
pub struct BandSizes {
    pub frames: u64,
    pub iqm: u64,
    pub state: u64,
    pub out: u64,
    /// The per-pixel values of `measure.wgsl` (0 for IQM).
    pub point: u64,
}

impl BandSizes {
    fn largest(&self) -> u64 {
        self.frames
            .max(self.iqm)
            .max(self.state)
            .max(self.out)
            .max(self.point)
    }
}

impl Plan {
    /// Cuts the frame into as few bands as the limits allow; each band holds
    /// its rows plus a [`halo`] of max(r, 1) + a rows above and below, so
    /// banded results equal unbanded ones.
    pub fn new(config: &StackConfig, lim: &PlanLimits) -> Result<Plan> {
        let sweep = config.sweep_params();
        let (w, h) = (sweep.width, sweep.height);
        let halo = halo(&sweep);
        let band = |y0: u32, rows: u32| band_params(config, lim, y0, rows, halo);
        let narrow = narrow(config);
        let fits =
            |rows: u32| band(0, rows).is_ok_and(|b| sizes(&sweep, &b).largest() <= lim.max_binding);
        // The point pass dispatches a band's rows plus 2a halo rows.
        let spare = if uses_point_pass(&sweep) {
            2 * sweep.area_radius
        } else {
            0
        };
        let most = h.min(lim.max_workgroups.saturating_sub(spare).max(1));
        if !fits(1) {
            let b = band(0, 1)?;
            return Err(Error::DeviceLimit {
                what: format!("one row of a {w}-pixel-wide frame"),
                bytes: sizes(&sweep, &b).largest(),
                limit: lim.max_binding,
            });
        }
        // The largest band height that fits (sizes grow with rows).
        let (mut lo, mut hi) = (1u32, most);
        while lo < hi {
            let mid = lo + (hi - lo).div_ceil(2);
            if fits(mid) {
                lo = mid;
            } else {
                hi = mid - 1;
            }
        }
        let count = h.div_ceil(lo);
        let rows = h.div_ceil(count);
        let bands = (0..count)
            .map(|i| band(i * rows, rows.min(h - i * rows)))
            .collect::<Result<Vec<_>>>()?;
        let plan = Plan {
            sweep,
            format: config.format,
            narrow,
            bands,
        };
        let readback = plan.readback_bytes();
        if readback > lim.max_buffer {
            return Err(Error::DeviceLimit {
                what: format!("the readback buffer of a {w}x{h} sweep"),
                bytes: readback,
                limit: lim.max_buffer,
            });
        }
        Ok(plan)
    }

    pub fn sizes(&self, band: &BandParams) -> BandSizes {
        sizes(&self.sweep, band)
    }

    /// Bytes of one band's output buffer (also its share of the readback).
    pub fn out_bytes(band: &BandParams) -> u64 {
        OUT_FIELDS as u64 * band.quads() as u64 * 16
    }

    pub fn readback_bytes(&self) -> u64 {
        self.bands.iter().map(Self::out_bytes).sum()
    }

    /// Sample rows a band's frame slot holds.
    pub fn frame_rows(&self, band: &BandParams) -> u32 {
        let halo = halo(&self.sweep);
        (band.y0 + band.rows)
            .saturating_add(halo)
            .min(self.sweep.height)
            - band.py0
    }

    /// The `warp.wgsl` band that writes a band's frame rows (with their
    /// halo) into its frame slot, as [`Plan::pack_band`] packs them.
    pub fn warp_band(&self, band: &BandParams) -> WarpBand {
        WarpBand {
            y0: band.py0,
            rows: self.frame_rows(band),
            row_words: band.row_words,
            format: self.format.code(),
        }
    }

    /// Bytes of a band's packed frame rows (a multiple of 4).
    pub fn frame_bytes(&self, band: &BandParams) -> u64 {
        self.frame_rows(band) as u64 * band.row_words as u64 * 4
    }

    /// A band's frame rows straight from the frame, when they need no padding.
    pub fn band_bytes<'a>(&self, band: &BandParams, frame: FrameView<'a>) -> Option<&'a [u8]> {
        let wb = self.sweep.width as usize * bytes_per_pixel(self.format) as usize;
        if wb != band.row_words as usize * 4 {
            return None;
        }
        let src: &'a [u8] = match frame.pixels() {
            PixelSlice::Gray8(s) | PixelSlice::Rgb8(s) => s,
            PixelSlice::Gray16(s) if cfg!(target_endian = "little") => bytemuck::cast_slice(s),
            PixelSlice::Gray16(_) => return None,
        };
        let y0 = band.py0 as usize;
        Some(&src[y0 * wb..(y0 + self.frame_rows(band) as usize) * wb])
    }

    /// Packs a band's frame rows (with their halo) into `dst`, each row padded
    /// to `stride` pixels with zeros. Gray16 is stored little-endian.
    pub fn pack_band(&self, band: &BandParams, frame: FrameView<'_>, dst: &mut [u8]) {
        let w = self.sweep.width as usize;
        let bpp = bytes_per_pixel(self.format) as usize;
        let row_bytes = band.row_words as usize * 4;
        let rows = self.frame_rows(band) as usize;
        let y0 = band.py0 as usize;
        let dst = &mut dst[..rows * row_bytes];
        let src: &[u8] = match frame.pixels() {
            PixelSlice::Gray8(s) | PixelSlice::Rgb8(s) => s,
            PixelSlice::Gray16(s) if cfg!(target_endian = "little") => bytemuck::cast_slice(s),
            PixelSlice::Gray16(s) => {
                for (r, d) in dst.chunks_exact_mut(row_bytes).enumerate() {
                    let row = &s[(y0 + r) * w..(y0 + r + 1) * w];
                    for (o, v) in d.chunks_exact_mut(2).zip(row) {
                        o.copy_from_slice(&v.to_le_bytes());
                    }
                    d[w * 2..].fill(0);
                }
                return;
            }
        };
        let wb = w * bpp;
        if wb == row_bytes {
            dst.copy_from_slice(&src[y0 * wb..(y0 + rows) * wb]);
        } else {
            for (r, d) in dst.chunks_exact_mut(row_bytes).enumerate() {
                d[..wb].copy_from_slice(&src[(y0 + r) * wb..(y0 + r + 1) * wb]);
                d[wb..].fill(0);
            }
        }
    }

    /// Builds the result from the output buffers of all bands, concatenated
    /// in band order (the readback buffer's layout).
    pub fn unpack(&self, out: &[u32], swing_um: f32, planes_pushed: u32) -> Result<StackResult> {
        let w = self.sweep.width as usize;
        let n = w * self.sweep.height as usize;
        let mut index = vec![0u16; n];
        let mut height_map = vec![0u8; n];
        let mut peak = vec![0u32; n];
        let mut depth_um = vec![0f32; n];
        let mut confidence = vec![0f32; n];
        let mut aif = vec![0u32; n];
        let (mut base, mut px) = (0usize, 0usize);
        for band in &self.bands {
            let field_len = band.quads() as usize * 4;
            for row in 0..band.rows as usize {
                let field = |f: u32| {
                    let s = base + f as usize * field_len + row * band.stride as usize;
                    &out[s..s + w]
                };
                let o = px..px + w;
                for ((i, h), &m) in index[o.clone()]
                    .iter_mut()
                    .zip(&mut height_map[o.clone()])
                    .zip(field(O_META))
                {
                    *i = m as u16;
                    *h = (m >> 16) as u8;
                }
                peak[o.clone()].copy_from_slice(field(O_PEAK));
                depth_um[o.clone()].copy_from_slice(bytemuck::cast_slice(field(O_DEPTH)));
                confidence[o.clone()].copy_from_slice(bytemuck::cast_slice(field(O_CONF)));
                aif[o].copy_from_slice(field(O_AIF));
                px += w;
            }
            base += OUT_FIELDS as usize * field_len;
        }
        let (w32, h32) = (self.sweep.width, self.sweep.height);
        let pixels = match self.format {
            PixelFormat::Gray8 => Pixels::Gray8(aif.iter().map(|&v| v as u8).collect()),
            PixelFormat::Gray16 => Pixels::Gray16(aif.iter().map(|&v| v as u16).collect()),
            PixelFormat::Rgb8 => Pixels::Rgb8(
                aif.iter()
                    .flat_map(|&p| [p as u8, (p >> 8) as u8, (p >> 16) as u8])
                    .collect(),
            ),
        };
        Ok(StackResult {
            width: w32,
            height: h32,
            planes: self.sweep.planes,
            swing_um,
            planes_pushed,
            aif: Frame::new(w32, h32, pixels)?,
            index,
            height_map,
            peak,
            depth_um,
            confidence,
            depth_regularized_um: Vec::new(),
            trusted: Vec::new(),
        })
    }
}

fn band_params(
    config: &StackConfig,
    lim: &PlanLimits,
    y0: u32,
    rows: u32,
    halo: u32,
) -> Result<BandParams> {
    let (w, h) = (config.width as u64, config.height);
    let stride = round_up(w, QUAD as u64);
    let bpp = bytes_per_pixel(config.format) as u64;
    let row_words = stride * bpp / 4;
    let py0 = y0.saturating_sub(halo);
    let prows = (y0 + rows).saturating_add(halo).min(h) - py0;
    let align = lim.offset_align.max(16) as u64;
    let slot_words = round_up(prows as u64 * row_words * 4, align) / 4;
    let quad_words = if narrow(config) { 2 } else { 4 };
    let iqm_words = round_up(rows as u64 * stride / 4 * quad_words * 4, align) / 4;
    let too_big = |what: &str, v: u64| Error::DeviceLimit {
        what: format!("{what} of a {w}-pixel-wide frame"),
        bytes: v,
        limit: u32::MAX as u64,
    };
    let u = |what: &str, v: u64| u32::try_from(v).map_err(|_| too_big(what, v));
    Ok(BandParams {
        y0,
        rows,
        py0,
        seg_rows: lim.seg_rows.max(1),
        stride: u("a padded row", stride)?,
        row_words: u("a packed row", row_words)?,
        slot_words: u("a frame slot", slot_words)?,
        iqm_words: u("an IQM slot", iqm_words)?,
    })
}

fn sizes(sweep: &SweepParams, b: &BandParams) -> BandSizes {
    let quads = b.rows as u64 * b.stride as u64 / 4;
    BandSizes {
        frames: BATCH as u64 * b.slot_words as u64 * 4,
        iqm: BATCH as u64 * b.iqm_words as u64 * 4,
        state: STATE_FIELDS as u64 * quads * 16,
        out: OUT_FIELDS as u64 * quads * 16,
        point: point_rows(sweep, b) as u64 * b.stride as u64 * 4,
    }
}
