//! `allfocus track --sim`: tracks a simulated micro hand moving in the object
//! plane, sweep after sweep, with LTPM in a predicted window (paper B §5.1),
//! and scores every sweep against the simulator's ground truth.
//!
//! The hand (both fingers) moves at `--speed` µm/s along a direction 30°
//! below the image's x axis, turning back every `--span` µm so that it stays
//! in view; it moves during each sweep too (the frames of one sweep see it
//! at different places: the ghosting of paper B §3.1.3). Writes
//! `track.csv` (one row per sweep), `track.json` (the summary) and
//! `last_overlay.png`.

use std::path::PathBuf;
use std::time::Instant;

use allfocus::acquire::live::Percentiles;
use allfocus::locate::track::{TrackParams, TrackStep, Tracker};
use allfocus::locate::{overlay, Geometry};
use allfocus::sim::scene::Object;
use allfocus::sim::{self, Scene, SimConfig};
use allfocus::{Backend, Frame};
use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::simulate::parse_size;

pub const TRACK_CSV: &str = "track.csv";
pub const TRACK_JSON: &str = "track.json";

#[derive(Debug, clap::Args)]
pub struct TrackArgs {
    /// Track a simulated hand (the only source so far).
    #[arg(long, required = true)]
    pub sim: bool,
    /// Speed of the hand, µm/s (paper B §5.1: the system's limit is 100).
    #[arg(long, value_name = "UM_PER_S", default_value_t = 100.0)]
    pub speed: f64,
    /// Sweeps to track (paper B: 500).
    #[arg(long, value_name = "N", default_value_t = 500)]
    pub frames: usize,
    /// How far the hand goes before it turns back, µm.
    #[arg(long, value_name = "UM", default_value_t = 60.0)]
    pub span: f64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Frame size, WxH.
    #[arg(long, value_name = "WxH", default_value = "512x512")]
    pub size: String,
    /// FRAME (paper B Eq. 2–3): 30·FRAME planes, 30/FRAME sweeps per second.
    #[arg(long, value_name = "F", default_value_t = 2)]
    pub frame: u32,
    /// A tip counts as tracked when its xy error is at most this, µm.
    #[arg(long, value_name = "UM", default_value_t = 3.0)]
    pub tolerance: f64,
    /// Print track.json on stdout.
    #[arg(long)]
    pub json: bool,
    #[arg(long, short, value_name = "DIR")]
    pub out: PathBuf,
}

/// One row of `track.csv`.
#[derive(Debug, Serialize)]
struct Row {
    sweep: usize,
    found: bool,
    tracked: bool,
    search_ms: f64,
    left_err_xy_um: f64,
    left_err_z_um: f64,
    right_err_xy_um: f64,
    right_err_z_um: f64,
    lines_left: usize,
    lines_right: usize,
}

/// The content of `track.json`.
#[derive(Debug, Serialize)]
pub struct TrackSummary {
    pub sweeps: usize,
    pub speed_um_s: f64,
    pub width: u32,
    pub height: u32,
    /// Sweeps where both fingers were found within `tolerance_um` in xy.
    pub success_rate: f64,
    /// Sweeps where LTPM matched both fingers (right or wrong).
    pub found_rate: f64,
    pub tolerance_um: f64,
    /// Time of LTPM's search per sweep, ms.
    pub search_ms: Percentiles,
    /// Of the fingers found, the fraction matched with three lines (Table 2)
    /// rather than four (Table 1).
    pub three_line_fraction: f64,
    /// Of the line groups (one per finger per sweep), the fraction holding
    /// exactly three lines (paper B §5.1: 58 %)…
    pub three_line_groups_fraction: f64,
    /// …and of those, the fraction whose pattern matched a row of Table 2
    /// (paper B: 93 %).
    pub three_line_table2_fraction: f64,
    /// Tip errors over the tracked fingers, µm.
    pub xy_error_rms_um: f64,
    pub z_error_rms_um: f64,
    pub z_error_mean_um: f64,
    pub render_s: f64,
}

fn dist2(a: [f64; 3], b: [f64; 3]) -> (f64, f64) {
    ((a[0] - b[0]).hypot(a[1] - b[1]), a[2] - b[2])
}

pub fn run(args: TrackArgs) -> Result<()> {
    if !(args.speed.is_finite() && (0.0..=10_000.0).contains(&args.speed)) {
        bail!("--speed {} µm/s is outside [0, 10000]", args.speed);
    }
    if args.frames == 0 {
        bail!("--frames must be at least 1");
    }
    if !(args.span.is_finite() && args.span > 0.0) {
        bail!("--span {} µm must be positive", args.span);
    }
    let (width, height) = parse_size(&args.size)?;
    let mut cfg = SimConfig::for_scene(Scene::Microhand);
    cfg.seed = args.seed;
    cfg.width = width;
    cfg.height = height;
    cfg.frame = args.frame;
    cfg.validate()?;
    let base = sim::layout(&cfg);
    let geom = Geometry {
        um_per_px: cfg.optics.um_per_px(),
        swing_um: cfg.swing_um,
        planes: cfg.planes(),
    };
    let period = cfg.planes() as f64 / cfg.fps;
    let dir = [30f64.to_radians().cos(), 30f64.to_radians().sin()];
    let mut tracker = Tracker::new(TrackParams::default());
    let mut rows = Vec::with_capacity(args.frames);
    let mut steps: Vec<TrackStep> = Vec::with_capacity(args.frames);
    let mut errors = Vec::new();
    let mut render_s = 0.0;
    let mut last_overlay = None;
    let mut progress = super::Progress::new(args.frames, "tracking");
    let (mut pos, mut sign) = (0.0f64, 1.0f64);
    for sweep in 0..args.frames {
        // Position along the path at the sweep's middle, turning at ±span/2.
        let v = sign * args.speed;
        let mut model = base.clone();
        for o in &mut model.objects {
            if let Object::Glass(g) = o {
                g.tip_um[0] += pos * dir[0];
                g.tip_um[1] += pos * dir[1];
                g.velocity_um_s = [v * dir[0], v * dir[1], 0.0];
            }
        }
        let t = Instant::now();
        let stack = sim::render_model(&cfg, &model)?;
        render_s += t.elapsed().as_secs_f64();
        let result = stack.run_stacker(Backend::Cpu)?;
        let step = tracker.step(&result, &geom);
        let truth_of = |name: &str| stack.truth.fingers.iter().find(|f| f.name == name);
        let mut err = |name: &str| -> (f64, f64) {
            let (Some(m), Some(t)) = (step.tips.iter().find(|t| t.name == name), truth_of(name))
            else {
                return (f64::NAN, f64::NAN);
            };
            let e = dist2(m.tip_um, t.tip_um);
            errors.push(e);
            e
        };
        let (l, r) = (err("left"), err("right"));
        let tracked = step.found && l.0 <= args.tolerance && r.0 <= args.tolerance;
        rows.push(Row {
            sweep,
            found: step.found,
            tracked,
            search_ms: step.search_ms,
            left_err_xy_um: l.0,
            left_err_z_um: l.1,
            right_err_xy_um: r.0,
            right_err_z_um: r.1,
            lines_left: step.lines_per_finger.first().copied().unwrap_or(0),
            lines_right: step.lines_per_finger.get(1).copied().unwrap_or(0),
        });
        if sweep + 1 == args.frames {
            let mut img = overlay::base(&result.aif);
            overlay::draw_lines(&mut img, &step.lines);
            overlay::draw_tips(&mut img, &step.tips);
            last_overlay = Some(img);
        }
        steps.push(step);
        pos += v * period;
        if pos.abs() >= args.span / 2.0 {
            pos = pos.clamp(-args.span / 2.0, args.span / 2.0);
            sign = -sign;
        }
        progress.inc();
    }
    drop(progress);

    let n = rows.len() as f64;
    let fingers_found: usize = steps.iter().map(|s| s.tips.len()).sum();
    let three: usize = steps
        .iter()
        .flat_map(|s| &s.lines_per_finger)
        .filter(|&&c| c == 3)
        .count();
    let groups: Vec<_> = steps.iter().flat_map(|s| &s.groups).collect();
    let groups3: Vec<_> = groups.iter().filter(|g| g.lines == 3).collect();
    let groups3_t2 = groups3
        .iter()
        .filter(|g| g.matched.is_some_and(|m| m.count == 3))
        .count();
    let ok: Vec<&(f64, f64)> = errors.iter().filter(|e| e.0 <= args.tolerance).collect();
    let rms = |f: &dyn Fn(&(f64, f64)) -> f64| {
        (ok.iter().map(|e| f(e).powi(2)).sum::<f64>() / ok.len().max(1) as f64).sqrt()
    };
    let summary = TrackSummary {
        sweeps: rows.len(),
        speed_um_s: args.speed,
        width,
        height,
        success_rate: rows.iter().filter(|r| r.tracked).count() as f64 / n,
        found_rate: rows.iter().filter(|r| r.found).count() as f64 / n,
        tolerance_um: args.tolerance,
        search_ms: Percentiles::of(&mut rows.iter().map(|r| r.search_ms).collect::<Vec<_>>()),
        three_line_fraction: three as f64 / fingers_found.max(1) as f64,
        three_line_groups_fraction: groups3.len() as f64 / groups.len().max(1) as f64,
        three_line_table2_fraction: groups3_t2 as f64 / groups3.len().max(1) as f64,
        xy_error_rms_um: rms(&|e| e.0),
        z_error_rms_um: rms(&|e| e.1),
        z_error_mean_um: ok.iter().map(|e| e.1).sum::<f64>() / ok.len().max(1) as f64,
        render_s,
    };

    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut csv = String::from(
        "sweep,found,tracked,search_ms,left_err_xy_um,left_err_z_um,right_err_xy_um,right_err_z_um,lines_left,lines_right\n",
    );
    for r in &rows {
        csv.push_str(&format!(
            "{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{},{}\n",
            r.sweep,
            r.found,
            r.tracked,
            r.search_ms,
            r.left_err_xy_um,
            r.left_err_z_um,
            r.right_err_xy_um,
            r.right_err_z_um,
            r.lines_left,
            r.lines_right
        ));
    }
    let json = serde_json::to_vec_pretty(&summary).context("cannot encode track.json")?;
    let mut staged = vec![
        allfocus::io::stage_bytes(args.out.join(TRACK_CSV), csv.as_bytes())?,
        allfocus::io::stage_bytes(args.out.join(TRACK_JSON), &json)?,
    ];
    if let Some(img) = last_overlay {
        let (w, h) = img.dimensions();
        let frame = Frame::rgb8(w, h, img.into_raw())?;
        staged.push(allfocus::io::stage_png(
            args.out.join("last_overlay.png"),
            &frame,
        )?);
    }
    allfocus::io::commit_staged(staged, true)?;
    say!(
        "tracked {} sweeps at {} µm/s: success {:.1} % (found {:.1} %), search median {:.2} ms (p99 {:.2}), xy RMS {:.2} µm, z RMS {:.2} µm",
        summary.sweeps,
        summary.speed_um_s,
        100.0 * summary.success_rate,
        100.0 * summary.found_rate,
        summary.search_ms.p50,
        summary.search_ms.p99,
        summary.xy_error_rms_um,
        summary.z_error_rms_um
    );
    say!(
        "matched with three lines (Table 2) for {:.1} % of the fingers found; {:.1} % of line groups held three lines, {:.1} % of those matched Table 2",
        100.0 * summary.three_line_fraction,
        100.0 * summary.three_line_groups_fraction,
        100.0 * summary.three_line_table2_fraction
    );
    if args.json {
        say!("{}", String::from_utf8_lossy(&json));
    }
    say!("wrote {}", args.out.display());
    Ok(())
}
