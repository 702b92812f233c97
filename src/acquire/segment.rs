//! z binning and sweep segmentation: from the focus drive's z readback to
//! (sweep, plane) pairs, with no pixel data involved.
//!
//! Paper B §2.1: the piezo moves the objective cyclically up and down over
//! SWING µm while the camera takes frames at 1000 fps; N = 30·FRAME planes lie
//! `d = SWING/N` apart (Eq. 2). Here plane k covers the z interval
//! `[z0 + k·d, z0 + (k+1)·d)`; set `z0 = −d/2` when the drive reports the
//! plane *centres* `k·d` (as the simulator does).
//!
//! A sweep ends
//! - when all N planes are filled ([`SweepEnd::Complete`]),
//! - when the frame lands on the end plane in the direction of travel (plane
//!   N−1 going up, plane 0 going down: [`SweepEnd::EndPlane`]), even if a
//!   plane in between was skipped,
//! - when z reverses direction by more than the hysteresis
//!   ([`SweepEnd::Reversal`]; the reversing frame starts the next sweep),
//! - when z leaves the range ([`SweepEnd::LeftRange`]),
//! - or when the caller says so ([`SweepEnd::Forced`], [`SweepEnd::Closed`]).
//!
//! The first two end a sweep on its last frame, so the result does not wait
//! for the next one. The direction of a sweep is known once z has moved more
//! than the hysteresis from the sweep's first frame; until then neither the
//! end-plane rule nor the reversal rule applies. The hysteresis (default d/2)
//! keeps jitter of the z readback (lens vibration, §2.1 and §5.2) from
//! looking like a reversal.
//!
//! Segmentation is a pure function of the z sequence: the same z tags always
//! give the same sweeps, whatever the load on the worker.

use serde::Serialize;

use super::policy::{Duplicates, OutOfRange};
use crate::error::{Error, Result};

/// The N planes of a SWING: plane k covers `[z0 + k·d, z0 + (k+1)·d)`,
/// `d = SWING/N` (paper B Eq. 2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZBins {
    /// z of the lower edge of plane 0, µm.
    pub z0_um: f32,
    /// SWING, µm.
    pub swing_um: f32,
    /// N.
    pub planes: usize,
}

impl ZBins {
    pub fn new(z0_um: f32, swing_um: f32, planes: usize) -> Result<Self> {
        if planes == 0 {
            return Err(Error::EmptyStack);
        }
        if !(swing_um.is_finite() && swing_um > 0.0) {
            return Err(Error::InvalidParameter(format!(
                "SWING must be a positive number of µm, got {swing_um}"
            )));
        }
        if !z0_um.is_finite() {
            return Err(Error::InvalidParameter(format!(
                "z0 must be a finite number of µm, got {z0_um}"
            )));
        }
        Ok(ZBins {
            z0_um,
            swing_um,
            planes,
        })
    }

    /// d = SWING/N, µm.
    pub fn plane_um(&self) -> f32 {
        self.swing_um / self.planes as f32
    }

    /// The plane z falls in, or `None` outside `[z0, z0 + SWING)` (and for
    /// NaN or infinite z).
    pub fn plane_of(&self, z_um: f32) -> Option<usize> {
        let t = (z_um as f64 - self.z0_um as f64) * self.planes as f64 / self.swing_um as f64;
        if t.is_finite() && t >= 0.0 && t < self.planes as f64 {
            Some((t.floor() as usize).min(self.planes - 1))
        } else {
            None
        }
    }

    /// The nearest plane to z (0 below the range, N−1 above); `None` for
    /// NaN or infinite z.
    pub fn clamped_plane_of(&self, z_um: f32) -> Option<usize> {
        if !z_um.is_finite() {
            return None;
        }
        Some(self.plane_of(z_um).unwrap_or(if z_um < self.z0_um {
            0
        } else {
            self.planes - 1
        }))
    }

    /// z of the centre of plane k, µm.
    pub fn centre_um(&self, plane: usize) -> f32 {
        self.z0_um + (plane as f32 + 0.5) * self.plane_um()
    }
}

/// Which way the focus travels during a sweep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SweepDirection {
    /// Not known yet (z has not moved more than the hysteresis).
    Unknown,
    /// z rising.
    Up,
    /// z falling.
    Down,
}

/// Why a sweep ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SweepEnd {
    /// All N planes were filled.
    Complete,
    /// The end plane in the direction of travel was reached.
    EndPlane,
    /// z turned back by more than the hysteresis; detected on the next
    /// sweep's first frame.
    Reversal,
    /// z left the range (detected on the first frame outside it).
    LeftRange,
    /// [`Segmenter::end_sweep`] (or `Pipeline::end_sweep`) was called.
    Forced,
    /// The pipeline was closed with the sweep in progress.
    Closed,
}

/// Why a frame was not stacked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Skip {
    /// z outside the range (and [`OutOfRange::Drop`]), or not finite.
    OutOfRange,
    /// Its plane was already filled in this sweep and the policy keeps the
    /// earlier frame.
    Duplicate,
}

/// What to do with one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    /// Stack the frame at `plane` of sweep `sweep`. `replaces` marks a frame
    /// on the same plane as the previous one stacked ([`Duplicates::KeepSharper`]):
    /// the sharper of the two is kept.
    Stack {
        sweep: u64,
        plane: usize,
        replaces: bool,
    },
    Skip(Skip),
}

/// A sweep that ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ended {
    pub sweep: u64,
    pub end: SweepEnd,
    pub direction: SweepDirection,
}

/// The segmenter's verdict on one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Step {
    /// A sweep that ended before this frame (reversal, z left the range).
    pub ended_before: Option<Ended>,
    pub action: Action,
    /// This frame is the last of its sweep (complete, end plane reached).
    pub ends_after: Option<Ended>,
}

/// The sweep being segmented.
#[derive(Debug, Clone, Copy)]
struct Current {
    id: u64,
    direction: SweepDirection,
    min_z: f32,
    max_z: f32,
    filled: usize,
    last_plane: usize,
}

impl Current {
    fn ended(&self, end: SweepEnd) -> Ended {
        Ended {
            sweep: self.id,
            end,
            direction: self.direction,
        }
    }
}

/// Turns z tags into sweeps and planes (see the module docs). O(1) per frame;
/// allocates only in [`Segmenter::new`].
#[derive(Debug, Clone)]
pub struct Segmenter {
    bins: ZBins,
    hysteresis_um: f32,
    duplicates: Duplicates,
    out_of_range: OutOfRange,
    /// `filled[k] == id + 1` when plane k is filled in sweep `id`.
    filled: Vec<u64>,
    current: Option<Current>,
    next_id: u64,
}

impl Segmenter {
    /// `hysteresis_um`: how far z must move back before a reversal counts;
    /// `None` for d/2.
    pub fn new(
        bins: ZBins,
        hysteresis_um: Option<f32>,
        duplicates: Duplicates,
        out_of_range: OutOfRange,
    ) -> Result<Self> {
        let hysteresis_um = hysteresis_um.unwrap_or(bins.plane_um() / 2.0);
        if !(hysteresis_um.is_finite() && hysteresis_um >= 0.0) {
            return Err(Error::InvalidParameter(format!(
                "hysteresis must be a non-negative number of µm, got {hysteresis_um}"
            )));
        }
        Ok(Segmenter {
            bins,
            hysteresis_um,
            duplicates,
            out_of_range,
            filled: vec![0; bins.planes],
            current: None,
            next_id: 0,
        })
    }

    pub fn bins(&self) -> &ZBins {
        &self.bins
    }

    pub fn hysteresis_um(&self) -> f32 {
        self.hysteresis_um
    }

    /// The sweep in progress, if any.
    pub fn current_sweep(&self) -> Option<u64> {
        self.current.map(|c| c.id)
    }

    /// Direction of the sweep in progress.
    pub fn direction(&self) -> SweepDirection {
        self.current
            .map_or(SweepDirection::Unknown, |c| c.direction)
    }

    /// Ends the sweep in progress, if any ([`SweepEnd::Forced`]).
    pub fn end_sweep(&mut self) -> Option<Ended> {
        self.current.take().map(|c| c.ended(SweepEnd::Forced))
    }

    fn start(&mut self, z: f32, direction: SweepDirection) -> Current {
        let c = Current {
            id: self.next_id,
            direction,
            min_z: z,
            max_z: z,
            filled: 0,
            last_plane: usize::MAX,
        };
        self.next_id += 1;
        c
    }

    /// Classifies the frame taken at focal z (µm).
    pub fn step(&mut self, z_um: f32) -> Step {
        let plane = match self.out_of_range {
            OutOfRange::Drop => self.bins.plane_of(z_um),
            OutOfRange::Clamp => self.bins.clamped_plane_of(z_um),
        };
        let Some(plane) = plane else {
            return Step {
                ended_before: self.current.take().map(|c| c.ended(SweepEnd::LeftRange)),
                action: Action::Skip(Skip::OutOfRange),
                ends_after: None,
            };
        };
        let h = self.hysteresis_um;
        let mut ended_before = None;
        let mut cur = match self.current.take() {
            None => self.start(z_um, SweepDirection::Unknown),
            Some(mut c) => {
                match c.direction {
                    SweepDirection::Unknown => {
                        if z_um > c.min_z + h {
                            c.direction = SweepDirection::Up;
                        } else if z_um < c.max_z - h {
                            c.direction = SweepDirection::Down;
                        }
                    }
                    SweepDirection::Up if z_um < c.max_z - h => {
                        ended_before = Some(c.ended(SweepEnd::Reversal));
                    }
                    SweepDirection::Down if z_um > c.min_z + h => {
                        ended_before = Some(c.ended(SweepEnd::Reversal));
                    }
                    _ => {}
                }
                if ended_before.is_some() {
                    let reversed = match c.direction {
                        SweepDirection::Up => SweepDirection::Down,
                        _ => SweepDirection::Up,
                    };
                    self.start(z_um, reversed)
                } else {
                    c.min_z = c.min_z.min(z_um);
                    c.max_z = c.max_z.max(z_um);
                    c
                }
            }
        };
        let mark = cur.id + 1;
        if self.filled[plane] == mark {
            let replaces = plane == cur.last_plane && self.duplicates == Duplicates::KeepSharper;
            self.current = Some(cur);
            let action = if replaces {
                Action::Stack {
                    sweep: cur.id,
                    plane,
                    replaces: true,
                }
            } else {
                Action::Skip(Skip::Duplicate)
            };
            return Step {
                ended_before,
                action,
                ends_after: None,
            };
        }
        self.filled[plane] = mark;
        cur.filled += 1;
        cur.last_plane = plane;
        let end_plane = match cur.direction {
            SweepDirection::Up => plane + 1 == self.bins.planes,
            SweepDirection::Down => plane == 0,
            SweepDirection::Unknown => false,
        };
        let ends_after = if cur.filled == self.bins.planes {
            Some(cur.ended(SweepEnd::Complete))
        } else if end_plane {
            Some(cur.ended(SweepEnd::EndPlane))
        } else {
            None
        };
        if ends_after.is_none() {
            self.current = Some(cur);
        }
        Step {
            ended_before,
            action: Action::Stack {
                sweep: cur.id,
                plane,
                replaces: false,
            },
            ends_after,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seg(planes: usize) -> Segmenter {
        let bins = ZBins::new(-0.5, planes as f32, planes).unwrap();
        Segmenter::new(bins, None, Duplicates::KeepSharper, OutOfRange::Drop).unwrap()
    }

    #[test]
    fn bins_follow_the_half_open_intervals() {
        let b = ZBins::new(0.0, 80.0, 60).unwrap();
        let d = b.plane_um();
        assert_eq!(b.plane_of(0.0), Some(0));
        assert_eq!(b.plane_of(d * 0.999), Some(0));
        assert_eq!(b.plane_of(d * 1.001), Some(1));
        assert_eq!(b.plane_of(79.99), Some(59));
        assert_eq!(b.plane_of(80.0), None);
        assert_eq!(b.plane_of(-0.01), None);
        assert_eq!(b.plane_of(f32::NAN), None);
        assert_eq!(b.clamped_plane_of(-5.0), Some(0));
        assert_eq!(b.clamped_plane_of(500.0), Some(59));
        assert_eq!(b.clamped_plane_of(f32::INFINITY), None);
    }

    #[test]
    fn an_up_sweep_ends_on_its_last_frame() {
        let mut s = seg(4);
        for k in 0..3 {
            let st = s.step(k as f32);
            assert_eq!(st.ends_after, None);
            assert_eq!(
                st.action,
                Action::Stack {
                    sweep: 0,
                    plane: k,
                    replaces: false
                }
            );
        }
        let end = s.step(3.0).ends_after.unwrap();
        assert_eq!(
            (end.sweep, end.end, end.direction),
            (0, SweepEnd::Complete, SweepDirection::Up)
        );
        assert_eq!(s.current_sweep(), None);
    }
}
