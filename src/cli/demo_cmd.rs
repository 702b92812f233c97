//! `allfocus demo`: the README's main command. Renders the simulated micro-hand
//! scene of paper B (two micro-fingers and a 55 µm microsphere, SWING 80 µm,
//! FRAME 2: 60 planes 1.33 µm apart), writes its frames and ground truth,
//! stacks the frames from disk exactly as `allfocus stack` does, and writes a
//! colourised depth image, a side-by-side picture and the accuracy figures,
//! then locates the finger tips and the sphere in 3D (`overlay.png`).

use std::path::PathBuf;
use std::time::Instant;

use allfocus::eval::evaluate;
use allfocus::locate::ltpm::{self, LtpmParams};
use allfocus::locate::overlay;
use allfocus::locate::spheres::{self, SphereParams};
use allfocus::sim::{self, Scene, SimConfig};
use allfocus::{io, FocusParams, Frame, Pixels};
use anyhow::{Context, Result};

use super::stack::{format_name, simulated_stack, stack_to_dir, StackOptions};
use super::BackendArg;

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Where to write the frames and results.
    #[arg(long, short, value_name = "DIR", default_value = "allfocus-demo")]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value_t = BackendArg::Auto)]
    pub backend: BackendArg,
    /// Seed of the simulated scene.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
}

pub fn run(args: DemoArgs) -> Result<()> {
    let out = &args.out;
    let sim_dir = out.join("frames");
    let cfg = SimConfig {
        scene: Scene::Microhand,
        seed: args.seed,
        width: 640,
        height: 480,
        swing_um: 80.0,
        frame: 2,
        sphere_diameter_um: Some(55.0),
        ..SimConfig::default()
    };
    let t = Instant::now();
    let stack = sim::render(&cfg)?;
    sim::write_stack(&stack, &sim_dir)?;
    let render_s = t.elapsed().as_secs_f64();

    let (frames, _) = simulated_stack(std::slice::from_ref(&sim_dir))?
        .context("the simulated stack has no truth.json")?;
    // The evaluation needs the truth images too.
    let truth = sim::Truth::load(&sim_dir)?;
    let opts = StackOptions {
        backend: args.backend,
        focus: FocusParams::default(),
        measure: Default::default(),
        swing_um: Some(truth.swing_um as f32),
        descending: truth.direction == sim::Direction::Down,
        discovery: Default::default(),
        align: Default::default(),
        crop: false,
        depth_filter: Default::default(),
        depth_params: Default::default(),
        fusion: Default::default(),
    };
    let done = stack_to_dir(&frames, out, &opts)?;
    let r = &done.result;
    // The regularised depth in colour, untrusted pixels grey (`stack` wrote
    // it as depth_color.png).
    let color = allfocus::output::depth_color(r)?;
    if r.trusted.is_empty() {
        io::write_png(out.join(allfocus::output::DEPTH_COLOR_PNG), &color)?;
    }
    let raw = &stack.frames[stack.frames.len() / 2];
    io::write_png(
        out.join("side_by_side.png"),
        &side_by_side(&[raw, &r.aif, &color])?,
    )?;
    let report = evaluate(&truth, r)?;

    // Paper B's 3D positions from the same sweep: tips by LTPM, the sphere by
    // Hough + Contour-Depth Averaging, with an overlay picture.
    let geom = truth.geometry();
    let t = Instant::now();
    let fingers = ltpm::analyse(r, &geom, &LtpmParams::default());
    let spheres = spheres::locate_spheres(r, &geom, &SphereParams::default());
    let locate_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut img = overlay::base(&r.aif);
    if let Ok(f) = &fingers {
        overlay::draw_lines(&mut img, &f.lines);
        overlay::draw_tips(
            &mut img,
            &f.fingers.iter().map(|f| f.tip.clone()).collect::<Vec<_>>(),
        );
    }
    if let Ok(s) = &spheres {
        overlay::draw_spheres(&mut img, s);
    }
    let (ow, oh) = img.dimensions();
    io::write_png(
        out.join(allfocus::locate::report::OVERLAY_PNG),
        &Frame::rgb8(ow, oh, img.into_raw())?,
    )?;

    let s = &done.summary;
    say!(
        "allfocus demo: micro hand with a 55 µm sphere, {} planes of {}x{} {}, SWING {} µm ({:.3} µm per plane)",
        s.planes,
        s.width,
        s.height,
        format_name(s.format),
        truth.swing_um,
        truth.plane_um
    );
    say!(
        "  simulated and wrote the frames in {render_s:.2} s: {}",
        sim_dir.display()
    );
    say!(
        "  stacked on {}{} ({}) in {:.2} s: setup {:.2} s, decode {:.2} s, compute {:.3} s, encode {:.2} s",
        s.backend,
        s.adapter.as_deref().map(|a| format!(" [{a}]")).unwrap_or_default(),
        s.backend_reason,
        s.timings.total_s,
        s.timings.setup_s,
        s.timings.decode_s,
        s.timings.compute_s,
        s.timings.encode_s
    );
    super::eval::print_report(&report);
    say!("  located in {locate_ms:.1} ms (LTPM tips, Hough + Contour-Depth Averaging), error against the truth:");
    match &fingers {
        Ok(f) => {
            for d in &f.fingers {
                let t = &d.tip;
                let err = truth.fingers.iter().find(|g| g.name == t.name).map(|g| {
                    (
                        (t.tip_um[0] - g.tip_um[0]).hypot(t.tip_um[1] - g.tip_um[1]),
                        t.tip_um[2] - g.tip_um[2],
                    )
                });
                say!(
                    "    {:>6} tip ({:.1}, {:.1}, {:.1}) µm, lines {}{}",
                    t.name,
                    t.tip_um[0],
                    t.tip_um[1],
                    t.tip_um[2],
                    d.pattern,
                    err.map(|(xy, z)| format!(": xy {xy:.2} µm, z {z:+.2} µm"))
                        .unwrap_or_default()
                );
            }
        }
        Err(e) => say!("    fingers: {e}"),
    }
    match &spheres {
        Ok(found) => {
            for s in found.iter().take(1) {
                let err = truth.spheres.first().map(|g| {
                    (
                        (s.center_um[0] - g.center_um[0]).hypot(s.center_um[1] - g.center_um[1]),
                        s.center_um[2] - g.center_um[2],
                    )
                });
                say!(
                    "    sphere centre ({:.1}, {:.1}, {:.1}) µm, diameter {:.1} µm{}",
                    s.center_um[0],
                    s.center_um[1],
                    s.center_um[2],
                    2.0 * s.radius_um,
                    err.map(|(xy, z)| format!(": xy {xy:.2} µm, z {z:+.2} µm"))
                        .unwrap_or_default()
                );
            }
        }
        Err(e) => say!("    spheres: {e}"),
    }
    say!(
        "  results in {}: {}, depth_color.png, side_by_side.png (a raw frame | AIF | depth), overlay.png (lines, tips, sphere)",
        out.display(),
        s.outputs.join(", ")
    );
    Ok(())
}

/// The frames side by side as one RGB picture (grey frames are repeated into
/// R, G and B; 16-bit frames keep their top 8 bits).
fn side_by_side(frames: &[&Frame]) -> allfocus::Result<Frame> {
    let h = frames.iter().map(|f| f.height()).max().unwrap_or(1);
    let w: u32 = frames.iter().map(|f| f.width()).sum();
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    let mut x0 = 0usize;
    for f in frames {
        let fw = f.width() as usize;
        for y in 0..f.height() as usize {
            for x in 0..fw {
                let i = y * fw + x;
                let px = match f.pixels() {
                    Pixels::Gray8(v) => [v[i]; 3],
                    Pixels::Gray16(v) => [(v[i] >> 8) as u8; 3],
                    Pixels::Rgb8(v) => [v[3 * i], v[3 * i + 1], v[3 * i + 2]],
                };
                let o = 3 * (y * w as usize + x0 + x);
                rgb[o..o + 3].copy_from_slice(&px);
            }
        }
        x0 += fw;
    }
    Frame::rgb8(w, h, rgb)
}
