//! The CPU twin of `shaders/warp.wgsl`, on the same [`WarpParams`] and
//! [`WarpBand`]; its pixels are those of [`crate::align::warp::warp_into`]
//! (the unit tests check it), which is the CPU path.

use crate::align::warp::WarpParams;
use crate::gpu::layout::*;

const ONE: i32 = 256;

fn src_byte(src: &[u32], a: u32) -> u32 {
    (src[(a >> 2) as usize] >> (8 * (a & 3))) & 0xff
}

fn load(band: &WarpBand, src: &[u32], i: u32, ch: u32) -> u32 {
    if band.format == 1 {
        let a = 2 * i;
        return (src[(a >> 2) as usize] >> (8 * (a & 3))) & 0xffff;
    } else if band.format == 2 {
        return src_byte(src, 3 * i + ch);
    }
    src_byte(src, i)
}

fn sample(
    p: &WarpParams,
    band: &WarpBand,
    src: &[u32],
    coords: &[i32],
    x: u32,
    y: u32,
    ch: u32,
) -> u32 {
    let (w, h) = (p.width as i32, p.height as i32);
    let u0 = coords[x as usize].wrapping_add(coords[(2 * w) as usize + y as usize]);
    let v0 =
        coords[(w as u32 + x) as usize].wrapping_add(coords[(2 * w + h) as usize + y as usize]);
    let (sw, sh) = (p.src_width, p.src_height);
    let u = u0.clamp(0, (sw as i32 - 1) * ONE);
    let v = v0.clamp(0, (sh as i32 - 1) * ONE);
    let (x0, y0) = ((u >> 8) as u32, (v >> 8) as u32);
    // The cubic weights follow the coordinate tables: 4 per fraction.
    let table = (2 * w + 2 * h) as usize;
    let weight = |f: i32, i: usize| coords[table + 4 * f as usize + i];
    let (fx, fy) = (u & (ONE - 1), v & (ONE - 1));
    let tap = |c0: u32, n: u32, i: u32| (c0 + i).saturating_sub(1).min(n - 1);
    let mut col = 0i32;
    for r in 0..4 {
        let yy = tap(y0, sh, r);
        let mut row = 0i32;
        for i in 0..4 {
            let xx = tap(x0, sw, i);
            row += load(band, src, yy * sw + xx, ch) as i32 * weight(fx, i as usize);
        }
        col += ((row + 1024) >> 11) * weight(fy, r as usize);
    }
    let max = if band.format == 1 { 65535 } else { 255 };
    ((col + 1024) >> 11).clamp(0, max) as u32
}

/// Twin of `warp.wgsl` `main` at invocation (wx, row): word `wx` of output
/// row `band.y0 + row` into `out` (the band's rows, `band.row_words` words
/// each). `src` is [`warp_source`]'s words, `coords` [`warp_coords`].
pub fn warp_invocation(
    p: &WarpParams,
    band: &WarpBand,
    src: &[u32],
    coords: &[i32],
    out: &mut [u32],
    wx: u32,
    row: u32,
) {
    if wx >= band.row_words || row >= band.rows {
        return;
    }
    let y = band.y0 + row;
    let mut word = 0u32;
    if band.format == 1 {
        for k in 0..2 {
            let x = 2 * wx + k;
            if x < p.width {
                word |= sample(p, band, src, coords, x, y, 0) << (16 * k);
            }
        }
    } else {
        let bpp = if band.format == 2 { 3 } else { 1 };
        for k in 0..4 {
            let a = 4 * wx + k;
            let x = a / bpp;
            if x < p.width {
                word |= sample(p, band, src, coords, x, y, a % bpp) << (8 * k);
            }
        }
    }
    out[(row * band.row_words + wx) as usize] = word;
}

/// Every invocation of one `warp.wgsl` dispatch over `band`.
pub fn warp_dispatch(
    p: &WarpParams,
    band: &WarpBand,
    src: &[u32],
    coords: &[i32],
    out: &mut [u32],
) {
    for row in 0..band.rows {
        for wx in 0..band.row_words {
            warp_invocation(p, band, src, coords, out, wx, row);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::align::warp::{warp, Tables};
    use crate::align::Transform;
    use crate::frame::{Frame, PixelFormat};

    fn noise(w: u32, h: u32, format: PixelFormat, seed: u64) -> Frame {
        let mut rng = crate::sim::rng::Rng::new(seed);
        let mut next = move || (rng.next_u64() >> 32) as u32;
        let len = (w * h) as usize * format.channels();
        match format {
            PixelFormat::Gray8 => Frame::gray8(w, h, (0..len).map(|_| next() as u8).collect()),
            PixelFormat::Rgb8 => Frame::rgb8(w, h, (0..len).map(|_| next() as u8).collect()),
            PixelFormat::Gray16 => Frame::gray16(w, h, (0..len).map(|_| next() as u16).collect()),
        }
        .unwrap()
    }

    #[test]
    fn twin_equals_the_cpu_warp() {
        let transforms = [
            Transform::IDENTITY,
            Transform::translation(2.37, -1.61),
            Transform::similarity(1.03, 1f64.to_radians(), -0.8, 1.3),
            Transform::similarity(0.97, -2f64.to_radians(), 9.5, -6.25),
            Transform::translation(-30.0, 12.0),
        ];
        let formats = [PixelFormat::Gray8, PixelFormat::Gray16, PixelFormat::Rgb8];
        for (i, m) in transforms.iter().enumerate() {
            for format in formats {
                for (sw, sh, w, h) in [(37, 23, 41, 29), (16, 9, 16, 9), (5, 3, 7, 2)] {
                    let f = noise(sw, sh, format, i as u64 + 1);
                    let want = warp(&f, m, w, h).unwrap();
                    let params = WarpParams {
                        width: w,
                        height: h,
                        src_width: sw,
                        src_height: sh,
                    };
                    let t = Tables::new(m, params).unwrap();
                    let band = WarpBand::whole(&params, format);
                    let src: Vec<u32> = bytemuck::pod_collect_to_vec(&warp_source(f.view()));
                    let mut out = vec![0u32; (band.rows * band.row_words) as usize];
                    warp_dispatch(&params, &band, &src, &warp_coords(&t), &mut out);
                    let got = unpack_warped(&out, &params, format).unwrap();
                    assert_eq!(got, want, "transform {i} {format:?} {sw}x{sh} -> {w}x{h}");
                }
            }
        }
    }
}
