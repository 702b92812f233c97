//! `allfocus setup --sim`: paper A's automated initial setup end to end on
//! the simulated rig: fine adjustment with the FAM (§IV), then calibration
//! of the lower module's Jacobian (§V). Writes `setup.json`,
//! `calibration.json` and the plots of paper A Fig. 12 and 13.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use allfocus::hand::calib::{self, CalibrationOptions, CalibrationReport};
use allfocus::hand::fam::{self, FineAdjustOptions};
use allfocus::hand::sensor::{LocateSensor, TipSensor, TruthSensor};
use allfocus::hand::sim::{SimRig, SimRigParams};
use allfocus::hand::{Needle, Rig};
use anyhow::{bail, Context, Result};
use plotters::prelude::*;

#[derive(Debug, clap::Args)]
pub struct SetupArgs {
    /// Run on the simulated rig (no hardware driver is attached to this build).
    #[arg(long)]
    pub sim: bool,
    /// Seeds the rig: layout, hidden Jacobians, FAM directions, all noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, short, value_name = "DIR")]
    pub out: PathBuf,
    /// Calibration sample voltages (25 in paper A §V.B).
    #[arg(long, default_value_t = 25)]
    pub samples: usize,
    /// Moves commanded through the inverse Jacobian for the instruction error.
    #[arg(long, default_value_t = 15)]
    pub instructions: usize,
    /// Piezo hysteresis weight h (default 0.15: a loop 10 % of the stroke wide).
    #[arg(long, value_name = "H")]
    pub hysteresis: Option<f64>,
    /// Play of each needle in its mount, ± µm per axis (default 0.3).
    #[arg(long, value_name = "UM")]
    pub mount_play: Option<f64>,
    /// Strain-gauge noise, µm RMS (default 0.02).
    #[arg(long, value_name = "UM")]
    pub gauge_noise: Option<f64>,
    /// Command the instruction moves with open-loop voltages, as paper A did,
    /// instead of the strain-gauge loop.
    #[arg(long)]
    pub open_loop: bool,
    /// FRAME of the calibration sweeps (SWING 60 µm): 2 gives 1 µm planes.
    #[arg(long, default_value_t = 2)]
    pub calibration_frame: u32,
    /// Use the ground-truth test double instead of the locate-based sensor.
    #[arg(long)]
    pub truth_sensor: bool,
    /// Skip the calibration (fine adjustment only).
    #[arg(long, conflicts_with = "calibration_only")]
    pub no_calibration: bool,
    /// Skip the fine adjustment: locate the tips once, calibrate with the FAM
    /// at rest (for the error tables of docs/accuracy.md).
    #[arg(long)]
    pub calibration_only: bool,
}

#[derive(serde::Serialize)]
struct FineJson {
    feasible: bool,
    alpha: f64,
    beta: f64,
    gamma: f64,
    voltages_v: [f64; 3],
    residual_um: [f64; 3],
    /// Simulation only: the true residual (lower − upper tip).
    true_residual_um: [f64; 3],
    nominal_voltages_v: [f64; 3],
    d_um: [f64; 3],
    workspace_um: [[f64; 3]; 3],
    true_workspace_um: [[f64; 3]; 3],
    message: Option<String>,
    refinements: usize,
    sweeps: usize,
    seconds: f64,
}

#[derive(serde::Serialize)]
struct CalibJson<'a> {
    samples: usize,
    samples_lost: usize,
    jacobian: [[f64; 3]; 3],
    offset_um: [f64; 3],
    true_jacobian: [[f64; 3]; 3],
    reprojection_error_um: calib::ErrorStats,
    instruction_error_um: calib::ErrorStats,
    closed_loop: bool,
    sample_points: &'a [calib::Sample],
    reprojected_um: &'a [[f64; 3]],
    instruction_points: &'a [calib::Instruction],
    sweeps: usize,
    seconds: f64,
}

pub fn run(args: SetupArgs) -> Result<()> {
    if !args.sim {
        bail!("setup: no rig driver is attached to this build; run it on the simulated rig with --sim");
    }
    let mut params = SimRigParams {
        seed: args.seed,
        ..SimRigParams::default()
    };
    if let Some(h) = args.hysteresis {
        params.hysteresis = h;
    }
    if let Some(b) = args.mount_play {
        params.mount_play_um = b;
    }
    if let Some(g) = args.gauge_noise {
        params.gauge_noise_um = g;
    }
    let rig = SimRig::new(params.clone()).context("simulated rig")?;
    if args.truth_sensor {
        let sensor = TruthSensor::new(args.seed, 0.3, 0.5);
        run_with(args, rig, sensor, "truth (test double)")
    } else {
        run_with(args, rig, LocateSensor::default(), "locate")
    }
}

fn run_with<S: TipSensor>(
    args: SetupArgs,
    mut rig: SimRig,
    mut sensor: S,
    sensor_name: &str,
) -> Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let t_all = Instant::now();
    say!(
        "simulated rig, seed {}: {}x{} camera, hysteresis {:.2}, mount play ±{} µm, gauge noise {} µm; sensor: {sensor_name}",
        args.seed,
        rig.params.width,
        rig.params.height,
        rig.params.hysteresis,
        rig.params.mount_play_um,
        rig.params.gauge_noise_um
    );
    let progress = |step: &str, m: &str| {
        say!("[{:6.1} s] {step}: {m}", t_all.elapsed().as_secs_f64());
    };

    let (fine, lower_guess, clear) = if args.calibration_only {
        progress(
            "calibration",
            "locating both tips (wide sweep), FAM at rest",
        );
        let sw = allfocus::hand::grab_sweep(&mut rig, FineAdjustOptions::default().wide)?;
        let [_, lower] = sensor.both_tips(&sw).context("locating the tips")?;
        (None, lower.tip_um, fam::REST_VOLTS)
    } else {
        let (fine, fa) = fine_adjustment(&mut rig, &mut sensor, &progress)?;
        (Some(fine), fa.initial_lower_um, fam::clear_volts(&fa))
    };
    let mut cal: Option<(CalibrationReport, f64)> = None;
    if !args.no_calibration {
        let t1 = Instant::now();
        let opts = CalibrationOptions {
            samples: args.samples,
            instructions: args.instructions,
            closed_loop: !args.open_loop,
            frame: args.calibration_frame,
            clear_fam_volts: Some(clear),
            seed: args.seed,
            ..CalibrationOptions::default()
        };
        let rep = calib::calibrate(
            &mut rig,
            &mut sensor,
            Needle::Lower,
            lower_guess,
            &opts,
            &mut |m| progress("calibration", m),
        )
        .context("calibration")?;
        cal = Some((rep, t1.elapsed().as_secs_f64()));
    }

    // Outputs: everything staged, then committed together.
    let out = &args.out;
    let mut root = serde_json::json!({
        "seed": args.seed,
        "sensor": sensor_name,
        "rig": rig.params,
        "fine_adjustment": fine,
        "seconds": t_all.elapsed().as_secs_f64(),
        "render_seconds": rig.render_s,
        "sweeps_rendered": rig.renders(),
    });
    let mut staged = Vec::new();
    if let Some((rep, secs)) = &cal {
        let c = CalibJson {
            samples: rep.samples.len(),
            samples_lost: rep.samples_lost,
            jacobian: rep.calibration.jacobian,
            offset_um: rep.calibration.offset_um,
            true_jacobian: rig.modules[1].jacobian,
            reprojection_error_um: rep.reprojection_error_um,
            instruction_error_um: rep.instruction_error_um,
            closed_loop: !args.open_loop,
            sample_points: &rep.samples,
            reprojected_um: &rep.reprojected_um,
            instruction_points: &rep.instructions,
            sweeps: rep.sweeps,
            seconds: *secs,
        };
        root["calibration"] = serde_json::to_value(&c)?;
        let measured: Vec<[f64; 3]> = rep.samples.iter().map(|s| s.tip_um).collect();
        staged.push(plot_png(
            &out.join("fig12_reprojection.png"),
            "Fig. 12: theoretical (x0 + J·p) vs measured tip",
            ("theoretical", &rep.reprojected_um),
            ("measured", &measured),
        )?);
        let cmd: Vec<[f64; 3]> = rep.instructions.iter().map(|i| i.command_um).collect();
        let act: Vec<[f64; 3]> = rep.instructions.iter().map(|i| i.actual_um).collect();
        staged.push(plot_png(
            &out.join("fig13_instruction.png"),
            "Fig. 13: command vs actual tip",
            ("command", &cmd),
            ("actual", &act),
        )?);
        let cpath = out.join("calibration.json");
        let text = serde_json::to_vec_pretty(&rep.calibration)?;
        staged.push(allfocus::io::stage(&cpath, |w| {
            w.write_all(&text).map_err(|e| allfocus::Error::Io {
                path: cpath.clone(),
                source: e,
            })
        })?);
    }
    let spath = out.join("setup.json");
    let text = serde_json::to_vec_pretty(&root)?;
    staged.push(allfocus::io::stage(&spath, |w| {
        w.write_all(&text).map_err(|e| allfocus::Error::Io {
            path: spath.clone(),
            source: e,
        })
    })?);
    for s in staged {
        s.commit()?;
    }
    if let Some((rep, _)) = &cal {
        say!(
            "calibration: re-projection error {:.2} ± {:.2} µm, instruction error {:.2} ± {:.2} µm (paper A Table I: 3.04 ± 1.99, 15.78 ± 10.49)",
            rep.reprojection_error_um.mean,
            rep.reprojection_error_um.sd,
            rep.instruction_error_um.mean,
            rep.instruction_error_um.sd
        );
    }
    say!(
        "wrote {} in {:.1} s ({} sweeps rendered in {:.1} s)",
        out.join("setup.json").display(),
        t_all.elapsed().as_secs_f64(),
        rig.renders(),
        rig.render_s
    );
    Ok(())
}

fn fine_adjustment<S: TipSensor>(
    rig: &mut SimRig,
    sensor: &mut S,
    progress: &dyn Fn(&str, &str),
) -> Result<(FineJson, fam::FineAdjustment)> {
    let t0 = Instant::now();
    let fa = fam::fine_adjust(rig, sensor, &FineAdjustOptions::default(), &mut |m| {
        progress("fine adjustment", m)
    })
    .context("fine adjustment")?;
    let fa_s = t0.elapsed().as_secs_f64();
    let truth = rig.ground_truth().unwrap_or_default();
    let tip = |n: &str| {
        truth
            .iter()
            .find(|t| t.name == n)
            .map(|t| t.tip_um)
            .unwrap_or([f64::NAN; 3])
    };
    let (tu, tl) = (tip("upper"), tip("lower"));
    let true_residual = [tl[0] - tu[0], tl[1] - tu[1], tl[2] - tu[2]];
    if fa.feasible {
        progress(
            "fine adjustment",
            &format!(
                "done: measured residual ({:.2}, {:.2}, {:.2}) µm, true ({:.2}, {:.2}, {:.2}) µm",
                fa.residual_um[0],
                fa.residual_um[1],
                fa.residual_um[2],
                true_residual[0],
                true_residual[1],
                true_residual[2]
            ),
        );
    }
    if let Some(h) = &fa.hint {
        progress("fine adjustment", &format!("not possible: {}", h.message));
    }
    let fine = FineJson {
        feasible: fa.feasible,
        alpha: fa.alpha,
        beta: fa.beta,
        gamma: fa.gamma,
        voltages_v: fa.voltages_v,
        residual_um: fa.residual_um,
        true_residual_um: true_residual,
        nominal_voltages_v: fa.nominal_voltages_v,
        d_um: fa.d_um,
        workspace_um: std::array::from_fn(|k| fa.workspace[k].vector_um),
        true_workspace_um: rig.true_fam_vectors(),
        message: fa.hint.as_ref().map(|h| h.message.clone()),
        refinements: fa.refinements,
        sweeps: fa.sweeps,
        seconds: fa_s,
    };

    Ok((fine, fa))
}

/// Registers a system sans-serif font for plot labels once; `false` when
/// none is found (the plots are then drawn without text).
fn font_ready() -> bool {
    static READY: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *READY.get_or_init(|| {
        const PATHS: [&str; 4] = [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
            "/System/Library/Fonts/Supplemental/Arial.ttf",
        ];
        for p in PATHS {
            if let Ok(bytes) = std::fs::read(p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// Three panels (x, y, z against sample number), two series each, as a PNG
/// staged at `path`.
fn plot_png(
    path: &Path,
    title: &str,
    a: (&str, &[[f64; 3]]),
    b: (&str, &[[f64; 3]]),
) -> Result<allfocus::io::Staged> {
    let (w, h) = (900u32, 900u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let text = font_ready();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
        let root = if text {
            root.titled(title, ("sans-serif", 22))
                .map_err(|e| anyhow::anyhow!("plot: {e}"))?
        } else {
            root
        };
        let panels = root.split_evenly((3, 1));
        for (axis, area) in panels.iter().enumerate() {
            let vals = a.1.iter().chain(b.1).map(|p| p[axis]);
            let (lo, hi) = vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
                (l.min(v), h.max(v))
            });
            let pad = ((hi - lo) * 0.1).max(0.5);
            let n = a.1.len().max(b.1.len()).max(1);
            let mut chart = ChartBuilder::on(area);
            chart.margin(10);
            if text {
                chart.x_label_area_size(30).y_label_area_size(60);
            }
            let mut chart = chart
                .build_cartesian_2d(0f64..(n as f64 + 1.0), (lo - pad)..(hi + pad))
                .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
            let axis_name = ["x", "y", "z"][axis];
            let mut mesh = chart.configure_mesh();
            if text {
                mesh.x_desc("sample").y_desc(format!("{axis_name} [µm]"));
            } else {
                mesh.disable_x_mesh().disable_y_mesh();
            }
            mesh.draw().map_err(|e| anyhow::anyhow!("plot: {e}"))?;
            let sa =
                chart
                    .draw_series(a.1.iter().enumerate().map(|(i, p)| {
                        Cross::new((i as f64 + 1.0, p[axis]), 5, RED.stroke_width(2))
                    }))
                    .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
            if text {
                sa.label(a.0)
                    .legend(|(x, y)| Cross::new((x, y), 5, RED.stroke_width(2)));
            }
            let sb =
                chart
                    .draw_series(b.1.iter().enumerate().map(|(i, p)| {
                        Circle::new((i as f64 + 1.0, p[axis]), 4, BLUE.stroke_width(2))
                    }))
                    .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
            if text {
                sb.label(b.0)
                    .legend(|(x, y)| Circle::new((x, y), 4, BLUE.stroke_width(2)));
                chart
                    .configure_series_labels()
                    .border_style(BLACK)
                    .background_style(WHITE.mix(0.8))
                    .draw()
                    .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
            }
        }
        root.present().map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    }
    let p = path.to_path_buf();
    Ok(allfocus::io::stage(path, move |wr| {
        use image::ImageEncoder as _;
        image::codecs::png::PngEncoder::new(wr)
            .write_image(&buf, w, h, image::ExtendedColorType::Rgb8)
            .map_err(|e| allfocus::Error::Decode {
                path: p.clone(),
                message: e.to_string(),
            })
    })?)
}
