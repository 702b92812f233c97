//! Line segments from edge pixels by split-and-merge (Jain, Kasturi and
//! Schunck, "Machine Vision", §6.4), and least-squares line fits: the lines
//! of Line-Type Pattern Matching (paper B §3.1) and the HEIGHT-vs-position
//! regression along an inner line (paper B §3.1.4).
//!
//! imageproc has no chain tracing, polygonal approximation or line fit
//! (its Hough lines give infinite lines without endpoints), so they are
//! written here.

use super::{invalid, GrayImage};
use crate::error::Result;

/// A total-least-squares line (orthogonal regression) through points.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LineFit {
    /// Mean of the points, a point of the line.
    pub centroid: [f64; 2],
    /// Unit direction (the principal axis of the points' scatter), with
    /// `direction[0] >= 0` (pointing right, or down when vertical).
    pub direction: [f64; 2],
    /// RMS orthogonal distance of the points to the line.
    pub rms: f64,
    /// Points fitted.
    pub n: usize,
}

impl LineFit {
    /// Unit normal: the direction turned +90° (x right, y down).
    pub fn normal(&self) -> [f64; 2] {
        [-self.direction[1], self.direction[0]]
    }

    /// Signed distance of `p` from the line along [`LineFit::normal`].
    pub fn signed_distance(&self, p: [f64; 2]) -> f64 {
        let n = self.normal();
        (p[0] - self.centroid[0]) * n[0] + (p[1] - self.centroid[1]) * n[1]
    }

    /// Position of `p`'s projection along the direction, from the centroid.
    pub fn project(&self, p: [f64; 2]) -> f64 {
        (p[0] - self.centroid[0]) * self.direction[0]
            + (p[1] - self.centroid[1]) * self.direction[1]
    }

    /// The line's point at `t` along the direction from the centroid.
    pub fn point_at(&self, t: f64) -> [f64; 2] {
        [
            self.centroid[0] + t * self.direction[0],
            self.centroid[1] + t * self.direction[1],
        ]
    }
}

/// The total-least-squares line of `points`: the line minimising the sum of
/// squared orthogonal distances, through the centroid along the principal
/// eigenvector of the 2×2 scatter matrix. `None` with fewer than two
/// distinct points or a non-finite coordinate.
pub fn fit_line(points: &[[f64; 2]]) -> Option<LineFit> {
    let n = points.len();
    if n < 2
        || points
            .iter()
            .any(|p| !(p[0].is_finite() && p[1].is_finite()))
    {
        return None;
    }
    let nf = n as f64;
    let cx = points.iter().map(|p| p[0]).sum::<f64>() / nf;
    let cy = points.iter().map(|p| p[1]).sum::<f64>() / nf;
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for p in points {
        let (dx, dy) = (p[0] - cx, p[1] - cy);
        sxx += dx * dx;
        syy += dy * dy;
        sxy += dx * dy;
    }
    let (sxx, syy, sxy) = (sxx / nf, syy / nf, sxy / nf);
    let half = 0.5 * (sxx - syy);
    let root = half.hypot(sxy);
    let mean = 0.5 * (sxx + syy);
    let (lmax, lmin) = (mean + root, mean - root);
    if lmax <= 0.0 || !lmax.is_finite() {
        return None;
    }
    let theta = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let mut d = [theta.cos(), theta.sin()];
    if d[0] < 0.0 || (d[0] == 0.0 && d[1] < 0.0) {
        d = [-d[0], -d[1]];
    }
    Some(LineFit {
        centroid: [cx, cy],
        direction: d,
        rms: lmin.max(0.0).sqrt(),
        n,
    })
}

/// An ordinary-least-squares fit `y = slope·x + intercept`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LinearFit {
    pub slope: f64,
    pub intercept: f64,
    /// RMS of the residuals `y − (slope·x + intercept)`.
    pub rms_residual: f64,
    /// Points fitted.
    pub n: usize,
}

impl LinearFit {
    /// The fitted y at `x`.
    pub fn at(&self, x: f64) -> f64 {
        self.slope * x + self.intercept
    }
}

/// Ordinary least squares of `ys` on `xs` (paper B §3.1.4 fits HEIGHT along
/// an inner line this way; its slope gives the inclination). `None` when
/// the lengths differ, with fewer than two points, when all x are equal or
/// a value is not finite.
pub fn fit_linear(xs: &[f64], ys: &[f64]) -> Option<LinearFit> {
    let n = xs.len();
    if n != ys.len() || n < 2 || xs.iter().chain(ys).any(|v| !v.is_finite()) {
        return None;
    }
    let nf = n as f64;
    let mx = xs.iter().sum::<f64>() / nf;
    let my = ys.iter().sum::<f64>() / nf;
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (&x, &y) in xs.iter().zip(ys) {
        sxx += (x - mx) * (x - mx);
        sxy += (x - mx) * (y - my);
    }
    if sxx <= 0.0 {
        return None;
    }
    let slope = sxy / sxx;
    let intercept = my - slope * mx;
    let ss: f64 = xs
        .iter()
        .zip(ys)
        .map(|(&x, &y)| (y - slope * x - intercept).powi(2))
        .sum();
    Some(LinearFit {
        slope,
        intercept,
        rms_residual: (ss / nf).sqrt(),
        n,
    })
}

/// Options of [`detect_segments`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SegmentParams {
    /// A chain is split at its farthest pixel from the chord while that
    /// distance exceeds this, and two pieces merge while every pixel of
    /// both lies within it of their joint fit, pixels.
    pub split_tolerance_px: f64,
    /// Segments shorter than this (endpoint to endpoint) are dropped, pixels.
    pub min_length_px: f64,
    /// Collinear segments of different chains whose nearest endpoints are
    /// at most this far apart are joined (gaps left by the edge detector);
    /// 0 turns joining off, pixels.
    pub max_gap_px: f64,
    /// Largest angle between two segments that may be joined, degrees.
    pub max_join_angle_deg: f64,
}

impl Default for SegmentParams {
    fn default() -> Self {
        SegmentParams {
            split_tolerance_px: 2.0,
            min_length_px: 40.0,
            max_gap_px: 4.0,
            max_join_angle_deg: 3.0,
        }
    }
}

impl SegmentParams {
    fn validate(&self) -> Result<()> {
        let ok = self.split_tolerance_px.is_finite()
            && self.split_tolerance_px > 0.0
            && self.min_length_px.is_finite()
            && self.min_length_px >= 0.0
            && self.max_gap_px.is_finite()
            && self.max_gap_px >= 0.0
            && self.max_join_angle_deg.is_finite()
            && (0.0..=90.0).contains(&self.max_join_angle_deg);
        if ok {
            Ok(())
        } else {
            Err(invalid(format!(
                "segments: {self:?} needs a positive split tolerance, non-negative length and gap, a join angle in [0, 90]"
            )))
        }
    }
}

/// A straight piece of an edge. Points are (column, row), pixel centres at
/// integers.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Segment {
    /// The end with the smaller row (the smaller column when level): the
    /// extreme projections of the segment's pixels on its least-squares line.
    pub p0: [f64; 2],
    pub p1: [f64; 2],
    /// |p1 − p0|, pixels.
    pub length: f64,
    /// Edge pixels it was fitted to.
    pub points: usize,
    /// RMS orthogonal distance of those pixels to the line, pixels.
    pub rms_px: f64,
}

impl Segment {
    /// Unit vector from p0 to p1.
    pub fn direction(&self) -> [f64; 2] {
        let (dx, dy) = (self.p1[0] - self.p0[0], self.p1[1] - self.p0[1]);
        let l = dx.hypot(dy);
        if l > 0.0 {
            [dx / l, dy / l]
        } else {
            [1.0, 0.0]
        }
    }

    /// Unit normal, the direction turned +90° (x right, y down).
    pub fn normal(&self) -> [f64; 2] {
        let d = self.direction();
        [-d[1], d[0]]
    }

    /// Midpoint.
    pub fn midpoint(&self) -> [f64; 2] {
        [
            0.5 * (self.p0[0] + self.p1[0]),
            0.5 * (self.p0[1] + self.p1[1]),
        ]
    }

    /// Angle of the direction to the +x axis, degrees in (−180, 180]
    /// (positive turning towards +y, i.e. down the image).
    pub fn angle_deg(&self) -> f64 {
        let d = self.direction();
        d[1].atan2(d[0]).to_degrees()
    }

    /// Signed distance of `p` from the segment's infinite line, along
    /// [`Segment::normal`].
    pub fn signed_distance(&self, p: [f64; 2]) -> f64 {
        let n = self.normal();
        (p[0] - self.p0[0]) * n[0] + (p[1] - self.p0[1]) * n[1]
    }
}

/// The 8-connected chains of the non-zero pixels of `edges`, each an
/// ordered walk (column, row). Open chains start at an end pixel; at a
/// junction one branch continues the chain and the others become chains of
/// their own; closed curves start anywhere on them. Every edge pixel is in
/// exactly one chain.
pub fn trace_chains(edges: &GrayImage) -> Vec<Vec<[u32; 2]>> {
    let (w, h) = (edges.width() as i64, edges.height() as i64);
    if w == 0 || h == 0 {
        return Vec::new();
    }
    let raw = edges.as_raw();
    let on = |x: i64, y: i64| x >= 0 && y >= 0 && x < w && y < h && raw[(y * w + x) as usize] != 0;
    // 4-neighbours first, so a staircase is walked pixel by pixel.
    const NB: [(i64, i64); 8] = [
        (1, 0),
        (0, 1),
        (-1, 0),
        (0, -1),
        (1, 1),
        (-1, 1),
        (-1, -1),
        (1, -1),
    ];
    let mut seen = vec![false; (w * h) as usize];
    let degree = |x: i64, y: i64| NB.iter().filter(|&&(dx, dy)| on(x + dx, y + dy)).count();
    let walk = |seen: &mut Vec<bool>, start: (i64, i64)| {
        let mut out = Vec::new();
        let mut cur = start;
        loop {
            let next = NB
                .iter()
                .map(|&(dx, dy)| (cur.0 + dx, cur.1 + dy))
                .find(|&(x, y)| on(x, y) && !seen[(y * w + x) as usize]);
            match next {
                Some(p) => {
                    seen[(p.1 * w + p.0) as usize] = true;
                    out.push([p.0 as u32, p.1 as u32]);
                    cur = p;
                }
                None => return out,
            }
        }
    };
    let mut chains = Vec::new();
    for pass in 0..2 {
        for y in 0..h {
            for x in 0..w {
                if !on(x, y) || seen[(y * w + x) as usize] || (pass == 0 && degree(x, y) > 1) {
                    continue;
                }
                seen[(y * w + x) as usize] = true;
                let fwd = walk(&mut seen, (x, y));
                let mut chain: Vec<[u32; 2]> = walk(&mut seen, (x, y)).into_iter().rev().collect();
                chain.push([x as u32, y as u32]);
                chain.extend(fwd);
                chains.push(chain);
            }
        }
    }
    chains
}

/// Line segments of an edge image (non-zero = edge, e.g. [`super::canny`]):
/// chains of 8-connected edge pixels ([`trace_chains`]) are split
/// recursively at the pixel farthest from the chord while it lies beyond
/// `split_tolerance_px`, adjacent pieces that stay within the tolerance of
/// their joint least-squares line are merged back, collinear pieces of
/// different chains across gaps of at most `max_gap_px` are joined, and
/// segments of at least `min_length_px` are kept, the longest first. The
/// endpoints are the extreme projections of the pixels on the segment's
/// total-least-squares line ([`fit_line`]).
pub fn detect_segments(edges: &GrayImage, params: &SegmentParams) -> Result<Vec<Segment>> {
    params.validate()?;
    let tol = params.split_tolerance_px;
    let mut pieces: Vec<Vec<[f64; 2]>> = Vec::new();
    for chain in trace_chains(edges) {
        let mut pts: Vec<[f64; 2]> = chain.iter().map(|p| [p[0] as f64, p[1] as f64]).collect();
        if pts.len() < 2 {
            continue;
        }
        // A closed curve starts wherever tracing met it, maybe at a
        // corner; start it instead in the middle of its longest straight
        // piece (the two halves are joined across the 1 px gap below).
        let (first, last) = (chain[0], chain[chain.len() - 1]);
        if pts.len() > 8 && first[0].abs_diff(last[0]) <= 1 && first[1].abs_diff(last[1]) <= 1 {
            let b = split(&pts, tol);
            if let Some(w) = b.windows(2).max_by_key(|w| w[1] - w[0]) {
                pts.rotate_left((w[0] + w[1]) / 2);
            }
        }
        let ranges = merge_adjacent(&pts, split(&pts, tol), tol);
        for (a, b) in adjust_breakpoints(&pts, ranges, tol) {
            pieces.push(pts[a..=b].to_vec());
        }
    }
    let mut fits: Vec<(Vec<[f64; 2]>, Segment)> = pieces
        .into_iter()
        .filter_map(|p| segment_of(&p).map(|s| (p, s)))
        .collect();
    if params.max_gap_px > 0.0 {
        join_across_gaps(&mut fits, params);
    }
    let mut out: Vec<Segment> = fits
        .into_iter()
        .map(|(_, s)| s)
        .filter(|s| s.length >= params.min_length_px)
        .collect();
    out.sort_by(|a, b| b.length.total_cmp(&a.length));
    Ok(out)
}

/// Perpendicular distance of `p` from the line through `a` and `b` (from
/// `a` when they coincide).
fn chord_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l = dx.hypot(dy);
    if l < 1e-12 {
        (p[0] - a[0]).hypot(p[1] - a[1])
    } else {
        ((p[0] - a[0]) * dy - (p[1] - a[1]) * dx).abs() / l
    }
}

/// The split step: breakpoints `0 = k0 < k1 < … = n−1` such that every
/// piece lies within `tol` of its chord. Iterative, so long chains cannot
/// overflow the stack.
fn split(pts: &[[f64; 2]], tol: f64) -> Vec<usize> {
    let mut breaks = vec![0, pts.len() - 1];
    let mut todo = vec![(0, pts.len() - 1)];
    while let Some((a, b)) = todo.pop() {
        if b <= a + 1 {
            continue;
        }
        let (k, d) = (a + 1..b)
            .map(|k| (k, chord_distance(pts[k], pts[a], pts[b])))
            .fold((a, -1.0), |m, c| if c.1 > m.1 { c } else { m });
        if d > tol {
            breaks.push(k);
            todo.push((a, k));
            todo.push((k, b));
        }
    }
    breaks.sort_unstable();
    breaks
}

/// Largest orthogonal distance of `pts` from their joint TLS line.
fn max_deviation(pts: &[[f64; 2]]) -> f64 {
    match fit_line(pts) {
        Some(f) => pts
            .iter()
            .map(|&p| f.signed_distance(p).abs())
            .fold(0.0, f64::max),
        None => 0.0,
    }
}

/// The merge step: neighbouring pieces (sharing a breakpoint) are joined,
/// the straightest pair first, while their union stays within `tol` of its
/// least-squares line. Returns inclusive index ranges.
fn merge_adjacent(pts: &[[f64; 2]], breaks: Vec<usize>, tol: f64) -> Vec<(usize, usize)> {
    let mut ranges: Vec<(usize, usize)> = breaks.windows(2).map(|w| (w[0], w[1])).collect();
    loop {
        let best = (0..ranges.len().saturating_sub(1))
            .map(|i| (i, max_deviation(&pts[ranges[i].0..=ranges[i + 1].1])))
            .filter(|&(_, d)| d <= tol)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match best {
            Some((i, _)) => {
                ranges[i].1 = ranges[i + 1].1;
                ranges.remove(i + 1);
            }
            None => return ranges,
        }
    }
}

/// Moves each breakpoint between two adjacent pieces to where the pixels
/// around it switch from being nearer the first piece's line to nearer the
/// second's (least total squared distance), the lines being fitted to the
/// pieces away from the breakpoint. The split step cuts within `tol` of a
/// corner, not at it, and would otherwise leave a corner's pixels on the
/// wrong side.
fn adjust_breakpoints(
    pts: &[[f64; 2]],
    mut ranges: Vec<(usize, usize)>,
    tol: f64,
) -> Vec<(usize, usize)> {
    let m = (3.0 * tol).ceil() as usize + 2;
    let d2 = |l: &LineFit, p: [f64; 2]| l.signed_distance(p).powi(2);
    // The cheapest switch point in lo..=hi from line li to line lj.
    let switch = |li: &LineFit, lj: &LineFit, lo: usize, hi: usize| {
        (lo..=hi)
            .map(|c| {
                let cost: f64 = (lo..c).map(|t| d2(li, pts[t])).sum::<f64>()
                    + (c + 1..=hi).map(|t| d2(lj, pts[t])).sum::<f64>();
                (c, cost)
            })
            .min_by(|x, y| x.1.total_cmp(&y.1))
            .map(|(c, _)| c)
    };
    // A short piece between two long ones is a cut corner (a chamfer of a
    // rounded corner): its pixels go to the neighbours if both stay lines.
    let mut i = 1;
    while i + 1 < ranges.len() {
        let ((a, _), (s0, s1), (_, b)) = (ranges[i - 1], ranges[i], ranges[i + 1]);
        let long = |x: usize, y: usize| y >= x + 2 * m + 3;
        if s1 < s0 + 2 * m && long(a, s0) && long(s1, b) {
            let (lo, hi) = (s0 - m, s1 + m);
            if let (Some(li), Some(lj)) = (fit_line(&pts[a..=lo]), fit_line(&pts[hi..=b])) {
                if let Some(c) = switch(&li, &lj, lo, hi) {
                    if max_deviation(&pts[a..=c]) <= tol && max_deviation(&pts[c..=b]) <= tol {
                        ranges[i - 1].1 = c;
                        ranges[i + 1].0 = c;
                        ranges.remove(i);
                        continue;
                    }
                }
            }
        }
        i += 1;
    }
    for i in 0..ranges.len().saturating_sub(1) {
        let ((a, k), (_, b)) = (ranges[i], ranges[i + 1]);
        if k < a + m + 3 || b < k + m + 3 {
            continue;
        }
        let (Some(li), Some(lj)) = (fit_line(&pts[a..=k - m]), fit_line(&pts[k + m..=b])) else {
            continue;
        };
        if let Some(c) = switch(&li, &lj, k - m, k + m) {
            ranges[i].1 = c;
            ranges[i + 1].0 = c;
        }
    }
    ranges
}

/// The segment of a piece's pixels, by its TLS line.
fn segment_of(pts: &[[f64; 2]]) -> Option<Segment> {
    let f = fit_line(pts)?;
    let (lo, hi) = pts
        .iter()
        .map(|&p| f.project(p))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), t| {
            (l.min(t), h.max(t))
        });
    let (mut p0, mut p1) = (f.point_at(lo), f.point_at(hi));
    if (p0[1], p0[0]) > (p1[1], p1[0]) {
        std::mem::swap(&mut p0, &mut p1);
    }
    Some(Segment {
        p0,
        p1,
        length: (hi - lo).max(0.0),
        points: pts.len(),
        rms_px: f.rms,
    })
}

/// Joins pairs of segments that are nearly parallel, whose nearest
/// endpoints are within `max_gap_px`, and whose pixels together stay within
/// the split tolerance of one line; sweeps until a sweep joins nothing
/// (each sweep is quadratic in the segments, with cheap rejections first).
fn join_across_gaps(fits: &mut Vec<(Vec<[f64; 2]>, Segment)>, params: &SegmentParams) {
    let cos_max = params.max_join_angle_deg.to_radians().cos();
    let dist = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
    let joinable = |a: &Segment, b: &Segment| {
        let (da, db) = (a.direction(), b.direction());
        if (da[0] * db[0] + da[1] * db[1]).abs() < cos_max {
            return false;
        }
        let gap = [
            dist(a.p0, b.p0),
            dist(a.p0, b.p1),
            dist(a.p1, b.p0),
            dist(a.p1, b.p1),
        ]
        .into_iter()
        .fold(f64::INFINITY, f64::min);
        gap <= params.max_gap_px
    };
    loop {
        let mut joined = false;
        let mut i = 0;
        while i < fits.len() {
            let mut j = i + 1;
            while j < fits.len() {
                if joinable(&fits[i].1, &fits[j].1) {
                    let mut pts = fits[i].0.clone();
                    pts.extend_from_slice(&fits[j].0);
                    let longest = fits[i].1.length.max(fits[j].1.length);
                    // The joint segment must be one line and not shorter
                    // than either piece (overlapping pieces are no join).
                    let s = (max_deviation(&pts) <= params.split_tolerance_px)
                        .then(|| segment_of(&pts))
                        .flatten()
                        .filter(|s| s.length + 1e-9 >= longest);
                    if let Some(s) = s {
                        fits[i] = (pts, s);
                        fits.swap_remove(j);
                        joined = true;
                        j = i + 1;
                        continue;
                    }
                }
                j += 1;
            }
            i += 1;
        }
        if !joined {
            return;
        }
    }
}
