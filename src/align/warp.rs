//! Resampling a frame into the reference plane's geometry: bilinear, all in
//! integers, so that every backend gives the same pixels.
//!
//! For output pixel (x, y), the frame is sampled at `M·(x, y, 1)`, `M` the
//! plane's 2×3 transform (reference pixel → frame pixel, [`super::Transform`]).
//! The coordinate is split into a per-column and a per-row term, each
//! rounded once to fixed point with [`FRAC_BITS`] fractional bits (as
//! OpenCV's `warpAffine` does), and summed in `i32`:
//!
//! `U = cu[x] + ru[y]`, `cu[x] = round(m00·x·2⁸)`, `ru[y] = round((m01·y + m02)·2⁸)`
//!
//! (and V likewise), so the tables hold all the floating point and the
//! per-pixel work is exact integer arithmetic: `x0 = U >> 8`, `fx = U & 255`,
//! and the value is `(Σ w·v + 2¹⁵) >> 16` with weights `(256 − fx)(256 − fy)`,
//! `fx(256 − fy)`, … that sum to 2¹⁶ (at most 65535·2¹⁶ < 2³² for 16-bit
//! samples). Coordinates outside the frame are clamped to its border (the
//! border pixels repeat); [`Tables::covered`] tells which output pixels the
//! frame covers.
//!
//! The GPU runs the same arithmetic in `shaders/warp.wgsl` on these very
//! tables (uploaded as they are, [`crate::gpu::layout::warp_coords`]), so
//! its pixels equal these bit for bit; its CPU twin is
//! `src/gpu/twin/warp.rs` (docs/design.md, "Where new code goes").

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::frame::{Frame, FrameView, PixelSlice, Pixels};

use super::Transform;

/// Fractional bits of the fixed-point coordinates (1/256 px).
pub const FRAC_BITS: u32 = 8;
const ONE: i32 = 1 << FRAC_BITS;

/// The parameters of one warp (output and frame size); the CPU code here
/// and a shader twin read the same struct.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct WarpParams {
    /// Output (reference) size.
    pub width: u32,
    pub height: u32,
    /// Frame size.
    pub src_width: u32,
    pub src_height: u32,
}

/// The fixed-point coordinate tables of one transform.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tables {
    pub params: WarpParams,
    /// Per output column: `round(m00·x·2⁸)`, `round(m10·x·2⁸)`.
    pub col_u: Vec<i32>,
    pub col_v: Vec<i32>,
    /// Per output row: `round((m01·y + m02)·2⁸)`, `round((m11·y + m12)·2⁸)`.
    pub row_u: Vec<i32>,
    pub row_v: Vec<i32>,
}

impl Tables {
    /// The tables of `m` for a `width`×`height` output from a
    /// `src_width`×`src_height` frame. Coordinates beyond ±2²² px are
    /// [`Error::InvalidParameter`] (they would overflow the `i32` sums).
    pub fn new(m: &Transform, params: WarpParams) -> Result<Self> {
        let limit = (1i64 << 30) as f64;
        let fixed = |v: f64| -> Result<i32> {
            let f = (v * ONE as f64).round();
            if f.is_finite() && f.abs() < limit {
                Ok(f as i32)
            } else {
                Err(Error::InvalidParameter(format!(
                    "alignment transform {m:?} maps pixels too far for the warp"
                )))
            }
        };
        let [[m00, m01, m02], [m10, m11, m12]] = m.m;
        let cols = 0..params.width as usize;
        let rows = 0..params.height as usize;
        Ok(Tables {
            params,
            col_u: cols
                .clone()
                .map(|x| fixed(m00 * x as f64))
                .collect::<Result<_>>()?,
            col_v: cols.map(|x| fixed(m10 * x as f64)).collect::<Result<_>>()?,
            row_u: rows
                .clone()
                .map(|y| fixed(m01 * y as f64 + m02))
                .collect::<Result<_>>()?,
            row_v: rows
                .map(|y| fixed(m11 * y as f64 + m12))
                .collect::<Result<_>>()?,
        })
    }

    /// Whether the tables are as long as their output's sides (the fields
    /// are public: tables made other than by [`Tables::new`]).
    pub fn check(&self) -> Result<()> {
        let (w, h) = (self.params.width as usize, self.params.height as usize);
        if self.col_u.len() != w
            || self.col_v.len() != w
            || self.row_u.len() != h
            || self.row_v.len() != h
        {
            return Err(Error::InvalidParameter(format!(
                "warp tables of {}, {} columns and {}, {} rows for a {w}x{h} output",
                self.col_u.len(),
                self.col_v.len(),
                self.row_u.len(),
                self.row_v.len()
            )));
        }
        Ok(())
    }

    /// [`Tables::check`], and whether `frame` has the source size the
    /// tables were made for.
    pub fn check_frame(&self, frame: &FrameView<'_>) -> Result<()> {
        self.check()?;
        let p = self.params;
        if (frame.width(), frame.height()) != (p.src_width, p.src_height) {
            return Err(Error::SizeMismatch {
                want_w: p.src_width,
                want_h: p.src_height,
                got_w: frame.width(),
                got_h: frame.height(),
            });
        }
        Ok(())
    }

    /// The fixed-point source coordinate of output pixel (x, y).
    #[inline]
    pub fn coord(&self, x: usize, y: usize) -> (i32, i32) {
        (
            self.col_u[x].wrapping_add(self.row_u[y]),
            self.col_v[x].wrapping_add(self.row_v[y]),
        )
    }

    /// Whether the frame covers output pixel (x, y): its coordinate lies in
    /// `[0, w−1] × [0, h−1]`.
    #[inline]
    pub fn covered(&self, x: usize, y: usize) -> bool {
        let (u, v) = self.coord(x, y);
        let p = &self.params;
        u >= 0
            && v >= 0
            && u <= (p.src_width as i32 - 1) * ONE
            && v <= (p.src_height as i32 - 1) * ONE
    }
}

/// One output pixel's four taps (indices into the frame) and weights.
#[inline(always)]
fn taps(t: &Tables, x: usize, y: usize) -> ([usize; 4], [u32; 4]) {
    let p = &t.params;
    let (u, v) = t.coord(x, y);
    let (wmax, hmax) = (
        (p.src_width as i32 - 1) * ONE,
        (p.src_height as i32 - 1) * ONE,
    );
    let (u, v) = (u.clamp(0, wmax), v.clamp(0, hmax));
    let (x0, y0) = ((u >> FRAC_BITS) as usize, (v >> FRAC_BITS) as usize);
    let x1 = (x0 + 1).min(p.src_width as usize - 1);
    let y1 = (y0 + 1).min(p.src_height as usize - 1);
    let sw = p.src_width as usize;
    (
        [y0 * sw + x0, y0 * sw + x1, y1 * sw + x0, y1 * sw + x1],
        weights(u, v),
    )
}

/// The bilinear weights of a fixed-point coordinate's fractions, summing
/// to 2¹⁶: top-left, top-right, bottom-left, bottom-right.
#[inline(always)]
fn weights(u: i32, v: i32) -> [u32; 4] {
    let (fx, fy) = ((u & (ONE - 1)) as u32, (v & (ONE - 1)) as u32);
    let one = ONE as u32;
    [
        (one - fx) * (one - fy),
        fx * (one - fy),
        (one - fx) * fy,
        fx * fy,
    ]
}

/// The weighted sum of four samples, rounded: `(Σ w·v + 2¹⁵) >> 16`.
#[inline(always)]
pub fn blend(v: [u32; 4], w: [u32; 4]) -> u32 {
    let s = v[0] * w[0] + v[1] * w[1] + v[2] * w[2] + v[3] * w[3];
    // s ≤ 65535·2¹⁶: adding 2¹⁵ stays below 2³².
    (s + (1 << 15)) >> 16
}

/// `frame` resampled by `tables` (see the module doc) into `out`, which
/// takes the output size and the frame's format.
pub fn warp_into<'a>(
    frame: impl Into<FrameView<'a>>,
    tables: &Tables,
    out: &mut Frame,
) -> Result<()> {
    let frame = frame.into();
    tables.check_frame(&frame)?;
    let p = tables.params;
    if (out.width(), out.height(), out.format()) != (p.width, p.height, frame.format()) {
        *out = Frame::zeros(p.width, p.height, frame.format())?;
    }
    let w = p.width as usize;
    match (frame.pixels(), out.pixels_mut()) {
        (PixelSlice::Gray8(s), Pixels::Gray8(d)) => rows::<u8, 1>(s, d, w, tables),
        (PixelSlice::Gray16(s), Pixels::Gray16(d)) => rows::<u16, 1>(s, d, w, tables),
        (PixelSlice::Rgb8(s), Pixels::Rgb8(d)) => rows::<u8, 3>(s, d, w, tables),
        _ => unreachable!("the output was made in the frame's format"),
    }
    Ok(())
}

/// A sample the warp blends: 8 or 16 bits.
trait Sample: Copy + Send + Sync {
    fn widen(self) -> u32;
    fn narrow(v: u32) -> Self;
}

impl Sample for u8 {
    #[inline(always)]
    fn widen(self) -> u32 {
        self as u32
    }
    #[inline(always)]
    fn narrow(v: u32) -> Self {
        v as u8
    }
}

impl Sample for u16 {
    #[inline(always)]
    fn widen(self) -> u32 {
        self as u32
    }
    #[inline(always)]
    fn narrow(v: u32) -> Self {
        v as u16
    }
}

/// The warp of one frame, rows in parallel; `C` channels per pixel.
fn rows<T: Sample, const C: usize>(src: &[T], dst: &mut [T], w: usize, t: &Tables) {
    let p = t.params;
    let (sw, sh) = (p.src_width as usize, p.src_height as usize);
    dst.par_chunks_mut(w * C).enumerate().for_each(|(y, row)| {
        let (ru, rv) = (t.row_u[y], t.row_v[y]);
        for (x, px) in row.chunks_exact_mut(C).enumerate() {
            let (u, v) = (t.col_u[x].wrapping_add(ru), t.col_v[x].wrapping_add(rv));
            let (x0, y0) = ((u >> FRAC_BITS) as usize, (v >> FRAC_BITS) as usize);
            if u >= 0 && v >= 0 && x0 + 1 < sw && y0 + 1 < sh {
                // Inside: the four taps without clamping (the same values
                // `taps` gives there).
                let wt = weights(u, v);
                let top = &src[(y0 * sw + x0) * C..(y0 * sw + x0 + 2) * C];
                let bottom = &src[((y0 + 1) * sw + x0) * C..((y0 + 1) * sw + x0 + 2) * C];
                for c in 0..C {
                    let v = [
                        top[c].widen(),
                        top[C + c].widen(),
                        bottom[c].widen(),
                        bottom[C + c].widen(),
                    ];
                    px[c] = T::narrow(blend(v, wt));
                }
                continue;
            }
            let (i, wt) = taps(t, x, y);
            for (c, out) in px.iter_mut().enumerate() {
                let v = [
                    src[i[0] * C + c].widen(),
                    src[i[1] * C + c].widen(),
                    src[i[2] * C + c].widen(),
                    src[i[3] * C + c].widen(),
                ];
                *out = T::narrow(blend(v, wt));
            }
        }
    });
}

/// [`warp_into`] a new frame of the reference size `width`×`height`.
pub fn warp(frame: &Frame, m: &Transform, width: u32, height: u32) -> Result<Frame> {
    let tables = Tables::new(
        m,
        WarpParams {
            width,
            height,
            src_width: frame.width(),
            src_height: frame.height(),
        },
    )?;
    let mut out = Frame::zeros(width, height, frame.format())?;
    warp_into(frame, &tables, &mut out)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: u32, h: u32) -> Frame {
        Frame::gray16(
            w,
            h,
            (0..h)
                .flat_map(|y| (0..w).map(move |x| (100 * x + 7 * y) as u16))
                .collect(),
        )
        .unwrap()
    }

    /// The obvious bilinear sample in f64, for comparison.
    fn reference(f: &Frame, x: f64, y: f64) -> f64 {
        let Pixels::Gray16(v) = f.pixels() else {
            unreachable!()
        };
        let w = f.width() as usize;
        let x = x.clamp(0.0, f.width() as f64 - 1.0);
        let y = y.clamp(0.0, f.height() as f64 - 1.0);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(f.height() as usize - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let at = |x: usize, y: usize| v[y * w + x] as f64;
        (at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx) * (1.0 - fy)
            + (at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx) * fy
    }

    #[test]
    fn identity_is_a_copy() {
        let f = ramp(37, 11);
        assert_eq!(warp(&f, &Transform::IDENTITY, 37, 11).unwrap(), f);
        let rgb = Frame::rgb8(3, 2, (0..18).map(|v| v * 13).collect()).unwrap();
        assert_eq!(warp(&rgb, &Transform::IDENTITY, 3, 2).unwrap(), rgb);
    }

    #[test]
    fn warped_values_match_the_float_bilinear_sample() {
        let f = ramp(64, 48);
        let m = Transform::similarity(1.013, 0.4_f64.to_radians(), 3.37, -2.61);
        let out = warp(&f, &m, 64, 48).unwrap();
        let Pixels::Gray16(o) = out.pixels() else {
            unreachable!()
        };
        for y in 0..48 {
            for x in 0..64 {
                let (u, v) = m.apply(x as f64, y as f64);
                let want = reference(&f, u, v);
                let got = o[y * 64 + x] as f64;
                // 1/256-px coordinates on a slope of 100 per px: ±0.4, plus rounding.
                assert!((got - want).abs() <= 1.0, "({x},{y}): {got} vs {want}");
            }
        }
    }

    #[test]
    fn coverage_follows_the_shift() {
        let m = Transform::translation(2.5, -1.0);
        let t = Tables::new(
            &m,
            WarpParams {
                width: 10,
                height: 10,
                src_width: 10,
                src_height: 10,
            },
        )
        .unwrap();
        assert!(t.covered(0, 1) && !t.covered(0, 0));
        assert!(t.covered(6, 5) && !t.covered(7, 5));
    }

    #[test]
    fn mismatched_frames_and_absurd_transforms_are_errors() {
        let f = ramp(8, 8);
        let t = Tables::new(
            &Transform::IDENTITY,
            WarpParams {
                width: 8,
                height: 8,
                src_width: 9,
                src_height: 8,
            },
        )
        .unwrap();
        let mut out = Frame::zeros(8, 8, f.format()).unwrap();
        assert!(warp_into(&f, &t, &mut out).is_err());
        assert!(warp(&f, &Transform::translation(1e12, 0.0), 8, 8).is_err());
        assert!(warp(&f, &Transform::translation(f64::NAN, 0.0), 8, 8).is_err());
    }
}
