//! Grey f32 planes for estimating the alignment: a frame's luma reduced by
//! area averaging, the pyramid's halvings, smoothing and gradients, bilinear
//! samples. Hand-written rather than through `imageproc`: the estimator
//! needs f32 planes, sub-pixel bilinear samples of image and gradients at
//! once, and exact control of the pixel-centre conventions that map a
//! transform between pyramid levels (`imageproc` works on `image` buffers of
//! integer pixels).

use crate::frame::{luma, Frame, Pixels};

/// A grey plane, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Gray {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Gray {
    pub fn new(width: usize, height: usize) -> Self {
        Gray {
            width,
            height,
            data: vec![0.0; width * height],
        }
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// `frame`'s luma, averaged over `factor`×`factor` blocks (a remainder
    /// row or column at the far edge is left out): reduced pixel (i, j) has
    /// its centre at full-size pixel `factor·i + (factor−1)/2`. 16-bit
    /// frames are scaled to the 8-bit range.
    pub fn reduced(frame: &Frame, factor: usize) -> Self {
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        match frame.pixels() {
            Pixels::Gray8(v) => Self::reduce_rows(w, h, factor, |y, row| {
                for (o, &p) in row.iter_mut().zip(&v[y * w..(y + 1) * w]) {
                    *o = p as f32;
                }
            }),
            Pixels::Gray16(v) => Self::reduce_rows(w, h, factor, |y, row| {
                for (o, &p) in row.iter_mut().zip(&v[y * w..(y + 1) * w]) {
                    *o = p as f32 * (1.0 / 257.0);
                }
            }),
            Pixels::Rgb8(v) => Self::reduce_rows(w, h, factor, |y, row| {
                for (o, p) in row
                    .iter_mut()
                    .zip(v[3 * y * w..3 * (y + 1) * w].chunks_exact(3))
                {
                    *o = luma(p[0], p[1], p[2]) as f32;
                }
            }),
        }
    }

    /// This plane averaged over `factor`×`factor` blocks, with the centre
    /// convention of [`Gray::reduced`] (reducing by f₁ and then f₂ equals
    /// reducing by f₁·f₂).
    pub fn block_reduced(&self, factor: usize) -> Self {
        let w = self.width;
        Self::reduce_rows(w, self.height, factor, |y, row| {
            row.copy_from_slice(&self.data[y * w..(y + 1) * w])
        })
    }

    /// A `w`×`h` plane, whose row y `row(y, buf)` writes into `buf`, averaged
    /// over `factor`×`factor` blocks, the far remainder left out.
    fn reduce_rows(w: usize, h: usize, factor: usize, row: impl Fn(usize, &mut [f32])) -> Self {
        let f = factor.max(1);
        let (rw, rh) = ((w / f).max(1), (h / f).max(1));
        let (fx, fy) = (f.min(w), f.min(h));
        let mut out = Gray::new(rw, rh);
        let norm = 1.0 / (fx * fy) as f32;
        let mut buf = vec![0.0f32; w];
        for (j, out_row) in out.data.chunks_exact_mut(rw).enumerate() {
            for y in j * fy..(j + 1) * fy {
                row(y, &mut buf);
                for (o, block) in out_row.iter_mut().zip(buf.chunks_exact(fx)) {
                    *o += block.iter().sum::<f32>();
                }
            }
            out_row.iter_mut().for_each(|o| *o *= norm);
        }
        out
    }

    /// The 2×2 box halving: pixel (i, j) has its centre at `2i + 0.5`.
    pub fn halved(&self) -> Self {
        let (w, h) = ((self.width / 2).max(1), (self.height / 2).max(1));
        let mut out = Gray::new(w, h);
        for j in 0..h {
            let (y0, y1) = (2 * j, (2 * j + 1).min(self.height - 1));
            for i in 0..w {
                let (x0, x1) = (2 * i, (2 * i + 1).min(self.width - 1));
                out.data[j * w + i] =
                    0.25 * (self.at(x0, y0) + self.at(x1, y0) + self.at(x0, y1) + self.at(x1, y1));
            }
        }
        out
    }

    /// A separable [1 4 6 4 1]/16 smoothing (σ ≈ 1 px), borders clamped:
    /// it tames noise and aliasing before the gradients.
    pub fn smoothed(&self) -> Self {
        const K: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
        let (w, h) = (self.width, self.height);
        let clamp = |v: isize, n: usize| v.clamp(0, n as isize - 1) as usize;
        let mut tmp = Gray::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let mut s = 0.0;
                for (k, c) in K.iter().enumerate() {
                    s += c * self.at(clamp(x as isize + k as isize - 2, w), y);
                }
                tmp.data[y * w + x] = s;
            }
        }
        let mut out = Gray::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let mut s = 0.0;
                for (k, c) in K.iter().enumerate() {
                    s += c * tmp.at(x, clamp(y as isize + k as isize - 2, h));
                }
                out.data[y * w + x] = s;
            }
        }
        out
    }

    /// Central-difference gradients (x, y); one-sided at the borders.
    pub fn gradients(&self) -> (Gray, Gray) {
        let (w, h) = (self.width, self.height);
        let mut gx = Gray::new(w, h);
        let mut gy = Gray::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let (xa, xb) = (x.saturating_sub(1), (x + 1).min(w - 1));
                let (ya, yb) = (y.saturating_sub(1), (y + 1).min(h - 1));
                let dx = (xb - xa).max(1) as f32;
                let dy = (yb - ya).max(1) as f32;
                gx.data[y * w + x] = (self.at(xb, y) - self.at(xa, y)) / dx;
                gy.data[y * w + x] = (self.at(x, yb) - self.at(x, ya)) / dy;
            }
        }
        (gx, gy)
    }

    /// Bilinear sample at (x, y); `None` outside `[0, w−1] × [0, h−1]`.
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> Option<f32> {
        let (w, h) = (self.width, self.height);
        if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let top = self.at(x0, y0) * (1.0 - fx) + self.at(x1, y0) * fx;
        let bottom = self.at(x0, y1) * (1.0 - fx) + self.at(x1, y1) * fx;
        Some(top * (1.0 - fy) + bottom * fy)
    }

    /// Mean and standard deviation of the values.
    pub fn mean_std(&self) -> (f64, f64) {
        let n = self.data.len().max(1) as f64;
        let mean = self.data.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = self
            .data
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n;
        (mean, var.sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reduction_averages_blocks_and_drops_the_remainder() {
        let f = Frame::gray8(5, 3, (0..15).map(|v| v as u8).collect()).unwrap();
        let r = Gray::reduced(&f, 2);
        assert_eq!((r.width, r.height), (2, 1));
        assert_eq!(
            r.data,
            vec![(0.0 + 1.0 + 5.0 + 6.0) / 4.0, (2.0 + 3.0 + 7.0 + 8.0) / 4.0]
        );
        let f16 = Frame::gray16(2, 1, vec![257 * 10, 257 * 20]).unwrap();
        assert_eq!(Gray::reduced(&f16, 1).data, vec![10.0, 20.0]);
    }

    #[test]
    fn bilinear_samples_interpolate_and_refuse_outside() {
        let g = Gray {
            width: 2,
            height: 2,
            data: vec![0.0, 10.0, 20.0, 30.0],
        };
        assert_eq!(g.sample(0.5, 0.5), Some(15.0));
        assert_eq!(g.sample(1.0, 1.0), Some(30.0));
        assert_eq!(g.sample(1.01, 0.0), None);
        assert_eq!(g.sample(-0.01, 0.0), None);
    }

    #[test]
    fn gradients_of_a_ramp_are_its_slopes() {
        let mut g = Gray::new(6, 4);
        for y in 0..4 {
            for x in 0..6 {
                g.data[y * 6 + x] = 2.0 * x as f32 + 3.0 * y as f32;
            }
        }
        let (gx, gy) = g.gradients();
        assert!(gx.data.iter().all(|&v| (v - 2.0).abs() < 1e-6));
        assert!(gy.data.iter().all(|&v| (v - 3.0).abs() < 1e-6));
    }
}
