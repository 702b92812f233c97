//! Fusion: how the AIF is made from the planes.
//!
//! - [`Fusion::Select`] is paper A's selection (paper B Eq. 2–3): each pixel
//!   takes the frame of its maximal IQM, k*. It is what the stacker produces
//!   while the frames stream, bit-exact between CPU and GPU.
//! - [`Fusion::Depth`] is a depth-guided blend, a second pass over the planes
//!   after the depth is regularised (src/depth/mod.rs): each pixel takes the
//!   two planes around its regularised depth `t = D̃/d` (d the plane spacing),
//!   `AIF = (1 − f)·I_⌊t⌋ + f·I_⌊t⌋+1` with `f = t − ⌊t⌋` in 1/256 steps. Where
//!   the argmax picked a plane by noise or by a near object's blur (a halo),
//!   the regularised depth brings the pixel back to the plane its
//!   neighbourhood is sharp in; between two planes it interpolates instead of
//!   snapping. The blend is integer arithmetic, so it is deterministic.
//!
//! The second pass needs the planes again: [`DepthGuidedFusion`] takes them
//! one at a time in any order (memory flat in N: a plane list per pixel of
//! two entries), so a caller decodes its files again or reuses frames it
//! kept. docs/design.md places it in the data flow.

use crate::error::{Error, Result};
use crate::frame::{Frame, FrameView, PixelFormat, PixelSlice, Pixels};
use crate::stack::StackResult;

/// `--fusion`: how the AIF is made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Fusion {
    /// Paper A's per-pixel selection of the sharpest plane, as streamed.
    Select,
    /// The two planes around the regularised depth, blended (a second pass).
    #[default]
    Depth,
}

/// Weights are in 1/256.
const ONE: u32 = 256;

/// The depth-guided blend of [`Fusion::Depth`]: built from the sweep's result
/// and a depth map, fed every plane once, finished into the AIF.
#[derive(Debug)]
pub struct DepthGuidedFusion {
    width: u32,
    height: u32,
    format: PixelFormat,
    planes: usize,
    /// `entries[starts[k]..starts[k + 1]]`: the pixels plane k contributes to.
    starts: Vec<u32>,
    entries: Vec<Entry>,
    /// Σ weight·value per pixel and channel.
    acc: Vec<u32>,
    /// Σ weight per pixel: 256 once both of its planes were pushed.
    got: Vec<u16>,
    pushed: Vec<bool>,
    /// The select AIF, for pixels whose planes never came.
    fallback: Frame,
}

#[derive(Debug, Clone, Copy)]
struct Entry {
    pixel: u32,
    weight: u16,
}

impl DepthGuidedFusion {
    /// Plans the blend: the two planes and weights of every pixel from
    /// `depth_um` (µm above plane 0, as [`StackResult::depth_um`]).
    pub fn new(result: &StackResult, depth_um: &[f32]) -> Result<Self> {
        let n = result.width as usize * result.height as usize;
        if depth_um.len() != n {
            return Err(Error::BufferLength {
                want: n,
                got: depth_um.len(),
            });
        }
        let planes = result.planes as usize;
        if planes == 0 {
            return Err(Error::InvalidParameter(
                "fusion: the sweep has no planes".into(),
            ));
        }
        let plane_um = result.swing_um / planes as f32;
        let last = (planes - 1) as f32;
        // Each pixel's lower plane and the upper plane's weight.
        let split = |i: usize| -> (usize, u32) {
            let d = depth_um[i];
            let t = if d.is_finite() && plane_um > 0.0 {
                (d / plane_um).clamp(0.0, last)
            } else {
                result.index.get(i).map_or(0.0, |&k| (k as f32).min(last))
            };
            let k0 = t.floor() as usize;
            let upper = ((t - k0 as f32) * ONE as f32).round() as u32;
            if k0 + 1 >= planes {
                (k0.min(planes - 1), 0)
            } else {
                (k0, upper)
            }
        };
        let splits: Vec<(usize, u32)> = (0..n).map(split).collect();
        // Counting sort of (pixel, weight) by plane.
        let mut counts = vec![0u32; planes + 1];
        for &(k0, upper) in &splits {
            if upper < ONE {
                counts[k0 + 1] += 1;
            }
            if upper > 0 {
                counts[k0 + 2] += 1;
            }
        }
        for k in 0..planes {
            counts[k + 1] += counts[k];
        }
        let starts = counts.clone();
        let mut fill = counts;
        let mut entries = vec![
            Entry {
                pixel: 0,
                weight: 0
            };
            starts[planes] as usize
        ];
        for (i, &(k0, upper)) in splits.iter().enumerate() {
            for (k, weight) in [(k0, ONE - upper), (k0 + 1, upper)] {
                if weight > 0 {
                    entries[fill[k] as usize] = Entry {
                        pixel: i as u32,
                        weight: weight as u16,
                    };
                    fill[k] += 1;
                }
            }
        }
        let format = result.aif.format();
        Ok(DepthGuidedFusion {
            width: result.width,
            height: result.height,
            format,
            planes,
            starts,
            entries,
            acc: vec![0; n * format.channels()],
            got: vec![0; n],
            pushed: vec![false; planes],
            fallback: result.aif.clone(),
        })
    }

    /// Adds plane `plane`'s share to the pixels that blend it.
    pub fn push<'a>(&mut self, frame: impl Into<FrameView<'a>>, plane: usize) -> Result<()> {
        let frame = frame.into();
        if (frame.width(), frame.height()) != (self.width, self.height) {
            return Err(Error::SizeMismatch {
                want_w: self.width,
                want_h: self.height,
                got_w: frame.width(),
                got_h: frame.height(),
            });
        }
        if frame.format() != self.format {
            return Err(Error::InvalidParameter(format!(
                "fusion: plane {plane} is {:?}, the sweep {:?}",
                frame.format(),
                self.format
            )));
        }
        if plane >= self.planes {
            return Err(Error::InvalidParameter(format!(
                "fusion: plane {plane} of a {}-plane sweep",
                self.planes
            )));
        }
        if std::mem::replace(&mut self.pushed[plane], true) {
            return Err(Error::InvalidParameter(format!(
                "fusion: plane {plane} pushed twice"
            )));
        }
        let list = &self.entries[self.starts[plane] as usize..self.starts[plane + 1] as usize];
        let (acc, got) = (&mut self.acc, &mut self.got);
        let mut add = |e: &Entry, values: &[u32]| {
            let c = values.len();
            for (j, &v) in values.iter().enumerate() {
                acc[e.pixel as usize * c + j] += v * e.weight as u32;
            }
            got[e.pixel as usize] += e.weight;
        };
        match frame.pixels() {
            PixelSlice::Gray8(p) => list
                .iter()
                .for_each(|e| add(e, &[p[e.pixel as usize] as u32])),
            PixelSlice::Gray16(p) => list
                .iter()
                .for_each(|e| add(e, &[p[e.pixel as usize] as u32])),
            PixelSlice::Rgb8(p) => list.iter().for_each(|e| {
                let i = 3 * e.pixel as usize;
                add(e, &[p[i] as u32, p[i + 1] as u32, p[i + 2] as u32])
            }),
        }
        Ok(())
    }

    /// The blended AIF. Pixels one of whose planes was not pushed keep the
    /// select AIF.
    pub fn finish(self) -> Result<Frame> {
        let c = self.format.channels();
        let blend = |i: usize, j: usize| -> Option<u32> {
            (self.got[i] as u32 == ONE).then(|| (self.acc[i * c + j] + ONE / 2) / ONE)
        };
        let pixels = match self.fallback.into_pixels() {
            Pixels::Gray8(mut p) => {
                p.iter_mut().enumerate().for_each(|(i, v)| {
                    *v = blend(i, 0).map_or(*v, |b| b as u8);
                });
                Pixels::Gray8(p)
            }
            Pixels::Gray16(mut p) => {
                p.iter_mut().enumerate().for_each(|(i, v)| {
                    *v = blend(i, 0).map_or(*v, |b| b as u16);
                });
                Pixels::Gray16(p)
            }
            Pixels::Rgb8(mut p) => {
                p.iter_mut().enumerate().for_each(|(k, v)| {
                    *v = blend(k / 3, k % 3).map_or(*v, |b| b as u8);
                });
                Pixels::Rgb8(p)
            }
        };
        Frame::new(self.width, self.height, pixels)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::rng::Rng;

    fn result(w: u32, h: u32, planes: u32, aif: Frame) -> StackResult {
        let n = (w * h) as usize;
        StackResult {
            width: w,
            height: h,
            planes,
            swing_um: planes as f32 * 2.0,
            planes_pushed: planes,
            aif,
            index: vec![0; n],
            height_map: vec![0; n],
            peak: vec![0; n],
            depth_um: vec![0.0; n],
            confidence: vec![0.0; n],
            depth_regularized_um: Vec::new(),
            trusted: Vec::new(),
        }
    }

    /// The blend, one pixel at a time in floating point, rounded.
    fn reference(frames: &[Frame], depth_um: &[f32], plane_um: f32) -> Vec<u32> {
        let c = frames[0].format().channels();
        let value = |f: &Frame, k: usize| -> f64 {
            match f.pixels() {
                Pixels::Gray8(p) | Pixels::Rgb8(p) => p[k] as f64,
                Pixels::Gray16(p) => p[k] as f64,
            }
        };
        let last = frames.len() - 1;
        (0..depth_um.len() * c)
            .map(|k| {
                let t = (depth_um[k / c] / plane_um).clamp(0.0, last as f32);
                let k0 = t.floor() as usize;
                let f = ((t - k0 as f32) * 256.0).round() as f64 / 256.0;
                let hi = if k0 < last {
                    value(&frames[k0 + 1], k)
                } else {
                    0.0
                };
                let f = if k0 < last { f } else { 0.0 };
                ((1.0 - f) * value(&frames[k0], k) + f * hi + 1e-9).round() as u32
            })
            .collect()
    }

    #[test]
    fn blend_equals_the_floating_point_reference_in_any_push_order() {
        let mut rng = Rng::new(3);
        for format in [PixelFormat::Gray8, PixelFormat::Gray16, PixelFormat::Rgb8] {
            let (w, h, planes) = (13u32, 7u32, 5usize);
            let n = (w * h) as usize;
            let frames: Vec<Frame> = (0..planes)
                .map(|_| {
                    let len = n * format.channels();
                    match format {
                        PixelFormat::Gray16 => Frame::gray16(
                            w,
                            h,
                            (0..len).map(|_| (rng.next_u64() % 65536) as u16).collect(),
                        ),
                        _ => Frame::new(
                            w,
                            h,
                            if format == PixelFormat::Rgb8 {
                                Pixels::Rgb8(
                                    (0..len).map(|_| (rng.next_u64() % 256) as u8).collect(),
                                )
                            } else {
                                Pixels::Gray8(
                                    (0..len).map(|_| (rng.next_u64() % 256) as u8).collect(),
                                )
                            },
                        ),
                    }
                    .unwrap()
                })
                .collect();
            let r = result(w, h, planes as u32, frames[0].clone());
            let depth: Vec<f32> = (0..n).map(|_| rng.range(-1.0, 12.0) as f32).collect();
            let mut fusion = DepthGuidedFusion::new(&r, &depth).unwrap();
            for k in [3, 0, 4, 1, 2] {
                fusion.push(&frames[k], k).unwrap();
            }
            let got = fusion.finish().unwrap();
            let want = reference(&frames, &depth, 2.0);
            let got: Vec<u32> = match got.pixels() {
                Pixels::Gray8(p) | Pixels::Rgb8(p) => p.iter().map(|&v| v as u32).collect(),
                Pixels::Gray16(p) => p.iter().map(|&v| v as u32).collect(),
            };
            assert_eq!(got, want, "{format:?}");
        }
    }

    #[test]
    fn memory_is_two_entries_a_pixel_whatever_the_number_of_planes() {
        let (w, h) = (16u32, 9u32);
        let n = (w * h) as usize;
        for planes in [2u32, 30, 300] {
            let r = result(w, h, planes, Frame::gray8(w, h, vec![0; n]).unwrap());
            let depth: Vec<f32> = (0..n).map(|i| (i % 97) as f32 * 0.37).collect();
            let fusion = DepthGuidedFusion::new(&r, &depth).unwrap();
            assert!(fusion.entries.len() <= 2 * n, "{planes} planes");
            assert_eq!(fusion.acc.len(), n);
            assert_eq!(fusion.starts.len(), planes as usize + 1);
        }
    }

    #[test]
    fn missing_planes_keep_the_select_aif_and_bad_pushes_are_errors() {
        let (w, h) = (4u32, 3u32);
        let aif = Frame::gray8(w, h, vec![7; 12]).unwrap();
        let r = result(w, h, 3, aif);
        let depth = vec![3.0f32; 12]; // t = 1.5: planes 1 and 2
        let mut fusion = DepthGuidedFusion::new(&r, &depth).unwrap();
        fusion
            .push(&Frame::gray8(w, h, vec![100; 12]).unwrap(), 1)
            .unwrap();
        assert!(fusion
            .push(&Frame::gray8(w, h, vec![0; 12]).unwrap(), 1)
            .is_err());
        assert!(fusion
            .push(&Frame::gray8(w, h, vec![0; 12]).unwrap(), 3)
            .is_err());
        assert!(fusion
            .push(&Frame::gray8(5, h, vec![0; 15]).unwrap(), 2)
            .is_err());
        assert!(fusion
            .push(&Frame::gray16(w, h, vec![0; 12]).unwrap(), 2)
            .is_err());
        let partial = fusion.finish().unwrap();
        assert_eq!(partial.pixels(), &Pixels::Gray8(vec![7; 12]));
        assert!(DepthGuidedFusion::new(&r, &depth[..5]).is_err());
    }
}
