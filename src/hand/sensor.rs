//! Where the tips are: the three measurements the setup needs, behind one
//! small trait, so that the procedures run with the real localisation
//! ([`LocateSensor`], paper A §III.D and §V.A) or, in tests, with a double
//! that reads a simulated rig's ground truth ([`TruthSensor`]).
//!
//! Every method returns tips in the focus drive's frame: the locators' z
//! (µm above the sweep's plane 0) plus the sweep's `z0_um`.

use super::Sweep;
use crate::error::{Error, Result};
use crate::locate::silhouette::{self, SilhouetteParams};
use crate::locate::template::{self, TemplateParams, TipTemplate};
use crate::locate::{Method, Tip};
use crate::sim::rng::Rng;

/// The three tip measurements of the setup.
pub trait TipSensor {
    /// What [`TipSensor::capture`] keeps of a tip.
    type Template;
    /// Both tips, `[upper, lower]` (paper A §III.D).
    fn both_tips(&mut self, sweep: &Sweep) -> Result<[Tip; 2]>;
    /// The needle that moved since `background` (paper A §IV.B, background
    /// subtraction removes the one that did not).
    fn moving_tip(&mut self, sweep: &Sweep, background: &Sweep) -> Result<Tip>;
    /// Takes a template of `tip` from `sweep` (paper A §V.A step 1).
    fn capture(&mut self, name: &str, sweep: &Sweep, tip: &Tip) -> Result<Self::Template>;
    /// The template's tip in `sweep` (paper A §V.A steps 2–5).
    fn template_tip(&mut self, template: &Self::Template, sweep: &Sweep) -> Result<Tip>;
}

/// A locator's tip (frame pixels, z above plane 0) in the rig's frame
/// (sensor pixels, focus-drive z).
fn to_world(mut t: Tip, sweep: &Sweep) -> Tip {
    let o = sweep.origin_um();
    t.tip_um[0] += o[0];
    t.tip_um[1] += o[1];
    t.tip_um[2] += sweep.spec.z0_um;
    t.tip_px[0] += sweep.origin_px[0] as f64;
    t.tip_px[1] += sweep.origin_px[1] as f64;
    t
}

/// The default sensor: [`crate::locate`]'s silhouette and template methods on
/// the sweep's AIF image and focal stack.
#[derive(Debug, Clone, Default)]
pub struct LocateSensor {
    pub silhouette: SilhouetteParams,
    pub template: TemplateParams,
}

impl TipSensor for LocateSensor {
    type Template = TipTemplate;

    fn both_tips(&mut self, sweep: &Sweep) -> Result<[Tip; 2]> {
        let tips = silhouette::locate_needles(
            &sweep.aif,
            &sweep.frames,
            &sweep.geometry(),
            &self.silhouette,
        )?;
        let find = |name: &str| {
            tips.iter()
                .find(|t| t.name == name)
                .cloned()
                .ok_or_else(|| {
                    Error::NotFound(format!("silhouette method: no {name} needle tip in view"))
                })
        };
        Ok([
            to_world(find("upper")?, sweep),
            to_world(find("lower")?, sweep),
        ])
    }

    fn moving_tip(&mut self, sweep: &Sweep, background: &Sweep) -> Result<Tip> {
        let t = silhouette::locate_moving_needle(
            &sweep.aif,
            &background.aif,
            &sweep.frames,
            &sweep.geometry(),
            &self.silhouette,
        )?;
        Ok(to_world(t, sweep))
    }

    fn capture(&mut self, name: &str, sweep: &Sweep, tip: &Tip) -> Result<TipTemplate> {
        let o = sweep.origin_um();
        let px = sweep
            .geometry()
            .um_to_px([tip.tip_um[0] - o[0], tip.tip_um[1] - o[1]]);
        TipTemplate::capture(name, &sweep.aif, px, &self.template)
    }

    fn template_tip(&mut self, t: &TipTemplate, sweep: &Sweep) -> Result<Tip> {
        let tip = template::locate_with_template(
            t,
            &sweep.aif,
            &sweep.frames,
            &sweep.geometry(),
            &self.template,
        )?;
        Ok(to_world(tip, sweep))
    }
}

/// TEST DOUBLE: reads the tips from the ground truth a simulated rig puts in
/// each [`Sweep`] and adds seeded Gaussian noise (`sigma_xy_um` on x and y,
/// `sigma_z_um` on z). A tip outside the image or outside the sweep's planes
/// is [`Error::NotFound`], as the real locators report it. It exists to
/// develop and test the procedures independently of [`crate::locate`]; the
/// setup's figures use [`LocateSensor`].
#[derive(Debug, Clone)]
pub struct TruthSensor {
    pub sigma_xy_um: f64,
    pub sigma_z_um: f64,
    rng: Rng,
}

impl TruthSensor {
    pub fn new(seed: u64, sigma_xy_um: f64, sigma_z_um: f64) -> Self {
        TruthSensor {
            sigma_xy_um,
            sigma_z_um,
            rng: Rng::stream(seed, &[0x7E57]),
        }
    }

    fn tip(&mut self, name: &str, sweep: &Sweep, method: Method) -> Result<Tip> {
        let truth = sweep.truth.as_ref().ok_or_else(|| {
            Error::InvalidParameter("TruthSensor needs a simulated rig's ground truth".into())
        })?;
        let t = truth
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| Error::NotFound(format!("no {name} needle in the scene")))?;
        let p = t.tip_um;
        let o = sweep.origin_um();
        let (w, h) = (
            sweep.aif.width() as f64 * sweep.um_per_px,
            sweep.aif.height() as f64 * sweep.um_per_px,
        );
        if !(0.0..w).contains(&(p[0] - o[0])) || !(0.0..h).contains(&(p[1] - o[1])) {
            return Err(Error::NotFound(format!(
                "{name} needle tip is out of the image (at x {:.1}, y {:.1} µm)",
                p[0], p[1]
            )));
        }
        if p[2] < sweep.spec.z0_um || p[2] > sweep.spec.z_last() {
            return Err(Error::NotFound(format!(
                "{name} needle tip (z {:.1} µm) is outside the sweep's planes {:.1}..{:.1} µm",
                p[2],
                sweep.spec.z0_um,
                sweep.spec.z_last()
            )));
        }
        let tip_um = [
            p[0] + self.sigma_xy_um * self.rng.gauss() as f64,
            p[1] + self.sigma_xy_um * self.rng.gauss() as f64,
            p[2] + self.sigma_z_um * self.rng.gauss() as f64,
        ];
        Ok(Tip {
            name: name.to_string(),
            tip_um,
            tip_px: [
                tip_um[0] / sweep.um_per_px - 0.5,
                tip_um[1] / sweep.um_per_px - 0.5,
            ],
            inclination_deg: None,
            method,
            confidence: 1.0,
        })
    }
}

impl TipSensor for TruthSensor {
    type Template = String;

    fn both_tips(&mut self, sweep: &Sweep) -> Result<[Tip; 2]> {
        Ok([
            self.tip("upper", sweep, Method::Silhouette)?,
            self.tip("lower", sweep, Method::Silhouette)?,
        ])
    }

    fn moving_tip(&mut self, sweep: &Sweep, _background: &Sweep) -> Result<Tip> {
        self.tip("upper", sweep, Method::Silhouette)
    }

    fn capture(&mut self, name: &str, _sweep: &Sweep, _tip: &Tip) -> Result<String> {
        Ok(name.to_string())
    }

    fn template_tip(&mut self, t: &String, sweep: &Sweep) -> Result<Tip> {
        self.tip(t, sweep, Method::Template)
    }
}
