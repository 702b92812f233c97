//! The closed loop: one sweep, one measurement, one command, at the AIF
//! frame rate (paper B §4.3), and the trials and tables of §5.2 (Table 3).

use std::collections::BTreeMap;
use std::time::Instant;

use super::pick::{AbortReason, Command, PickController, PickParams, Plan, State, Verdict};
use super::rig::{RigEvent, RigParams, SimRig};
use super::{Hand, Microscope, Observation, Sensor};
use crate::error::{Error, Result};
use crate::frame::Frame;

/// One step of a run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StepRecord {
    pub step: usize,
    /// The state the step ran in, and the one it left the controller in.
    pub state: String,
    pub next_state: String,
    /// The measurements (world z).
    pub observation: Observation,
    pub command: Command,
    /// Wall time to acquire the sweep (rendering, in simulation), s.
    pub acquire_s: f64,
    /// Wall time from the sweep's frames to the observation (stack + locate), s.
    pub sense_s: f64,
    /// Wall time of the controller's step, s.
    pub control_s: f64,
    /// Where the objects really were (world z; simulated rigs only), for
    /// traces that compare the measurements with the truth.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth: Option<super::SweepTruth>,
}

/// Mean and maximum.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Spread {
    pub mean: f64,
    pub max: f64,
}

impl Spread {
    pub fn of(v: &[f64]) -> Spread {
        if v.is_empty() {
            return Spread::default();
        }
        Spread {
            mean: v.iter().sum::<f64>() / v.len() as f64,
            max: v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

/// How one cycle ended.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PickReport {
    pub final_state: State,
    pub steps: usize,
    /// Rig time of the cycle: steps × AIF period, s (the latency below fits
    /// inside a period, so the rig never waits on the controller).
    pub cycle_s: f64,
    pub plan: Plan,
    pub pushes: u32,
    /// Stack + locate per step, ms.
    pub sense_ms: Spread,
    /// Controller step per step, ms.
    pub control_ms: Spread,
    /// Sweep acquisition (rendering) per step, ms.
    pub acquire_ms: Spread,
}

fn world(mut obs: Observation, z0: f64) -> Observation {
    for p in [&mut obs.left, &mut obs.right].into_iter().flatten() {
        p[2] += z0;
    }
    for s in &mut obs.spheres {
        s.center_um[2] += z0;
    }
    obs.sweep_z_um = [obs.sweep_z_um[0] + z0, obs.sweep_z_um[1] + z0];
    obs
}

fn apply<R: Hand + Microscope>(rig: &mut R, cmd: &Command) -> Result<()> {
    match cmd {
        Command::Hold => rig.move_stage([0.0; 3]),
        Command::Move {
            stage_um,
            finger_um,
        } => {
            rig.move_stage(*stage_um)?;
            rig.move_finger(*finger_um)
        }
        Command::SetSweep { z0_um, swing_um } => {
            rig.move_stage([0.0; 3])?;
            rig.set_sweep(*z0_um, *swing_um)
        }
        Command::Halt => {
            rig.halt();
            Ok(())
        }
    }
}

/// Runs one pick-and-place cycle to its end (or `max_steps`): each sweep is
/// measured by `sensor`, its z moved into the world frame, stepped through
/// the controller and the command applied to the rig. A device error aborts
/// the sequence and halts the hand; `on_step` sees every step with the AIF
/// the sensor made, if any.
pub fn run_pick<R, S>(
    rig: &mut R,
    sensor: &mut S,
    params: &PickParams,
    max_steps: usize,
    mut on_step: impl FnMut(&StepRecord, Option<&Frame>) -> Result<()>,
) -> Result<PickReport>
where
    R: Hand + Microscope,
    S: Sensor + ?Sized,
{
    let mut params = params.clone();
    params.period_s = rig.period_s();
    let mut ctl = PickController::new(params)?;
    let (mut sense, mut control, mut acquire) = (Vec::new(), Vec::new(), Vec::new());
    let mut steps = 0;
    while !ctl.state().is_terminal() {
        if steps >= max_steps {
            ctl.abort(AbortReason::Timeout(format!("cycle ({max_steps} sweeps)")));
            rig.halt();
            break;
        }
        let t = Instant::now();
        let sweep = rig.sweep()?;
        let acquire_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let obs = world(sensor.measure(&sweep)?, sweep.z0_um);
        let truth = sweep.truth.clone().map(|mut t| {
            for p in [&mut t.left, &mut t.right, &mut t.sphere.center_um] {
                p[2] += sweep.z0_um;
            }
            t
        });
        let sense_s = t.elapsed().as_secs_f64();
        let state = ctl.state().name().to_string();
        let t = Instant::now();
        let mut command = ctl.step(&obs);
        let control_s = t.elapsed().as_secs_f64();
        if let Err(e) = apply(rig, &command) {
            let reason = match e {
                Error::Device(m) | Error::InvalidParameter(m) => m,
                other => other.to_string(),
            };
            command = ctl.abort(AbortReason::Device(reason));
            rig.halt();
        }
        if matches!(ctl.state(), State::Aborted(_)) {
            rig.halt();
        } else {
            sensor.commanded(&command);
        }
        let rec = StepRecord {
            step: steps,
            state,
            next_state: ctl.state().name().to_string(),
            observation: obs,
            command,
            acquire_s,
            sense_s,
            control_s,
            truth,
        };
        sense.push(sense_s * 1e3);
        control.push(control_s * 1e3);
        acquire.push(acquire_s * 1e3);
        on_step(&rec, sensor.last_aif())?;
        steps += 1;
    }
    Ok(PickReport {
        final_state: ctl.state().clone(),
        steps,
        cycle_s: steps as f64 * rig.period_s(),
        plan: ctl.plan().clone(),
        pushes: ctl.pushes(),
        sense_ms: Spread::of(&sense),
        control_ms: Spread::of(&control),
        acquire_ms: Spread::of(&acquire),
    })
}

/// One simulated trial, judged by the rig's ground truth.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrialResult {
    pub seed: u64,
    pub diameter_um: f64,
    /// The sphere rests on the plate within `max(4, D/5)` µm of its target
    /// and the controller said so.
    pub success: bool,
    /// Why not: a physics event (`missed-grasp`, `slipped`), the abort's
    /// cause, `stuck` or `misplaced`.
    pub cause: Option<String>,
    /// Where the sphere ended, from its target, µm (truth).
    pub error_um: Option<f64>,
    pub report: PickReport,
    pub events: Vec<(f64, RigEvent)>,
}

/// Judges a finished cycle on `rig` by its ground truth.
pub fn judge(rig: &SimRig, seed: u64, params: &PickParams, report: PickReport) -> TrialResult {
    let d = rig.diameter_um();
    let t0 = rig.initial_sphere();
    let target = [
        t0[0] + params.transport_um[0],
        t0[1] + params.transport_um[1],
        t0[2] + params.transport_um[2],
    ];
    let tol = params.place_tol_um.unwrap_or((d / 5.0).max(4.0));
    let error_um = rig.sphere_resting().map(|c| {
        ((c[0] - target[0]).powi(2) + (c[1] - target[1]).powi(2) + (c[2] - target[2]).powi(2))
            .sqrt()
    });
    let placed = error_um.is_some_and(|e| e <= tol);
    let said = matches!(report.final_state, State::Done(Verdict::Placed { .. }));
    let success = placed && said;
    let cause = (!success).then(|| {
        if let Some(c) = rig.events().iter().find_map(|(_, e)| e.cause()) {
            return c.to_string();
        }
        match &report.final_state {
            State::Aborted(r) => r.cause().to_string(),
            _ if rig.sphere_stuck() => "stuck".to_string(),
            State::Done(Verdict::Placed { .. }) => "wrongly-verified".to_string(),
            _ => "misplaced".to_string(),
        }
    });
    TrialResult {
        seed,
        diameter_um: d,
        success,
        cause,
        error_um,
        events: rig.events().to_vec(),
        report,
    }
}

/// Success table of one sphere size (paper B Table 3), the `pick --json`
/// object.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Summary {
    pub diameter_um: f64,
    pub trials: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub failures: BTreeMap<String, usize>,
    pub cycle_s: Spread,
    /// Stack + locate per step, ms (on top of the AIF period).
    pub sense_ms: Spread,
    /// Controller step, ms.
    pub control_ms: Spread,
    /// Rendering of a sweep (simulation only), ms.
    pub render_ms: Spread,
    /// Sweeps per cycle.
    pub steps: Spread,
    /// Push-offs per trial.
    pub pushes: Spread,
    pub rig: RigParams,
    pub sensor: String,
    pub adaptive_swing: bool,
}

/// Summarises trials of one size.
pub fn summarize(
    diameter_um: f64,
    trials: &[TrialResult],
    rig: &RigParams,
    sensor: &str,
    adaptive_swing: bool,
) -> Summary {
    let mut failures = BTreeMap::new();
    for t in trials {
        if let Some(c) = &t.cause {
            *failures.entry(c.clone()).or_insert(0) += 1;
        }
    }
    let successes = trials.iter().filter(|t| t.success).count();
    let col = |f: &dyn Fn(&TrialResult) -> f64| -> Spread {
        Spread::of(&trials.iter().map(f).collect::<Vec<_>>())
    };
    let max_of =
        |f: &dyn Fn(&TrialResult) -> f64| -> f64 { trials.iter().map(f).fold(0.0, f64::max) };
    Summary {
        diameter_um,
        trials: trials.len(),
        successes,
        success_rate: if trials.is_empty() {
            0.0
        } else {
            successes as f64 / trials.len() as f64
        },
        failures,
        cycle_s: col(&|t| t.report.cycle_s),
        sense_ms: Spread {
            mean: col(&|t| t.report.sense_ms.mean).mean,
            max: max_of(&|t| t.report.sense_ms.max),
        },
        control_ms: Spread {
            mean: col(&|t| t.report.control_ms.mean).mean,
            max: max_of(&|t| t.report.control_ms.max),
        },
        render_ms: Spread {
            mean: col(&|t| t.report.acquire_ms.mean).mean,
            max: max_of(&|t| t.report.acquire_ms.max),
        },
        steps: col(&|t| t.report.steps as f64),
        pushes: col(&|t| t.report.pushes as f64),
        rig: rig.clone(),
        sensor: sensor.to_string(),
        adaptive_swing,
    }
}
