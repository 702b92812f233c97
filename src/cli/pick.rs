//! `allfocus pick --sim`: automated pick-and-place trials on the simulated
//! rig (paper B §4.3), a success table like paper B Table 3 with the failure
//! causes, or one JSON object per sphere size with `--json`.

use std::path::PathBuf;
use std::time::Instant;

use allfocus::control::record::Recorder;
use allfocus::control::run::{judge, summarize, Summary, TrialResult};
use allfocus::control::{
    run_pick, AifSensor, PickParams, RigParams, Sensor, SimRig, TruthSensor, TruthSensorParams,
};
use anyhow::{bail, Context, Result};

use super::simulate::parse_size;

#[derive(Debug, clap::Args)]
pub struct PickArgs {
    /// Use the simulated rig (required: a real rig drives the library).
    #[arg(long)]
    pub sim: bool,
    /// Sphere diameter, µm; repeat for several (default: paper B's 96, 55 and 20).
    #[arg(long, value_name = "UM")]
    pub diameter: Vec<f64>,
    /// Trials per diameter.
    #[arg(long, value_name = "N", default_value_t = 20)]
    pub trials: usize,
    /// Seed of the first trial; trial i uses S + i.
    #[arg(long, value_name = "S", default_value_t = 1)]
    pub seed: u64,
    /// Write the first trial's AIF frames with overlays (step_NNNN.png) and
    /// an animated PNG (pick.png) into DIR (DIR/dNN per diameter when several).
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// Print one JSON object per diameter (one line each).
    #[arg(long)]
    pub json: bool,
    /// RMS vibration of the piezo sweep, µm (default: the rig's).
    #[arg(long, value_name = "UM")]
    pub vibration: Option<f64>,
    /// Stick probability of a 20 µm sphere on release (scales with 1/D).
    #[arg(long, value_name = "P")]
    pub adhesion: Option<f64>,
    /// Multiplies vibration and adhesion (2: the "doubled" table).
    #[arg(long, value_name = "K", default_value_t = 1.0)]
    pub harsh: f64,
    /// Frame size, WxH (0.8 µm/px).
    #[arg(long, value_name = "WxH", default_value = "336x256")]
    pub size: String,
    /// Depth slice spacing of the renderer, µm (default: the simulator's).
    #[arg(long, value_name = "UM")]
    pub slice: Option<f64>,
    /// Narrow SWING after measuring the sphere (paper B §5.2).
    #[arg(long)]
    pub adaptive_swing: bool,
    /// Do not push a stuck sphere off with the other finger.
    #[arg(long)]
    pub no_push_off: bool,
    /// Measure with the ground-truth test double instead of AIF + locate
    /// (no rendering; for the controller and physics alone).
    #[arg(long)]
    pub truth_sensor: bool,
    /// Print every step (state, measurements, command) on stderr.
    #[arg(long)]
    pub trace: bool,
    /// Longest cycle, sweeps.
    #[arg(long, value_name = "N", default_value_t = 600)]
    pub max_steps: usize,
}

fn rig_params(args: &PickArgs) -> Result<RigParams> {
    let (width, height) = parse_size(&args.size)?;
    let mut rig = RigParams {
        width,
        height,
        render: !args.truth_sensor,
        slice_um: args.slice,
        ..RigParams::default()
    };
    if let Some(v) = args.vibration {
        rig.vibration_um = v;
    }
    if let Some(a) = args.adhesion {
        rig.adhesion = a;
    }
    if !(args.harsh.is_finite() && args.harsh >= 0.0) {
        bail!("--harsh {} must be finite and non-negative", args.harsh);
    }
    let rig = rig.harsher(args.harsh);
    rig.validate()?;
    Ok(rig)
}

fn trial(
    d: f64,
    seed: u64,
    rig_params: &RigParams,
    params: &PickParams,
    args: &PickArgs,
    record: Option<PathBuf>,
) -> Result<TrialResult> {
    let mut rig = SimRig::new(d, seed, rig_params.clone())?;
    let mut sensor: Box<dyn Sensor> = if args.truth_sensor {
        Box::new(TruthSensor::new(TruthSensorParams {
            seed,
            ..TruthSensorParams::default()
        }))
    } else {
        Box::new(AifSensor::default())
    };
    let upp = allfocus::sim::Optics::default().um_per_px();
    let mut recorder = record
        .map(|dir| Recorder::new(dir, upp, params.period_s))
        .transpose()?;
    let report = run_pick(
        &mut rig,
        &mut *sensor,
        params,
        args.max_steps,
        |rec, aif| {
            if args.trace {
                eprintln!("{}", serde_json::to_string(rec).unwrap_or_default());
            }
            match &mut recorder {
                Some(r) => r.add(rec, aif),
                None => Ok(()),
            }
        },
    )?;
    if let Some(r) = recorder {
        r.finish()?;
    }
    Ok(judge(&rig, seed, params, report))
}

pub fn run(args: PickArgs) -> Result<()> {
    if !args.sim {
        bail!("only the simulated rig is built in: pass --sim");
    }
    if args.trials == 0 {
        bail!("--trials must be at least 1");
    }
    if args.record.is_some() && args.truth_sensor {
        bail!("--record needs AIF frames: drop --truth-sensor");
    }
    let diameters = if args.diameter.is_empty() {
        vec![96.0, 55.0, 20.0]
    } else {
        args.diameter.clone()
    };
    let rig = rig_params(&args)?;
    let params = PickParams {
        push_off: !args.no_push_off,
        adaptive_swing: args.adaptive_swing,
        ..PickParams::default()
    };
    params.validate()?;
    for &d in &diameters {
        SimRig::new(d, args.seed, rig.clone()).with_context(|| format!("a {d} µm sphere"))?;
    }
    let sensor = if args.truth_sensor {
        "truth-double"
    } else {
        "aif"
    };
    let mut summaries = Vec::new();
    for &d in &diameters {
        let t = Instant::now();
        let mut results = Vec::with_capacity(args.trials);
        for i in 0..args.trials {
            let record = (i == 0).then(|| {
                args.record.as_ref().map(|dir| {
                    if diameters.len() > 1 {
                        dir.join(format!("d{d}"))
                    } else {
                        dir.clone()
                    }
                })
            });
            let seed = args.seed + i as u64;
            let r = trial(d, seed, &rig, &params, &args, record.flatten())
                .with_context(|| format!("trial {i} ({d} µm, seed {seed})"))?;
            {
                log::info!(
                    "{d} µm seed {seed}: {} in {} sweeps{}",
                    if r.success { "placed" } else { "failed" },
                    r.report.steps,
                    r.cause
                        .as_deref()
                        .map(|c| format!(" ({c})"))
                        .unwrap_or_default()
                );
            }
            results.push(r);
        }
        let s = summarize(d, &results, &rig, sensor, args.adaptive_swing);
        if args.json {
            say!("{}", serde_json::to_string(&s)?);
        } else {
            eprintln!(
                "{d} µm: {} trials in {:.1} s",
                args.trials,
                t.elapsed().as_secs_f64()
            );
        }
        summaries.push(s);
    }
    if !args.json {
        print_table(&summaries, &rig, sensor);
    }
    Ok(())
}

fn print_table(s: &[Summary], rig: &RigParams, sensor: &str) {
    let row = |name: &str, f: &dyn Fn(&Summary) -> String| {
        let mut line = format!("{name:<22}");
        for x in s {
            line.push_str(&format!("{:>14}", f(x)));
        }
        say!("{line}");
    };
    say!(
        "pick-and-place, {} sensor, {}x{} px, SWING {} µm, FRAME {}, vibration {} µm, adhesion {}",
        sensor,
        rig.width,
        rig.height,
        rig.swing_um,
        rig.frame,
        rig.vibration_um,
        rig.adhesion
    );
    row("Microsphere", &|x| format!("{} µm", x.diameter_um));
    row("Success rate", &|x| {
        format!("{:.0}%", 100.0 * x.success_rate)
    });
    row("Successes / trials", &|x| {
        format!("{}/{}", x.successes, x.trials)
    });
    row("Cycle s (mean/max)", &|x| {
        format!("{:.1}/{:.1}", x.cycle_s.mean, x.cycle_s.max)
    });
    row("Sense ms (mean/max)", &|x| {
        format!("{:.1}/{:.1}", x.sense_ms.mean, x.sense_ms.max)
    });
    row("Control µs (mean/max)", &|x| {
        format!(
            "{:.1}/{:.1}",
            1e3 * x.control_ms.mean,
            1e3 * x.control_ms.max
        )
    });
    row("Push-offs (mean)", &|x| format!("{:.2}", x.pushes.mean));
    let mut causes: Vec<&String> = s.iter().flat_map(|x| x.failures.keys()).collect();
    causes.sort();
    causes.dedup();
    for c in causes {
        row(&format!("  failed: {c}"), &|x| {
            x.failures.get(c).copied().unwrap_or(0).to_string()
        });
    }
}
