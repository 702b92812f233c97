//! The CPU twin of `shaders/measure.wgsl`.

// Index loops on purpose: they read like the WGSL beside them.
#![allow(clippy::needless_range_loop)]

use crate::gpu::layout::*;
use crate::stack::SweepParams;

pub(super) const MLAP: u32 = 1;
pub(super) const TENENGRAD: u32 = 2;
pub(super) const VARIANCE: u32 = 3;

/// Twin of `measure.wgsl` `byte_at`.
pub(super) fn byte_at(frame: &[u32], b: u32) -> u32 {
    (frame[(b >> 2) as usize] >> (8 * (b & 3))) & 0xff
}

/// Twin of `measure.wgsl` `sample`.
pub(super) fn sample(p: &SweepParams, band: &BandParams, frame: &[u32], x: i32, y: i32) -> i32 {
    let xc = x.clamp(0, p.width as i32 - 1) as u32;
    let yc = y.clamp(0, p.height as i32 - 1) as u32;
    let b = (yc - band.py0) * band.row_words * 4 + xc * bytes_per_pixel_code(p.format);
    let mut v = byte_at(frame, b);
    if p.format == 1 {
        v |= byte_at(frame, b + 1) << 8;
    } else if p.format == 2 {
        v = (77 * v + 150 * byte_at(frame, b + 1) + 29 * byte_at(frame, b + 2) + 128) >> 8;
    }
    v as i32
}

/// Twin of `measure.wgsl` `point_row0`.
pub(super) fn point_row0(p: &SweepParams, band: &BandParams) -> u32 {
    band.y0 - band.y0.min(p.area_radius)
}

/// Twin of `measure.wgsl` `point` at invocation (x, t): the per-pixel value
/// at column x of point row t, into `point` (the band's point buffer).
pub fn measure_point_invocation(
    p: &SweepParams,
    band: &BandParams,
    frame: &[u32],
    point: &mut [u32],
    x: u32,
    t: u32,
) {
    let y0 = point_row0(p, band);
    let y = y0 + t;
    let yend = (band.y0 + band.rows + p.area_radius).min(p.height);
    if x >= p.width || y >= yend {
        return;
    }
    let at = |dx: i32, dy: i32| sample(p, band, frame, x as i32 + dx, y as i32 + dy);
    let v = if p.measure == MLAP {
        let s = p.dispersion_radius as i32;
        let c = 2 * at(0, 0);
        ((c - at(-s, 0) - at(s, 0)).abs() + (c - at(0, -s) - at(0, s)).abs()) as u32
    } else if p.measure == TENENGRAD {
        let (nw, n, ne) = (at(-1, -1), at(0, -1), at(1, -1));
        let (w, e) = (at(-1, 0), at(1, 0));
        let (sw, s, se) = (at(-1, 1), at(0, 1), at(1, 1));
        let gx = ne + 2 * e + se - nw - 2 * w - sw;
        let gy = sw + 2 * s + se - nw - 2 * n - ne;
        (gx * gx + gy * gy) as u32
    } else {
        at(0, 0) as u32
    };
    point[(t * band.stride + x) as usize] = v;
}

/// Twin of `measure.wgsl` `main` at invocation (qx, row): the area sums of
/// the quad's 4 pixels into `focus` (the frame's IQM slot).
pub fn measure_area_invocation(
    p: &SweepParams,
    band: &BandParams,
    narrow: bool,
    point: &[u32],
    focus: &mut [u32],
    qx: u32,
    row: u32,
) {
    let qpr = band.stride / 4;
    if qx >= qpr || row >= band.rows {
        return;
    }
    let a = p.area_radius;
    let y0 = point_row0(p, band);
    let y = band.y0 + row;
    let x0 = (qx * 4) as i32 - a as i32;
    let (wmax, hmax) = (p.width as i32 - 1, p.height as i32 - 1);
    let mut s1 = [0u32; 4];
    let mut s2 = [0u32; 4];
    for j in 0..=2 * a {
        let yy = (y as i32 - a as i32 + j as i32).clamp(0, hmax) as u32;
        let base = (yy - y0) * band.stride;
        for i in 0..4 + 2 * a {
            let v = point[(base + (x0 + i as i32).clamp(0, wmax) as u32) as usize];
            for k in 0..4 {
                if i >= k as u32 && i <= k as u32 + 2 * a {
                    s1[k] = s1[k].wrapping_add(v);
                    if p.measure == VARIANCE {
                        s2[k] = s2[k].wrapping_add(v.wrapping_mul(v));
                    }
                }
            }
        }
    }
    let mut acc = s1;
    if p.measure == VARIANCE {
        let n = (2 * a + 1) * (2 * a + 1);
        acc = std::array::from_fn(|k| {
            n.wrapping_mul(s2[k])
                .wrapping_sub(s1[k].wrapping_mul(s1[k]))
        });
    }
    let q = (row * qpr + qx) as usize;
    if narrow {
        focus[2 * q] = acc[0] | acc[1] << 16;
        focus[2 * q + 1] = acc[2] | acc[3] << 16;
    } else {
        focus[4 * q..4 * q + 4].copy_from_slice(&acc);
    }
}
