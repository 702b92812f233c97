//! Paper B §3.1: Line-Type Pattern Matching (LTPM). The finger tips of the
//! two-fingered micro hand in 2D from the lines of the AIF image, their z
//! from the HEIGHT image along the inner lines.
//!
//! 1. Line detection (§3.1.1): edges of the AIF image, segments by
//!    split-and-merge ([`crate::vision::detect_segments`]) longer than a
//!    threshold, which removes the short false lines of a moving finger's
//!    ghost. Only lines within [`LtpmParams::max_tilt_deg`] of the image's
//!    vertical are kept (the fingers are set roughly vertical).
//! 2. Classification (§3.1.2): a line belongs to the left finger when the x
//!    of its lower end point is below the mean of all lower end points.
//! 3. Line types (§3.1.3): going across a line from left to right the AIF
//!    turns from bright to dark (type 0) or from dark to bright (type 1). A
//!    finger is darker than the background with a bright middle band, so its
//!    four lines L1…L4 read 0 1 0 1 (Table 1); with one line missed, Table 2:
//!    missed L1 → 1 0 1, L2 → 0 0 1, L3 → 0 1 1, L4 → 0 1 0. Where more lines
//!    are found (broken borders, ghosts), a window of four, or else three,
//!    neighbouring lines that matches is used.
//! 4. The tip (§3.1.3): y of the topmost end point of the finger's matched
//!    lines; x from the inner lines L2, L3 at that y (their mean when both).
//! 5. Depth and inclination (§3.1.4): HEIGHT values (z = H·SWING/256,
//!    Eq. 1; or the sub-plane depth map, [`LtpmParams::z_source`]) of the
//!    `fit_px` pixels at the tip end of each inner line, a
//!    least-squares line z(s) over the distance s from the tip; the inner line
//!    with the smaller regression error gives the tip's z (the fit at s = 0)
//!    and the inclination atan(dz/ds) to the object plane.
//!
//! The micropipette variant (§3.1.4): the x of a rounded tip is the mean of
//! the x of the upper end points of its lines.
//!
//! This is paper B's layout (fingers roughly vertical, tips up). On paper A's
//! layout (needles from the right) the vertical-line filter keeps nothing and
//! the method reports [`crate::Error::NotFound`]; use the silhouette or
//! template method there.

use super::refine::{refine_tip, sample};
use super::{not_found, Geometry, Method, Tip, ZSource};
use crate::error::{Error, Result};
use crate::frame::Frame;
use crate::stack::StackResult;
use crate::vision::{self, Rect};

/// Options of LTPM. Defaults suit the 20×/0.45 objective at 0.8 µm/px.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LtpmParams {
    /// Pixels along the tip end of an inner line used for the HEIGHT fit
    /// (80 in paper B §3.1.4).
    pub fit_px: usize,
    /// Shortest line kept, pixels (the ghost-line threshold of §3.1.1).
    pub min_line_px: f64,
    /// Largest angle of a finger line to the image's vertical, degrees.
    pub max_tilt_deg: f64,
    /// Distance from a line at which the intensities on its two sides are
    /// compared for its type, pixels.
    pub type_offset_px: f64,
    /// Smallest intensity step across a line for it to have a type (grey
    /// levels of the 8-bit image); weaker lines are dropped.
    pub min_contrast: f64,
    /// Canny thresholds on the gradient magnitude of the 8-bit AIF.
    pub canny_low: f32,
    pub canny_high: f32,
    /// Only look inside this rectangle of the image (a tracking window).
    pub window: Option<Rect>,
    /// Circles (centre, radius in pixels; e.g. the spheres found in the same
    /// sweep) whose outline explains a line: a segment whose end points and
    /// middle all lie within 3 px of one is a sphere's rim, not a finger's.
    pub exclude_circles: Vec<([f64; 2], f64)>,
    /// Treat the lines as one micropipette rather than two fingers.
    pub pipette: bool,
    /// Which map the inclined-line fit reads: the sub-plane depth map by
    /// default (z RMS 0.29 against HEIGHT's 0.49 µm on the simulated hands,
    /// docs/accuracy.md), HEIGHT as paper B §3.1.4 does.
    pub z_source: ZSource,
    /// Refine the tip along the finger's axis past the lines' top end
    /// ([`refine_tip`]); off gives paper B's tip exactly.
    pub refine_tip: bool,
}

impl Default for LtpmParams {
    fn default() -> Self {
        LtpmParams {
            fit_px: 80,
            min_line_px: 40.0,
            max_tilt_deg: 35.0,
            type_offset_px: 2.5,
            min_contrast: 6.0,
            canny_low: 20.0,
            canny_high: 50.0,
            window: None,
            exclude_circles: Vec::new(),
            pipette: false,
            refine_tip: true,
            z_source: ZSource::Depth,
        }
    }
}

/// A detected line, end points in image pixels, `top` the one with smaller y.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FingerLine {
    pub top: [f64; 2],
    pub bottom: [f64; 2],
    /// 0: bright to dark from left to right; 1: dark to bright (§3.1.3).
    pub line_type: u8,
}

impl FingerLine {
    /// Orders the end points (top first).
    pub fn new(a: [f64; 2], b: [f64; 2], line_type: u8) -> Self {
        let (top, bottom) = if a[1] <= b[1] { (a, b) } else { (b, a) };
        FingerLine {
            top,
            bottom,
            line_type,
        }
    }

    pub fn length(&self) -> f64 {
        (self.bottom[0] - self.top[0]).hypot(self.bottom[1] - self.top[1])
    }

    /// x of the line's infinite extension at row `y`.
    pub fn x_at(&self, y: f64) -> f64 {
        let dy = self.bottom[1] - self.top[1];
        if dy.abs() < 1e-9 {
            return (self.top[0] + self.bottom[0]) / 2.0;
        }
        self.top[0] + (y - self.top[1]) * (self.bottom[0] - self.top[0]) / dy
    }

    fn mid_x(&self) -> f64 {
        (self.top[0] + self.bottom[0]) / 2.0
    }
}

/// Which table a finger's lines matched (paper B Tables 1 and 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PatternMatch {
    /// First matched line in the finger's lines (sorted left to right).
    pub start: usize,
    /// 4 (Table 1) or 3 (Table 2).
    pub count: usize,
    /// The missed line L1…L4 of Table 2; `None` for Table 1.
    pub missed: Option<u8>,
}

impl PatternMatch {
    /// Indices (into the sorted lines) of the matched inner lines L2, L3.
    pub fn inner(&self) -> Vec<usize> {
        // Which of L1..L4 each matched line is.
        let labels: Vec<u8> = (1..=4u8).filter(|&l| Some(l) != self.missed).collect();
        labels
            .iter()
            .enumerate()
            .filter(|(_, &l)| l == 2 || l == 3)
            .map(|(i, _)| self.start + i)
            .collect()
    }
}

/// Table 1 and Table 2 of paper B, as (missed line, pattern).
const TABLE_1: [u8; 4] = [0, 1, 0, 1];
const TABLE_2: [(u8, [u8; 3]); 4] = [
    (1, [1, 0, 1]),
    (2, [0, 0, 1]),
    (3, [0, 1, 1]),
    (4, [0, 1, 0]),
];

/// Matches line types, left to right, against Table 1 (any four neighbouring
/// lines) and then Table 2 (any three); among several matching windows the
/// one with the longest lines wins. `None` when nothing matches.
pub fn match_pattern(types: &[u8], lengths: &[f64]) -> Option<PatternMatch> {
    let score = |s: usize, n: usize| lengths[s..s + n].iter().sum::<f64>();
    let best = |cands: Vec<PatternMatch>| {
        cands.into_iter().max_by(|a, b| {
            score(a.start, a.count)
                .partial_cmp(&score(b.start, b.count))
                .unwrap_or(std::cmp::Ordering::Equal)
        })
    };
    let four: Vec<PatternMatch> = (0..types.len().saturating_sub(3))
        .filter(|&s| types[s..s + 4] == TABLE_1)
        .map(|start| PatternMatch {
            start,
            count: 4,
            missed: None,
        })
        .collect();
    if let Some(m) = best(four) {
        return Some(m);
    }
    let three: Vec<PatternMatch> = (0..types.len().saturating_sub(2))
        .filter_map(|s| {
            TABLE_2
                .iter()
                .find(|(_, p)| types[s..s + 3] == *p)
                .map(|&(missed, _)| PatternMatch {
                    start: s,
                    count: 3,
                    missed: Some(missed),
                })
        })
        .collect();
    best(three)
}

/// Splits lines into the left and right finger by the mean x of their lower
/// end points (paper B §3.1.2, Fig. 7).
pub fn group_lines(lines: &[FingerLine]) -> (Vec<FingerLine>, Vec<FingerLine>) {
    if lines.is_empty() {
        return (Vec::new(), Vec::new());
    }
    let mid = lines.iter().map(|l| l.bottom[0]).sum::<f64>() / lines.len() as f64;
    lines.iter().partition(|l| l.bottom[0] < mid)
}

/// One finger as LTPM saw it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FingerDetection {
    pub tip: Tip,
    /// The finger's lines, left to right.
    pub lines: Vec<FingerLine>,
    /// Their types as a string, e.g. `"0101"`.
    pub pattern: String,
    pub matched: PatternMatch,
    /// RMS residual of the HEIGHT fit of the chosen inner line, µm.
    pub fit_rms_um: f64,
}

/// How one group of lines fared (paper B §5.1 counts these).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GroupStat {
    pub name: String,
    /// Lines in the group after dropping continuations.
    pub lines: usize,
    /// The table row it matched, if any.
    pub matched: Option<PatternMatch>,
}

/// Everything LTPM found in one sweep.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LtpmReport {
    /// The fingers found, `left` then `right` (or one `pipette`).
    pub fingers: Vec<FingerDetection>,
    /// Every typed line that passed the filters, for overlays.
    pub lines: Vec<FingerLine>,
    /// Each group of lines (left, right; or the pipette), matched or not.
    pub groups: Vec<GroupStat>,
}

/// The type of a line (§3.1.3): mean intensity at `offset` px to its right
/// minus that to its left along the line; 1 if brighter on the right, 0 if
/// darker, `None` when the step is below `min_contrast`.
pub fn line_type(
    img: &vision::GrayImage,
    a: [f64; 2],
    b: [f64; 2],
    offset: f64,
    min_contrast: f64,
) -> Option<u8> {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len = dx.hypot(dy);
    if len < 1.0 {
        return None;
    }
    // The unit normal pointing to +x ("right" of a roughly vertical line).
    let (mut nx, mut ny) = (dy / len, -dx / len);
    if nx < 0.0 {
        nx = -nx;
        ny = -ny;
    }
    let n = (len as usize).clamp(2, 200);
    let mut diff = 0.0;
    for i in 0..n {
        let t = (i as f64 + 0.5) / n as f64;
        let (x, y) = (a[0] + t * dx, a[1] + t * dy);
        diff += sample(img, x + offset * nx, y + offset * ny)
            - sample(img, x - offset * nx, y - offset * ny);
    }
    let diff = diff / n as f64;
    if diff.abs() < min_contrast {
        None
    } else if diff > 0.0 {
        Some(1)
    } else {
        Some(0)
    }
}

/// Whether the segment a–b lies on one of the circles (ends and middle
/// within 3 px of its outline).
fn on_a_circle(a: [f64; 2], b: [f64; 2], circles: &[([f64; 2], f64)]) -> bool {
    let m = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0];
    circles.iter().any(|&(c, r)| {
        [a, b, m]
            .iter()
            .all(|p| ((p[0] - c[0]).hypot(p[1] - c[1]) - r).abs() <= 3.0)
    })
}

/// The typed, roughly vertical lines of an AIF image (steps 1 and 3).
pub fn detect_lines(aif: &Frame, params: &LtpmParams) -> Result<Vec<FingerLine>> {
    detect_lines_gray(&vision::to_gray8(aif), params)
}

fn detect_lines_gray(gray: &vision::GrayImage, params: &LtpmParams) -> Result<Vec<FingerLine>> {
    let (w, h) = (gray.width(), gray.height());
    let win = params.window.unwrap_or(Rect::new(0, 0, w, h)).clip(w, h);
    if win.is_empty() || win.width < 3 || win.height < 3 {
        return Err(not_found("LTPM: the search window is empty"));
    }
    let crop = image::imageops::crop_imm(gray, win.x, win.y, win.width, win.height).to_image();
    let edges = vision::canny(&crop, params.canny_low, params.canny_high)?;
    let seg_params = vision::SegmentParams {
        min_length_px: params.min_line_px,
        ..vision::SegmentParams::default()
    };
    let off = [win.x as f64, win.y as f64];
    let max_tilt = params.max_tilt_deg.to_radians();
    let mut lines = Vec::new();
    for s in vision::detect_segments(&edges, &seg_params)? {
        let a = [s.p0[0] + off[0], s.p0[1] + off[1]];
        let b = [s.p1[0] + off[0], s.p1[1] + off[1]];
        let tilt = (b[0] - a[0]).abs().atan2((b[1] - a[1]).abs());
        if tilt > max_tilt || on_a_circle(a, b, &params.exclude_circles) {
            continue;
        }
        if let Some(t) = line_type(gray, a, b, params.type_offset_px, params.min_contrast) {
            lines.push(FingerLine::new(a, b, t));
        }
    }
    Ok(lines)
}

/// Least-squares z(s) along one inner line from its tip end (step 5):
/// returns (z at the tip, slope dz/ds, rms residual), in µm.
fn fit_inner_line(
    line: &FingerLine,
    tip_px: [f64; 2],
    result: &StackResult,
    geom: &Geometry,
    params: &LtpmParams,
) -> Option<(f64, f64, f64)> {
    let (width, height, fit_px) = (result.width, result.height, params.fit_px);
    let (dx, dy) = (line.bottom[0] - line.top[0], line.bottom[1] - line.top[1]);
    let len = dx.hypot(dy);
    if len < 2.0 {
        return None;
    }
    let (ux, uy) = (dx / len, dy / len);
    // The tip's position along the line (usually ≈ 0, the top end).
    let s_tip = (tip_px[0] - line.top[0]) * ux + (tip_px[1] - line.top[1]) * uy;
    let n = fit_px.min(len.floor() as usize).max(2);
    let (mut xs, mut zs) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for i in 0..n {
        let s = i as f64;
        let (x, y) = (line.top[0] + s * ux, line.top[1] + s * uy);
        let (xi, yi) = (x.round() as i64, y.round() as i64);
        if xi < 0 || yi < 0 || xi >= width as i64 || yi >= height as i64 {
            continue;
        }
        let k = yi as usize * width as usize + xi as usize;
        xs.push((s - s_tip) * geom.um_per_px);
        zs.push(match params.z_source {
            ZSource::Height => geom.height_to_um(result.height_map[k] as f64),
            ZSource::Depth => result.depth_um[k] as f64,
        });
    }
    let fit = vision::fit_linear(&xs, &zs)?;
    Some((fit.intercept, fit.slope, fit.rms_residual))
}

/// Drops the lower pieces of lines that bend (a finger whose taper stops at
/// its full width kinks its borders): a line whose top end meets another
/// line's bottom end continues it, away from the tip.
fn drop_continuations(lines: &mut Vec<FingerLine>) {
    let near = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]) <= 3.0;
    let keep: Vec<bool> = lines
        .iter()
        .map(|b| !lines.iter().any(|a| near(a.bottom, b.top)))
        .collect();
    let mut k = keep.iter();
    lines.retain(|_| *k.next().unwrap_or(&true));
}

/// Unit vector from the tip down the finger: the mean direction of its lines.
fn axis_direction(lines: &[FingerLine]) -> [f64; 2] {
    let (mut x, mut y) = (0.0, 0.0);
    for l in lines {
        let (dx, dy) = (l.bottom[0] - l.top[0], l.bottom[1] - l.top[1]);
        let n = dx.hypot(dy).max(1e-9);
        x += dx / n;
        y += dy / n;
    }
    let n = x.hypot(y);
    if n > 0.0 {
        [x / n, y / n]
    } else {
        [0.0, 1.0]
    }
}

/// One finger from its group of lines (steps 3–5), named `name`.
fn finger_from_lines(
    gray: &vision::GrayImage,
    name: &str,
    mut lines: Vec<FingerLine>,
    stats: &mut Vec<GroupStat>,
    result: &StackResult,
    geom: &Geometry,
    params: &LtpmParams,
) -> Option<FingerDetection> {
    drop_continuations(&mut lines);
    lines.sort_by(|a, b| a.mid_x().total_cmp(&b.mid_x()));
    let types: Vec<u8> = lines.iter().map(|l| l.line_type).collect();
    let lengths: Vec<f64> = lines.iter().map(FingerLine::length).collect();
    let m = match_pattern(&types, &lengths);
    stats.push(GroupStat {
        name: name.to_string(),
        lines: lines.len(),
        matched: m,
    });
    let m = m?;
    let matched = &lines[m.start..m.start + m.count];
    let top_y = matched
        .iter()
        .map(|l| l.top[1])
        .fold(f64::INFINITY, f64::min);
    let inner = m.inner();
    let tip_x = if params.pipette {
        matched.iter().map(|l| l.top[0]).sum::<f64>() / matched.len() as f64
    } else {
        inner.iter().map(|&i| lines[i].x_at(top_y)).sum::<f64>() / inner.len() as f64
    };
    let tip_px = if params.refine_tip {
        refine_tip(gray, [tip_x, top_y], axis_direction(matched), 16.0)
    } else {
        [tip_x, top_y]
    };
    // The inner line with the smaller regression error gives z (§3.1.4).
    let fit = inner
        .iter()
        .filter_map(|&i| fit_inner_line(&lines[i], tip_px, result, geom, params))
        .min_by(|a, b| a.2.total_cmp(&b.2))?;
    let (z, slope, rms) = fit;
    let xy = geom.px_to_um(tip_px);
    let pattern: String = types.iter().map(|t| char::from(b'0' + t)).collect();
    Some(FingerDetection {
        tip: Tip {
            name: name.to_string(),
            tip_um: [xy[0], xy[1], z],
            tip_px,
            inclination_deg: Some(slope.atan().to_degrees()),
            method: Method::Ltpm,
            confidence: m.count as f64 / 4.0,
        },
        lines,
        pattern,
        matched: m,
        fit_rms_um: rms,
    })
}

/// The tip of a detected finger placed on image row `row_px` instead of its
/// lines' top end: x from the inner lines L2, L3 at that row (their mean),
/// z from the inclined-line fit (step 5) extrapolated to that point; `None`
/// when no inner line gives a fit. A tracker that knows the tip's row from
/// the motion it commanded uses it where the top end is unreliable: a
/// sphere's rim beside the tip lengthens or shortens the lines along the
/// finger's axis, and the lines' extension is still the axis.
pub fn tip_at_row(
    finger: &FingerDetection,
    row_px: f64,
    result: &StackResult,
    geom: &Geometry,
    params: &LtpmParams,
) -> Option<Tip> {
    let inner = finger.matched.inner();
    let lines: Vec<&FingerLine> = inner.iter().filter_map(|&i| finger.lines.get(i)).collect();
    if lines.is_empty() || !row_px.is_finite() {
        return None;
    }
    let x = lines.iter().map(|l| l.x_at(row_px)).sum::<f64>() / lines.len() as f64;
    let tip_px = [x, row_px];
    let (z, slope, _) = lines
        .iter()
        .filter_map(|l| fit_inner_line(l, tip_px, result, geom, params))
        .min_by(|a, b| a.2.total_cmp(&b.2))?;
    let xy = geom.px_to_um(tip_px);
    Some(Tip {
        tip_um: [xy[0], xy[1], z],
        tip_px,
        inclination_deg: Some(slope.atan().to_degrees()),
        ..finger.tip.clone()
    })
}

/// LTPM on one sweep: both fingers (or the pipette with
/// [`LtpmParams::pipette`]), with their lines and patterns.
pub fn analyse(result: &StackResult, geom: &Geometry, params: &LtpmParams) -> Result<LtpmReport> {
    geom.validate()?;
    if params.fit_px < 2 || params.min_line_px.is_nan() || params.min_line_px < 2.0 {
        return Err(Error::InvalidParameter(
            "LTPM: fit_px and min_line_px must be at least 2".into(),
        ));
    }
    let gray = vision::to_gray8(&result.aif);
    let lines = detect_lines_gray(&gray, params)?;
    if lines.is_empty() {
        return Err(not_found("LTPM: no finger lines in the AIF image"));
    }
    let mut groups = Vec::new();
    let fingers: Vec<FingerDetection> = if params.pipette {
        finger_from_lines(
            &gray,
            "pipette",
            lines.clone(),
            &mut groups,
            result,
            geom,
            params,
        )
        .into_iter()
        .collect()
    } else {
        let (left, right) = group_lines(&lines);
        [("left", left), ("right", right)]
            .into_iter()
            .filter_map(|(name, group)| {
                finger_from_lines(&gray, name, group, &mut groups, result, geom, params)
            })
            .collect()
    };
    if fingers.is_empty() {
        return Err(not_found(format!(
            "LTPM: {} lines, but no finger's line types match paper B Table 1 or 2",
            lines.len()
        )));
    }
    Ok(LtpmReport {
        fingers,
        lines,
        groups,
    })
}

/// The finger tips of one sweep (paper B's layout: two fingers, tips up),
/// named `left` and `right`; [`crate::Error::NotFound`] when neither is.
pub fn locate_fingers(
    result: &StackResult,
    geom: &Geometry,
    params: &LtpmParams,
) -> Result<Vec<Tip>> {
    Ok(analyse(result, geom, params)?
        .fingers
        .into_iter()
        .map(|f| f.tip)
        .collect())
}
