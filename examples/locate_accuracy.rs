//! Localisation accuracy against the simulator's ground truth (issue #4's
//! figures; docs/accuracy.md): tips by each method on both layouts, sphere
//! centres by Contour-Depth Averaging, and the z linearity of paper B
//! Figs. 11 and 12. Prints Markdown tables.
//!
//! `cargo run --release --example locate_accuracy [-- SEEDS]` (default 10).

use allfocus::locate::ltpm::{self, LtpmParams};
use allfocus::locate::silhouette::{self, SilhouetteParams};
use allfocus::locate::spheres::{self, SphereParams};
use allfocus::locate::template::{self, TemplateParams, TipTemplate};
use allfocus::locate::{Layout, Tip, ZSource};
use allfocus::sim::scene::Object;
use allfocus::sim::{self, Scene, SimConfig, SimStack};
use allfocus::{Backend, StackResult};

#[derive(Default)]
struct Errors {
    tried: usize,
    found: usize,
    xy_px: Vec<f64>,
    z_um: Vec<f64>,
}

impl Errors {
    fn add(&mut self, stack: &SimStack, tips: allfocus::Result<Vec<Tip>>, want: usize) {
        self.tried += want;
        let Ok(tips) = tips else { return };
        for t in tips {
            let Some(truth) = stack.truth.fingers.iter().find(|f| f.name == t.name) else {
                continue;
            };
            self.found += 1;
            let dxy = (t.tip_um[0] - truth.tip_um[0]).hypot(t.tip_um[1] - truth.tip_um[1]);
            self.xy_px.push(dxy / stack.truth.um_per_px);
            self.z_um.push(t.tip_um[2] - truth.tip_um[2]);
        }
    }

    fn row(&self, label: &str) -> String {
        if self.xy_px.is_empty() {
            return format!("| {label} | 0 / {} | – | – | – | – |", self.tried);
        }
        let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        let max = |v: &[f64]| v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let mean = self.z_um.iter().sum::<f64>() / self.z_um.len() as f64;
        format!(
            "| {label} | {} / {} | {:.2} | {:.2} | {:.2} | {:+.2} |",
            self.found,
            self.tried,
            rms(&self.xy_px),
            max(&self.xy_px),
            rms(&self.z_um),
            mean
        )
    }
}

fn tips_by(
    method: &str,
    layout: Layout,
    stack: &SimStack,
    result: &StackResult,
) -> allfocus::Result<Vec<Tip>> {
    let geom = stack.truth.geometry();
    let frames = stack.frames_in_plane_order();
    let sp = SilhouetteParams {
        layout,
        ..SilhouetteParams::default()
    };
    match method {
        "ltpm" => ltpm::locate_fingers(result, &geom, &LtpmParams::default()),
        "ltpm-height" => ltpm::locate_fingers(result, &geom, &height_ltpm()),
        "silhouette" => silhouette::locate_needles(&result.aif, &frames, &geom, &sp),
        _ => {
            // The template is taken once from the silhouette's tip (paper A
            // §V.A step 1), then found again in the sweep.
            let tp = TemplateParams {
                layout,
                ..TemplateParams::default()
            };
            silhouette::locate_needles(&result.aif, &frames, &geom, &sp)?
                .into_iter()
                .map(|t| {
                    let tpl = TipTemplate::capture(&t.name, &result.aif, t.tip_px, &tp)?;
                    template::locate_with_template(&tpl, &result.aif, &frames, &geom, &tp)
                })
                .collect()
        }
    }
}

/// LTPM fitting the inclined line to HEIGHT as paper B does, not the
/// sub-plane depth map (the default).
fn height_ltpm() -> LtpmParams {
    LtpmParams {
        z_source: ZSource::Height,
        ..LtpmParams::default()
    }
}

fn r_squared(x: &[f64], y: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
    let syy: f64 = y.iter().map(|b| (b - my).powi(2)).sum();
    (sxy * sxy / (sxx * syy), sxy / sxx)
}

fn main() -> allfocus::Result<()> {
    let seeds: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    let methods = ["ltpm", "ltpm-height", "silhouette", "template"];

    println!("### Tips, {seeds} seeded scenes per layout\n");
    println!(
        "| scene, method | tips found | xy RMS (px) | xy max (px) | z RMS (µm) | z mean (µm) |"
    );
    println!("|---|---|---|---|---|---|");
    for (scene, layout) in [
        (Scene::Microhand, Layout::Vertical),
        (Scene::Needles, Layout::Horizontal),
    ] {
        let mut errs: Vec<Errors> = methods.iter().map(|_| Errors::default()).collect();
        for seed in 1..=seeds {
            let cfg = SimConfig {
                seed,
                ..SimConfig::for_scene(scene)
            };
            let stack = sim::render(&cfg)?;
            let result = stack.run_stacker(Backend::Cpu)?;
            for (m, e) in methods.iter().zip(&mut errs) {
                e.add(&stack, tips_by(m, layout, &stack, &result), 2);
            }
        }
        let cfg = SimConfig::for_scene(scene);
        for (m, e) in methods.iter().zip(&errs) {
            println!(
                "{}",
                e.row(&format!(
                    "{} (SWING {}, FRAME {}), {m}",
                    scene.name(),
                    cfg.swing_um,
                    cfg.frame
                ))
            );
        }
    }

    println!("\n### Sphere centres (Contour-Depth Averaging, Eq. 4), {seeds} seeds per size\n");
    println!("| diameter | found | z error RMS, HEIGHT (µm) | max | z error RMS, depth map (µm) | xy RMS (µm) | diameter error RMS (µm) |");
    println!("|---|---|---|---|---|---|---|");
    for d in [20.0, 55.0, 96.0] {
        let (mut zh, mut zd, mut xy, mut dr, mut found) = (vec![], vec![], vec![], vec![], 0);
        for seed in 1..=seeds {
            let cfg = SimConfig {
                seed,
                sphere_diameter_um: Some(d),
                ..SimConfig::for_scene(Scene::Microhand)
            };
            let stack = sim::render(&cfg)?;
            let result = stack.run_stacker(Backend::Cpu)?;
            let truth = &stack.truth.spheres[0];
            let Ok(found_spheres) =
                spheres::locate_spheres(&result, &stack.truth.geometry(), &SphereParams::default())
            else {
                continue;
            };
            let near = found_spheres.iter().find(|s| {
                (s.center_um[0] - truth.center_um[0]).hypot(s.center_um[1] - truth.center_um[1])
                    < truth.radius_um / 2.0
            });
            if let Some(s) = near {
                found += 1;
                zh.push(s.z_height_um - truth.center_um[2]);
                zd.push(s.z_depth_um - truth.center_um[2]);
                xy.push(
                    (s.center_um[0] - truth.center_um[0])
                        .hypot(s.center_um[1] - truth.center_um[1]),
                );
                dr.push(2.0 * (s.radius_um - truth.radius_um));
            }
        }
        let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
        let max = |v: &[f64]| v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        println!(
            "| {d} µm | {found} / {seeds} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
            rms(&zh),
            max(&zh),
            rms(&zd),
            rms(&xy),
            rms(&dr)
        );
    }

    println!("\n### z linearity (paper B Figs. 11 and 12)\n");
    println!("| what | steps | R² | slope | max residual (µm) |");
    println!("|---|---|---|---|---|");
    let cfg = SimConfig {
        seed: 7,
        sphere_diameter_um: Some(55.0),
        ..SimConfig::for_scene(Scene::Microhand)
    };
    let base = sim::layout(&cfg);
    // A 55 µm sphere moved 60 µm in z in 2 µm steps.
    let (mut moved, mut measured) = (vec![], vec![]);
    for i in 0..=30 {
        let dz = 2.0 * i as f64;
        let mut model = base.clone();
        for o in &mut model.objects {
            if let Object::Sphere(s) = o {
                s.center_um[2] = 10.0 + dz;
            }
        }
        let stack = sim::render_model(&cfg, &model)?;
        let result = stack.run_stacker(Backend::Cpu)?;
        if let Ok(s) =
            spheres::locate_spheres(&result, &stack.truth.geometry(), &SphereParams::default())
        {
            moved.push(dz);
            measured.push(s[0].center_um[2]);
        }
    }
    linearity_row("55 µm sphere, 60 µm in 2 µm steps", &moved, &measured);
    // The hand moved 30 µm in z in 2 µm steps.
    for (name, params) in [
        ("left", LtpmParams::default()),
        ("right", LtpmParams::default()),
        ("left (HEIGHT)", height_ltpm()),
        ("right (HEIGHT)", height_ltpm()),
    ] {
        let (mut moved, mut measured) = (vec![], vec![]);
        for i in 0..=15 {
            let dz = 2.0 * i as f64;
            let mut model = base.clone();
            for o in &mut model.objects {
                if let Object::Glass(g) = o {
                    g.tip_um[2] = 12.0 + dz + if g.name == "right" { 3.0 } else { 0.0 };
                }
            }
            let stack = sim::render_model(&cfg, &model)?;
            let result = stack.run_stacker(Backend::Cpu)?;
            if let Ok(tips) = ltpm::locate_fingers(&result, &stack.truth.geometry(), &params) {
                let finger = name.split(' ').next().unwrap_or(name);
                if let Some(t) = tips.iter().find(|t| t.name == finger) {
                    moved.push(dz);
                    measured.push(t.tip_um[2]);
                }
            }
        }
        linearity_row(
            &format!("{name} finger, 30 µm in 2 µm steps"),
            &moved,
            &measured,
        );
    }
    Ok(())
}

fn linearity_row(what: &str, moved: &[f64], measured: &[f64]) {
    if moved.len() < 3 {
        println!("| {what} | {} | – | – | – |", moved.len());
        return;
    }
    let (r2, slope) = r_squared(moved, measured);
    let n = moved.len() as f64;
    let (mx, my) = (
        moved.iter().sum::<f64>() / n,
        measured.iter().sum::<f64>() / n,
    );
    let resid = moved
        .iter()
        .zip(measured)
        .map(|(x, y)| (y - (my + slope * (x - mx))).abs())
        .fold(0.0, f64::max);
    println!(
        "| {what} | {} | {r2:.5} | {slope:.4} | {resid:.2} |",
        moved.len()
    );
}
