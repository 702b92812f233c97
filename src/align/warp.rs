//! Resampling a frame into the reference plane's geometry: bicubic
//! (Catmull-Rom, Keys a = −½), all in integers, so that every backend gives
//! the same pixels.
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
//! per-pixel work is exact integer arithmetic. The coordinate is clamped to
//! the frame, `x0 = U >> 8`, `fx = U & 255`; the taps are x0 − 1 … x0 + 2
//! (clamped to the frame: the border pixels repeat) and their weights
//! [`cubic_weights`]`[fx]`, four integers that sum to 2¹¹. Each of the four
//! tap rows is summed and rounded, `h = (Σ w·v + 2¹⁰) >> 11`, then the
//! column, `(Σ w·h + 2¹⁰) >> 11`, clamped to the sample range (the cubic
//! overshoots at edges). For 16-bit samples every sum stays below
//! 65535·2¹¹·1.25 < 2³¹. Bicubic keeps the fine texture a focus stack is
//! made of: a sub-pixel shift there and back costs 48.2 dB of PSNR on the
//! simulator's textured surface, 45.6 dB with the bilinear warp this
//! replaced (`examples/align_checks.rs`, docs/accuracy.md).
//! [`Tables::covered`] tells which output pixels the frame covers.
//!
//! The GPU runs the same arithmetic in `shaders/warp.wgsl` on these very
//! tables and weights (uploaded as they are, [`crate::gpu::layout::warp_coords`]),
//! so its pixels equal these bit for bit; its CPU twin is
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

    /// Each output row's covered pixels as one span `[x0, x1)` (`[0, 0]`
    /// when none), eroded by `margin`: pixel (x, y) is in its row's span
    /// when every pixel (clamp(x + i), clamp(y + j)), |i|, |j| ≤ `margin`,
    /// is [`Tables::covered`] (a focus window of that radius, clamped to
    /// the image as the measures clamp it, sees only covered pixels). The
    /// tables of an affine map are monotone along a row, so its covered
    /// pixels are one run; for other tables the span runs from the first
    /// covered pixel to the last. Written into `out`, one span a row.
    pub fn coverage(&self, margin: u32, out: &mut Vec<[u32; 2]>) {
        let (w, h) = (self.params.width as usize, self.params.height as usize);
        let m = margin as usize;
        let spans: Vec<[usize; 2]> = (0..h)
            .map(|y| match (0..w).find(|&x| self.covered(x, y)) {
                Some(x0) => {
                    let x1 = (x0..w).rev().find(|&x| self.covered(x, y)).unwrap_or(x0) + 1;
                    // The window's columns clamp at the image's edges.
                    let lo = if x0 == 0 { 0 } else { x0 + m };
                    let hi = if x1 == w { w } else { x1.saturating_sub(m) };
                    [lo, hi]
                }
                None => [0, 0],
            })
            .collect();
        out.clear();
        out.extend((0..h).map(|y| {
            let rows = y.saturating_sub(m)..(y + m + 1).min(h);
            let [lo, hi] = spans[rows]
                .iter()
                .fold([0, w], |[a, b], &[c, d]| [a.max(c), b.min(d)]);
            if lo < hi {
                [lo as u32, hi as u32]
            } else {
                [0, 0]
            }
        }));
    }
}

/// Fractional bits of the cubic weights: each axis' four sum to 2¹¹.
pub const WEIGHT_BITS: u32 = 11;

/// The Catmull-Rom weights of taps −1, 0, 1, 2 at every fraction `f/256`:
/// `(−t³ + 2t² − t)/2`, `(3t³ − 5t² + 2)/2`, `(−3t³ + 4t² + t)/2`,
/// `(t³ − t²)/2` times 2¹¹, rounded, the second made so that they sum to
/// 2¹¹ exactly.
pub fn cubic_weights() -> &'static [[i32; 4]; 256] {
    static TABLE: std::sync::OnceLock<[[i32; 4]; 256]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let one = (1 << WEIGHT_BITS) as f64;
        let mut table = [[0i32; 4]; 256];
        for (f, w) in table.iter_mut().enumerate() {
            let t = f as f64 / 256.0;
            let (t2, t3) = (t * t, t * t * t);
            let q = |v: f64| (v * one).round() as i32;
            w[0] = q((-t3 + 2.0 * t2 - t) / 2.0);
            w[2] = q((-3.0 * t3 + 4.0 * t2 + t) / 2.0);
            w[3] = q((t3 - t2) / 2.0);
            w[1] = (1 << WEIGHT_BITS) - w[0] - w[2] - w[3];
        }
        table
    })
}

/// `(Σ w·v + 2¹⁰) >> 11`: one row (or the column) of the cubic.
#[inline(always)]
pub fn cubic_sum(v: [i32; 4], w: &[i32; 4]) -> i32 {
    (v[0] * w[0] + v[1] * w[1] + v[2] * w[2] + v[3] * w[3] + (1 << (WEIGHT_BITS - 1)))
        >> WEIGHT_BITS
}

/// The taps of one axis: `c0 − 1 … c0 + 2` clamped to `0 … n − 1`.
#[inline(always)]
fn axis_taps(c0: usize, n: usize) -> [usize; 4] {
    let last = n - 1;
    [
        c0.saturating_sub(1),
        c0.min(last),
        (c0 + 1).min(last),
        (c0 + 2).min(last),
    ]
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
    fn widen(self) -> i32;
    fn narrow(v: i32) -> Self;
}

impl Sample for u8 {
    #[inline(always)]
    fn widen(self) -> i32 {
        self as i32
    }
    #[inline(always)]
    fn narrow(v: i32) -> Self {
        v.clamp(0, 255) as u8
    }
}

impl Sample for u16 {
    #[inline(always)]
    fn widen(self) -> i32 {
        self as i32
    }
    #[inline(always)]
    fn narrow(v: i32) -> Self {
        v.clamp(0, 65535) as u16
    }
}

/// The warp of one frame, rows in parallel; `C` channels per pixel.
fn rows<T: Sample, const C: usize>(src: &[T], dst: &mut [T], w: usize, t: &Tables) {
    let p = t.params;
    let (sw, sh) = (p.src_width as usize, p.src_height as usize);
    let (umax, vmax) = ((sw as i32 - 1) * ONE, (sh as i32 - 1) * ONE);
    let table = cubic_weights();
    dst.par_chunks_mut(w * C).enumerate().for_each(|(y, row)| {
        let (ru, rv) = (t.row_u[y], t.row_v[y]);
        for (x, px) in row.chunks_exact_mut(C).enumerate() {
            let u = t.col_u[x].wrapping_add(ru).clamp(0, umax);
            let v = t.col_v[x].wrapping_add(rv).clamp(0, vmax);
            let (x0, y0) = ((u >> FRAC_BITS) as usize, (v >> FRAC_BITS) as usize);
            let wx = &table[(u & (ONE - 1)) as usize];
            let wy = &table[(v & (ONE - 1)) as usize];
            if x0 >= 1 && y0 >= 1 && x0 + 2 < sw && y0 + 2 < sh {
                // Inside: the 4×4 taps without clamping (the same values
                // the clamped taps give there).
                for (c, out) in px.iter_mut().enumerate() {
                    let h = [0, 1, 2, 3].map(|r| {
                        let at = ((y0 + r - 1) * sw + x0 - 1) * C + c;
                        cubic_sum([0, 1, 2, 3].map(|i| src[at + i * C].widen()), wx)
                    });
                    *out = T::narrow(cubic_sum(h, wy));
                }
                continue;
            }
            let (xs, ys) = (axis_taps(x0, sw), axis_taps(y0, sh));
            for (c, out) in px.iter_mut().enumerate() {
                let h =
                    ys.map(|yy| cubic_sum(xs.map(|xx| src[(yy * sw + xx) * C + c].widen()), wx));
                *out = T::narrow(cubic_sum(h, wy));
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

    /// The obvious Catmull-Rom sample in f64 (taps clamped to the frame,
    /// the result to the sample range), for comparison.
    fn reference(f: &Frame, x: f64, y: f64) -> f64 {
        let (w, h) = (f.width() as usize, f.height() as usize);
        let at = |x: usize, y: usize| -> f64 {
            match f.pixels() {
                Pixels::Gray16(v) => v[y * w + x] as f64,
                Pixels::Gray8(v) => v[y * w + x] as f64,
                Pixels::Rgb8(_) => unreachable!(),
            }
        };
        let x = x.clamp(0.0, w as f64 - 1.0);
        let y = y.clamp(0.0, h as f64 - 1.0);
        let (x0, y0) = (x.floor() as i64, y.floor() as i64);
        let kernel = |d: f64| {
            let d = d.abs();
            if d < 1.0 {
                1.5 * d * d * d - 2.5 * d * d + 1.0
            } else if d < 2.0 {
                -0.5 * d * d * d + 2.5 * d * d - 4.0 * d + 2.0
            } else {
                0.0
            }
        };
        let mut s = 0.0;
        for j in -1..=2 {
            for i in -1..=2 {
                let (xx, yy) = (x0 + i, y0 + j);
                let v = at(
                    xx.clamp(0, w as i64 - 1) as usize,
                    yy.clamp(0, h as i64 - 1) as usize,
                );
                s += v * kernel(x - xx as f64) * kernel(y - yy as f64);
            }
        }
        let max = if f.format() == crate::frame::PixelFormat::Gray16 {
            65535.0
        } else {
            255.0
        };
        s.clamp(0.0, max)
    }

    #[test]
    fn cubic_weights_sum_to_one_and_are_catmull_rom() {
        for (f, w) in cubic_weights().iter().enumerate() {
            assert_eq!(w.iter().sum::<i32>(), 1 << WEIGHT_BITS, "fraction {f}");
        }
        assert_eq!(cubic_weights()[0], [0, 2048, 0, 0]);
        // t = ½: −1/16, 9/16, 9/16, −1/16.
        assert_eq!(cubic_weights()[128], [-128, 1152, 1152, -128]);
    }

    #[test]
    fn warped_texture_matches_the_float_bicubic_sample() {
        let (w, h) = (41u32, 29u32);
        let mut rng = crate::sim::rng::Rng::new(11);
        let f = Frame::gray8(
            w,
            h,
            (0..w * h).map(|_| (rng.next_u64() % 256) as u8).collect(),
        )
        .unwrap();
        let m = Transform::similarity(1.021, 0.7_f64.to_radians(), -1.37, 2.61);
        let t = Tables::new(
            &m,
            WarpParams {
                width: w,
                height: h,
                src_width: w,
                src_height: h,
            },
        )
        .unwrap();
        let out = warp(&f, &m, w, h).unwrap();
        let Pixels::Gray8(o) = out.pixels() else {
            unreachable!()
        };
        for y in 0..h as usize {
            for x in 0..w as usize {
                // At the fixed-point coordinate the warp samples.
                let (u, v) = t.coord(x, y);
                let want = reference(&f, u as f64 / 256.0, v as f64 / 256.0);
                let got = o[y * w as usize + x] as f64;
                // Weights in 1/2048 and two roundings.
                assert!((got - want).abs() <= 1.5, "({x},{y}): {got} vs {want}");
            }
        }
    }

    #[test]
    fn identity_is_a_copy() {
        let f = ramp(37, 11);
        assert_eq!(warp(&f, &Transform::IDENTITY, 37, 11).unwrap(), f);
        let rgb = Frame::rgb8(3, 2, (0..18).map(|v| v * 13).collect()).unwrap();
        assert_eq!(warp(&rgb, &Transform::IDENTITY, 3, 2).unwrap(), rgb);
    }

    #[test]
    fn warped_ramp_matches_the_float_sample() {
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
                // 1/256-px coordinates on a slope of 100 per px: ±0.4, plus
                // two roundings (the cubic is exact on a ramp).
                assert!((got - want).abs() <= 1.5, "({x},{y}): {got} vs {want}");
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

    /// [`Tables::coverage`] against the per-pixel rule: every pixel of the
    /// clamped window covered.
    #[test]
    fn coverage_spans_equal_the_per_pixel_rule() {
        let (w, h) = (23usize, 17usize);
        let transforms = [
            Transform::IDENTITY,
            Transform::translation(2.5, -1.0),
            Transform::about(1.04, 0.05, (0.7, -0.4), (11.0, 8.0)),
            Transform::about(0.95, -0.2, (-1.3, 2.2), (11.0, 8.0)),
            Transform::translation(40.0, 0.0),
        ];
        for (i, m) in transforms.iter().enumerate() {
            let params = WarpParams {
                width: w as u32,
                height: h as u32,
                src_width: 21,
                src_height: 19,
            };
            let t = Tables::new(m, params).unwrap();
            for margin in [0usize, 1, 3] {
                let mut spans = Vec::new();
                t.coverage(margin as u32, &mut spans);
                assert_eq!(spans.len(), h);
                for (y, &[x0, x1]) in spans.iter().enumerate() {
                    for x in 0..w {
                        let want = (0..=2 * margin).all(|j| {
                            (0..=2 * margin).all(|i| {
                                let xx = (x + i).saturating_sub(margin).min(w - 1);
                                let yy = (y + j).saturating_sub(margin).min(h - 1);
                                t.covered(xx, yy)
                            })
                        });
                        let got = (x0 as usize..x1 as usize).contains(&x);
                        assert_eq!(got, want, "transform {i} margin {margin} at ({x}, {y})");
                    }
                }
            }
        }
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
