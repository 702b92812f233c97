//! Located against true tip per calibration sweep (docs/accuracy.md, issue #5: the per-sweep
//! x error along the needle): the fine adjustment and the calibration on a seeded rig with the
//! real locators, printing each sweep's error.
//! `cargo run --release --example calibration_diagnosis -- [SEED] [full]` (`HYST=h` sets the hysteresis).
use allfocus::hand::calib::{self, CalibrationOptions};
use allfocus::hand::fam::{self, FineAdjustOptions};
use allfocus::hand::sensor::{LocateSensor, TipSensor};
use allfocus::hand::sim::{SimRig, SimRigParams};
use allfocus::hand::{Needle, Sweep};
use allfocus::locate::template::TipTemplate;
use allfocus::locate::Tip;

/// One located tip: (located µm, true µm, the sweep's window origin px, the sweep's centre z µm,
/// the match confidence).
type Record = ([f64; 3], [f64; 3], [f64; 2], f64, f64);

/// The simulator's true tip of the lower (measured) needle, µm.
fn true_lower_um(s: &Sweep) -> [f64; 3] {
    let truth = s
        .truth
        .as_ref()
        .expect("a simulated sweep carries its truth");
    truth
        .iter()
        .find(|x| x.name == "lower")
        .expect("the lower needle")
        .tip_um
}

/// [`true_lower_um`] in the sweep's window pixels.
fn true_lower_px(s: &Sweep) -> [f64; 2] {
    let (t, o) = (true_lower_um(s), s.origin_um());
    s.geometry().um_to_px([t[0] - o[0], t[1] - o[1]])
}

/// The real sensor, recording every located tip beside the truth.
struct Rec {
    inner: LocateSensor,
    log: Vec<Record>,
}
impl TipSensor for Rec {
    type Template = TipTemplate;
    fn both_tips(&mut self, s: &Sweep) -> allfocus::Result<[Tip; 2]> {
        self.inner.both_tips(s)
    }
    fn moving_tip(&mut self, s: &Sweep, b: &Sweep) -> allfocus::Result<Tip> {
        self.inner.moving_tip(s, b)
    }
    fn capture(&mut self, n: &str, s: &Sweep, t: &Tip) -> allfocus::Result<TipTemplate> {
        let g = allfocus::vision::to_gray8(&s.aif);
        let o = s.origin_um();
        let px = s
            .geometry()
            .um_to_px([t.tip_um[0] - o[0], t.tip_um[1] - o[1]]);
        eprintln!("capture guess px {:?} truth px {:?}", px, true_lower_px(s));
        eprintln!(
            "capture es {:?}",
            allfocus::locate::refine::tip_edge_spread(&g, px, [1.0, 0.0], 16.0, 7, 10)
        );
        let r = self.inner.capture(n, s, t)?;
        eprintln!("template offset {:?}", r.tip_offset_px);
        Ok(r)
    }
    fn template_tip(&mut self, t: &TipTemplate, s: &Sweep) -> allfocus::Result<Tip> {
        let r = self.inner.template_tip(t, s)?;
        if std::env::var("DUMP")
            .map(|v| {
                v.split(',')
                    .any(|k| k.parse::<usize>().unwrap() == self.log.len())
            })
            .unwrap_or(false)
        {
            let g = allfocus::vision::to_gray8(&s.aif);
            let px = [
                r.tip_px[0] - s.origin_px[0] as f64,
                r.tip_px[1] - s.origin_px[1] as f64,
            ];
            eprintln!("located px {:?} truth px {:?}", px, true_lower_px(s));
            let (cx, cy) = (px[0].round() as i64, px[1].round() as i64);
            for y in cy - 8..=cy + 8 {
                let mut l = format!("{y:4}:");
                for x in cx - 12..=cx + 16 {
                    l += &format!("{:4}", g.get_pixel(x as u32, y as u32).0[0]);
                }
                eprintln!("{l}");
            }
            let locate = |p: &allfocus::locate::template::TemplateParams| {
                allfocus::locate::template::locate_with_template(
                    t,
                    &s.aif,
                    &s.frames,
                    &s.geometry(),
                    p,
                )
                .unwrap()
            };
            let mut p0 = self.inner.template.clone();
            p0.edge_spread_half_px = 0;
            let r0 = locate(&p0);
            let mut p1 = p0.clone();
            p1.refine_tip_px = 0.0;
            let r1 = locate(&p1);
            eprintln!(
                "ncc {:?} refined {:?} tmpl offset {:?}",
                r1.tip_px, r0.tip_px, t.tip_offset_px
            );
            let cm = allfocus::vision::best_match(
                &allfocus::vision::match_template_ncc(&g, &t.image, None).unwrap(),
            )
            .unwrap();
            eprintln!("coarse aif {:?}", cm);
            for (k, f) in s.frames.iter().enumerate() {
                let m = allfocus::vision::best_match(
                    &allfocus::vision::match_template_ncc(
                        &allfocus::vision::to_gray8(f),
                        &t.image,
                        None,
                    )
                    .unwrap(),
                )
                .unwrap();
                if k % 4 == 0 {
                    eprintln!("frame {k} {:?}", m);
                }
            }
            {
                let mut bgv: Vec<f64> = (0..20)
                    .flat_map(|y| (0..20).map(move |x| (x, y)))
                    .map(|(x, y)| g.get_pixel(x, y).0[0] as f64)
                    .collect();
                bgv.sort_by(f64::total_cmp);
                let bg = bgv[200];
                let mut l = String::from("profile:");
                for x in cx - 8..=cx + 14 {
                    let a: f64 = (cy - 7..=cy + 7)
                        .map(|y| bg - g.get_pixel(x as u32, y as u32).0[0] as f64)
                        .sum();
                    l += &format!(" {a:.0}");
                }
                eprintln!("{l}");
            }
            eprintln!(
                "es(ncc) {:?}",
                allfocus::locate::refine::tip_edge_spread(&g, r1.tip_px, [1.0, 0.0], 6.0, 7, 3)
            );
            eprintln!(
                "es(ref) {:?}",
                allfocus::locate::refine::tip_edge_spread(&g, r0.tip_px, [1.0, 0.0], 6.0, 7, 3)
            );
        }
        let truth = true_lower_um(s);
        let zc = s.spec.z0_um + 0.5 * (s.spec.planes() as f64 - 1.0) * s.spec.plane_um();
        self.log.push((
            r.tip_um,
            truth,
            [s.origin_px[0] as f64, s.origin_px[1] as f64],
            zc,
            r.confidence,
        ));
        Ok(r)
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = args.get(1).map(|s| s.parse().unwrap()).unwrap_or(1);
    let full = args.get(2).map(|s| s == "full").unwrap_or(false);
    let mut params = SimRigParams {
        seed,
        ..Default::default()
    };
    if let Ok(h) = std::env::var("HYST") {
        params.hysteresis = h.parse().unwrap();
    }
    let mut rig = SimRig::new(params).unwrap();
    let mut inner = LocateSensor::default();
    if let Ok(v) = std::env::var("ES") {
        inner.template.edge_spread_half_px = v.parse().unwrap();
    }
    if let Ok(v) = std::env::var("RT") {
        inner.template.refine_tip_px = v.parse().unwrap();
    }
    let mut sensor = Rec { inner, log: vec![] };
    let (guess, clear) = if full {
        let fa = fam::fine_adjust(
            &mut rig,
            &mut sensor,
            &FineAdjustOptions::default(),
            &mut |_| {},
        )
        .unwrap();
        (fa.initial_lower_um, fam::clear_volts(&fa))
    } else {
        let sw = allfocus::hand::grab_sweep(&mut rig, FineAdjustOptions::default().wide).unwrap();
        let [upper, lower] = sensor.both_tips(&sw).unwrap();
        eprintln!(
            "silhouette lower {:?} upper {:?} truth {:?}",
            lower.tip_um, upper.tip_um, sw.truth
        );
        (lower.tip_um, fam::REST_VOLTS)
    };
    sensor.log.clear();
    let opts = CalibrationOptions {
        clear_fam_volts: Some(clear),
        seed,
        ..Default::default()
    };
    let rep = calib::calibrate(
        &mut rig,
        &mut sensor,
        Needle::Lower,
        guess,
        &opts,
        &mut |m| eprintln!("{m}"),
    )
    .unwrap();
    let upp = 0.0;
    let _ = upp;
    println!(
        "reproj {:.3} instr {:.3}",
        rep.reprojection_error_um.mean, rep.instruction_error_um.mean
    );
    let n = sensor.log.len() as f64;
    let mut mean = [0.0; 3];
    for (m, t, ..) in &sensor.log {
        for i in 0..3 {
            mean[i] += (m[i] - t[i]) / n;
        }
    }
    let mut var = [0.0; 3];
    for (m, t, ..) in &sensor.log {
        for i in 0..3 {
            var[i] += (m[i] - t[i] - mean[i]).powi(2) / n;
        }
    }
    println!("bias {:.3?} sd {:.3?}", mean, var.map(f64::sqrt));
    println!("k mx my mz tx ty tz ex ey ez zrel conf");
    for (k, (m, t, o, zc, c)) in sensor.log.iter().enumerate() {
        println!(
            "{k} {:.2} {:.2} {:.2} {:.3} {:.3} {:.3} {:.3} {:.3} {:.3} {:.2} {:.3} o{:?}",
            m[0],
            m[1],
            m[2],
            t[0],
            t[1],
            t[2],
            m[0] - t[0] - mean[0],
            m[1] - t[1] - mean[1],
            m[2] - t[2] - mean[2],
            t[2] - zc,
            c,
            o
        );
    }
}
