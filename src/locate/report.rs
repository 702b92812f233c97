//! The outputs of `allfocus locate`: `locate.json` ([`LocateReport`]) and
//! `overlay.png` (the AIF with the lines, tips and circles found, drawn by
//! [`super::overlay`]).
//!
//! `locate.json` carries the tips and spheres in the field names and
//! coordinates of the simulator's `truth.json` (see the [module](super)), the
//! method's evidence (LTPM: lines, pattern, matched table), why anything
//! asked for was not found, and the time each part took.
//! [`LocateReport::write`] writes both files under temporary names and
//! renames them into place together.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use serde::Serialize;

use std::time::Instant;

use super::ltpm::{self, LtpmParams, LtpmReport};
use super::silhouette::{self, SilhouetteParams};
use super::spheres::{self, SphereParams};
use super::template::{self, TemplateParams, TipTemplate};
use super::{overlay, Geometry, Layout, Method, SphereFound, Tip};
use crate::error::{Error, Result};
use crate::frame::Frame;
use crate::io;
use crate::stack::StackResult;

/// The silhouette tips of the sweep's `frames` (paper A §V.A), or with the
/// template method each tip's template taken once from its silhouette tip
/// (step 1) and found again in the sweep.
fn tips_from_frames(
    method: Method,
    layout: Layout,
    result: &StackResult,
    frames: &[Frame],
    geom: &Geometry,
) -> Result<Vec<Tip>> {
    let params = SilhouetteParams {
        layout,
        ..SilhouetteParams::default()
    };
    let tips = silhouette::locate_needles(&result.aif, frames, geom, &params)?;
    if method != Method::Template {
        return Ok(tips);
    }
    let tp = TemplateParams {
        layout,
        ..TemplateParams::default()
    };
    tips.into_iter()
        .map(|t| {
            let tpl = TipTemplate::capture(&t.name, &result.aif, t.tip_px, &tp)?;
            template::locate_with_template(&tpl, &result.aif, frames, geom, &tp)
        })
        .collect()
}

/// The report's file name.
pub const LOCATE_JSON: &str = "locate.json";
/// The overlay's file name.
pub const OVERLAY_PNG: &str = "overlay.png";

/// The content of `locate.json`.
#[derive(Debug, Serialize)]
pub struct LocateReport {
    /// The tip method: `silhouette`, `template` or `ltpm`.
    pub method: Method,
    /// How the glass enters the image: `horizontal` or `vertical`.
    pub layout: Layout,
    pub width: u32,
    pub height: u32,
    pub um_per_px: f64,
    pub swing_um: f64,
    pub planes: usize,
    /// Tips with `truth.json`'s fields (`name`, `tip_um`, `inclination_deg`)
    /// and the method's evidence (LTPM: lines, pattern, matched table).
    pub fingers: Vec<FingerEntry>,
    pub pipette: Option<FingerEntry>,
    pub spheres: Vec<SphereFound>,
    /// Why something asked for was not found, by kind.
    pub not_found: BTreeMap<String, String>,
    pub timings_ms: LocateTimings,
    /// The rectangle `[x, y, width, height]` of the reference frame a
    /// `stack --crop` result holds (absent otherwise): `width` and `height`
    /// are the result's, every position is in the reference frame's
    /// coordinates ([`LocateReport::uncrop`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub crop: Option<[u32; 4]>,
}

/// One tip of `locate.json`: the tip and, from LTPM, its evidence.
#[derive(Debug, Serialize)]
pub struct FingerEntry {
    #[serde(flatten)]
    pub tip: Tip,
    /// LTPM: the finger's line types left to right, e.g. `"0101"`.
    pub pattern: Option<String>,
    /// LTPM: the line Table 2 says was missed (1–4), null for Table 1.
    pub missed_line: Option<u8>,
    pub lines: Vec<ltpm::FingerLine>,
    pub fit_rms_um: Option<f64>,
}

impl FingerEntry {
    /// A tip without evidence (the silhouette and template methods).
    pub fn plain(tip: Tip) -> Self {
        FingerEntry {
            tip,
            pattern: None,
            missed_line: None,
            lines: Vec::new(),
            fit_rms_um: None,
        }
    }

    /// The fingers (or the pipette) LTPM found, with their evidence.
    pub fn from_ltpm(report: LtpmReport) -> Vec<Self> {
        report
            .fingers
            .into_iter()
            .map(|f| FingerEntry {
                tip: f.tip,
                pattern: Some(f.pattern),
                missed_line: f.matched.missed,
                lines: f.lines,
                fit_rms_um: Some(f.fit_rms_um),
            })
            .collect()
    }
}

/// `locate.json`'s `timings_ms`, in milliseconds.
#[derive(Debug, Serialize, Default)]
pub struct LocateTimings {
    /// Stacking the sweep (0 for a `stack` result folder).
    pub stack: f64,
    /// Locating the fingers and the pipette.
    pub fingers: f64,
    /// Locating the spheres.
    pub spheres: f64,
}

/// Which searches `locate` runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Wanted {
    pub fingers: bool,
    pub pipette: bool,
    pub spheres: bool,
}

impl Wanted {
    /// Nothing asked for means the fingers and the spheres.
    pub fn or_default(self) -> Self {
        if self == Wanted::default() {
            Wanted {
                fingers: true,
                pipette: false,
                spheres: true,
            }
        } else {
            self
        }
    }
}

/// `locate`'s choice of method and layout: the layout from the method
/// (silhouette and template: horizontal, LTPM: vertical), else horizontal for
/// paper A's needles, else vertical; the method from the layout.
pub fn choose(method: Option<Method>, layout: Option<Layout>, needles: bool) -> (Method, Layout) {
    let layout = layout.unwrap_or(match (method, needles) {
        (Some(Method::Silhouette | Method::Template), _) => Layout::Horizontal,
        (Some(Method::Ltpm), _) => Layout::Vertical,
        (None, true) => Layout::Horizontal,
        _ => Layout::Vertical,
    });
    let method = method.unwrap_or(match layout {
        Layout::Horizontal => Method::Silhouette,
        Layout::Vertical => Method::Ltpm,
    });
    (method, layout)
}

impl LocateReport {
    /// Locates what `wanted` asks for in `result` (the silhouette and
    /// template methods also need the sweep's `frames`), as `allfocus
    /// locate` does: a report with the tips, the pipette, the spheres and
    /// why anything was not found, and the overlay (the AIF with the LTPM
    /// lines, tips and circles). `stack_ms` is the stacking's time.
    pub fn search(
        method: Method,
        layout: Layout,
        result: &StackResult,
        frames: Option<&[Frame]>,
        geom: &Geometry,
        wanted: Wanted,
        stack_ms: f64,
    ) -> Result<(LocateReport, Frame)> {
        let wanted = wanted.or_default();
        let mut report = LocateReport {
            method,
            layout,
            width: result.width,
            height: result.height,
            um_per_px: geom.um_per_px,
            swing_um: geom.swing_um,
            planes: geom.planes,
            fingers: Vec::new(),
            pipette: None,
            spheres: Vec::new(),
            not_found: Default::default(),
            timings_ms: LocateTimings {
                stack: stack_ms,
                ..LocateTimings::default()
            },
            crop: None,
        };
        let mut lines = Vec::new();
        let start = Instant::now();
        if wanted.fingers {
            let found = match method {
                Method::Ltpm => ltpm::analyse(result, geom, &LtpmParams::default()).map(|r| {
                    lines.extend(r.lines.iter().copied());
                    FingerEntry::from_ltpm(r)
                }),
                Method::Silhouette | Method::Template => {
                    let frames = frames.ok_or_else(|| {
                        Error::InvalidParameter(
                            "the silhouette and template methods need the focal images, not a stack result folder".into(),
                        )
                    })?;
                    tips_from_frames(method, layout, result, frames, geom)
                        .map(|t| t.into_iter().map(FingerEntry::plain).collect())
                }
            };
            match found {
                Ok(f) => report.fingers = f,
                Err(e) => {
                    report.not_found.insert("fingers".into(), e.to_string());
                }
            }
        }
        if wanted.pipette {
            let params = LtpmParams {
                pipette: true,
                ..LtpmParams::default()
            };
            match ltpm::analyse(result, geom, &params) {
                Ok(r) => {
                    lines.extend(r.lines.iter().copied());
                    report.pipette = FingerEntry::from_ltpm(r).into_iter().next();
                }
                Err(e) => {
                    report.not_found.insert("pipette".into(), e.to_string());
                }
            }
        }
        report.timings_ms.fingers = start.elapsed().as_secs_f64() * 1e3;
        if wanted.spheres {
            let start = Instant::now();
            match spheres::locate_spheres(result, geom, &SphereParams::default()) {
                Ok(s) => report.spheres = s,
                Err(e) => {
                    report.not_found.insert("spheres".into(), e.to_string());
                }
            }
            report.timings_ms.spheres = start.elapsed().as_secs_f64() * 1e3;
        }
        // The overlay: lines by type, tips, circles.
        let mut img = overlay::base(&result.aif);
        overlay::draw_lines(&mut img, &lines);
        let tips: Vec<Tip> = report
            .fingers
            .iter()
            .chain(&report.pipette)
            .map(|f| f.tip.clone())
            .collect();
        overlay::draw_tips(&mut img, &tips);
        overlay::draw_spheres(&mut img, &report.spheres);
        let (w, h) = img.dimensions();
        Ok((report, Frame::rgb8(w, h, img.into_raw())?))
    }

    /// Moves every position found in a result cropped to `rect` (its
    /// pixels) into the reference frame's coordinates: `rect`'s origin
    /// added to the pixel positions and lines, times the pixel size to the
    /// µm ones; records `rect` in [`LocateReport::crop`].
    pub fn uncrop(&mut self, rect: [u32; 4]) {
        let (dx, dy) = (rect[0] as f64, rect[1] as f64);
        let (ux, uy) = (dx * self.um_per_px, dy * self.um_per_px);
        let px = |p: &mut [f64; 2]| {
            p[0] += dx;
            p[1] += dy;
        };
        for f in self.fingers.iter_mut().chain(self.pipette.as_mut()) {
            px(&mut f.tip.tip_px);
            f.tip.tip_um[0] += ux;
            f.tip.tip_um[1] += uy;
            for l in &mut f.lines {
                px(&mut l.top);
                px(&mut l.bottom);
            }
        }
        for s in &mut self.spheres {
            px(&mut s.center_px);
            s.center_um[0] += ux;
            s.center_um[1] += uy;
        }
        self.crop = Some(rect);
    }

    /// `locate.json`'s bytes: pretty-printed JSON, without a final newline.
    pub fn to_json_pretty(&self) -> Result<Vec<u8>> {
        serde_json::to_vec_pretty(self)
            .map_err(|e| Error::InvalidParameter(format!("cannot encode {LOCATE_JSON}: {e}")))
    }

    /// Writes `locate.json` and `overlay` (as `overlay.png`) into the
    /// directory `out`, created if missing: both are staged under temporary
    /// names, synced and renamed into place together. Returns their paths.
    /// A failure to create `out` is an [`Error::Io`] on `out` itself.
    pub fn write(&self, out: &Path, overlay: &Frame) -> Result<Vec<PathBuf>> {
        fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
        let json = self.to_json_pretty()?;
        io::commit_staged(
            vec![
                io::stage_bytes(out.join(LOCATE_JSON), &json)?,
                io::stage_png(out.join(OVERLAY_PNG), overlay)?,
            ],
            true,
        )
    }
}
