//! Automated pick-and-place with the two-fingered micro hand, steered only by
//! the 3D positions the AIF system measures in real time (paper B, Nguyen et
//! al., §4.3 and §5.2).
//!
//! The pieces, in the order data flows through them:
//!
//! - [`Microscope`] gives one sweep of frames per AIF period (paper B §2.1:
//!   SWING 80 µm, FRAME 2, so 60 planes at d ≈ 1.3 µm and 15 AIF/s);
//! - a [`Sensor`] turns a sweep into an [`Observation`]: the `left` and
//!   `right` finger tips and the microspheres, in µm. [`AifSensor`] is the
//!   real one: it stacks the sweep on the CPU ([`crate::Stacker`]) and runs
//!   Line-Type Pattern Matching ([`crate::locate::ltpm`], paper B §3.1) and
//!   the sphere search with Contour-Depth Averaging
//!   ([`crate::locate::spheres`], §3.2, Eq. 4). [`TruthSensor`] is a
//!   clearly named test double that reads a simulated sweep's ground truth
//!   and degrades it the way the AIF does (z quantised to the planes,
//!   vibration, pixel noise);
//! - [`PickController`] ([`pick`]) is a small explicit state machine that
//!   maps each observation to one [`Command`] for the [`Hand`]: paper B
//!   §2.2's hand, whose right finger sits on a fine 3-DOF parallel-link
//!   module and whose two fingers ride together on a motorised 3-axis stage;
//! - [`run_pick`] ([`run`]) closes the loop, one command per sweep, and
//!   records each step's state, measurements and latencies.
//!
//! [`rig::SimRig`] is the simulated rig (the one place here that imports
//! [`crate::sim`]): it renders every sweep through
//! [`crate::sim::render_model`] with the fingers and the sphere where its
//! contact physics puts them, and models what makes paper B Table 3's
//! success rates fall as spheres shrink (vibration of the piezo sweep, the
//! z resolution d, adhesion of small spheres to the fingers), each a
//! documented field of [`rig::RigParams`].
//!
//! Coordinates: x, y µm from the image's top-left corner (docs/design.md,
//! "Scene geometry and coordinates"); z µm
//! in the *world* frame of the rig, `z = z0 + z_sweep` where `z0` is the
//! world height of the sweep's plane 0 ([`SweepData::z0_um`]), so that an
//! adaptive SWING (paper B §5.2) does not move the controller's targets.

pub mod estimate;
pub mod pick;
pub mod record;
pub mod rig;
pub mod run;
pub mod sensor;

pub use pick::{AbortReason, Command, PickController, PickParams, State, Verdict};
pub use rig::{RigEvent, RigParams, SimRig};
pub use run::{run_pick, PickReport, StepRecord};
pub use sensor::{AifSensor, TruthSensor, TruthSensorParams};

use crate::error::Result;
use crate::frame::Frame;
use crate::locate::Geometry;

/// A microsphere as the controller sees it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SphereObs {
    /// Centre, µm (z in the world frame once [`run_pick`] has added `z0`).
    pub center_um: [f64; 3],
    pub diameter_um: f64,
}

/// What one sweep showed: the measurements a step of the controller acts on.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Observation {
    /// When the sweep ended, s since the start of the run.
    pub time_s: f64,
    /// The left finger's tip (paper B layout), µm; `None` when not found.
    pub left: Option<[f64; 3]>,
    /// The right finger's tip, the one on the fine module.
    pub right: Option<[f64; 3]>,
    /// The microspheres found, most confident first.
    pub spheres: Vec<SphereObs>,
    /// The world z range the sweep covers, `[z0, z0 + (N−1)·d]`, µm.
    pub sweep_z_um: [f64; 2],
    /// The field of view, µm (width, height).
    pub fov_um: [f64; 2],
    /// d = SWING/N of the sweep, µm (paper B Eq. 2).
    pub plane_um: f64,
}

/// Where the objects of a simulated sweep really were (sweep coordinates:
/// z above plane 0). A real microscope has none; only [`TruthSensor`] reads it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SweepTruth {
    pub left: [f64; 3],
    pub right: [f64; 3],
    pub sphere: SphereObs,
}

/// One sweep of frames from the microscope.
#[derive(Debug, Clone)]
pub struct SweepData {
    /// The frames in acquisition order; frame i lies at plane `plane_index[i]`.
    pub frames: Vec<Frame>,
    pub plane_index: Vec<usize>,
    pub geometry: Geometry,
    pub width: u32,
    pub height: u32,
    /// World z of plane 0, µm.
    pub z0_um: f64,
    /// When the sweep ended, s.
    pub time_s: f64,
    /// Ground truth, from a simulator only.
    pub truth: Option<SweepTruth>,
}

/// The microscope's side of the rig: a camera behind an objective that a
/// piezo sweeps over SWING (paper B §2.1).
pub trait Microscope {
    /// Acquires the next sweep (one AIF period).
    fn sweep(&mut self) -> Result<SweepData>;
    /// The AIF period, s: `FRAME/30` (paper B Eq. 3).
    fn period_s(&self) -> f64;
    /// Narrows or widens the sweep: plane 0 at world `z0_um`, over
    /// `swing_um` (adaptive SWING, paper B §5.2).
    fn set_sweep(&mut self, z0_um: f64, swing_um: f64) -> Result<()>;
    /// `(z0, SWING)` of the current sweep, µm.
    fn sweep_range(&self) -> (f64, f64);
}

/// The two-fingered micro hand after its initial setup (paper B §2.2): the
/// right finger on a 3-DOF parallel-link module whose Jacobian has been
/// calibrated, so it takes tip displacements in µm; both fingers on a
/// motorised 3-axis stage.
pub trait Hand {
    /// Moves both fingers by `delta_um` (the stage).
    fn move_stage(&mut self, delta_um: [f64; 3]) -> Result<()>;
    /// Moves the right finger's tip by `delta_um` (the fine module).
    fn move_finger(&mut self, delta_um: [f64; 3]) -> Result<()>;
    /// Stops every axis and refuses further motion until the hand is set up
    /// again: the safe state of an abort.
    fn halt(&mut self);
    /// Whether [`Hand::halt`] was called.
    fn is_halted(&self) -> bool;
}

/// Turns a sweep into an [`Observation`] (z in sweep coordinates; the run
/// loop adds `z0`).
pub trait Sensor {
    fn measure(&mut self, sweep: &SweepData) -> Result<Observation>;
    /// The AIF image of the last measured sweep, if this sensor made one.
    fn last_aif(&self) -> Option<&Frame> {
        None
    }
    /// The command the hand was given after the last measurement (a sensor
    /// that tracks uses it to predict the next sweep; see [`estimate`]).
    fn commanded(&mut self, _cmd: &Command) {}
}
