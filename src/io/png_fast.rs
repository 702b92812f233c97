//! A fast decoder for the PNGs focal stacks are stored in: 8/16-bit grey or
//! RGB, not interlaced. Anything else (palette, alpha, bit depths below 8,
//! Adam7), and any file it finds malformed, it leaves to the `png` crate
//! (through `image`). That crate then decodes the file or reports the error,
//! with its own message. The fast path takes a file only when its chunks
//! follow the rules `png` enforces (the header first, the image data in one
//! run, before it only ancillary chunks whose errors `png` ignores, 64 KiB of
//! them at most) and every
//! checksum holds; then it gives the same pixels as `png`. The one kind of
//! file it takes that `png` refuses: a zlib stream that libdeflate decodes
//! and fdeflate calls malformed (more code lengths than the format allows,
//! a Huffman code of a single 1-bit codeword). Only a hand-made stream does
//! that, and its Adler-32 still proves the data are what was compressed.
//!
//! **Why by hand.** Decoding a 512×512 grey frame with `png` 0.18 takes about
//! 0.67 ms. Less than half of that is inflating (with fdeflate); libdeflate,
//! used here, inflates 5–20 % faster (the more so on zlib's own streams).
//! The rest is undoing the row filters. With one byte per pixel, the Avg and
//! Paeth filters are a serial chain: each byte needs the byte to its left
//! (3–8 cycles a byte). `png` undoes one row at a time, and no other crate
//! does better (zune-png was 2× slower here). Here rows are undone together,
//! each a column behind the one above, so that their chains run side by
//! side: 32 rows in the lanes of AVX2 vectors where the CPU has it
//! ([`wavefront`]), else four rows at a time for Avg and Paeth. Reading a
//! 512² Paeth-filtered frame takes 0.63 ms with the first, 0.82 ms with the
//! second (`cargo bench --bench png`, docs/performance.md). The whole decode
//! is 1.6–1.7× faster than `png`'s. Paeth uses stb_image's branch-free form of the predictor, as
//! `png` does.
//!
//! Checks: every chunk's CRC, the zlib stream's Adler-32, and that the stream
//! holds exactly the image's bytes. The filter types must be 0–4.

use crate::frame::Frame;

#[cfg(target_arch = "x86_64")]
mod wavefront;

const SIGNATURE: &[u8; 8] = b"\x89PNG\r\n\x1a\n";
/// Larger images go to `image`, which applies its own allocation limits.
const MAX_RAW_BYTES: usize = 512 << 20;

/// What a decoding thread keeps from one frame to the next: the inflated
/// rows and libdeflate's decompressor. A fresh 257 KiB buffer a frame (512²
/// grey) cost its zeroing and 64 page faults, a tenth of the decode.
#[derive(Default)]
pub(super) struct Scratch {
    raw: Vec<u8>,
    inflater: Option<libdeflater::Decompressor>,
    /// The wavefront's padded rows.
    rows: Vec<u8>,
}

impl Scratch {
    /// Frees a buffer above `max` bytes rather than keep it for the next frame.
    pub(super) fn trim(&mut self, max: usize) {
        for v in [&mut self.raw, &mut self.rows] {
            if v.capacity() > max {
                *v = Vec::new();
            }
        }
    }
}

/// The frame of a PNG this path handles, or `None` to leave the file to
/// `image`. `reuse` becomes the pixels of an 8-bit frame (its contents are
/// overwritten), so a caller that recycles frames takes no fresh pages.
pub(super) fn decode_with(bytes: &[u8], scratch: &mut Scratch, reuse: Vec<u8>) -> Option<Frame> {
    let png = Parsed::new(bytes)?;
    png.inflate(scratch)?;
    let row_bytes = png.width * png.bpp;
    // Every byte is written by `unfilter`: the old contents do not matter.
    let mut out = reuse;
    crate::buf::resize_zeroed(&mut out, row_bytes * png.height, 0);
    unfilter(
        &scratch.raw,
        &mut out,
        row_bytes,
        png.bpp,
        &mut scratch.rows,
    )?;
    let (w, h) = (png.width as u32, png.height as u32);
    let big_endian = |b: &[u8]| -> Vec<u16> {
        b.chunks_exact(2)
            .map(|p| u16::from_be_bytes([p[0], p[1]]))
            .collect()
    };
    match (png.color, png.depth) {
        (Color::Gray, 8) => Frame::gray8(w, h, out),
        (Color::Gray, _) => Frame::gray16(w, h, big_endian(&out)),
        (Color::Rgb, 8) => Frame::rgb8(w, h, out),
        (Color::Rgb, _) => Frame::gray16(w, h, super::decode::rgb16_to_gray(&big_endian(&out), 3)),
    }
    .ok()
}

/// [`decode_with`] on fresh buffers.
#[cfg(test)]
fn decode(bytes: &[u8]) -> Option<Frame> {
    decode_with(bytes, &mut Scratch::default(), Vec::new())
}

#[derive(Clone, Copy, PartialEq)]
enum Color {
    Gray,
    Rgb,
}

/// The header and the image data chunks of a PNG.
struct Parsed<'a> {
    width: usize,
    height: usize,
    color: Color,
    depth: u8,
    /// Bytes per pixel: 1, 2, 3 or 6.
    bpp: usize,
    idat: Vec<&'a [u8]>,
}

/// Ancillary chunks `png` checks in ways that fail a decode (animation):
/// their files go to `png`.
const CHECKED_ANCILLARY: [&[u8; 4]; 3] = [b"acTL", b"fcTL", b"fdAT"];
/// The most bytes of other chunks skipped before the image data. `png` keeps
/// metadata (inflating iCCP, zTXt and iTXt, at most 1032× their size) within
/// `image`'s memory limit of 512 MiB, and fails a file that exceeds it: this
/// cap keeps every skipped file far below it, and larger ones go to `png`.
const MAX_SKIPPED: usize = 64 << 10;

/// The next chunk of `rest`: its type, its data and what follows; `None`
/// when truncated, over the spec's 2³¹ − 1 bytes, or its CRC mismatches.
fn chunk(rest: &[u8]) -> Option<(&[u8], &[u8], &[u8])> {
    let len = u32::from_be_bytes(rest.get(..4)?.try_into().ok()?);
    if len > 0x7fff_ffff {
        return None;
    }
    let len = len as usize;
    let body = rest.get(4..len.checked_add(8)?)?; // type + data
    let end = len.checked_add(12)?;
    let crc = u32::from_be_bytes(rest.get(len + 8..end)?.try_into().ok()?);
    if crc32fast::hash(body) != crc {
        return None;
    }
    let (kind, data) = body.split_at(4);
    Some((kind, data, &rest[end..]))
}

impl<'a> Parsed<'a> {
    fn new(bytes: &'a [u8]) -> Option<Self> {
        let (kind, h, mut rest) = chunk(bytes.strip_prefix(SIGNATURE)?)?;
        // The header first, checked before any other chunk is read.
        if kind != b"IHDR" || h.len() != 13 || h[10..13] != [0, 0, 0] {
            return None; // another compression or filter method, or Adam7
        }
        let width = u32::from_be_bytes(h[0..4].try_into().ok()?) as usize;
        let height = u32::from_be_bytes(h[4..8].try_into().ok()?) as usize;
        let (depth, color) = (h[8], h[9]);
        let (color, channels) = match color {
            0 => (Color::Gray, 1),
            2 => (Color::Rgb, 3),
            _ => return None,
        };
        if !(depth == 8 || depth == 16) || width == 0 || height == 0 {
            return None;
        }
        let bpp = channels * depth as usize / 8;
        let raw = width
            .checked_mul(bpp)?
            .checked_add(1)?
            .checked_mul(height)?;
        if raw > MAX_RAW_BYTES {
            return None;
        }
        let (mut idat, mut skipped) = (Vec::new(), 0);
        loop {
            let (kind, data, next) = chunk(rest)?;
            rest = next;
            let ancillary = kind[0].is_ascii_lowercase();
            match kind {
                b"IDAT" => idat.push(data),
                b"IEND" if !idat.is_empty() => break,
                // Image data must be consecutive chunks.
                _ if !idat.is_empty() => return None,
                // Before the image data: only ancillary chunks, whose errors
                // `png` ignores (gAMA, pHYs, tRNS, iCCP, tEXt, unknown
                // ones…), up to MAX_SKIPPED bytes in all. Any critical chunk
                // (PLTE, a second IHDR, unknown ones) and the animation
                // chunks go to `png`.
                _ if ancillary && !CHECKED_ANCILLARY.iter().any(|c| kind == &c[..]) => {
                    skipped += data.len();
                    if skipped > MAX_SKIPPED {
                        return None;
                    }
                }
                _ => return None,
            }
        }
        Some(Parsed {
            width,
            height,
            color,
            depth,
            bpp,
            idat,
        })
    }

    /// Inflates the filtered rows, each led by its filter type byte, into
    /// `scratch.raw`: exactly `height × (1 + width × bpp)` bytes, or `None`.
    fn inflate(&self, scratch: &mut Scratch) -> Option<()> {
        let joined;
        let stream = match self.idat.as_slice() {
            [one] => one,
            many => {
                joined = many.concat();
                &joined[..]
            }
        };
        let raw = &mut scratch.raw;
        let len = self.height * (1 + self.width * self.bpp);
        // libdeflate writes every byte it reports; the rest is checked below.
        // The slack after the rows is for the wavefront's loads.
        crate::buf::resize_zeroed(raw, len + SLACK, 0);
        let filled = scratch
            .inflater
            .get_or_insert_with(libdeflater::Decompressor::new)
            .zlib_decompress(stream, &mut raw[..len])
            .ok()?;
        (filled == len).then_some(())
    }
}

/// Bytes `raw` holds after its rows, for [`wavefront`]'s loads.
#[cfg(target_arch = "x86_64")]
const SLACK: usize = wavefront::SLACK;
#[cfg(not(target_arch = "x86_64"))]
const SLACK: usize = 0;

/// Undoes the row filters of `raw` (rows of `1 + row_bytes`, and maybe some
/// bytes more) into `out` (rows of `row_bytes`); `None` on a filter type
/// above 4. `tmp` is scratch space. One byte per pixel goes 32 rows at a
/// time where the CPU has AVX2 ([`wavefront`]; `ALLFOCUS_SIMD=baseline`
/// turns it off), else four at a time.
fn unfilter(
    raw: &[u8],
    out: &mut [u8],
    row_bytes: usize,
    bpp: usize,
    tmp: &mut Vec<u8>,
) -> Option<()> {
    let rows = out.len() / row_bytes;
    let zeros = vec![0u8; row_bytes];
    #[cfg(target_arch = "x86_64")]
    let simd = crate::simd::simd_level();
    let mut y = 0;
    while y < rows {
        let (done, todo) = out.split_at_mut(y * row_bytes);
        let prev = if y == 0 {
            &zeros[..]
        } else {
            &done[(y - 1) * row_bytes..]
        };
        let filtered = |j: usize| {
            let row = &raw[(y + j) * (row_bytes + 1)..][..row_bytes + 1];
            (row[0], &row[1..])
        };
        #[cfg(target_arch = "x86_64")]
        if bpp == 1
            && y + wavefront::ROWS <= rows
            && wavefront::unfilter(&raw[y * (row_bytes + 1)..], prev, todo, tmp, simd)
        {
            y += wavefront::ROWS;
            continue;
        }
        if bpp == 1 && y + 4 <= rows {
            let rows4 = [filtered(0), filtered(1), filtered(2), filtered(3)];
            if four_rows(rows4, prev, todo) {
                y += 4;
                continue;
            }
        }
        let (kind, row) = filtered(0);
        let cur = &mut todo[..row_bytes];
        match bpp {
            1 => unfilter_row::<1>(kind, row, prev, cur)?,
            2 => unfilter_row::<2>(kind, row, prev, cur)?,
            3 => unfilter_row::<3>(kind, row, prev, cur)?,
            _ => unfilter_row::<6>(kind, row, prev, cur)?,
        }
        y += 1;
    }
    Some(())
}

/// The PNG predictor of filter `kind` from the left (`a`), upper (`b`) and
/// upper-left (`c`) bytes; Paeth in stb_image's branch-free form.
#[inline(always)]
fn predict(kind: u8, a: u8, b: u8, c: u8) -> u8 {
    match kind {
        0 => 0,
        1 => a,
        2 => b,
        3 => ((a as u16 + b as u16) >> 1) as u8,
        _ => {
            let (a, b, c) = (a as i16, b as i16, c as i16);
            let thresh = 3 * c - (a + b);
            let (lo, hi) = (a.min(b), a.max(b));
            let t0 = if hi <= thresh { lo } else { c };
            (if thresh <= lo { hi } else { t0 }) as u8
        }
    }
}

/// One row, any filter, `BPP` bytes per pixel.
fn unfilter_row<const BPP: usize>(kind: u8, row: &[u8], prev: &[u8], cur: &mut [u8]) -> Option<()> {
    fn run<const BPP: usize, const KIND: u8>(row: &[u8], prev: &[u8], cur: &mut [u8]) {
        for i in 0..row.len() {
            let (a, c) = if i >= BPP {
                (cur[i - BPP], prev[i - BPP])
            } else {
                (0, 0)
            };
            cur[i] = row[i].wrapping_add(predict(KIND, a, prev[i], c));
        }
    }
    match kind {
        0 => cur.copy_from_slice(row),
        1 => run::<BPP, 1>(row, prev, cur),
        2 => run::<BPP, 2>(row, prev, cur),
        3 => run::<BPP, 3>(row, prev, cur),
        4 => run::<BPP, 4>(row, prev, cur),
        _ => return None,
    }
    Some(())
}

/// Four rows of one byte per pixel at once when each is Avg or Paeth (the
/// serial filters); `false` leaves them to [`unfilter_row`].
fn four_rows(rows: [(u8, &[u8]); 4], prev: &[u8], out: &mut [u8]) -> bool {
    /// Row j's byte i needs row j's byte i − 1 and row j − 1's bytes i and
    /// i − 1, all ready one step earlier: four independent chains.
    fn run<const K0: u8, const K1: u8, const K2: u8, const K3: u8>(
        f: [&[u8]; 4],
        prev: &[u8],
        out: &mut [u8],
    ) {
        let w = prev.len();
        let (o0, rest) = out.split_at_mut(w);
        let (o1, rest) = rest.split_at_mut(w);
        let (o2, rest) = rest.split_at_mut(w);
        let o3 = &mut rest[..w];
        let (f0, f1, f2, f3) = (&f[0][..w], &f[1][..w], &f[2][..w], &f[3][..w]);
        let (mut a0, mut a1, mut a2, mut a3, mut c0) = (0u8, 0u8, 0u8, 0u8, 0u8);
        for i in 0..w {
            let b0 = prev[i];
            let x0 = f0[i].wrapping_add(predict(K0, a0, b0, c0));
            let x1 = f1[i].wrapping_add(predict(K1, a1, x0, a0));
            let x2 = f2[i].wrapping_add(predict(K2, a2, x1, a1));
            let x3 = f3[i].wrapping_add(predict(K3, a3, x2, a2));
            (o0[i], o1[i], o2[i], o3[i]) = (x0, x1, x2, x3);
            (a0, a1, a2, a3, c0) = (x0, x1, x2, x3, b0);
        }
    }
    let f = rows.map(|(_, row)| row);
    macro_rules! dispatch {
        ($($k0:literal $k1:literal $k2:literal $k3:literal),*) => {
            match rows.map(|(kind, _)| kind) {
                $([$k0, $k1, $k2, $k3] => run::<$k0, $k1, $k2, $k3>(f, prev, out),)*
                _ => return false,
            }
        };
    }
    dispatch!(3 3 3 3, 3 3 3 4, 3 3 4 3, 3 3 4 4, 3 4 3 3, 3 4 3 4, 3 4 4 3, 3 4 4 4,
              4 3 3 3, 4 3 3 4, 4 3 4 3, 4 3 4 4, 4 4 3 3, 4 4 3 4, 4 4 4 3, 4 4 4 4);
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A PNG written by the `png` crate with one filter for every row.
    fn encode(
        w: u32,
        h: u32,
        color: png::ColorType,
        depth: png::BitDepth,
        filter: png::Filter,
        data: &[u8],
    ) -> Vec<u8> {
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(color);
        enc.set_depth(depth);
        enc.set_filter(filter);
        enc.write_header().unwrap().write_image_data(data).unwrap();
        out
    }

    /// The reference: the `png` crate through `image` (the fallback path).
    fn reference(bytes: &[u8]) -> Frame {
        let image = image::load_from_memory(bytes).unwrap();
        super::super::decode::from_dynamic(std::path::Path::new("x.png"), image).unwrap()
    }

    const FILTERS: [png::Filter; 6] = [
        png::Filter::NoFilter,
        png::Filter::Sub,
        png::Filter::Up,
        png::Filter::Avg,
        png::Filter::Paeth,
        png::Filter::Adaptive,
    ];

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn equals_the_png_crate(
            w in 1u32..70, h in 1u32..20, format in 0usize..4, filter in 0usize..6,
            seed in any::<u64>(), smooth in any::<bool>(),
        ) {
            let (color, depth, bytes_pp) = [
                (png::ColorType::Grayscale, png::BitDepth::Eight, 1),
                (png::ColorType::Grayscale, png::BitDepth::Sixteen, 2),
                (png::ColorType::Rgb, png::BitDepth::Eight, 3),
                (png::ColorType::Rgb, png::BitDepth::Sixteen, 6),
            ][format];
            let n = (w * h) as usize * bytes_pp;
            let mut state = seed | 1;
            let data: Vec<u8> = (0..n).map(|i| {
                state ^= state << 13; state ^= state >> 7; state ^= state << 17;
                // Smooth data makes the adaptive filter pick every kind.
                if smooth { (i / 3 + (state % 4) as usize) as u8 } else { state as u8 }
            }).collect();
            let file = encode(w, h, color, depth, FILTERS[filter], &data);
            let fast = decode(&file).expect("the fast path takes this file");
            prop_assert_eq!(fast, reference(&file));
        }
    }

    /// PNG's unfiltering as the spec writes it (Paeth with pa, pb, pc).
    fn spec_unfilter(raw: &[u8], row_bytes: usize, bpp: usize) -> Vec<u8> {
        let rows = raw.len() / (row_bytes + 1);
        let mut out = vec![0u8; rows * row_bytes];
        for y in 0..rows {
            let kind = raw[y * (row_bytes + 1)];
            for i in 0..row_bytes {
                let x = raw[y * (row_bytes + 1) + 1 + i] as i32;
                let at = |yy: Option<usize>, ii: Option<usize>| match (yy, ii) {
                    (Some(yy), Some(ii)) => out[yy * row_bytes + ii] as i32,
                    _ => 0,
                };
                let (up, left) = (y.checked_sub(1), i.checked_sub(bpp));
                let (a, b, c) = (at(Some(y), left), at(up, Some(i)), at(up, left));
                let p = a + b - c;
                let (pa, pb, pc) = ((p - a).abs(), (p - b).abs(), (p - c).abs());
                let paeth = if pa <= pb && pa <= pc {
                    a
                } else if pb <= pc {
                    b
                } else {
                    c
                };
                let pred = [0, a, b, (a + b) / 2, paeth][kind as usize];
                out[y * row_bytes + i] = (x + pred) as u8;
            }
        }
        out
    }

    /// Rows of random bytes, each led by a filter type from `kinds`, and
    /// [`SLACK`] bytes more.
    fn random_rows(w: usize, rows: usize, seed: u64, kinds: &[u8]) -> Vec<u8> {
        let mut x = seed.wrapping_mul(0x9e3779b97f4a7c15) | 1;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let mut raw = Vec::new();
        for _ in 0..rows {
            raw.push(kinds[next() as usize % kinds.len()]);
            raw.extend((0..w).map(|_| next() as u8));
        }
        raw.extend((0..SLACK).map(|_| next() as u8));
        raw
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn wavefront_of_32_rows_matches_the_spec_for_every_filter_mix() {
        use crate::simd::{simd_level, Level, Simd};
        let avx2 = simd_level().capped(Level::Avx2);
        if avx2.level() != Level::Avx2 {
            eprintln!("skip: no AVX2, the wavefront is not used on this CPU");
            return;
        }
        let mut tmp = Vec::new();
        for w in [1, 2, 3, 15, 16, 17, 31, 32, 33, 47, 100, 257] {
            for (seed, kinds) in [&[0, 1, 2, 3, 4][..], &[4], &[3], &[1, 2], &[3, 4]]
                .into_iter()
                .enumerate()
            {
                // Whole groups and a rest; the row above the first group is
                // zeros, above the next the previous group's last row.
                for rows in [32, 64, 77] {
                    let raw = random_rows(w, rows, (w * 131 + seed * 7 + rows) as u64, kinds);
                    let want = spec_unfilter(&raw[..rows * (w + 1)], w, 1);
                    let mut got = vec![0u8; rows * w];
                    unfilter(&raw, &mut got, w, 1, &mut tmp).unwrap();
                    assert_eq!(got, want, "width {w}, rows {rows}, kinds {kinds:?}");
                }
                // The kernel itself, under a row of real data.
                let raw = random_rows(w, 33, (w + seed) as u64, kinds);
                let want = spec_unfilter(&raw[..33 * (w + 1)], w, 1);
                let mut got = vec![0u8; 32 * w];
                assert!(wavefront::unfilter(
                    &raw[w + 1..],
                    &want[..w],
                    &mut got,
                    &mut tmp,
                    avx2
                ));
                assert_eq!(got, want[w..], "width {w}, kinds {kinds:?}");
            }
        }
        // Not taken: too few bytes after the rows, a filter type above 4, no
        // AVX2.
        let mut raw = random_rows(9, 32, 1, &[1]);
        let prev = [0u8; 9];
        let mut out = vec![0u8; 32 * 9];
        assert!(!wavefront::unfilter(
            &raw[..32 * 10 + SLACK - 1],
            &prev,
            &mut out,
            &mut tmp,
            avx2
        ));
        raw[5 * 10] = 5;
        assert!(!wavefront::unfilter(&raw, &prev, &mut out, &mut tmp, avx2));
        raw[5 * 10] = 1;
        assert!(!wavefront::unfilter(
            &raw,
            &prev,
            &mut out,
            &mut tmp,
            Simd::BASELINE
        ));
        assert!(
            out.iter().all(|&b| b == 0),
            "nothing written when not taken"
        );
    }

    #[test]
    fn every_mix_of_serial_filters_in_four_rows() {
        // An Up row first (left to the one-row path), then four rows of
        // Avg/Paeth in all 16 orders (the four-row kernel, under a row of
        // real data), then Paeth and Sub rows; against the spec.
        for w in [1, 2, 37] {
            for mask in 0..16u8 {
                let mut raw = Vec::new();
                for y in 0..7u8 {
                    let kind = match y {
                        0 => 2,
                        1..=4 => 3 + ((mask >> (y - 1)) & 1),
                        5 => 4,
                        _ => 1,
                    };
                    raw.push(kind);
                    raw.extend((0..w).map(|x| (x as u8).wrapping_mul(37).wrapping_add(y * 91)));
                }
                let mut fast = vec![0u8; w * 7];
                unfilter(&raw, &mut fast, w, 1, &mut Vec::new()).unwrap();
                assert_eq!(
                    fast,
                    spec_unfilter(&raw, w, 1),
                    "width {w}, filters {mask:04b}"
                );
            }
        }
        // Two and three bytes per pixel, every filter.
        for bpp in [2, 3, 6] {
            let w = 11 * bpp;
            let raw: Vec<u8> = (0..10 * (w + 1))
                .map(|i| {
                    if i % (w + 1) == 0 {
                        (i / (w + 1) % 5) as u8
                    } else {
                        (i * 29 % 251) as u8
                    }
                })
                .collect();
            let mut fast = vec![0u8; w * 10];
            unfilter(&raw, &mut fast, w, bpp, &mut Vec::new()).unwrap();
            assert_eq!(fast, spec_unfilter(&raw, w, bpp), "bpp {bpp}");
        }
    }

    #[test]
    fn files_png_rejects_are_left_to_it() {
        let raw: Vec<u8> = (0..8 * 9)
            .map(|i| if i % 9 == 0 { 4 } else { i as u8 })
            .collect();
        let stream = fdeflate::compress_to_vec(&raw);
        let ihdr = [0, 0, 0, 8, 0, 0, 0, 8, 8, 0, 0, 0, 0];
        let cases: [(&[u8; 4], Vec<u8>, bool); 10] = [
            (b"gAMA", 45455u32.to_be_bytes().to_vec(), true),
            (b"tEXt", b"Comment\0hello".to_vec(), true),
            (b"prVt", vec![1, 2, 3], true), // unknown, ancillary
            // A colour profile (name, method 0, zlib stream), and a broken
            // one, which png ignores.
            (
                b"iCCP",
                [&b"icc\0\0"[..], &fdeflate::compress_to_vec(&[7; 300])].concat(),
                true,
            ),
            (b"iCCP", b"icc\0\0garbage".to_vec(), true),
            (b"IHDR", ihdr.to_vec(), false), // a second header
            (b"ABCD", vec![0], false),       // unknown, critical
            (b"PLTE", vec![1, 2], false),    // a palette of 2/3 of an entry
            (b"fcTL", vec![0; 5], false),
            (b"tEXt", vec![b'a'; MAX_SKIPPED + 1], false),
        ];
        for (kind, data, fast) in cases {
            let file = png_with(8, 8, &[(kind, &data)], &[&stream]);
            let name = String::from_utf8_lossy(kind);
            match decode(&file) {
                Some(frame) => {
                    assert!(fast, "{name}: the fast path took it");
                    assert_eq!(frame, reference(&file), "{name}");
                }
                None => assert!(!fast, "{name}: left to png"),
            }
            // Whatever the fast path takes, png takes too.
            assert!(decode(&file).is_none() || image::load_from_memory(&file).is_ok());
        }
    }

    #[test]
    fn other_pngs_and_damage_go_to_the_png_crate() {
        let data: Vec<u8> = (0..64u8).collect();
        let file = encode(
            8,
            8,
            png::ColorType::Grayscale,
            png::BitDepth::Eight,
            png::Filter::Paeth,
            &data,
        );
        assert!(decode(&file).is_some());
        // Alpha, palette-free but not handled: left to `image`.
        let rgba: Vec<u8> = (0..=255u8).collect();
        let file_rgba = encode(
            8,
            8,
            png::ColorType::Rgba,
            png::BitDepth::Eight,
            png::Filter::Sub,
            &rgba,
        );
        assert!(decode(&file_rgba).is_none());
        // Any flipped byte after the signature: a CRC or Adler-32 mismatch,
        // or a header it does not take; never a wrong frame, never a panic.
        for i in 8..file.len() {
            let mut bad = file.clone();
            bad[i] ^= 0x10;
            if let Some(frame) = decode(&bad) {
                panic!("byte {i} flipped still decodes to {:?}", frame.width());
            }
        }
        // Every truncation, even the one that drops IEND whole (`png`
        // rejects that file too).
        for len in 0..file.len() {
            assert!(decode(&file[..len]).is_none(), "truncated to {len}");
        }
        assert!(image::load_from_memory(&file[..file.len() - 12]).is_err());
        // A filter type above 4, with a valid CRC and Adler-32.
        let mut raw = vec![0u8; 8 * 9];
        raw[9 * 3] = 5;
        assert!(decode(&png_of(8, 8, &[&fdeflate::compress_to_vec(&raw)])).is_none());
        // The same file with a valid filter decodes: the test above is not vacuous.
        raw[9 * 3] = 4;
        let good = png_of(8, 8, &[&fdeflate::compress_to_vec(&raw)]);
        assert!(decode(&good).is_some());
    }

    /// A grey 8-bit PNG made by hand from its zlib stream, in IDAT chunks.
    fn png_of(w: u8, h: u8, idat: &[&[u8]]) -> Vec<u8> {
        png_with(w, h, &[], idat)
    }

    /// [`png_of`] with chunks between the header and the image data.
    fn png_with(w: u8, h: u8, before: &[(&[u8; 4], &[u8])], idat: &[&[u8]]) -> Vec<u8> {
        let mut file = Vec::from(&SIGNATURE[..]);
        let mut chunk = |kind: &[u8], data: &[u8]| {
            file.extend((data.len() as u32).to_be_bytes());
            let body = [kind, data].concat();
            file.extend(&body);
            file.extend(crc32fast::hash(&body).to_be_bytes());
        };
        chunk(b"IHDR", &[0, 0, 0, w, 0, 0, 0, h, 8, 0, 0, 0, 0]);
        for (kind, data) in before {
            chunk(&kind[..], data);
        }
        for data in idat {
            chunk(b"IDAT", data);
        }
        chunk(b"IEND", &[]);
        file
    }

    #[test]
    fn image_data_split_over_chunks() {
        let raw: Vec<u8> = (0..40 * 41)
            .map(|i| if i % 41 == 0 { 3 } else { (i * 7) as u8 })
            .collect();
        let stream = fdeflate::compress_to_vec(&raw);
        let whole = decode(&png_of(40, 40, &[&stream])).unwrap();
        let (a, rest) = stream.split_at(5);
        let (b, c) = rest.split_at(rest.len() / 2);
        let split = png_of(40, 40, &[a, b, &[], c]);
        assert_eq!(decode(&split).as_ref(), Some(&whole));
        assert_eq!(reference(&split), whole);
    }
}
