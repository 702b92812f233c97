//! The CPU twin of `shaders/iqm.wgsl`.

// Index loops on purpose: they read like the WGSL beside them.
#![allow(clippy::needless_range_loop)]

use crate::gpu::layout::*;
use crate::stack::SweepParams;

pub(super) const MAX_WR: usize = 17;
pub(super) const MAX_WC: usize = 52;
pub(super) const MAX_DC: usize = 36;
pub(super) const MAX_WORDS: usize = 40;
pub(super) const MAX_RING: usize = 33;

pub(super) fn byte_of(word: u32, b: i32) -> u32 {
    (word >> (8 * (b & 3) as u32)) & 0xff
}

/// The registers of one `iqm.wgsl` invocation.
pub(super) struct IqmInvocation<'a> {
    pub(super) p: &'a SweepParams,
    pub(super) band: &'a BandParams,
    pub(super) frame: &'a [u32],
    pub(super) qx: u32,
    pub(super) win: [[u32; MAX_WC]; MAX_WR],
}

impl IqmInvocation<'_> {
    pub(super) fn load_row(&mut self, t: usize, y: u32) {
        let (r, a) = (self.p.dispersion_radius, self.p.area_radius);
        let bpp = bytes_per_pixel_code(self.p.format) as i32;
        let h = (a + r) as i32;
        let wc = (4 + 2 * (a + r)) as usize;
        let kmin = (-bpp * h) >> 2;
        let kmax = (bpp * (4 + h) - 1) >> 2;
        let base = (y - self.band.py0) * self.band.row_words;
        let mut words = [0u32; MAX_WORDS];
        for k in kmin..=kmax {
            let wi = (self.qx as i32 * bpp + k).clamp(0, self.band.row_words as i32 - 1);
            words[(k - kmin) as usize] = self.frame[(base + wi as u32) as usize];
        }
        for o in 0..wc {
            let b = bpp * (o as i32 - h) - 4 * kmin;
            let b0 = byte_of(words[(b >> 2) as usize], b);
            let mut v = b0;
            if self.p.format == 1 {
                v = b0 | byte_of(words[((b + 1) >> 2) as usize], b + 1) << 8;
            } else if self.p.format == 2 {
                let g = byte_of(words[((b + 1) >> 2) as usize], b + 1);
                let bl = byte_of(words[((b + 2) >> 2) as usize], b + 2);
                v = (77 * b0 + 150 * g + 29 * bl + 128) >> 8;
            }
            self.win[t][o] = v;
        }
        let c0 = (self.qx * 4) as i32 - h;
        for o in (0..h).rev() {
            if c0 + o < 0 {
                self.win[t][o as usize] = self.win[t][o as usize + 1];
            }
        }
        for o in h as usize + 1..wc {
            if c0 + o as i32 >= self.p.width as i32 {
                self.win[t][o] = self.win[t][o - 1];
            }
        }
    }

    pub(super) fn slide(&mut self, dr: i32) {
        let r = self.p.dispersion_radius as usize;
        let wc = 4 + 2 * (self.p.area_radius as usize + r);
        for t in 0..2 * r {
            for o in 0..wc {
                self.win[t][o] = self.win[t + 1][o];
            }
        }
        let y = (dr + r as i32).clamp(0, self.p.height as i32 - 1) as u32;
        self.load_row(2 * r, y);
    }

    pub(super) fn area_row(&self) -> [u32; 4] {
        let (r, a) = (
            self.p.dispersion_radius as usize,
            self.p.area_radius as usize,
        );
        let dc = 4 + 2 * a;
        let n = 2 * r + 1;
        let mut d = [0u32; MAX_DC];
        for i in 0..dc {
            let c = self.win[r][i + r];
            let mut s = 0u32;
            for q in 0..n {
                for p in 0..n {
                    if q != r || p != r {
                        s += (c as i32 - self.win[q][i + p] as i32).unsigned_abs();
                    }
                }
            }
            d[i] = s;
        }
        let c0 = (self.qx * 4) as i32 - a as i32;
        for i in (0..a).rev() {
            if c0 + (i as i32) < 0 {
                d[i] = d[i + 1];
            }
        }
        for i in a + 1..dc {
            if c0 + i as i32 >= self.p.width as i32 {
                d[i] = d[i - 1];
            }
        }
        let mut s = 0u32;
        for &di in &d[..=2 * a] {
            s += di;
        }
        let mut hs = [s, 0, 0, 0];
        for (j, h) in hs.iter_mut().enumerate().skip(1) {
            s = s.wrapping_add(d[j + 2 * a]).wrapping_sub(d[j - 1]);
            *h = s;
        }
        hs
    }
}

pub(super) fn add4(a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
    std::array::from_fn(|j| a[j].wrapping_add(b[j]))
}

pub(super) fn sub4(a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
    std::array::from_fn(|j| a[j].wrapping_sub(b[j]))
}

/// Twin of `iqm.wgsl` `main` at invocation (qx, seg): writes the IQM of the
/// quad's column segment into `iqm` (the frame's IQM slot). `narrow` is the
/// shader's NARROW.
pub fn iqm_invocation(
    p: &SweepParams,
    band: &BandParams,
    narrow: bool,
    frame: &[u32],
    iqm: &mut [u32],
    qx: u32,
    seg: u32,
) {
    let qpr = band.stride / 4;
    let ys = band.y0 + seg * band.seg_rows;
    let yend = band.y0 + band.rows;
    if qx >= qpr || ys >= yend {
        return;
    }
    let ye = (ys + band.seg_rows).min(yend);
    let (r, a) = (p.dispersion_radius, p.area_radius);
    let hmax = p.height as i32 - 1;
    let mut inv = IqmInvocation {
        p,
        band,
        frame,
        qx,
        win: [[0; MAX_WC]; MAX_WR],
    };
    let mut ring = [[0u32; 4]; MAX_RING];
    let mut dr = (ys as i32 - a as i32).clamp(0, hmax);
    for t in 0..=2 * r {
        inv.load_row(t as usize, (dr - r as i32 + t as i32).clamp(0, hmax) as u32);
    }
    let mut hcur = inv.area_row();
    ring[0] = hcur;
    let mut acc = hcur;
    for j in 1..=2 * a {
        let want = (ys as i32 - a as i32 + j as i32).clamp(0, hmax);
        if want != dr {
            dr = want;
            inv.slide(dr);
            hcur = inv.area_row();
        }
        ring[j as usize] = hcur;
        acc = add4(acc, hcur);
    }
    for y in ys..ye {
        let q = ((y - band.y0) * qpr + qx) as usize;
        if narrow {
            iqm[2 * q] = acc[0] | acc[1] << 16;
            iqm[2 * q + 1] = acc[2] | acc[3] << 16;
        } else {
            iqm[4 * q..4 * q + 4].copy_from_slice(&acc);
        }
        if y + 1 == ye {
            break;
        }
        let want = (y as i32 + 1 + a as i32).clamp(0, hmax);
        if want != dr {
            dr = want;
            inv.slide(dr);
            hcur = inv.area_row();
        }
        acc = sub4(add4(acc, hcur), ring[0]);
        for j in 0..2 * a as usize {
            ring[j] = ring[j + 1];
        }
        ring[2 * a as usize] = hcur;
    }
}
