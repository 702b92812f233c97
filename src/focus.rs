//! Focus measures, defined exactly. This module knows no device: it is the
//! specification both backends are tested against.
//!
//! The Image Quality Measure of paper A Eq. (1) (Hatta et al., after Ohba's
//! Micro VR camera), with dispersion radius `r` (the paper's Lc = Lr) and area
//! radius `a` (the paper's 5×5 area is `a = 2`):
//!
//! ```text
//! D(x,y)   = Σ_{|p|≤r, |q|≤r} | I(x,y) − I(clamp(x+p), clamp(y+q)) |
//! IQM(x,y) = Σ_{|i|≤a, |j|≤a} D(clamp(x+i), clamp(y+j))
//! ```
//!
//! computed in unsigned integers. Reads outside the image clamp to the nearest
//! edge pixel. The paper's `1/D` normalisation is a constant and is left out.

use crate::error::{Error, Result};
use crate::frame::{FrameView, PixelFormat};
use crate::simd::simd_level;

/// Largest dispersion radius accepted.
pub const MAX_DISPERSION_RADIUS: u32 = 8;
/// Largest area radius accepted.
pub const MAX_AREA_RADIUS: u32 = 16;

/// Parameters of the IQM focus measure (paper A Eq. 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FocusParams {
    /// Dispersion radius r: D compares a pixel with its (2r+1)² neighbourhood.
    pub dispersion_radius: u32,
    /// Area radius a: IQM sums D over a (2a+1)² area.
    pub area_radius: u32,
}

impl Default for FocusParams {
    /// 3×3 differences over a 15×15 area (r = 1, a = 7): chosen by
    /// measurement (docs/accuracy.md), where it cut the depth RMSE of the
    /// paper's 5×5 area several-fold on every simulated scene.
    fn default() -> Self {
        FocusParams {
            dispersion_radius: 1,
            area_radius: 7,
        }
    }
}

impl FocusParams {
    /// Paper A's setting: 3×3 differences, 5×5 area (§III.C).
    pub const PAPER: FocusParams = FocusParams {
        dispersion_radius: 1,
        area_radius: 2,
    };
}

impl FocusParams {
    /// The largest IQM value any pixel can reach for samples up to `max_value`.
    pub fn max_iqm(&self, max_value: u32) -> u64 {
        let r = self.dispersion_radius as u64;
        let a = self.area_radius as u64;
        ((2 * r + 1).pow(2) - 1) * max_value as u64 * (2 * a + 1).pow(2)
    }

    /// Checks the radii, and that IQM fits in u32 for this pixel format.
    pub fn validate(&self, format: PixelFormat) -> Result<()> {
        if self.dispersion_radius == 0 || self.dispersion_radius > MAX_DISPERSION_RADIUS {
            return Err(Error::InvalidParameter(format!(
                "dispersion radius {} is out of range 1..={MAX_DISPERSION_RADIUS}",
                self.dispersion_radius
            )));
        }
        if self.area_radius > MAX_AREA_RADIUS {
            return Err(Error::InvalidParameter(format!(
                "area radius {} is out of range 0..={MAX_AREA_RADIUS}",
                self.area_radius
            )));
        }
        let max = self.max_iqm(format.max_value());
        if max >= u32::MAX as u64 {
            return Err(Error::InvalidParameter(format!(
                "dispersion radius {} with area radius {} can overflow 32-bit IQM for {format:?} input",
                self.dispersion_radius, self.area_radius
            )));
        }
        Ok(())
    }
}

#[inline]
fn clamp_coord(v: i64, n: u32) -> usize {
    v.clamp(0, n as i64 - 1) as usize
}

/// D(x, y) straight from paper A Eq. (1): the sum of absolute differences between
/// a pixel and its (2r+1)² neighbourhood, edges clamped. Slow and obviously right.
pub fn dispersion_reference(frame: &FrameView<'_>, r: u32, x: u32, y: u32) -> u32 {
    let (w, h) = (frame.width(), frame.height());
    let at =
        |xx: i64, yy: i64| frame.focus_value(clamp_coord(yy, h) * w as usize + clamp_coord(xx, w));
    let c = at(x as i64, y as i64);
    let r = r as i64;
    let mut d = 0u32;
    for q in -r..=r {
        for p in -r..=r {
            d += c.abs_diff(at(x as i64 + p, y as i64 + q));
        }
    }
    d
}

/// IQM(x, y) straight from paper A Eq. (1): D summed over the (2a+1)² area,
/// edges clamped. Slow and obviously right; the fast paths are tested against it.
pub fn iqm_reference(frame: &FrameView<'_>, params: &FocusParams, x: u32, y: u32) -> u32 {
    let (w, h) = (frame.width(), frame.height());
    let a = params.area_radius as i64;
    let mut s = 0u32;
    for j in -a..=a {
        for i in -a..=a {
            let xx = clamp_coord(x as i64 + i, w) as u32;
            let yy = clamp_coord(y as i64 + j, h) as u32;
            s += dispersion_reference(frame, params.dispersion_radius, xx, yy);
        }
    }
    s
}

/// The IQM of every pixel of a frame, by [`iqm_reference`].
pub fn iqm_map_reference(frame: &FrameView<'_>, params: &FocusParams) -> Vec<u32> {
    let (w, h) = (frame.width(), frame.height());
    let mut out = Vec::with_capacity(w as usize * h as usize);
    for y in 0..h {
        for x in 0..w {
            out.push(iqm_reference(frame, params, x, y));
        }
    }
    out
}

/// The focus measures the stacker can select by. All are integers, so both
/// backends agree exactly; each is a per-pixel value summed over the
/// (2a+1)² area of [`FocusParams::area_radius`] (edges clamped).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum FocusMeasure {
    /// Paper A Eq. (1): the sum of absolute differences D over the (2r+1)²
    /// neighbourhood, summed over the area.
    #[default]
    Iqm,
    /// Nayar's sum-modified-Laplacian: `|2I − I(x−s,y) − I(x+s,y)| +
    /// |2I − I(x,y−s) − I(x,y+s)|` with step s = the dispersion radius,
    /// summed over the area.
    Mlap,
    /// Tenengrad: `Gx² + Gy²` of the 3×3 Sobel operator, summed over the area.
    Tenengrad,
    /// Grey-level variance of the area, as the exact integer `n·ΣI² − (ΣI)²`
    /// (= n²·variance, n = (2a+1)²).
    Variance,
}

impl FocusMeasure {
    pub const ALL: [FocusMeasure; 4] = [
        FocusMeasure::Iqm,
        FocusMeasure::Mlap,
        FocusMeasure::Tenengrad,
        FocusMeasure::Variance,
    ];

    pub fn name(self) -> &'static str {
        match self {
            FocusMeasure::Iqm => "iqm",
            FocusMeasure::Mlap => "mlap",
            FocusMeasure::Tenengrad => "tenengrad",
            FocusMeasure::Variance => "variance",
        }
    }

    /// A stable numeric code (shared with the shaders' parameters).
    pub fn code(self) -> u32 {
        self as u32
    }

    /// The largest focus value any pixel can reach with these parameters and
    /// samples up to `max_value`.
    pub fn max_value(self, p: &FocusParams, max_value: u32) -> u64 {
        let n = (2 * p.area_radius as u64 + 1).pow(2);
        let m = max_value as u64;
        match self {
            FocusMeasure::Iqm => p.max_iqm(max_value),
            FocusMeasure::Mlap => 4 * m * n,
            FocusMeasure::Tenengrad => 2 * (4 * m).pow(2) * n,
            FocusMeasure::Variance => n * n * m * m,
        }
    }

    /// Checks that the measure fits 32 bits for `p` and `format`.
    pub fn validate(self, p: &FocusParams, format: PixelFormat) -> Result<()> {
        p.validate(format)?;
        if self.max_value(p, format.max_value()) >= u32::MAX as u64 {
            return Err(Error::InvalidParameter(format!(
                "the {} measure with area radius {} can overflow 32 bits for {format:?} input{}",
                self.name(),
                p.area_radius,
                if format == PixelFormat::Gray16 {
                    " (use iqm or mlap for 16-bit frames)"
                } else {
                    " (use a smaller area radius)"
                }
            )));
        }
        Ok(())
    }
}

impl std::str::FromStr for FocusMeasure {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        FocusMeasure::ALL
            .into_iter()
            .find(|m| m.name() == s.to_ascii_lowercase())
            .ok_or_else(|| {
                Error::InvalidParameter(format!(
                    "unknown focus measure {s:?} (iqm, mlap, tenengrad or variance)"
                ))
            })
    }
}

/// The per-pixel value of `measure` before the area sum (not used for
/// variance, whose area statistic is not a sum of per-pixel values).
pub fn point_reference(
    frame: &FrameView<'_>,
    measure: FocusMeasure,
    r: u32,
    x: u32,
    y: u32,
) -> u32 {
    let (w, h) = (frame.width(), frame.height());
    let at = |dx: i64, dy: i64| {
        frame
            .focus_value(clamp_coord(y as i64 + dy, h) * w as usize + clamp_coord(x as i64 + dx, w))
            as i64
    };
    match measure {
        FocusMeasure::Iqm => dispersion_reference(frame, r, x, y),
        FocusMeasure::Mlap => {
            let s = r as i64;
            let c = 2 * at(0, 0);
            ((c - at(-s, 0) - at(s, 0)).abs() + (c - at(0, -s) - at(0, s)).abs()) as u32
        }
        FocusMeasure::Tenengrad => {
            let gx = at(1, -1) + 2 * at(1, 0) + at(1, 1) - at(-1, -1) - 2 * at(-1, 0) - at(-1, 1);
            let gy = at(-1, 1) + 2 * at(0, 1) + at(1, 1) - at(-1, -1) - 2 * at(0, -1) - at(1, -1);
            (gx * gx + gy * gy) as u32
        }
        FocusMeasure::Variance => 0,
    }
}

/// The focus value of `measure` at (x, y), straight from its definition.
pub fn measure_reference(
    frame: &FrameView<'_>,
    measure: FocusMeasure,
    p: &FocusParams,
    x: u32,
    y: u32,
) -> u32 {
    if measure == FocusMeasure::Iqm {
        return iqm_reference(frame, p, x, y);
    }
    let (w, h) = (frame.width(), frame.height());
    let a = p.area_radius as i64;
    let (mut s, mut s1, mut s2, mut n) = (0u64, 0u64, 0u64, 0u64);
    for j in -a..=a {
        for i in -a..=a {
            let xx = clamp_coord(x as i64 + i, w) as u32;
            let yy = clamp_coord(y as i64 + j, h) as u32;
            if measure == FocusMeasure::Variance {
                let v = frame.focus_value(yy as usize * w as usize + xx as usize) as u64;
                s1 += v;
                s2 += v * v;
                n += 1;
            } else {
                s += point_reference(frame, measure, p.dispersion_radius, xx, yy) as u64;
            }
        }
    }
    if measure == FocusMeasure::Variance {
        (n * s2 - s1 * s1) as u32
    } else {
        s as u32
    }
}

/// The focus value of every pixel of a frame, computed fast (exact
/// integers, equal to [`measure_reference`]): the frame's focus values once
/// into a plane with clamped borders, the per-pixel values from it by direct
/// indexing, then separable area sums: running sums down bands of rows and
/// along each row. `out` gets W×H values. The CPU stacker uses it
/// for every measure but IQM, which it fuses into its own pipeline. (It was
/// per pixel through [`point_reference`] and a clamped sum of 2a+1 terms per
/// pixel: 15 ms a 512² frame, 30× the IQM sweep.)
pub fn measure_map(
    frame: &FrameView<'_>,
    measure: FocusMeasure,
    p: &FocusParams,
    out: &mut Vec<u32>,
) {
    use rayon::prelude::*;
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let a = p.area_radius as usize;
    let n = w * h;
    // The caller's buffers from its last frame: a stack's frames reuse
    // their pages (taken out, not borrowed: see `io::read_frame`).
    let mut sc = MEASURE_SCRATCH.with_borrow_mut(std::mem::take);
    let MeasureScratch {
        plane,
        channels,
        sums,
    } = &mut sc;
    // The plane, `pad` pixels of clamped border around it.
    let pad = match measure {
        FocusMeasure::Mlap => p.dispersion_radius.max(1) as usize,
        _ => 1,
    };
    let pw = w + 2 * pad;
    plane.resize(pw * (h + 2 * pad), 0);
    plane.par_chunks_mut(pw).enumerate().for_each(|(py, row)| {
        let y = py.saturating_sub(pad).min(h - 1);
        for (px, o) in row.iter_mut().enumerate() {
            let x = px.saturating_sub(pad).min(w - 1);
            *o = frame.focus_value(y * w + x) as i64;
        }
    });
    // One or two per-pixel channels, then their area sums.
    /// `f(plane, i)` for the plane index `i` of every pixel, row-parallel.
    fn point<F: Fn(&[i64], usize) -> u64 + Sync>(
        plane: &[i64],
        (w, h, pad): (usize, usize, usize),
        f: F,
        c: &mut Vec<u64>,
    ) {
        let simd = simd_level();
        let pw = w + 2 * pad;
        c.resize(w * h, 0);
        c.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let base = (y + pad) * pw + pad;
            simd.run(|| point_row(plane, base, row, &f))
        });
    }
    let dims = (w, h, pad);
    let [c0, c1] = channels;
    match measure {
        FocusMeasure::Variance => {
            point(plane, dims, |v, i| v[i] as u64, c0);
            point(plane, dims, |v, i| (v[i] * v[i]) as u64, c1);
        }
        FocusMeasure::Mlap => {
            let (s, sv) = (
                p.dispersion_radius as usize,
                p.dispersion_radius as usize * pw,
            );
            let f = |v: &[i64], i: usize| {
                let c = 2 * v[i];
                ((c - v[i - s] - v[i + s]).abs() + (c - v[i - sv] - v[i + sv]).abs()) as u64
            };
            point(plane, dims, f, c0);
        }
        FocusMeasure::Tenengrad => {
            let f = |v: &[i64], i: usize| {
                let (u, d) = (i - pw, i + pw);
                let gx = v[u + 1] + 2 * v[i + 1] + v[d + 1] - v[u - 1] - 2 * v[i - 1] - v[d - 1];
                let gy = v[d - 1] + 2 * v[d] + v[d + 1] - v[u - 1] - 2 * v[u] - v[u + 1];
                (gx * gx + gy * gy) as u64
            };
            point(plane, dims, f, c0);
        }
        FocusMeasure::Iqm => {
            let f = |_: &[i64], i: usize| {
                let (x, y) = ((i - pad) % pw, (i - pad) / pw - pad);
                dispersion_reference(frame, p.dispersion_radius, x as u32, y as u32) as u64
            };
            point(plane, dims, f, c0);
        }
    }
    let two = measure == FocusMeasure::Variance;
    let [s0, s1] = sums;
    box_sum(c0, w, h, a, s0);
    if two {
        box_sum(c1, w, h, a, s1);
    }
    out.resize(n, 0);
    let count = ((2 * a + 1) * (2 * a + 1)) as u64;
    out.par_chunks_mut(w).enumerate().for_each(|(y, o)| {
        let (s0, s1) = (&s0[y * w..][..w], &s1[..]);
        for (x, o) in o.iter_mut().enumerate() {
            *o = if two {
                (count * s1[y * w + x] - s0[x] * s0[x]) as u32
            } else {
                s0[x] as u32
            };
        }
    });
    // A large frame's buffers are not kept.
    if plane.capacity() <= MAX_KEPT_MEASURE {
        MEASURE_SCRATCH.with_borrow_mut(|s| *s = sc);
    }
}

/// `row[x] = f(plane, base + x)`.
#[inline(always)]
fn point_row<F: Fn(&[i64], usize) -> u64>(plane: &[i64], base: usize, row: &mut [u64], f: &F) {
    for (x, o) in row.iter_mut().enumerate() {
        *o = f(plane, base + x);
    }
}

/// `acc += enter − leave`, lane by lane (`leave` was added before).
#[inline(always)]
fn slide_row(acc: &mut [u64], enter: &[u64], leave: Option<&[u64]>) {
    match leave {
        Some(leave) => {
            for ((a, e), l) in acc.iter_mut().zip(enter).zip(leave) {
                *a = *a + e - l;
            }
        }
        None => acc.iter_mut().zip(enter).for_each(|(a, e)| *a += e),
    }
}

/// The buffers of [`measure_map`], kept by each calling thread.
#[derive(Default)]
struct MeasureScratch {
    plane: Vec<i64>,
    channels: [Vec<u64>; 2],
    sums: [Vec<u64>; 2],
}

/// A thread keeps [`MeasureScratch`] only for frames up to this many plane
/// values (1024² and a border: five buffers of 8 bytes a value, 48 MB at
/// most); larger frames allocate theirs every time.
const MAX_KEPT_MEASURE: usize = 1100 * 1100;

thread_local! {
    static MEASURE_SCRATCH: std::cell::RefCell<MeasureScratch> = std::cell::RefCell::default();
}

/// Σ over the clamped (2a+1)² area of every pixel, separably: bands of rows
/// in parallel, each keeping a running vertical sum (one row in, one out per
/// row), then a running sum along each row, clamped at its ends, for the
/// horizontal sums.
fn box_sum(v: &[u64], w: usize, h: usize, a: usize, out: &mut Vec<u64>) {
    use rayon::prelude::*;
    const BAND: usize = 32;
    let simd = simd_level();
    let row = |y: isize| &v[y.clamp(0, h as isize - 1) as usize * w..][..w];
    out.resize(w * h, 0);
    out.par_chunks_mut(BAND * w)
        .enumerate()
        .for_each(|(band, o)| {
            let y0 = (band * BAND) as isize;
            let mut vert = vec![0u64; w];
            for j in -(a as isize)..=a as isize {
                simd.run(|| slide_row(&mut vert, row(y0 + j), None));
            }
            for (dy, o) in o.chunks_exact_mut(w).enumerate() {
                let y = y0 + dy as isize;
                if dy > 0 {
                    let (enter, leave) = (row(y + a as isize), row(y - a as isize - 1));
                    simd.run(|| slide_row(&mut vert, enter, Some(leave)));
                }
                // Sum of vert over [x − a, x + a], indices clamped to [0, w):
                // the edge values count once for every index past the edge.
                let at = |i: isize| vert[i.clamp(0, w as isize - 1) as usize];
                let mut acc: u64 = (-(a as isize)..=a as isize).map(at).sum();
                for (x, ov) in o.iter_mut().enumerate() {
                    *ov = acc;
                    let x = x as isize;
                    acc = acc + at(x + a as isize + 1) - at(x - a as isize);
                }
            }
        });
}
