//! Calibration of a micro-hand module, paper A §V: the Jacobian between the
//! three piezo displacements (strain gauges) and the glass tip's position,
//! by least squares over sampled voltages, with the errors of Table I.
//!
//! Model (the linear part of the parallel-link mechanism): `x = x0 + J·p`,
//! `p` the gauge displacements, µm, `x` the tip, µm. [`fit_jacobian`] solves
//! the 12 unknowns `[J | x0]` from n ≥ 4 samples by an SVD least squares of
//! `[pᵀ 1]·[J x0]ᵀ = X`. Re-projection error (Table I, Fig. 12): `|x0 + J·p_i −
//! x_i|` over the samples. Instruction error (Table I, Fig. 13): the hand is
//! commanded to tip positions through `J⁻¹` ([`Calibration::command`]) and
//! the tip is measured where it went.

use std::path::Path;

use nalgebra::{DMatrix, Matrix3, Vector3};

use super::sensor::TipSensor;
use super::{
    add, fam, grab_window, mean_sd, norm, read_gauge, servo, sub, Needle, Rig, ServoOptions,
    SweepSpec, MAX_VOLTS,
};
use crate::error::{Error, Result};
use crate::sim::rng::Rng;

/// One calibration sample: gauge displacements and the measured tip.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Sample {
    pub volts: [f64; 3],
    pub displacement_um: [f64; 3],
    pub tip_um: [f64; 3],
}

/// A least-squares fit of `x = x0 + J·p`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct JacobianFit {
    /// Row i: ∂x_i/∂p_j.
    pub jacobian: [[f64; 3]; 3],
    pub offset_um: [f64; 3],
    /// Singular values of the design matrix `[pᵀ 1]` (largest first).
    pub singular_values: Vec<f64>,
}

/// The smallest `σ_min/σ_max` of the design matrix [`fit_jacobian`] accepts.
pub const MIN_SAMPLE_RCOND: f64 = 1e-9;

/// Fits `x = x0 + J·p` to `(p, x)` pairs by SVD least squares. Fewer than 4
/// samples, or samples whose displacements do not span 3D (all on a plane or
/// a line, one channel never moved), are an [`Error::InvalidParameter`].
pub fn fit_jacobian(samples: &[([f64; 3], [f64; 3])]) -> Result<JacobianFit> {
    let n = samples.len();
    if n < 4 {
        return Err(Error::InvalidParameter(format!(
            "Jacobian fit needs at least 4 samples (12 unknowns, 3 per sample), got {n}"
        )));
    }
    if !samples
        .iter()
        .all(|(p, x)| p.iter().chain(x).all(|v| v.is_finite()))
    {
        return Err(Error::InvalidParameter(
            "Jacobian fit: a sample is not finite".into(),
        ));
    }
    // Centre and scale the displacements so the rank test is scale-free.
    let mut a = DMatrix::<f64>::zeros(n, 4);
    let mut b = DMatrix::<f64>::zeros(n, 3);
    for (i, (p, x)) in samples.iter().enumerate() {
        for j in 0..3 {
            a[(i, j)] = p[j];
            b[(i, j)] = x[j];
        }
        a[(i, 3)] = 1.0;
    }
    let svd = a.clone().svd(true, true);
    let sv: Vec<f64> = {
        let mut v: Vec<f64> = svd.singular_values.iter().copied().collect();
        v.sort_by(|x, y| y.total_cmp(x));
        v
    };
    let (smax, smin) = (sv[0], sv[sv.len() - 1]);
    if smax.is_nan() || smax <= 0.0 || smin < MIN_SAMPLE_RCOND * smax {
        return Err(Error::InvalidParameter(format!(
            "calibration samples are rank-deficient (singular values {smin:.3e}..{smax:.3e}): \
             the piezo displacements must span all three channels; sample more varied voltages"
        )));
    }
    let sol = svd
        .solve(&b, MIN_SAMPLE_RCOND * smax)
        .map_err(|e| Error::InvalidParameter(format!("Jacobian fit: {e}")))?;
    // sol is 4×3: rows p1, p2, p3, 1; column i is axis i.
    let jacobian = std::array::from_fn(|i| std::array::from_fn(|j| sol[(j, i)]));
    let offset_um = std::array::from_fn(|i| sol[(3, i)]);
    Ok(JacobianFit {
        jacobian,
        offset_um,
        singular_values: sv,
    })
}

/// A tip's command: piezo displacements and their voltages.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PiezoCommand {
    /// Gauge displacement targets, µm.
    pub displacement_um: [f64; 3],
    /// The voltages of the targets on the channels' nominal linear scale
    /// (`150·(p − p_min)/(p_max − p_min)`); with hysteresis, servo on the
    /// gauges to the displacements instead.
    pub volts: [f64; 3],
}

/// A module's calibration, saved and loaded as JSON.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calibration {
    /// `upper` or `lower`.
    pub needle: Needle,
    pub jacobian: [[f64; 3]; 3],
    pub offset_um: [f64; 3],
    /// Gauge displacements of the reference posture (all channels 75 V).
    pub rest_displacement_um: [f64; 3],
    /// Gauge readings at 0 V and 150 V per channel, µm: the limits.
    pub limits_um: [[f64; 2]; 3],
}

impl Calibration {
    /// The tip the model predicts at gauge displacements `p`, µm.
    pub fn predict(&self, p: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|i| {
            self.offset_um[i] + (0..3).map(|j| self.jacobian[i][j] * p[j]).sum::<f64>()
        })
    }

    /// The piezo command that moves the tip by `delta_um` from the reference
    /// posture: `p = p_rest + J⁻¹·Δ` (paper A §V.B's instruction through the
    /// Jacobian). A command beyond a channel's 0–150 V range is an
    /// [`Error::InvalidParameter`] that says which channel and by how much.
    pub fn command(&self, delta_um: [f64; 3]) -> Result<PiezoCommand> {
        if !delta_um.iter().all(|v| v.is_finite()) {
            return Err(Error::InvalidParameter(format!(
                "tip displacement {delta_um:?} is not finite"
            )));
        }
        let j = Matrix3::from_fn(|r, c| self.jacobian[r][c]);
        let dp = j
            .lu()
            .solve(&Vector3::from(delta_um))
            .ok_or_else(|| Error::InvalidParameter("the calibrated Jacobian is singular".into()))?;
        let p: [f64; 3] = std::array::from_fn(|k| self.rest_displacement_um[k] + dp[k]);
        let mut volts = [0.0; 3];
        for k in 0..3 {
            let [lo, hi] = self.limits_um[k];
            let (a, b) = (lo.min(hi), lo.max(hi));
            if p[k] < a || p[k] > b {
                return Err(Error::InvalidParameter(format!(
                    "tip displacement {:?} µm needs channel {k} at {:.2} µm, outside its {:.2}..{:.2} µm range",
                    delta_um, p[k], a, b
                )));
            }
            volts[k] = MAX_VOLTS * (p[k] - lo) / (hi - lo);
        }
        Ok(PiezoCommand {
            displacement_um: p,
            volts,
        })
    }

    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        crate::io::write_atomic(path, |w| {
            serde_json::to_writer_pretty(&mut *w, self).map_err(|e| Error::Decode {
                path: path.to_path_buf(),
                message: e.to_string(),
            })
        })
    }

    pub fn load(path: impl AsRef<Path>) -> Result<Calibration> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        serde_json::from_str(&text).map_err(|e| Error::Decode {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }
}

/// Options of [`calibrate`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CalibrationOptions {
    /// Sample voltages (25 in paper A §V.B).
    pub samples: usize,
    /// Commanded moves for the instruction error.
    pub instructions: usize,
    /// The sweep around the tip: SWING 60 µm, FRAME 2 (1 µm planes, paper
    /// A §V.B's step; the paper swept ±40 µm).
    pub swing_um: f64,
    pub frame: u32,
    /// Side of the camera's region of interest around the tip, pixels (0:
    /// the full sensor); it follows the tip.
    pub roi_px: u32,
    /// Sweeps per measured tip position, averaged (the template locator's
    /// error is mostly per sweep: camera noise).
    pub repeats: usize,
    /// Sample voltages are drawn uniformly in [lo, hi] V.
    pub volts_range: [f64; 2],
    /// Commanded moves are drawn with displacements within this fraction of
    /// each channel's range around its middle.
    pub instruction_span: f64,
    /// Drive the instruction moves by the gauges (`true`) or by the nominal
    /// voltages open loop, as paper A did.
    pub closed_loop: bool,
    /// FAM voltages that take the upper needle out of the image before
    /// calibrating the lower one (`None`: the FAM's rest, PZT1 0 V, which
    /// lifts it 100–200 µm above the lower tip's sweep; see
    /// [`fam::clear_volts`] for one that also moves it aside).
    pub clear_fam_volts: Option<[f64; 3]>,
    pub seed: u64,
    pub servo: ServoOptions,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        CalibrationOptions {
            samples: 25,
            instructions: 15,
            swing_um: 60.0,
            frame: 2,
            roi_px: 160,
            repeats: 2,
            volts_range: [0.0, 150.0],
            instruction_span: 0.7,
            closed_loop: true,
            clear_fam_volts: None,
            seed: 1,
            servo: ServoOptions::default(),
        }
    }
}

/// One commanded move.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Instruction {
    /// The commanded tip position, µm.
    pub command_um: [f64; 3],
    /// Where the tip was measured, µm.
    pub actual_um: [f64; 3],
    pub volts: [f64; 3],
}

/// Mean and SD of an error, µm.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ErrorStats {
    pub mean: f64,
    pub sd: f64,
}

impl ErrorStats {
    pub fn of(errors: &[f64]) -> Self {
        let (mean, sd) = mean_sd(errors);
        ErrorStats { mean, sd }
    }
}

/// What [`calibrate`] measured (paper A Table I, Fig. 12, Fig. 13).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CalibrationReport {
    pub calibration: Calibration,
    pub samples: Vec<Sample>,
    /// Samples where the tip was not found (skipped).
    pub samples_lost: usize,
    /// `x0 + J·p_i` of every sample, µm (Fig. 12's theoretical value).
    pub reprojected_um: Vec<[f64; 3]>,
    pub reprojection_error_um: ErrorStats,
    pub instructions: Vec<Instruction>,
    pub instruction_error_um: ErrorStats,
    pub singular_values: Vec<f64>,
    pub sweeps: usize,
}

/// The mean tip over `repeats` sweeps around `at`.
fn measure<S: TipSensor>(
    rig: &mut dyn Rig,
    sensor: &mut S,
    template: &S::Template,
    spec: SweepSpec,
    at: [f64; 3],
    opts: &CalibrationOptions,
    sweeps: &mut usize,
) -> Result<[f64; 3]> {
    let n = opts.repeats.max(1);
    let mut sum = [0.0; 3];
    for _ in 0..n {
        let sw = grab_window(rig, spec, [at[0], at[1]], opts.roi_px)?;
        *sweeps += 1;
        sum = add(sum, sensor.template_tip(template, &sw)?.tip_um);
    }
    Ok(std::array::from_fn(|i| sum[i] / n as f64))
}

/// Paper A §V: calibrates the module of `needle`, whose tip is near
/// `tip_guess_um` (from the fine adjustment).
///
/// 1. The other needle is moved out of the image with the FAM (only the
///    upper one can be: calibrating the upper module leaves the lower glass
///    where it is).
/// 2. The module's channels are driven to 0 and 150 V to read their gauge
///    limits (a channel whose gauge does not move is an [`Error::Device`]),
///    then rest at 75 V; a narrow sweep around the tip gives its template.
/// 3. `samples` seeded voltage triples (paper A: 25), open loop; at each,
///    the gauges and the tip by template matching and partial-image IQM
///    (§V.A); the sweep follows the tip in z.
/// 4. [`fit_jacobian`]; re-projection errors.
/// 5. `instructions` commanded moves through [`Calibration::command`], the
///    tip measured after each: the instruction error.
pub fn calibrate<S: TipSensor>(
    rig: &mut dyn Rig,
    sensor: &mut S,
    needle: Needle,
    tip_guess_um: [f64; 3],
    opts: &CalibrationOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<CalibrationReport> {
    if opts.samples < 4 {
        return Err(Error::InvalidParameter(format!(
            "calibration needs at least 4 samples, {} asked",
            opts.samples
        )));
    }
    let [vlo, vhi] = opts.volts_range;
    if !(vlo.is_finite() && vhi.is_finite() && 0.0 <= vlo && vlo < vhi && vhi <= MAX_VOLTS) {
        return Err(Error::InvalidParameter(format!(
            "calibration voltage range {:?}",
            opts.volts_range
        )));
    }
    if !tip_guess_um.iter().all(|v| v.is_finite()) {
        return Err(Error::InvalidParameter(format!(
            "tip guess {tip_guess_um:?}"
        )));
    }
    let mut sweeps = 0usize;
    let spec = |z: f64| SweepSpec::centred(z, opts.swing_um, opts.frame);
    let window = |rig: &mut dyn Rig, at: [f64; 3]| {
        grab_window(rig, spec(at[2]), [at[0], at[1]], opts.roi_px)
    };
    let reads = opts.servo.reads;

    // 1. The other needle out of the image.
    if needle == Needle::Lower {
        let v = opts.clear_fam_volts.unwrap_or(fam::REST_VOLTS);
        progress(&format!(
            "moving the upper needle out of the image (FAM {:.0} V, {:.0} V, {:.0} V)",
            v[0], v[1], v[2]
        ));
        for (ch, volts) in v.iter().enumerate() {
            rig.fam().apply(ch, *volts)?;
        }
    }

    // 2. Limits and template.
    let mut limits = [[0.0; 2]; 3];
    for (ch, lim) in limits.iter_mut().enumerate() {
        let m = rig.module(needle);
        m.apply(ch, 0.0)?;
        lim[0] = read_gauge(m, ch, reads)?;
        m.apply(ch, MAX_VOLTS)?;
        lim[1] = read_gauge(m, ch, reads)?;
        m.apply(ch, 75.0)?;
        if (lim[1] - lim[0]).abs() < 0.1 {
            return Err(Error::Device(format!(
                "{} module channel {ch}: its strain gauge moved {:.3} µm over 0–150 V: the piezo does not move",
                needle.name(),
                lim[1] - lim[0]
            )));
        }
    }
    let mut rest = [0.0; 3];
    for (ch, r) in rest.iter_mut().enumerate() {
        *r = read_gauge(rig.module(needle), ch, reads)?;
    }
    progress(&format!("taking a template of the {} tip", needle.name()));
    let sw = window(rig, tip_guess_um)?;
    sweeps += 1;
    let guess_tip = crate::locate::Tip {
        name: needle.name().into(),
        tip_um: tip_guess_um,
        tip_px: [
            tip_guess_um[0] / sw.um_per_px - 0.5,
            tip_guess_um[1] / sw.um_per_px - 0.5,
        ],
        inclination_deg: None,
        method: crate::locate::Method::Silhouette,
        confidence: 1.0,
    };
    let template = sensor.capture(needle.name(), &sw, &guess_tip)?;
    let mut track = sensor.template_tip(&template, &sw)?.tip_um;

    // 3. Samples.
    let mut rng = Rng::stream(opts.seed, &[0xCA11B]);
    let mut samples = Vec::new();
    let mut lost = 0;
    for s in 0..opts.samples {
        let volts: [f64; 3] = std::array::from_fn(|_| rng.range(vlo, vhi));
        let m = rig.module(needle);
        let mut p = [0.0; 3];
        for (ch, v) in volts.iter().enumerate() {
            m.apply(ch, *v)?;
        }
        for (ch, pc) in p.iter_mut().enumerate() {
            *pc = read_gauge(rig.module(needle), ch, reads)?;
        }
        match measure(
            rig,
            sensor,
            &template,
            spec(track[2]),
            track,
            opts,
            &mut sweeps,
        ) {
            Ok(t) => {
                track = t;
                samples.push(Sample {
                    volts,
                    displacement_um: p,
                    tip_um: t,
                });
            }
            Err(Error::NotFound(m)) => {
                lost += 1;
                progress(&format!("sample {}: tip not found ({m})", s + 1));
            }
            Err(e) => return Err(e),
        }
        if (s + 1) % 5 == 0 || s + 1 == opts.samples {
            progress(&format!("sample {}/{}", s + 1, opts.samples));
        }
    }
    if samples.len() < opts.samples.div_ceil(2).max(4) {
        return Err(Error::NotFound(format!(
            "{} tip lost from view in {lost} of {} calibration samples",
            needle.name(),
            opts.samples
        )));
    }

    // 4. Fit.
    let pairs: Vec<([f64; 3], [f64; 3])> = samples
        .iter()
        .map(|s| (s.displacement_um, s.tip_um))
        .collect();
    let fit = fit_jacobian(&pairs)?;
    let calibration = Calibration {
        needle,
        jacobian: fit.jacobian,
        offset_um: fit.offset_um,
        rest_displacement_um: rest,
        limits_um: limits,
    };
    let reprojected: Vec<[f64; 3]> = samples
        .iter()
        .map(|s| calibration.predict(s.displacement_um))
        .collect();
    let re: Vec<f64> = samples
        .iter()
        .zip(&reprojected)
        .map(|(s, r)| norm(sub(*r, s.tip_um)))
        .collect();
    let reprojection = ErrorStats::of(&re);
    progress(&format!(
        "Jacobian fitted: re-projection error {:.2} ± {:.2} µm",
        reprojection.mean, reprojection.sd
    ));

    // 5. Instructions.
    let x_rest = calibration.predict(rest);
    let mut instructions = Vec::new();
    for _ in 0..opts.instructions {
        let p_goal: [f64; 3] = std::array::from_fn(|k| {
            let [lo, hi] = limits[k];
            let mid = (lo + hi) / 2.0;
            mid + (hi - lo) * opts.instruction_span / 2.0 * rng.range(-1.0, 1.0)
        });
        let delta = sub(calibration.predict(p_goal), x_rest);
        let cmd = calibration.command(delta)?;
        let mut volts = cmd.volts;
        for ch in 0..3 {
            if opts.closed_loop {
                let [lo, hi] = limits[ch];
                volts[ch] = servo(
                    rig.module(needle),
                    ch,
                    cmd.displacement_um[ch],
                    (hi - lo) / MAX_VOLTS,
                    &opts.servo,
                )?;
            } else {
                rig.module(needle).apply(ch, cmd.volts[ch])?;
            }
        }
        let t = measure(
            rig,
            sensor,
            &template,
            spec(track[2]),
            track,
            opts,
            &mut sweeps,
        )?;
        track = t;
        instructions.push(Instruction {
            command_um: add(x_rest, delta),
            actual_um: t,
            volts,
        });
    }
    let ie: Vec<f64> = instructions
        .iter()
        .map(|i| norm(sub(i.actual_um, i.command_um)))
        .collect();
    let instruction = ErrorStats::of(&ie);
    progress(&format!(
        "instruction error {:.2} ± {:.2} µm over {} moves",
        instruction.mean,
        instruction.sd,
        instructions.len()
    ));
    for ch in 0..3 {
        rig.module(needle).apply(ch, 75.0)?;
    }
    Ok(CalibrationReport {
        calibration,
        samples,
        samples_lost: lost,
        reprojected_um: reprojected,
        reprojection_error_um: reprojection,
        instructions,
        instruction_error_um: instruction,
        singular_values: fit.singular_values,
        sweeps,
    })
}
