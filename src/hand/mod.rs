//! The two-fingered micro hand's devices and its automated initial setup
//! (paper A, Hatta et al., §IV fine adjustment with the fine adjustment
//! module (FAM), §V Jacobian calibration).
//!
//! - Device traits, small and synchronous so that a real rig implements
//!   them directly: [`FocusDrive`] (objective z, cyclic sweeps with SWING and
//!   FRAME), [`Camera`] (a frame with its focal z), [`PiezoBank`] (channels
//!   driven 0–150 V, strain-gauge displacement read back) and [`Stage`]
//!   (motorised xyz). [`Rig`] hands them out.
//! - [`sim`]: a simulated rig rendering through [`crate::sim`] that is honest
//!   about what makes the real hand hard: an unknown Jacobian with a mild
//!   nonlinearity, piezo hysteresis, strain-gauge noise, play in the needle
//!   mounts, a FAM with non-orthogonal directions.
//! - [`sensor`]: where the tips are, behind [`sensor::TipSensor`]; the
//!   default [`sensor::LocateSensor`] calls [`crate::locate`] on sweeps grabbed
//!   through the traits.
//! - [`fam`]: paper A §IV, Eq. (2)–(3), the fine adjustment.
//! - [`calib`]: paper A §V, the Jacobian calibration, re-projection and
//!   instruction errors (Table I), commands through the inverse Jacobian.
//!
//! Coordinates: x, y µm from the image's top-left corner (docs/design.md,
//! "Scene geometry and coordinates"), z µm in
//! the focus drive's frame (z of its focal plane); a [`Sweep`] turns the
//! stack's plane-relative z into that frame.

pub mod calib;
pub mod fam;
pub mod sensor;
pub mod sim;

use crate::error::{Error, Result};
use crate::frame::Frame;
use crate::stack::{Backend, StackConfig, Stacker};

/// Highest voltage a piezo channel takes (paper A §IV.B: 0–150 V).
pub const MAX_VOLTS: f64 = 150.0;

/// A cyclic focal sweep (paper B §2.1): `N = 30·FRAME` planes spaced
/// `d = SWING/N` from `z0_um`, plane k at `z0_um + k·d`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SweepSpec {
    /// z of plane 0, µm (focus-drive frame).
    pub z0_um: f64,
    /// SWING, µm.
    pub swing_um: f64,
    /// FRAME: `N = 30·FRAME` planes.
    pub frame: u32,
}

impl SweepSpec {
    /// A sweep whose planes span `swing_um` centred on `z_um`.
    pub fn centred(z_um: f64, swing_um: f64, frame: u32) -> Self {
        let n = 30.0 * frame as f64;
        let d = swing_um / n;
        SweepSpec {
            z0_um: z_um - (n - 1.0) * d / 2.0,
            swing_um,
            frame,
        }
    }

    pub fn planes(&self) -> usize {
        30 * self.frame as usize
    }

    /// d = SWING/N, µm (paper B Eq. 2).
    pub fn plane_um(&self) -> f64 {
        self.swing_um / self.planes() as f64
    }

    /// z of plane `k`, µm.
    pub fn plane_z(&self, k: usize) -> f64 {
        self.z0_um + k as f64 * self.plane_um()
    }

    /// z of the last plane, µm.
    pub fn z_last(&self) -> f64 {
        self.plane_z(self.planes() - 1)
    }

    pub fn validate(&self) -> Result<()> {
        if self.z0_um.is_finite()
            && self.swing_um.is_finite()
            && self.swing_um > 0.0
            && (1..=8).contains(&self.frame)
        {
            Ok(())
        } else {
            Err(Error::InvalidParameter(format!(
                "sweep {self:?}: needs a finite z0, a positive SWING and FRAME 1..=8"
            )))
        }
    }
}

/// One frame from the camera and the focal z it was exposed at.
#[derive(Debug, Clone)]
pub struct Grab {
    pub frame: Frame,
    /// Focal z when the frame was exposed, µm.
    pub z_um: f64,
}

/// The objective's focus drive (a piezo or motor under the objective).
pub trait FocusDrive {
    /// Moves the focal plane to `z_um` and stops any sweep.
    fn move_to(&mut self, z_um: f64) -> Result<()>;
    /// The focal plane's z now, µm.
    fn z_um(&self) -> f64;
    /// Starts a cyclic sweep; the camera's next grabs walk its planes.
    fn start_sweep(&mut self, spec: SweepSpec) -> Result<()>;
    /// Stops the sweep (the drive stays where it is).
    fn stop_sweep(&mut self) -> Result<()>;
}

/// A region of interest of the sensor, pixels (high-speed cameras read out
/// a window to go faster).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Roi {
    pub x0: u32,
    pub y0: u32,
    pub width: u32,
    pub height: u32,
}

impl Roi {
    /// A `side`×`side` window centred on `(x_um, y_um)`, kept inside a
    /// `full_w`×`full_h` sensor.
    pub fn around(
        x_um: f64,
        y_um: f64,
        um_per_px: f64,
        side: u32,
        full_w: u32,
        full_h: u32,
    ) -> Roi {
        let (w, h) = (side.min(full_w), side.min(full_h));
        let place = |c_um: f64, size: u32, full: u32| {
            let c = (c_um / um_per_px).round() as i64 - size as i64 / 2;
            c.clamp(0, (full - size) as i64) as u32
        };
        Roi {
            x0: place(x_um, w, full_w),
            y0: place(y_um, h, full_h),
            width: w,
            height: h,
        }
    }
}

/// A camera that grabs frames (synchronised with the focus drive).
pub trait Camera {
    fn grab(&mut self) -> Result<Grab>;
    /// Pixel size in the object plane, µm.
    fn um_per_px(&self) -> f64;
    /// The full sensor, pixels.
    fn sensor_size(&self) -> (u32, u32);
    /// Reads out only `roi` (`None`: the full sensor) from the next grab on.
    fn set_roi(&mut self, roi: Option<Roi>) -> Result<()>;
    fn roi(&self) -> Option<Roi>;
}

/// A bank of piezo channels, each driven 0–[`MAX_VOLTS`] V with a strain
/// gauge that reads its displacement back.
pub trait PiezoBank {
    fn channels(&self) -> usize;
    /// Applies `volts` (0–150) to channel `ch`.
    fn apply(&mut self, ch: usize, volts: f64) -> Result<()>;
    /// The voltage last applied to `ch`.
    fn volts(&self, ch: usize) -> Result<f64>;
    /// The strain gauge's reading of channel `ch`'s displacement, µm.
    fn displacement_um(&mut self, ch: usize) -> Result<f64>;
}

/// A motorised xyz stage carrying the specimen.
pub trait Stage {
    fn move_to(&mut self, xyz_um: [f64; 3]) -> Result<()>;
    fn position_um(&self) -> [f64; 3];
}

/// Which needle (paper A's layout: the FAM carries the upper one).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Needle {
    Upper,
    Lower,
}

impl Needle {
    pub fn name(self) -> &'static str {
        match self {
            Needle::Upper => "upper",
            Needle::Lower => "lower",
        }
    }
    pub fn index(self) -> usize {
        match self {
            Needle::Upper => 0,
            Needle::Lower => 1,
        }
    }
}

/// A named tip position (ground truth a simulated rig can report).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TruthTip {
    pub name: String,
    pub tip_um: [f64; 3],
}

/// The whole rig: microscope, FAM (three piezos moving the upper needle's
/// mount) and the two 3-DOF modules of the micro hand.
pub trait Rig {
    fn focus(&mut self) -> &mut dyn FocusDrive;
    fn camera(&mut self) -> &mut dyn Camera;
    fn fam(&mut self) -> &mut dyn PiezoBank;
    /// The 3-DOF parallel-link module carrying `needle`.
    fn module(&mut self, needle: Needle) -> &mut dyn PiezoBank;
    fn stage(&mut self) -> &mut dyn Stage;
    /// Ground-truth tips, µm, in the focus drive's frame: a simulated rig's
    /// answer for tests and reports; `None` on a real rig (the default).
    fn ground_truth(&self) -> Option<Vec<TruthTip>> {
        None
    }
}

/// A grabbed sweep: its focal images in plane order and their AIF image.
#[derive(Debug, Clone)]
pub struct Sweep {
    pub spec: SweepSpec,
    pub um_per_px: f64,
    /// The sensor pixel of the frames' pixel (0, 0) (a region of interest).
    pub origin_px: [u32; 2],
    /// Frame k at `spec.plane_z(k)`.
    pub frames: Vec<Frame>,
    /// The AIF image (paper A Eq. 1 IQM, CPU stacker).
    pub aif: Frame,
    /// The rig's ground truth at the time of the sweep, if it has one.
    pub truth: Option<Vec<TruthTip>>,
}

impl Sweep {
    /// The `locate` geometry of this sweep.
    pub fn geometry(&self) -> crate::locate::Geometry {
        crate::locate::Geometry {
            um_per_px: self.um_per_px,
            swing_um: self.spec.swing_um,
            planes: self.spec.planes(),
        }
    }

    /// The frames' origin in µm (x, y) on the full sensor.
    pub fn origin_um(&self) -> [f64; 2] {
        [
            self.origin_px[0] as f64 * self.um_per_px,
            self.origin_px[1] as f64 * self.um_per_px,
        ]
    }
}

/// Runs one sweep: starts it on the focus drive, grabs one frame per plane,
/// puts each in its plane by its focal z, stops, and stacks the AIF image.
/// A frame whose z is not on a plane, or a plane left empty, is a
/// [`Error::Device`] (the drive and camera are not synchronised).
pub fn grab_sweep(rig: &mut dyn Rig, spec: SweepSpec) -> Result<Sweep> {
    spec.validate()?;
    let n = spec.planes();
    let d = spec.plane_um();
    rig.focus().start_sweep(spec)?;
    let mut frames: Vec<Option<Frame>> = vec![None; n];
    let um_per_px = rig.camera().um_per_px();
    let origin_px = rig.camera().roi().map_or([0, 0], |r| [r.x0, r.y0]);
    let mut result = Ok(());
    for _ in 0..n {
        let g = match rig.camera().grab() {
            Ok(g) => g,
            Err(e) => {
                result = Err(e);
                break;
            }
        };
        let k = ((g.z_um - spec.z0_um) / d).round();
        if !(k >= 0.0 && k < n as f64 && (g.z_um - spec.plane_z(k as usize)).abs() < 0.25 * d) {
            result = Err(Error::Device(format!(
                "camera frame at z = {:.3} µm is not on a plane of the sweep {spec:?}",
                g.z_um
            )));
            break;
        }
        frames[k as usize] = Some(g.frame);
    }
    rig.focus().stop_sweep()?;
    result?;
    let frames: Vec<Frame> = frames
        .into_iter()
        .enumerate()
        .map(|(k, f)| {
            f.ok_or_else(|| Error::Device(format!("sweep {spec:?}: plane {k} was never grabbed")))
        })
        .collect::<Result<_>>()?;
    let f0 = &frames[0];
    let cfg =
        StackConfig::new(f0.width(), f0.height(), f0.format(), n).with_swing(spec.swing_um as f32);
    let mut stacker = Stacker::new(cfg, Backend::Cpu)?;
    for (k, f) in frames.iter().enumerate() {
        stacker.push(f, k)?;
    }
    let aif = stacker.finish()?.aif;
    Ok(Sweep {
        spec,
        um_per_px,
        origin_px,
        frames,
        aif,
        truth: rig.ground_truth(),
    })
}

/// [`grab_sweep`] through a `side`×`side` region of interest centred on
/// `centre_um` (x, y); `side = 0` reads the full sensor. The camera goes
/// back to the full sensor afterwards.
pub fn grab_window(
    rig: &mut dyn Rig,
    spec: SweepSpec,
    centre_um: [f64; 2],
    side: u32,
) -> Result<Sweep> {
    if side == 0 {
        rig.camera().set_roi(None)?;
        return grab_sweep(rig, spec);
    }
    let upp = rig.camera().um_per_px();
    let (w, h) = rig.camera().sensor_size();
    let roi = Roi::around(centre_um[0], centre_um[1], upp, side, w, h);
    rig.camera().set_roi(Some(roi))?;
    let sweep = grab_sweep(rig, spec);
    rig.camera().set_roi(None)?;
    sweep
}

/// Options of [`servo`], the strain-gauge loop that puts a channel at a
/// displacement despite the piezo's hysteresis.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ServoOptions {
    /// Stop when the gauge is this close to the target, µm.
    pub tolerance_um: f64,
    pub max_iterations: usize,
    /// Gauge reads averaged per step.
    pub reads: usize,
}

impl Default for ServoOptions {
    fn default() -> Self {
        ServoOptions {
            tolerance_um: 0.03,
            max_iterations: 30,
            reads: 4,
        }
    }
}

/// The mean of `n` gauge reads of channel `ch`.
pub fn read_gauge(bank: &mut dyn PiezoBank, ch: usize, n: usize) -> Result<f64> {
    let n = n.max(1);
    let mut s = 0.0;
    for _ in 0..n {
        s += bank.displacement_um(ch)?;
    }
    Ok(s / n as f64)
}

/// Drives channel `ch` until its strain gauge reads `target_um`: a secant
/// step on the voltage with `um_per_volt` (the channel's measured stroke /
/// 150 V) as the first slope. Returns the voltage it settled at. A target
/// outside what 0–150 V reaches is a [`Error::Device`] naming the channel.
pub fn servo(
    bank: &mut dyn PiezoBank,
    ch: usize,
    target_um: f64,
    um_per_volt: f64,
    opts: &ServoOptions,
) -> Result<f64> {
    if !(um_per_volt.is_finite() && um_per_volt.abs() > 1e-9 && target_um.is_finite()) {
        return Err(Error::InvalidParameter(format!(
            "servo channel {ch}: slope {um_per_volt} µm/V and target {target_um} µm must be finite, the slope non-zero"
        )));
    }
    let mut v = bank.volts(ch)?;
    let mut g = read_gauge(bank, ch, opts.reads)?;
    for _ in 0..opts.max_iterations {
        let err = target_um - g;
        if err.abs() <= opts.tolerance_um {
            return Ok(v);
        }
        let next = (v + err / um_per_volt).clamp(0.0, MAX_VOLTS);
        if next == v {
            break;
        }
        v = next;
        bank.apply(ch, v)?;
        g = read_gauge(bank, ch, opts.reads)?;
    }
    if (target_um - g).abs() <= 3.0 * opts.tolerance_um {
        return Ok(v);
    }
    Err(Error::Device(format!(
        "piezo channel {ch} cannot reach {target_um:.3} µm: its strain gauge reads {g:.3} µm at {v:.1} V"
    )))
}

pub(crate) fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub(crate) fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// Mean and sample standard deviation.
pub fn mean_sd(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (m, 0.0);
    }
    let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
    (m, v.sqrt())
}
