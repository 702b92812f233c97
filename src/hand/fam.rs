//! Fine adjustment with the fine adjustment module (FAM), paper A §IV.
//!
//! The FAM moves the upper needle along three piezo directions that are not
//! orthogonal. With `d` the vector from the upper tip to the lower tip and
//! `t1, t2, t3` the FAM's workspace vectors (the upper tip's motion when a
//! piezo goes 0 → 150 V, §IV.B), Eq. (2)
//!
//! ```text
//!     d = α·t1 − β·t2 − γ·t3
//! ```
//!
//! is solved for `(α, β, γ)` ([`solve_coefficients`]) and checked against
//! Eq. (3) ([`check_eq3`]): `0 ≤ α ≤ 1`, `−½ ≤ β ≤ ½`, `−½ ≤ γ ≤ ½`.
//!
//! **Coefficients to volts.** The ranges of Eq. (3) say where the FAM rests:
//! PZT1 at 0 V (α = 0, it can only push the upper needle along t1), PZT2 and
//! PZT3 in the middle of their range, 75 V (β = γ = 0), so that ±½ reach both
//! ends. `−β·t2` is PZT2 moving by `−β` of its 0 → 150 V stroke from rest:
//!
//! ```text
//!     V1 = 150·α        V2 = 75 − 150·β        V3 = 75 − 150·γ      (nominal)
//! ```
//!
//! so β = +½ is 0 V and β = −½ is 150 V. These are the voltages of a
//! hysteresis-free linear piezo. Because the real (and simulated) piezos have
//! hysteresis, [`fine_adjust`] applies the same fractions of each stroke as
//! strain-gauge targets (`g1 = g1_rest + α·s1`, `g2 = g2_rest − β·s2`,
//! `g3 = g3_rest − γ·s3`, `s_k` the gauge's 0 → 150 V range) through
//! [`super::servo`], and reports the voltages that reached them.
//!
//! When Eq. (3) fails, [`realign_hint`] says how far and which way to move
//! the upper needle by hand so that it holds.

use nalgebra::{Matrix3, Vector3};

use super::sensor::TipSensor;
use super::{
    add, grab_sweep, grab_window, norm, read_gauge, scale, servo, sub, Rig, ServoOptions, Sweep,
    SweepSpec, MAX_VOLTS,
};
use crate::error::{Error, Result};
use crate::locate::Tip;

/// `(α, β, γ)` of Eq. (2).
pub type Coefficients = [f64; 3];

/// The smallest `σ_min/σ_max` of `[t1, −t2, −t3]` accepted by
/// [`solve_coefficients`].
pub const MIN_RCOND: f64 = 1e-3;

/// Solves Eq. (2), `d = α·t1 − β·t2 − γ·t3`, for `(α, β, γ)`. Workspace
/// vectors that are (nearly) coplanar or zero give no unique answer: an
/// [`Error::InvalidParameter`] naming the condition, when the smallest
/// singular value of `[t1, −t2, −t3]` is below [`MIN_RCOND`] of the largest.
pub fn solve_coefficients(d: [f64; 3], t: [[f64; 3]; 3]) -> Result<Coefficients> {
    let all = d.iter().chain(t.iter().flatten());
    if !all.clone().all(|v| v.is_finite()) {
        return Err(Error::InvalidParameter(format!(
            "FAM solve: d {d:?} and workspace vectors {t:?} must be finite"
        )));
    }
    let m = Matrix3::from_columns(&[
        Vector3::from(t[0]),
        -Vector3::from(t[1]),
        -Vector3::from(t[2]),
    ]);
    let sv = m.singular_values();
    let (smax, smin) = (sv.max(), sv.min());
    if smax.is_nan() || smax <= 0.0 || smin < MIN_RCOND * smax {
        return Err(Error::InvalidParameter(format!(
            "FAM workspace vectors are degenerate (coplanar or zero): singular values {:.3e}..{:.3e} µm, \
             Eq. (2) has no unique solution",
            smin, smax
        )));
    }
    let c = m
        .lu()
        .solve(&Vector3::from(d))
        .ok_or_else(|| Error::InvalidParameter("FAM workspace vectors are singular".into()))?;
    Ok([c[0], c[1], c[2]])
}

/// The bounds of Eq. (3): `[lo, hi]` of α, β, γ.
pub const EQ3_BOUNDS: [[f64; 2]; 3] = [[0.0, 1.0], [-0.5, 0.5], [-0.5, 0.5]];

/// The result of checking Eq. (3).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Eq3Check {
    pub feasible: bool,
    /// One line per bound broken, e.g. `β = 0.73 > ½`.
    pub violations: Vec<String>,
}

/// Checks Eq. (3): `0 ≤ α ≤ 1`, `−½ ≤ β ≤ ½`, `−½ ≤ γ ≤ ½`.
pub fn check_eq3(c: Coefficients) -> Eq3Check {
    let names = ["α", "β", "γ"];
    let shown = [["0", "1"], ["−½", "½"], ["−½", "½"]];
    let mut violations = Vec::new();
    for k in 0..3 {
        let [lo, hi] = EQ3_BOUNDS[k];
        if c[k] < lo || c[k].is_nan() {
            violations.push(format!("{} = {:.3} < {}", names[k], c[k], shown[k][0]));
        } else if c[k] > hi {
            violations.push(format!("{} = {:.3} > {}", names[k], c[k], shown[k][1]));
        }
    }
    Eq3Check {
        feasible: violations.is_empty(),
        violations,
    }
}

/// The nominal voltages of the coefficients (module docs):
/// `[150·α, 75 − 150·β, 75 − 150·γ]`, clamped to 0–150 V.
pub fn coefficients_to_volts(c: Coefficients) -> [f64; 3] {
    [
        (MAX_VOLTS * c[0]).clamp(0.0, MAX_VOLTS),
        (REST_VOLTS[1] - MAX_VOLTS * c[1]).clamp(0.0, MAX_VOLTS),
        (REST_VOLTS[2] - MAX_VOLTS * c[2]).clamp(0.0, MAX_VOLTS),
    ]
}

/// The FAM's rest voltages that the ranges of Eq. (3) imply.
pub const REST_VOLTS: [f64; 3] = [0.0, 75.0, 75.0];

/// How to re-align the upper needle by hand when Eq. (3) fails.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RealignHint {
    /// Move the upper needle by this much, µm (x, y, z).
    pub move_um: [f64; 3],
    pub message: String,
}

/// When Eq. (3) fails: the FAM can bring the upper tip to `M·c'` with `c'`
/// the coefficients clamped into Eq. (3)'s ranges shrunk by `margin` (0.05:
/// 5 % inside each bound, so that the new solve is comfortably feasible);
/// the rest, `d − M·c'`, is what the operator moves by hand.
pub fn realign_hint(d: [f64; 3], t: [[f64; 3]; 3], c: Coefficients, margin: f64) -> RealignHint {
    let cc: [f64; 3] = std::array::from_fn(|k| {
        let [lo, hi] = EQ3_BOUNDS[k];
        let m = margin * (hi - lo);
        c[k].clamp(lo + m, hi - m)
    });
    let reach = add(
        scale(t[0], cc[0]),
        add(scale(t[1], -cc[1]), scale(t[2], -cc[2])),
    );
    let mv = sub(d, reach);
    let axes = ["x", "y", "z"];
    let parts: Vec<String> = (0..3)
        .filter(|&i| mv[i].abs() >= 0.5)
        .map(|i| {
            format!(
                "{:.0} µm in {}{}",
                mv[i].abs(),
                if mv[i] < 0.0 { "−" } else { "+" },
                axes[i]
            )
        })
        .collect();
    let why = check_eq3(c).violations.join(", ");
    let message = if parts.is_empty() {
        format!("Eq. (3) fails ({why}): re-align the needles by hand and run again")
    } else {
        format!(
            "Eq. (3) fails ({why}): move the upper needle {} by hand, then run again",
            parts.join(" and ")
        )
    };
    RealignHint {
        move_um: mv,
        message,
    }
}

/// Options of [`fine_adjust`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FineAdjustOptions {
    /// The wide sweep that sees both needles and the FAM's whole workspace
    /// (paper A: tips 100–200 µm apart in z; the FAM's PZT1 moves the upper
    /// one by up to its stroke). Default: z −120…+277 µm, 240 planes 1.67 µm
    /// apart.
    pub wide: SweepSpec,
    /// The narrow sweep (SWING, FRAME) centred on a tip to measure it
    /// finely: 60 µm, FRAME 2, 1 µm planes (paper A §V.B's step).
    pub narrow_swing_um: f64,
    pub narrow_frame: u32,
    /// FRAME of the tracking sweeps over `wide`'s span (4: 120 planes,
    /// 3.3 µm apart; the workspace vectors need ~1 %, the refinement
    /// corrects the rest).
    pub track_frame: u32,
    /// Side of the camera's region of interest for the narrow sweeps, pixels
    /// (0: the full sensor).
    pub roi_px: u32,
    /// Voltage steps of each workspace measurement 0 → 150 V (paper A
    /// §IV.B): the upper tip is tracked at each.
    pub workspace_steps: usize,
    /// A tip closer than this to the image border is taken as lost, pixels.
    pub border_margin_px: f64,
    /// Measure-and-correct iterations after the first adjustment. Default 0:
    /// with the two tips on top of each other the template can lock onto
    /// the other tip, so the measured residual is off by up to ~3.6 µm in x
    /// (along the needles) and correcting on it made the true residual worse
    /// (20 simulated rigs: x up to 2.6 µm with one iteration, 1.4 µm without;
    /// docs/accuracy.md). The measured residual is still reported.
    pub refine_iterations: usize,
    /// Refine only while some axis of the measured residual exceeds this, µm.
    pub refine_tolerance_um: f64,
    pub servo: ServoOptions,
}

impl Default for FineAdjustOptions {
    fn default() -> Self {
        FineAdjustOptions {
            wide: SweepSpec {
                z0_um: -120.0,
                swing_um: 400.0,
                frame: 8,
            },
            narrow_swing_um: 60.0,
            narrow_frame: 2,
            track_frame: 4,
            roi_px: 192,
            workspace_steps: 6,
            border_margin_px: 8.0,
            refine_iterations: 0,
            refine_tolerance_um: 1.0,
            servo: ServoOptions::default(),
        }
    }
}

/// One FAM piezo's measured workspace.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Workspace {
    /// t_k: the upper tip's motion over the gauge's 0 → 150 V range, µm.
    pub vector_um: [f64; 3],
    /// Tip motion per µm of gauge displacement.
    pub per_gauge_um: [f64; 3],
    /// Gauge at 0 V and at 150 V (on the way up), µm.
    pub gauge_range_um: [f64; 2],
    /// (volts, gauge µm, tip µm) of every step where the tip was found.
    pub track: Vec<(f64, f64, [f64; 3])>,
    /// Steps where the tip was out of view, or off the line of the others
    /// by more than [`TRACK_OUTLIER_UM`] (dropped).
    pub lost: usize,
}

/// What [`fine_adjust`] did.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FineAdjustment {
    pub feasible: bool,
    pub alpha: f64,
    pub beta: f64,
    pub gamma: f64,
    /// The voltages applied (strain-gauge servo); the nominal ones of the
    /// coefficients when Eq. (3) failed and nothing was applied.
    pub voltages_v: [f64; 3],
    /// Nominal voltages of the coefficients (module docs).
    pub nominal_voltages_v: [f64; 3],
    /// Lower tip − upper tip after the adjustment, measured, µm; the
    /// distance before it when nothing was applied.
    pub residual_um: [f64; 3],
    /// d before the adjustment (upper → lower, at the FAM's rest), µm.
    pub d_um: [f64; 3],
    pub initial_upper_um: [f64; 3],
    pub initial_lower_um: [f64; 3],
    pub workspace: [Workspace; 3],
    pub eq3: Eq3Check,
    pub hint: Option<RealignHint>,
    /// Refinement iterations done.
    pub refinements: usize,
    /// Sweeps grabbed.
    pub sweeps: usize,
}

/// A tip further than this from the line fit of a workspace track is an
/// outlier (the moving needle crossing the other one), µm.
pub const TRACK_OUTLIER_UM: f64 = 3.0;

/// Line fit of tip position on gauge displacement, robust: the worst point
/// is dropped while it lies more than [`TRACK_OUTLIER_UM`] off the line and
/// more than 3 points remain. Returns the slope and the points dropped.
fn robust_slope(track: &mut Vec<(f64, f64, [f64; 3])>) -> ([f64; 3], usize) {
    let mut dropped = 0;
    loop {
        let (per, icpt) = line_fit(track);
        if track.len() <= 3 {
            return (per, dropped);
        }
        let off = |t: &(f64, f64, [f64; 3])| {
            let p: [f64; 3] = std::array::from_fn(|i| icpt[i] + per[i] * t.1);
            norm(sub(p, t.2))
        };
        let (worst, e) = track
            .iter()
            .enumerate()
            .map(|(i, t)| (i, off(t)))
            .fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
        if e <= TRACK_OUTLIER_UM {
            return (per, dropped);
        }
        track.remove(worst);
        dropped += 1;
    }
}

/// Least-squares line of tip on gauge: slope and intercept per axis.
fn line_fit(track: &[(f64, f64, [f64; 3])]) -> ([f64; 3], [f64; 3]) {
    let s = slope(track);
    let n = track.len() as f64;
    let gm = track.iter().map(|t| t.1).sum::<f64>() / n;
    let icpt = std::array::from_fn(|i| track.iter().map(|t| t.2[i]).sum::<f64>() / n - s[i] * gm);
    (s, icpt)
}

/// Line fit of tip position on gauge displacement: the slope per axis.
fn slope(track: &[(f64, f64, [f64; 3])]) -> [f64; 3] {
    let n = track.len() as f64;
    let gm = track.iter().map(|t| t.1).sum::<f64>() / n;
    let var: f64 = track.iter().map(|t| (t.1 - gm).powi(2)).sum();
    std::array::from_fn(|i| {
        let xm = track.iter().map(|t| t.2[i]).sum::<f64>() / n;
        track
            .iter()
            .map(|t| (t.1 - gm) * (t.2[i] - xm))
            .sum::<f64>()
            / var
    })
}

fn in_view(tip: &Tip, sweep: &Sweep, margin_px: f64) -> bool {
    let (w, h) = (sweep.aif.width() as f64, sweep.aif.height() as f64);
    let x = tip.tip_px[0] - sweep.origin_px[0] as f64;
    let y = tip.tip_px[1] - sweep.origin_px[1] as f64;
    x >= margin_px && y >= margin_px && x <= w - 1.0 - margin_px && y <= h - 1.0 - margin_px
}

fn grab(count: &mut usize, rig: &mut dyn Rig, spec: SweepSpec) -> Result<Sweep> {
    *count += 1;
    grab_sweep(rig, spec)
}

/// A narrow sweep through the camera's ROI around `at`.
fn grab_at(
    count: &mut usize,
    opts: &FineAdjustOptions,
    rig: &mut dyn Rig,
    z: f64,
    at: [f64; 3],
) -> Result<Sweep> {
    *count += 1;
    let spec = SweepSpec::centred(z, opts.narrow_swing_um, opts.narrow_frame);
    grab_window(rig, spec, [at[0], at[1]], opts.roi_px)
}

/// Paper A §IV.D: the automated fine adjustment, from the rig as the
/// operator left it (FAM at rest, needles roughly aligned by hand).
///
/// 1. One wide sweep; both tips located (§III.D), kept as the background.
/// 2. Each FAM piezo driven 0 → 150 V in steps (PZT2 and PZT3 first down
///    from their 75 V rest), the upper tip tracked by background subtraction
///    (§IV.B); `t_k` from a line fit of tip on gauge over the steps it was in
///    view, scaled to the gauge's 0 → 150 V range. A piezo whose gauge does
///    not move, or a needle that does not follow, is an [`Error::Device`];
///    a tip lost at all but one step is [`Error::NotFound`].
/// 3. Back to rest; `d` = lower − upper, the upper corrected by the gauges'
///    rest readings (hysteresis leaves them off their first values).
/// 4. Eq. (2) solved, Eq. (3) checked; when it fails, nothing is moved and
///    the result carries [`RealignHint`].
/// 5. The coefficients applied as gauge targets; the upper tip's motion
///    measured by template matching in narrow sweeps (before and after, so
///    the method's bias cancels) gives the residual; refined
///    `refine_iterations` times by solving Eq. (2) for the residual.
pub fn fine_adjust<S: TipSensor>(
    rig: &mut dyn Rig,
    sensor: &mut S,
    opts: &FineAdjustOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<FineAdjustment> {
    opts.wide.validate()?;
    if opts.workspace_steps < 2 {
        return Err(Error::InvalidParameter(
            "fine adjustment: workspace_steps must be ≥ 2".into(),
        ));
    }
    let mut sweeps = 0usize;
    for (ch, v) in REST_VOLTS.iter().enumerate() {
        rig.fam().apply(ch, *v)?;
    }
    let reads = opts.servo.reads;
    let g_init: [f64; 3] = {
        let mut g = [0.0; 3];
        for (ch, gi) in g.iter_mut().enumerate() {
            *gi = read_gauge(rig.fam(), ch, reads)?;
        }
        g
    };
    progress("locating both tips (wide sweep)");
    let background = grab(&mut sweeps, rig, opts.wide)?;
    let [upper0, lower0] = sensor.both_tips(&background)?;
    progress(&format!(
        "upper tip ({:.1}, {:.1}, {:.1}) µm, lower tip ({:.1}, {:.1}, {:.1}) µm",
        upper0.tip_um[0],
        upper0.tip_um[1],
        upper0.tip_um[2],
        lower0.tip_um[0],
        lower0.tip_um[1],
        lower0.tip_um[2]
    ));

    // 2. Workspaces.
    let track_spec = SweepSpec {
        frame: opts.track_frame,
        ..opts.wide
    };
    let mut workspace: Vec<Workspace> = Vec::new();
    for (ch, &rest_v) in REST_VOLTS.iter().enumerate() {
        let mut track = vec![];
        let mut lost = 0;
        let mut g_range = [0.0; 2];
        let steps = opts.workspace_steps;
        if ch == 0 {
            track.push((0.0, g_init[0], upper0.tip_um));
        }
        for s in 0..=steps {
            if ch == 0 && s == 0 {
                g_range[0] = g_init[0];
                continue;
            }
            let v = MAX_VOLTS * s as f64 / steps as f64;
            rig.fam().apply(ch, v)?;
            let g = read_gauge(rig.fam(), ch, reads)?;
            if s == 0 {
                g_range[0] = g;
            }
            if s == steps {
                g_range[1] = g;
            }
            let sw = grab(&mut sweeps, rig, track_spec)?;
            match sensor.moving_tip(&sw, &background) {
                Ok(t) if in_view(&t, &sw, opts.border_margin_px) => track.push((v, g, t.tip_um)),
                Ok(_) | Err(Error::NotFound(_)) => lost += 1,
                Err(e) => return Err(e),
            }
        }
        rig.fam().apply(ch, rest_v)?;
        let stroke = g_range[1] - g_range[0];
        if stroke.abs() < 0.01 * opts.wide.swing_um.max(1.0) || stroke.abs() < 1.0 {
            return Err(Error::Device(format!(
                "FAM PZT{}: its strain gauge moved {stroke:.2} µm over 0–150 V: the piezo does not move",
                ch + 1
            )));
        }
        if track.len() < 2 {
            return Err(Error::NotFound(format!(
                "FAM PZT{}: the upper tip was out of view at {lost} of {} steps: cannot measure its workspace",
                ch + 1,
                steps + 1
            )));
        }
        let span = track.iter().map(|t| t.1).fold(f64::NEG_INFINITY, f64::max)
            - track.iter().map(|t| t.1).fold(f64::INFINITY, f64::min);
        if span < 0.2 * stroke.abs() {
            return Err(Error::NotFound(format!(
                "FAM PZT{}: the upper tip was in view over only {span:.1} of {stroke:.1} µm of its stroke",
                ch + 1
            )));
        }
        let (per, outliers) = robust_slope(&mut track);
        lost += outliers;
        let t = scale(per, stroke);
        let moved = norm(sub(track[track.len() - 1].2, track[0].2));
        if moved < 1.0 {
            return Err(Error::Device(format!(
                "FAM PZT{}: the gauge moved {span:.1} µm but the upper tip only {moved:.2} µm: the needle is not held",
                ch + 1
            )));
        }
        progress(&format!(
            "t{} = ({:.1}, {:.1}, {:.1}) µm ({} steps in view, {lost} lost or dropped)",
            ch + 1,
            t[0],
            t[1],
            t[2],
            track.len()
        ));
        workspace.push(Workspace {
            vector_um: t,
            per_gauge_um: per,
            gauge_range_um: g_range,
            track,
            lost,
        });
    }
    let workspace: [Workspace; 3] = workspace
        .try_into()
        .map_err(|_| Error::InvalidParameter("three workspaces".into()))?;
    let tv: [[f64; 3]; 3] = std::array::from_fn(|k| workspace[k].vector_um);
    let strokes: [f64; 3] =
        std::array::from_fn(|k| workspace[k].gauge_range_um[1] - workspace[k].gauge_range_um[0]);

    // 3. At rest again: the upper tip from the gauges.
    let mut g_rest = [0.0; 3];
    for (ch, g) in g_rest.iter_mut().enumerate() {
        *g = read_gauge(rig.fam(), ch, reads)?;
    }
    let mut upper_rest = upper0.tip_um;
    for k in 0..3 {
        upper_rest = add(
            upper_rest,
            scale(workspace[k].per_gauge_um, g_rest[k] - g_init[k]),
        );
    }
    let d = sub(lower0.tip_um, upper_rest);
    let c = solve_coefficients(d, tv)?;
    let eq3 = check_eq3(c);
    let nominal = coefficients_to_volts(c);
    progress(&format!(
        "d = ({:.1}, {:.1}, {:.1}) µm: α = {:.3}, β = {:.3}, γ = {:.3}",
        d[0], d[1], d[2], c[0], c[1], c[2]
    ));
    let mut out = FineAdjustment {
        feasible: eq3.feasible,
        alpha: c[0],
        beta: c[1],
        gamma: c[2],
        voltages_v: nominal,
        nominal_voltages_v: nominal,
        residual_um: d,
        d_um: d,
        initial_upper_um: upper0.tip_um,
        initial_lower_um: lower0.tip_um,
        workspace,
        eq3,
        hint: None,
        refinements: 0,
        sweeps: 0,
    };
    if !out.feasible {
        let hint = realign_hint(d, tv, c, 0.05);
        progress(&hint.message);
        out.hint = Some(hint);
        out.sweeps = sweeps;
        return Ok(out);
    }

    // 5. Apply, measure, refine.
    let template = sensor.capture("upper", &background, &upper0)?;
    let rest_sweep = grab_at(&mut sweeps, opts, rig, upper_rest[2], upper_rest)?;
    let upper_rest_t = sensor.template_tip(&template, &rest_sweep)?.tip_um;
    let mut coeffs = c;
    let mut volts = nominal;
    let mut residual = d;
    for it in 0..=opts.refine_iterations {
        let targets = [
            g_rest[0] + coeffs[0] * strokes[0],
            g_rest[1] - coeffs[1] * strokes[1],
            g_rest[2] - coeffs[2] * strokes[2],
        ];
        for ch in 0..3 {
            volts[ch] = servo(
                rig.fam(),
                ch,
                targets[ch],
                strokes[ch] / MAX_VOLTS,
                &opts.servo,
            )?;
        }
        let sw = grab_at(&mut sweeps, opts, rig, lower0.tip_um[2], lower0.tip_um)?;
        let now = sensor.template_tip(&template, &sw)?.tip_um;
        let upper_now = add(upper_rest, sub(now, upper_rest_t));
        residual = sub(lower0.tip_um, upper_now);
        progress(&format!(
            "applied {:.1} V, {:.1} V, {:.1} V: residual ({:.2}, {:.2}, {:.2}) µm",
            volts[0], volts[1], volts[2], residual[0], residual[1], residual[2]
        ));
        out.refinements = it;
        if it == opts.refine_iterations
            || residual.iter().all(|r| r.abs() <= opts.refine_tolerance_um)
        {
            break;
        }
        let dc = solve_coefficients(residual, tv)?;
        let next: [f64; 3] = std::array::from_fn(|k| coeffs[k] + dc[k]);
        if !check_eq3(next).feasible {
            break;
        }
        coeffs = next;
    }
    out.alpha = coeffs[0];
    out.beta = coeffs[1];
    out.gamma = coeffs[2];
    out.voltages_v = volts;
    out.residual_um = residual;
    out.sweeps = sweeps;
    Ok(out)
}

/// FAM voltages that take the upper needle out of the lower tip's image
/// before calibrating the lower module (paper A §V): PZT1 at 0 V (α = 0,
/// the upper tip back up by its distance in z) and PZT2 at the end of its
/// range that moves it away from the lower tip in the image.
pub fn clear_volts(fa: &FineAdjustment) -> [f64; 3] {
    let t2 = fa.workspace[1].vector_um;
    let away = sub(fa.initial_upper_um, fa.initial_lower_um);
    // 150 V moves the tip by +t2/2 from rest, 0 V by −t2/2.
    let dot = t2[0] * away[0] + t2[1] * away[1];
    [0.0, if dot > 0.0 { MAX_VOLTS } else { 0.0 }, REST_VOLTS[2]]
}
