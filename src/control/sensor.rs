//! Sensors: from a sweep to an [`Observation`].
//!
//! [`AifSensor`] is the real one (paper B §3): the sweep is stacked on the
//! CPU into AIF and HEIGHT (Eq. 1), the finger tips come from Line-Type
//! Pattern Matching (§3.1) and the spheres from the circle search with
//! Contour-Depth Averaging (§3.2, Eq. 4). [`TruthSensor`] is a test double:
//! it reads a simulated sweep's ground truth and degrades it like the AIF.

use std::time::Instant;

use super::estimate::{Evidence, GateParams, SphereHint, Taken, TipGate};
use super::{Command, Observation, Sensor, SphereObs, SweepData};
use crate::error::{Error, Result};
use crate::frame::Frame;
use crate::locate::ltpm::{self, LtpmParams};
use crate::locate::spheres::{locate_spheres, SphereParams};
use crate::sim::rng::Rng;
use crate::stack::{Backend, StackConfig, StackResult, Stacker};

fn observation(sweep: &SweepData) -> Observation {
    let g = &sweep.geometry;
    Observation {
        time_s: sweep.time_s,
        left: None,
        right: None,
        spheres: Vec::new(),
        sweep_z_um: [0.0, (g.planes as f64 - 1.0) * g.plane_um()],
        fov_um: [
            sweep.width as f64 * g.um_per_px,
            sweep.height as f64 * g.um_per_px,
        ],
        plane_um: g.plane_um(),
    }
}

/// Stacks each sweep and locates tips and spheres in it (paper B §3).
pub struct AifSensor {
    pub ltpm: LtpmParams,
    pub spheres: SphereParams,
    pub backend: Backend,
    stacker: Option<(StackConfig, Stacker)>,
    last: Option<StackResult>,
    /// Seconds the last sweep took to stack, and to locate.
    pub last_stack_s: f64,
    pub last_locate_s: f64,
    /// Gates the tips on the commanded motion ([`super::estimate`]);
    /// `None`: LTPM's tips as they come.
    pub gate: Option<TipGate>,
    /// How the last sweep's left and right tips were taken.
    pub last_taken: Option<(Taken, Taken)>,
}

impl Default for AifSensor {
    fn default() -> Self {
        AifSensor::new(LtpmParams::default(), SphereParams::default())
    }
}

impl AifSensor {
    pub fn new(ltpm: LtpmParams, spheres: SphereParams) -> Self {
        AifSensor {
            ltpm,
            spheres,
            backend: Backend::Cpu,
            stacker: None,
            last: None,
            last_stack_s: 0.0,
            last_locate_s: 0.0,
            gate: Some(TipGate::new(GateParams::default())),
            last_taken: None,
        }
    }

    /// Without the motion gate: every sweep's LTPM tips as they come.
    pub fn ungated(mut self) -> Self {
        self.gate = None;
        self
    }

    /// The last sweep's stack result.
    pub fn last_result(&self) -> Option<&StackResult> {
        self.last.as_ref()
    }
}

impl Sensor for AifSensor {
    fn measure(&mut self, sweep: &SweepData) -> Result<Observation> {
        let first = sweep.frames.first().ok_or(Error::EmptyStack)?;
        let config = StackConfig::new(
            sweep.width,
            sweep.height,
            first.format(),
            sweep.geometry.planes,
        )
        .with_swing(sweep.geometry.swing_um as f32);
        let t = Instant::now();
        if self.stacker.as_ref().is_none_or(|(c, _)| *c != config) {
            self.stacker = Some((config, Stacker::new(config, self.backend)?));
        }
        let (_, stacker) = self.stacker.as_mut().ok_or(Error::EmptyStack)?;
        for (f, &k) in sweep.frames.iter().zip(&sweep.plane_index) {
            stacker.push(f, k)?;
        }
        let result = stacker.finish()?;
        self.last_stack_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut obs = observation(sweep);
        let g = &sweep.geometry;
        let mut ltpm = self.ltpm.clone();
        let z0 = sweep.z0_um;
        let mut hint = None;
        match locate_spheres(&result, g, &self.spheres) {
            Ok(found) => {
                // A sphere's rim is not a finger's line (LTPM would group
                // its near-vertical arcs with the fingers').
                ltpm.exclude_circles
                    .extend(found.iter().map(|s| (s.center_px, s.radius_px)));
                obs.spheres = found
                    .iter()
                    .map(|s| SphereObs {
                        center_um: s.center_um,
                        diameter_um: 2.0 * s.radius_um,
                    })
                    .collect();
                // The gate's sphere: the one nearest the last it knew.
                let last = self.gate.as_ref().and_then(|gate| gate.last_sphere());
                hint = obs
                    .spheres
                    .iter()
                    .min_by(|a, b| {
                        let d = |s: &SphereObs| {
                            last.map_or(0.0, |h| {
                                (s.center_um[0] - h.center_um[0])
                                    .hypot(s.center_um[1] - h.center_um[1])
                            })
                        };
                        d(a).total_cmp(&d(b))
                    })
                    .map(|s| SphereHint {
                        center_um: [s.center_um[0], s.center_um[1], s.center_um[2] + z0],
                        diameter_um: s.diameter_um,
                    });
            }
            Err(Error::NotFound(_)) => {}
            Err(e) => return Err(e),
        }
        let fingers = match ltpm::analyse(&result, g, &ltpm) {
            Ok(report) => report.fingers,
            Err(Error::NotFound(_)) => Vec::new(),
            Err(e) => return Err(e),
        };
        let find = |name: &str| fingers.iter().find(|f| f.tip.name == name);
        let (left, right) = (find("left"), find("right"));
        let world = |p: [f64; 3]| [p[0], p[1], p[2] + z0];
        match self.gate.as_mut() {
            None => {
                obs.left = left.map(|f| f.tip.tip_um);
                obs.right = right.map(|f| f.tip.tip_um);
            }
            Some(gate) => {
                gate.see_sphere(hint);
                let (res, lp) = (&result, &ltpm);
                let read = |f: Option<&ltpm::FingerDetection>, y_um: f64| {
                    let row = g.um_to_px([0.0, y_um])[1];
                    ltpm::tip_at_row(f?, row, res, g, lp).map(|t| world(t.tip_um))
                };
                let al = |y: f64| read(left, y);
                let ar = |y: f64| read(right, y);
                let ((l, tl), (r, tr)) = gate.update(
                    Evidence {
                        raw: left.map(|f| world(f.tip.tip_um)),
                        at_row: &al,
                    },
                    Evidence {
                        raw: right.map(|f| world(f.tip.tip_um)),
                        at_row: &ar,
                    },
                );
                let sweep_z = |p: [f64; 3]| [p[0], p[1], p[2] - z0];
                obs.left = l.map(sweep_z);
                obs.right = r.map(sweep_z);
                self.last_taken = Some((tl, tr));
            }
        }
        self.last_locate_s = t.elapsed().as_secs_f64();
        self.last = Some(result);
        Ok(obs)
    }

    fn last_aif(&self) -> Option<&Frame> {
        self.last.as_ref().map(|r| &r.aif)
    }

    fn commanded(&mut self, cmd: &Command) {
        if let Some(gate) = self.gate.as_mut() {
            gate.commanded(cmd);
        }
    }
}

/// How [`TruthSensor`] degrades the truth.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TruthSensorParams {
    /// RMS error in x and y, µm.
    pub xy_noise_um: f64,
    /// RMS error in z added after quantising to the planes, µm.
    pub z_noise_um: f64,
    /// Round z to the nearest plane (the AIF's z resolution d).
    pub quantise: bool,
    /// RMS error of the diameter, µm.
    pub diameter_noise_um: f64,
    pub seed: u64,
}

impl Default for TruthSensorParams {
    fn default() -> Self {
        TruthSensorParams {
            xy_noise_um: 0.4,
            z_noise_um: 0.4,
            quantise: true,
            diameter_noise_um: 0.5,
            seed: 1,
        }
    }
}

/// **Test double**: reports a simulated sweep's ground truth with the
/// AIF's errors added (z rounded to the planes d apart, Gaussian noise).
/// Objects outside the sweep's z range or the view are not found, as with
/// the real sensor. Fails on a sweep without truth (a real microscope).
#[derive(Debug, Clone)]
pub struct TruthSensor {
    pub params: TruthSensorParams,
    rng: Rng,
}

impl TruthSensor {
    pub fn new(params: TruthSensorParams) -> Self {
        let rng = Rng::new(params.seed);
        TruthSensor { params, rng }
    }

    fn degrade(&mut self, p: [f64; 3], d: f64) -> [f64; 3] {
        let p0 = self.params.clone();
        let z = if p0.quantise {
            (p[2] / d).round() * d
        } else {
            p[2]
        };
        [
            p[0] + p0.xy_noise_um * self.rng.gauss() as f64,
            p[1] + p0.xy_noise_um * self.rng.gauss() as f64,
            z + p0.z_noise_um * self.rng.gauss() as f64,
        ]
    }
}

impl Sensor for TruthSensor {
    fn measure(&mut self, sweep: &SweepData) -> Result<Observation> {
        let truth = sweep.truth.as_ref().ok_or_else(|| {
            Error::InvalidParameter("TruthSensor: the sweep carries no ground truth".into())
        })?;
        let mut obs = observation(sweep);
        let d = obs.plane_um;
        let [lo, hi] = obs.sweep_z_um;
        let fov = obs.fov_um;
        let seen = |p: [f64; 3]| {
            (lo..=hi).contains(&p[2])
                && (0.0..=fov[0]).contains(&p[0])
                && (0.0..=fov[1]).contains(&p[1])
        };
        if seen(truth.left) {
            obs.left = Some(self.degrade(truth.left, d));
        }
        if seen(truth.right) {
            obs.right = Some(self.degrade(truth.right, d));
        }
        if seen(truth.sphere.center_um) {
            let c = self.degrade(truth.sphere.center_um, d);
            let dn = self.params.diameter_noise_um * self.rng.gauss() as f64;
            obs.spheres.push(SphereObs {
                center_um: c,
                diameter_um: truth.sphere.diameter_um + dn,
            });
        }
        Ok(obs)
    }
}
