//! The slow, obviously correct stacker: every IQM map by
//! [`crate::focus::iqm_reference`], the whole stack held, the selection written
//! as the definition reads. Tests compare both backends against it.

use super::{finalize_pixel, StackConfig, StackResult};
use crate::error::{Error, Result};
use crate::focus::measure_reference;
use crate::frame::{Frame, FrameView, PixelSlice, Pixels};

/// Stacks `frames[k]` = the frame at plane k, all N planes present.
pub fn stack_reference(config: &StackConfig, frames: &[FrameView<'_>]) -> Result<StackResult> {
    stack_reference_covered(config, frames, &|_, _, _| true)
}

/// [`stack_reference`] where plane k's focus value at (x, y) counts as 0
/// unless `covered(k, x, y)`: what [`super::Stacker::push_warped`] does
/// outside a warped frame's cover.
pub fn stack_reference_covered(
    config: &StackConfig,
    frames: &[FrameView<'_>],
    covered: &dyn Fn(usize, u32, u32) -> bool,
) -> Result<StackResult> {
    config.validate()?;
    if frames.len() != config.planes {
        return Err(Error::InvalidParameter(format!(
            "reference stacker needs all {} planes, got {}",
            config.planes,
            frames.len()
        )));
    }
    for f in frames {
        if f.width() != config.width || f.height() != config.height {
            return Err(Error::SizeMismatch {
                want_w: config.width,
                want_h: config.height,
                got_w: f.width(),
                got_h: f.height(),
            });
        }
        if f.format() != config.format {
            return Err(Error::FormatMismatch {
                want: config.format,
                got: f.format(),
            });
        }
    }
    let (w, h) = (config.width, config.height);
    let maps: Vec<Vec<u32>> = frames
        .iter()
        .enumerate()
        .map(|(k, f)| {
            (0..h)
                .flat_map(|y| (0..w).map(move |x| (x, y)))
                .map(|(x, y)| {
                    if covered(k, x, y) {
                        measure_reference(f, config.measure, &config.focus, x, y)
                    } else {
                        0
                    }
                })
                .collect()
        })
        .collect();
    let n = config.pixels();
    let p = config.sweep_params();
    let mut index = vec![0u16; n];
    let mut height_map = vec![0u8; n];
    let mut peak = vec![0u32; n];
    let mut depth_um = vec![0f32; n];
    let mut confidence = vec![0f32; n];
    for i in 0..n {
        // k* = the lowest plane whose IQM equals the maximum.
        let max = maps.iter().map(|m| m[i]).max().unwrap_or(0);
        let k = maps.iter().position(|m| m[i] == max).unwrap_or(0);
        let left = if k > 0 {
            maps[k - 1][i]
        } else {
            super::UNKNOWN
        };
        let right = if k + 1 < maps.len() {
            maps[k + 1][i]
        } else {
            super::UNKNOWN
        };
        let sum: u64 = maps.iter().map(|m| m[i] as u64).sum();
        let f = finalize_pixel(
            &p,
            k as u32,
            max,
            left,
            right,
            sum as u32,
            (sum >> 32) as u32,
        );
        index[i] = k as u16;
        height_map[i] = f.height;
        peak[i] = max;
        depth_um[i] = f.depth_um;
        confidence[i] = f.confidence;
    }
    let pick = |i: usize| index[i] as usize;
    let pixels = match frames[0].pixels() {
        PixelSlice::Gray8(_) => Pixels::Gray8(
            (0..n)
                .map(|i| match frames[pick(i)].pixels() {
                    PixelSlice::Gray8(s) => s[i],
                    _ => unreachable!("formats checked by the caller"),
                })
                .collect(),
        ),
        PixelSlice::Gray16(_) => Pixels::Gray16(
            (0..n)
                .map(|i| match frames[pick(i)].pixels() {
                    PixelSlice::Gray16(s) => s[i],
                    _ => unreachable!("formats checked by the caller"),
                })
                .collect(),
        ),
        PixelSlice::Rgb8(_) => Pixels::Rgb8(
            (0..n)
                .flat_map(|i| match frames[pick(i)].pixels() {
                    PixelSlice::Rgb8(s) => [s[3 * i], s[3 * i + 1], s[3 * i + 2]],
                    _ => unreachable!("formats checked by the caller"),
                })
                .collect(),
        ),
    };
    Ok(StackResult {
        width: config.width,
        height: config.height,
        planes: config.planes as u32,
        swing_um: config.swing_um,
        planes_pushed: config.planes as u32,
        aif: Frame::new(config.width, config.height, pixels)?,
        index,
        height_map,
        peak,
        depth_um,
        confidence,
        depth_regularized_um: Vec::new(),
        trusted: Vec::new(),
    })
}
