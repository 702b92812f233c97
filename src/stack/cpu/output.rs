//! The per-pixel outputs of a sweep and the AIF pixel types.

#![allow(clippy::needless_range_loop)]

use crate::frame::Pixels;

/// Per-pixel outputs of a sweep.
#[derive(Default)]
pub(super) struct Outputs<P> {
    pub(super) index: Vec<u16>,
    pub(super) height: Vec<u8>,
    pub(super) peak: Vec<u32>,
    pub(super) depth: Vec<f32>,
    pub(super) confidence: Vec<f32>,
    pub(super) aif: Vec<P>,
}

/// Mutable views of a run of [`Outputs`] pixels.
pub(super) struct OutputsMut<'a, P> {
    pub(super) index: &'a mut [u16],
    pub(super) height: &'a mut [u8],
    pub(super) peak: &'a mut [u32],
    pub(super) depth: &'a mut [f32],
    pub(super) confidence: &'a mut [f32],
    pub(super) aif: &'a mut [P],
}

impl<P: Pix> Outputs<P> {
    /// Sizes every output for `n` pixels. A new buffer comes zeroed from the
    /// allocator (fresh pages, not yet touched): the bands' finalisation
    /// then takes its page faults in parallel, rather than this thread
    /// zeroing 16 bytes a pixel alone (1 ms at 512²).
    pub(super) fn resize(&mut self, n: usize) {
        use crate::buf::resize_zeroed;
        resize_zeroed(&mut self.index, n, 0);
        resize_zeroed(&mut self.height, n, 0);
        resize_zeroed(&mut self.peak, n, 0);
        resize_zeroed(&mut self.depth, n, 0.0);
        resize_zeroed(&mut self.confidence, n, 0.0);
        resize_zeroed(&mut self.aif, n, P::default());
    }
    pub(super) fn split(&mut self) -> OutputsMut<'_, P> {
        OutputsMut {
            index: &mut self.index,
            height: &mut self.height,
            peak: &mut self.peak,
            depth: &mut self.depth,
            confidence: &mut self.confidence,
            aif: &mut self.aif,
        }
    }
}

impl<P> OutputsMut<'_, P> {
    pub(super) fn split_at(self, m: usize) -> (Self, Self) {
        let (a0, a1) = self.index.split_at_mut(m);
        let (b0, b1) = self.height.split_at_mut(m);
        let (c0, c1) = self.peak.split_at_mut(m);
        let (d0, d1) = self.depth.split_at_mut(m);
        let (e0, e1) = self.confidence.split_at_mut(m);
        let (f0, f1) = self.aif.split_at_mut(m);
        (
            OutputsMut {
                index: a0,
                height: b0,
                peak: c0,
                depth: d0,
                confidence: e0,
                aif: f0,
            },
            OutputsMut {
                index: a1,
                height: b1,
                peak: c1,
                depth: d1,
                confidence: e1,
                aif: f1,
            },
        )
    }
}

/// A pixel of the AIF store: u8, u16, or packed RGB in a u32.
pub(super) trait Pix: bytemuck::Pod + Default + Send + Sync {
    /// `if mask != 0 { new } else { old }`, written as bit operations so that
    /// the loop vectorises; `mask` is all ones or all zeros.
    fn blend(mask: u32, new: Self, old: Self) -> Self;
    fn from_u32(v: u32) -> Self;
    /// Takes a reusable buffer out of an earlier AIF, if it has this layout.
    fn take(pixels: &mut Pixels) -> Vec<Self>;
    fn into_pixels(v: Vec<Self>) -> Pixels;
}

/// The grey AIF stores: the pixel type and its [`Pixels`] variant.
macro_rules! grey_pix {
    ($t:ty, $variant:ident) => {
        impl Pix for $t {
            #[inline(always)]
            fn blend(mask: u32, new: Self, old: Self) -> Self {
                let m = mask as $t;
                (new & m) | (old & !m)
            }
            #[inline(always)]
            fn from_u32(v: u32) -> Self {
                v as $t
            }
            fn take(pixels: &mut Pixels) -> Vec<Self> {
                match pixels {
                    Pixels::$variant(v) => std::mem::take(v),
                    _ => Vec::new(),
                }
            }
            fn into_pixels(v: Vec<Self>) -> Pixels {
                Pixels::$variant(v)
            }
        }
    };
}
grey_pix!(u8, Gray8);
grey_pix!(u16, Gray16);

impl Pix for u32 {
    #[inline(always)]
    fn blend(mask: u32, new: Self, old: Self) -> Self {
        (new & mask) | (old & !mask)
    }
    #[inline(always)]
    fn from_u32(v: u32) -> Self {
        v
    }
    fn take(_: &mut Pixels) -> Vec<Self> {
        Vec::new()
    }
    fn into_pixels(v: Vec<Self>) -> Pixels {
        Pixels::Rgb8(
            v.iter()
                .flat_map(|&p| [p as u8, (p >> 8) as u8, (p >> 16) as u8])
                .collect(),
        )
    }
}
