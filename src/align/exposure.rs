//! Per-plane exposure (`--align-exposure`): the gain and offset that bring
//! each frame's brightness to the reference plane's, for stacks whose
//! light flickers or drifts over the sweep.
//!
//! A brighter frame has more contrast, and the focus measure (IQM, Hatta et
//! al., Eq. 1, a sum of absolute differences) would prefer it wherever the
//! planes are about equally sharp. Defocus changes a frame's detail but not
//! its local mean brightness (a blur keeps mass), so the exposure is fitted
//! on **cell means**: the reference frame is cut into [`CELLS`]×[`CELLS`]
//! cells, and each cell's mean in the reference is regressed on the mean of
//! the same scene region in plane k (sampled through plane k's transform),
//! `ref ≈ gain·frame + offset` (least squares over the cells). Flickering
//! light scales the picture, so a gain alone (the ratio of the means) is
//! the fit unless the offset quarters the residual ([`OFFSET_GAIN`]); where
//! the cells hardly differ in brightness (a flat field) the offset cannot
//! be told from the gain at all ([`FLAT_SPREAD`]). Each plane is fitted to the reference directly: cell means do
//! not depend on defocus, so nothing is gained by chaining through
//! neighbours, and nothing accumulates.
//!
//! The correction is applied to the frame before anything else sees it
//! ([`ExposureLut`]): one table lookup per sample, rounded and clamped to the
//! sample range, the same on every backend (the corrected frame is what is
//! pushed or uploaded).

use crate::frame::{Frame, PixelFormat, Pixels};

use super::gray::Gray;
use super::Transform;

/// Cells per side of the brightness grid.
pub const CELLS: usize = 4;

/// Below this spread of the cell means (standard deviation over mean), the
/// fit is a gain alone.
pub const FLAT_SPREAD: f64 = 0.05;

/// The gain-and-offset fit replaces the gain alone only when it leaves at
/// most this share of the gain's residual over the cells (measured: on the pcb stack, steady light, a looser 0.5 let the strongly defocused first plane take gain 0.90 and offset +8.8, which made the white paper's blotches darker).
pub const OFFSET_GAIN: f64 = 0.25;

/// A plane's exposure against the reference: `ref ≈ gain·v + offset`, the
/// offset in 8-bit units (16-bit frames: ×257).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exposure {
    pub gain: f64,
    pub offset: f64,
}

impl Exposure {
    pub const IDENTITY: Exposure = Exposure {
        gain: 1.0,
        offset: 0.0,
    };

    /// Gains outside 0.5–2 or offsets beyond a quarter of the range are
    /// not flicker but frames that do not belong together.
    pub fn is_plausible(&self) -> bool {
        (0.5..=2.0).contains(&self.gain) && self.offset.abs() <= 64.0 && self.offset.is_finite()
    }
}

/// The cell means of the reference plane `t` and of `i` seen through `m`
/// (reduced pixels of `t` → reduced pixels of `i`), over the cells where
/// every sample of `i` falls inside it.
fn cell_means(t: &Gray, i: &Gray, m: &Transform) -> Vec<(f64, f64)> {
    let (w, h) = (t.width, t.height);
    let stride = (w.max(h) / 128).max(1);
    let mut out = Vec::with_capacity(CELLS * CELLS);
    for cy in 0..CELLS {
        for cx in 0..CELLS {
            let (x0, x1) = (cx * w / CELLS, (cx + 1) * w / CELLS);
            let (y0, y1) = (cy * h / CELLS, (cy + 1) * h / CELLS);
            let (mut st, mut si, mut n, mut outside) = (0.0, 0.0, 0usize, false);
            for y in (y0..y1).step_by(stride) {
                for x in (x0..x1).step_by(stride) {
                    let (u, v) = m.apply(x as f64, y as f64);
                    match i.sample(u, v) {
                        Some(iv) => {
                            st += t.at(x, y) as f64;
                            si += iv as f64;
                            n += 1;
                        }
                        None => outside = true,
                    }
                }
            }
            if n > 0 && !outside {
                out.push((st / n as f64, si / n as f64));
            }
        }
    }
    out
}

/// Fits `ref ≈ gain·frame + offset` to the cells' (ref, frame) means.
fn fit(cells: &[(f64, f64)]) -> Option<Exposure> {
    let n = cells.len() as f64;
    if cells.is_empty() {
        return None;
    }
    let (mt, mi) = (
        cells.iter().map(|c| c.0).sum::<f64>() / n,
        cells.iter().map(|c| c.1).sum::<f64>() / n,
    );
    if mi <= 1e-6 || mt <= 1e-6 {
        return None;
    }
    let var_i = cells.iter().map(|c| (c.1 - mi).powi(2)).sum::<f64>() / n;
    let cov = cells.iter().map(|c| (c.0 - mt) * (c.1 - mi)).sum::<f64>() / n;
    let gain_alone = Exposure {
        gain: mt / mi,
        offset: 0.0,
    };
    if cells.len() < 4 || var_i.sqrt() < FLAT_SPREAD * mi {
        return gain_alone.gain.is_finite().then_some(gain_alone);
    }
    let gain = cov / var_i;
    let line = Exposure {
        gain,
        offset: mt - gain * mi,
    };
    let rms = |e: &Exposure| {
        (cells
            .iter()
            .map(|c| (c.0 - e.gain * c.1 - e.offset).powi(2))
            .sum::<f64>()
            / n)
            .sqrt()
    };
    // Light that flickers scales the picture: the offset is kept only when
    // it explains the cells much better than a gain alone.
    let e = if rms(&line) < OFFSET_GAIN * rms(&gain_alone) {
        line
    } else {
        gain_alone
    };
    (e.gain.is_finite() && e.offset.is_finite()).then_some(e)
}

/// The map between reduced pixels (factor `f`) of the map `t` between
/// full-size ones: the inverse of [`Transform::unreduced`].
fn reduced(t: &Transform, f: usize) -> Transform {
    let f = f as f64;
    let o = (f - 1.0) / 2.0;
    let up = Transform {
        m: [[f, 0.0, o], [0.0, f, o]],
    };
    up.inverse().compose(t).compose(&up)
}

/// Every plane's exposure against the reference.
///
/// `planes[i]` is the reduced grey plane (factor `reduction`) of the i-th
/// frame in push order, `transforms[i]` its full-size transform to the
/// reference (reference pixel → frame pixel; the identity when the stack is
/// not warped) and `reference` the push index of the reference plane.
/// A plane whose fit fails or is not [`Exposure::is_plausible`] keeps its
/// brightness (identity) and is reported in the second value.
pub fn estimate(
    planes: &[Gray],
    transforms: &[Transform],
    reference: usize,
    reduction: usize,
) -> (Vec<Exposure>, Vec<usize>) {
    let mut failed = Vec::new();
    let out = (0..planes.len())
        .map(|i| {
            if i == reference {
                return Exposure::IDENTITY;
            }
            let m = reduced(&transforms[i], reduction);
            match fit(&cell_means(&planes[reference], &planes[i], &m)) {
                Some(e) if e.is_plausible() => e,
                _ => {
                    failed.push(i);
                    Exposure::IDENTITY
                }
            }
        })
        .collect();
    (out, failed)
}

/// `--align-exposure` for a whole stack: every plane's exposure against
/// the reference (`alignment`'s, else `reference` or N/2), on the reduced
/// planes `planes` (push order, factor `reduction`) seen through the
/// transforms the warp uses (`warped`; the identity otherwise). The
/// exposures are recorded in `alignment`, made here (every plane where it
/// is) when nothing was estimated. Returns the tables by plane k, and the
/// planes whose fit failed (they keep their brightness).
#[allow(clippy::too_many_arguments)]
pub fn match_stack(
    planes: &[Gray],
    alignment: &mut Option<super::Alignment>,
    warped: bool,
    plane_of: &dyn Fn(usize) -> usize,
    reference: Option<usize>,
    (width, height): (u32, u32),
    reduction: usize,
    format: PixelFormat,
) -> crate::Result<(Vec<ExposureLut>, Vec<usize>)> {
    let n = planes.len();
    let k_ref = match alignment {
        Some(a) => a.reference,
        None => reference.unwrap_or(n / 2),
    };
    let i_ref = (0..n)
        .find(|&i| plane_of(i) == k_ref)
        .ok_or(crate::Error::PlaneOutOfRange {
            plane: k_ref,
            planes: n,
        })?;
    let transforms: Vec<Transform> = (0..n)
        .map(|i| match alignment.as_ref().filter(|_| warped) {
            Some(a) => a.transform(plane_of(i)),
            None => Transform::IDENTITY,
        })
        .collect();
    let (found, failed) = estimate(planes, &transforms, i_ref, reduction);
    let mut by_plane = vec![Exposure::IDENTITY; n];
    for (i, e) in found.into_iter().enumerate() {
        by_plane[plane_of(i)] = e;
    }
    let a = alignment.get_or_insert_with(|| {
        let mut a = super::Alignment::still(width, height, n, plane_of);
        a.reference = k_ref;
        a.planes.iter_mut().for_each(|p| p.failure = None);
        a
    });
    a.set_exposures(&by_plane);
    let luts = by_plane
        .iter()
        .map(|e| ExposureLut::new(*e, format))
        .collect();
    Ok((luts, failed.into_iter().map(plane_of).collect()))
}

/// An exposure as a lookup table over a format's sample values.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExposureLut {
    format: PixelFormat,
    table: Vec<u16>,
}

impl ExposureLut {
    /// `v ↦ clamp(round(gain·v + offset))`, the offset scaled by 257 for
    /// 16-bit samples; ties round up.
    pub fn new(e: Exposure, format: PixelFormat) -> Self {
        let (max, scale) = match format {
            PixelFormat::Gray16 => (65535.0, 257.0),
            _ => (255.0, 1.0),
        };
        let table = (0..=max as u32)
            .map(|v| {
                (e.gain * v as f64 + e.offset * scale + 0.5)
                    .floor()
                    .clamp(0.0, max) as u16
            })
            .collect();
        ExposureLut { format, table }
    }

    /// Whether the table changes nothing (the frame can be used as it is).
    pub fn is_identity(&self) -> bool {
        self.table.iter().enumerate().all(|(v, &o)| v == o as usize)
    }

    /// Corrects `frame` in place; a frame of another format is left alone
    /// (the stack checks formats before this).
    pub fn apply(&self, frame: &mut Frame) {
        if frame.format() != self.format {
            return;
        }
        let t = &self.table;
        match frame.pixels_mut() {
            Pixels::Gray8(v) | Pixels::Rgb8(v) => {
                v.iter_mut().for_each(|p| *p = t[*p as usize] as u8)
            }
            Pixels::Gray16(v) => v.iter_mut().for_each(|p| *p = t[*p as usize]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::align::ecc::tests::texture;

    fn scaled(f: &Frame, e: Exposure) -> Frame {
        let mut g = f.clone();
        ExposureLut::new(e, f.format()).apply(&mut g);
        g
    }

    #[test]
    fn the_lut_rounds_and_clamps() {
        let lut = ExposureLut::new(
            Exposure {
                gain: 1.5,
                offset: -10.0,
            },
            PixelFormat::Gray8,
        );
        let mut f = Frame::gray8(4, 1, vec![0, 7, 100, 250]).unwrap();
        lut.apply(&mut f);
        // 0 → −10 → 0; 7 → 0.5 → 1 (ties up); 100 → 140; 250 → 365 → 255.
        assert_eq!(f.pixels(), &Pixels::Gray8(vec![0, 1, 140, 255]));
        let lut16 = ExposureLut::new(
            Exposure {
                gain: 1.0,
                offset: 1.0,
            },
            PixelFormat::Gray16,
        );
        let mut g = Frame::gray16(2, 1, vec![0, 65535]).unwrap();
        lut16.apply(&mut g);
        assert_eq!(g.pixels(), &Pixels::Gray16(vec![257, 65535]));
        assert!(ExposureLut::new(Exposure::IDENTITY, PixelFormat::Gray8).is_identity());
    }

    /// A known gain and offset on a textured frame shifted between the
    /// planes is found to within 2 grey levels.
    #[test]
    fn recovers_a_known_gain_and_offset() {
        // The texture with a brightness ramp across it, which tells the
        // offset from the gain.
        let t = texture(256, 192, 3);
        let Pixels::Gray8(v) = t.pixels() else {
            unreachable!()
        };
        let ramp = v
            .iter()
            .enumerate()
            .map(|(j, &p)| (20.0 + p as f64 * 0.5 + 0.25 * (j % 256) as f64) as u8)
            .collect();
        let t = Frame::gray8(256, 192, ramp).unwrap();
        let m = Transform::translation(6.0, -3.0);
        // frame(m·x) = ref(x).
        let moved = crate::align::warp::warp(&t, &m.inverse(), 256, 192).unwrap();
        let truth = Exposure {
            gain: 0.8,
            offset: 12.0,
        };
        // The frame is `ref = gain·frame + offset` ⇒ frame = (ref − offset)/gain.
        let frame = scaled(
            &moved,
            Exposure {
                gain: 1.0 / truth.gain,
                offset: -truth.offset / truth.gain,
            },
        );
        let planes = [Gray::reduced(&t, 1), Gray::reduced(&frame, 1)];
        let (e, failed) = estimate(&planes, &[Transform::IDENTITY, m], 0, 1);
        assert!(failed.is_empty());
        assert_eq!(e[0], Exposure::IDENTITY);
        // Brightness at the same scene point: ref(x) vs gain·frame(x) + offset.
        for v in [60.0, 128.0, 200.0] {
            let want = v;
            let got = e[1].gain * (v - truth.offset) / truth.gain + e[1].offset;
            assert!((got - want).abs() < 2.0, "{v}: {got} ({:?})", e[1]);
        }
    }

    #[test]
    fn a_flat_field_gets_a_gain_alone_and_a_blank_plane_fails() {
        let t = Frame::gray8(64, 64, vec![100; 64 * 64]).unwrap();
        let f = Frame::gray8(64, 64, vec![125; 64 * 64]).unwrap();
        let z = Frame::gray8(64, 64, vec![0; 64 * 64]).unwrap();
        let planes = [
            Gray::reduced(&t, 1),
            Gray::reduced(&f, 1),
            Gray::reduced(&z, 1),
        ];
        let (e, failed) = estimate(&planes, &[Transform::IDENTITY; 3], 0, 1);
        assert!((e[1].gain - 0.8).abs() < 1e-9 && e[1].offset == 0.0);
        assert_eq!(failed, vec![2]);
        assert_eq!(e[2], Exposure::IDENTITY);
    }
}
