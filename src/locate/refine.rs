//! Tip refinement shared by every tip method: a sharp glass tip fades out a
//! few pixels before its end, where it is narrower than an edge detector
//! resolves, an erosion keeps, or a template pins along the glass's axis.

use crate::vision;

/// Intensity of the 8-bit image at a real position (bilinear, clamped).
pub(crate) fn sample(img: &vision::GrayImage, x: f64, y: f64) -> f64 {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x, y) = (x.clamp(0.0, (w - 1) as f64), y.clamp(0.0, (h - 1) as f64));
    let (x0, y0) = (x.floor() as i64, y.floor() as i64);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let p = |x: i64, y: i64| img.get_pixel(x as u32, y as u32).0[0] as f64;
    let top = p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx;
    let bot = p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx;
    top * (1.0 - fy) + bot * fy
}

/// Refines the tip past where its lines (or an eroded silhouette) end. The
/// edges of a sharp tip fade out a few pixels before its end, where the
/// glass is narrower than the edge detector resolves (or than an erosion
/// keeps), so `start` lies short of the tip. The glass darkens the pixels it
/// covers, less and less as it covers less of a pixel: the pixels darker
/// than the background by at least a quarter of the darkening 4 px inside
/// the finger (and by more than the background's noise) are grown from
/// `start` (across gaps of one pixel, within `reach_px`), and the tip is the grown pixel
/// farthest along −`u` (`u`: the unit axis from the tip toward the base),
/// moved by the fraction of a pixel that the darkening of the next pixel out
/// interpolates to. The background is the median of samples 0–8 px beyond
/// the reach along the axis, its noise their median absolute deviation.
/// Returns `start` unchanged when the profile does not show glass there.
pub fn refine_tip(
    img: &vision::GrayImage,
    start: [f64; 2],
    u: [f64; 2],
    reach_px: f64,
) -> [f64; 2] {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let n = [-u[1], u[0]];
    let at = |s: f64, v: f64| {
        sample(
            img,
            start[0] + s * u[0] + v * n[0],
            start[1] + s * u[1] + v * n[1],
        )
    };
    let mut bg: Vec<f64> = (0..=16)
        .flat_map(|i| {
            let s = -reach_px - 0.5 * i as f64;
            [-3.0, 0.0, 3.0].map(|v| at(s, v))
        })
        .collect();
    bg.sort_by(f64::total_cmp);
    let b = bg[bg.len() / 2];
    let mut dev: Vec<f64> = bg.iter().map(|v| (v - b).abs()).collect();
    dev.sort_by(f64::total_cmp);
    let sigma = 1.4826 * dev[dev.len() / 2];
    let reference = (-6..=6)
        .map(|j| b - at(4.0, j as f64 * 0.5))
        .fold(f64::NEG_INFINITY, f64::max);
    let threshold = (0.25 * reference).max(4.0 * sigma + 2.0);
    if reference < 2.0 * threshold {
        return start;
    }
    let dark = |x: i64, y: i64| {
        if x < 0 || y < 0 || x >= w || y >= h {
            return f64::NEG_INFINITY;
        }
        b - img.get_pixel(x as u32, y as u32).0[0] as f64
    };
    // Seed: the darkest pixel within 2 px of the start.
    let (sx, sy) = (start[0].round() as i64, start[1].round() as i64);
    let seed = (-2..=2)
        .flat_map(|j| (-2..=2).map(move |i| (sx + i, sy + j)))
        .max_by(|a, b| dark(a.0, a.1).total_cmp(&dark(b.0, b.1)))
        .unwrap_or((sx, sy));
    if dark(seed.0, seed.1) < threshold {
        return start;
    }
    let r2 = (reach_px + 4.0).powi(2);
    let mut seen = std::collections::HashSet::from([seed]);
    let mut queue = vec![seed];
    let mut best = (seed, f64::INFINITY);
    while let Some((x, y)) = queue.pop() {
        let proj = (x as f64 - start[0]) * u[0] + (y as f64 - start[1]) * u[1];
        if proj < best.1 {
            best = ((x, y), proj);
        }
        // Up to two pixels away: where a needle's two dark borders meet at
        // its tip, the pixel between them can be lighter than the threshold.
        for (dx, dy) in (-2..=2i64).flat_map(|j| (-2..=2i64).map(move |i| (i, j))) {
            let (nx, ny) = (x + dx, y + dy);
            let d2 = (nx as f64 - start[0]).powi(2) + (ny as f64 - start[1]).powi(2);
            if d2 <= r2 && dark(nx, ny) >= threshold && seen.insert((nx, ny)) {
                queue.push((nx, ny));
            }
        }
    }
    let ((x, y), _) = best;
    let (tx, ty) = (x as f64, y as f64);
    // Sub-pixel: where the darkening crosses the threshold toward the next
    // pixel out along the axis.
    let (d_in, d_out) = (dark(x, y), (b - sample(img, tx - u[0], ty - u[1])).max(0.0));
    let frac = if d_in > d_out {
        ((d_in - threshold) / (d_in - d_out)).clamp(0.0, 1.0)
    } else {
        0.0
    };
    [tx - frac * u[0], ty - frac * u[1]]
}

/// What [`tip_edge_spread`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeSpreadTip {
    /// The tip, pixels.
    pub tip_px: [f64; 2],
    /// The integrated darkening of the glass a few pixels inside the tip
    /// (grey levels × pixels) over its noise: how clearly the glass shows.
    pub snr: f64,
}

/// The tip along the glass's axis from the glass's *integrated* darkening,
/// an edge-spread estimate that does not depend on where the glass falls
/// within the pixel grid.
///
/// Near its end a sharp glass is narrower than a pixel: how dark any one
/// pixel gets depends on how much of it the glass covers, so the last pixel
/// darker than a threshold ([`refine_tip`]), or the best template placement,
/// jumps by pixels along the axis as the glass's sub-pixel position *across*
/// it changes (a glass a few degrees off the pixel rows crosses a row every
/// few pixels). The darkening summed across the glass (a strip
/// `±half_width_px` wide) depends only on how much glass there is: its
/// profile along the axis is a blurred step at the round end followed by the
/// slow rise of the cone. The tip is where that profile (smoothed along the
/// axis by a 5-tap triangle) crosses 35 % of its mean 3–6 px inside the tip,
/// interpolated linearly between the samples (one per pixel along `u`, the
/// unit axis from the tip toward the base),
/// searched within `reach_px` of `start` along the axis (starting from
/// where the profile first stays above 4 times its noise) and iterated so
/// that the level follows the tip found. Across the axis the tip is the
/// glass's darkness-weighted centre line 1–12 px inside the tip (darkness
/// above the pixels' noise; a weighted line fit) extrapolated to the tip:
/// that line does not depend on the pixel grid either.
///
/// `start` may be up to `across_px` off the glass's axis: the strip is first
/// centred on the darkness-weighted centre of the glass 1–10 px inside
/// `start` within `±(half_width_px + across_px)`.
///
/// The background is the median of the strip's flanks (`half_width_px + 1`
/// to `+ 4` px off the axis) and of the samples beyond the searched range.
/// `None` when the glass does not show (the darkening inside is below 6
/// times the profile's noise) or the profile never crosses the level inside
/// the range.
pub fn tip_edge_spread(
    img: &vision::GrayImage,
    start: [f64; 2],
    u: [f64; 2],
    reach_px: f64,
    half_width_px: u32,
    across_px: u32,
) -> Option<EdgeSpreadTip> {
    let n = [-u[1], u[0]];
    let hw = half_width_px.max(2) as i64;
    let mut o = [start[0].round(), start[1].round()];
    if across_px > 0 {
        let wide = hw + across_px as i64;
        let at =
            |s: f64, v: f64| sample(img, o[0] + s * u[0] + v * n[0], o[1] + s * u[1] + v * n[1]);
        let mut all: Vec<f64> = (-6..=12)
            .flat_map(|k| (-wide - 4..=wide + 4).map(move |v| (k, v)))
            .map(|(k, v)| at(k as f64, v as f64))
            .collect();
        all.sort_by(f64::total_cmp);
        let bg = all[all.len() / 2];
        let mut dev: Vec<f64> = all.iter().map(|x| (x - bg).abs()).collect();
        dev.sort_by(f64::total_cmp);
        let floor = 3.0 * 1.4826 * dev[dev.len() / 2];
        let (mut w, mut wv) = (0.0, 0.0);
        for k in 1..=10 {
            for v in -wide..=wide {
                let d = (bg - at(k as f64, v as f64) - floor).max(0.0);
                w += d;
                wv += d * v as f64;
            }
        }
        if w > 0.0 {
            let c = wv / w;
            o = [(o[0] + c * n[0]).round(), (o[1] + c * n[1]).round()];
        }
    }
    edge_spread_at(img, o, u, reach_px, hw)
}

/// The fraction of the profile 3–6 px inside the tip at which
/// [`tip_edge_spread`] places the tip: low enough to fall on the step of the
/// round end (about half of that darkening on the simulator's needles) rather
/// than on the top of the step where the profile flattens.
const LEVEL: f64 = 0.35;

/// [`tip_edge_spread`] with the strip on the line through pixel `o` along `u`.
fn edge_spread_at(
    img: &vision::GrayImage,
    o: [f64; 2],
    u: [f64; 2],
    reach_px: f64,
    hw: i64,
) -> Option<EdgeSpreadTip> {
    let n = [-u[1], u[0]];
    let at = |s: f64, v: f64| sample(img, o[0] + s * u[0] + v * n[0], o[1] + s * u[1] + v * n[1]);
    let r = reach_px.ceil().max(2.0) as i64;
    // Samples along the axis: k ∈ [−r − 6, r + 10] px from the origin.
    let (k0, k1) = (-r - 6, r + 10);
    let mut flank = Vec::new();
    for k in k0..=k1 {
        for v in (hw + 1)..=(hw + 4) {
            flank.push(at(k as f64, v as f64));
            flank.push(at(k as f64, -v as f64));
        }
    }
    for k in (k0 - 6)..k0 {
        for v in -hw..=hw {
            flank.push(at(k as f64, v as f64));
        }
    }
    flank.sort_by(f64::total_cmp);
    let bg = flank[flank.len() / 2];
    let profile: Vec<f64> = (k0..=k1)
        .map(|k| (-hw..=hw).map(|v| bg - at(k as f64, v as f64)).sum())
        .collect();
    // Smoothed along the axis by a symmetric 5-tap triangle (1 2 3 2 1)/9:
    // it keeps a ramp and the middle of a step where they are, and averages
    // the noise of 19/81 of a sample's variance away.
    let raw = |k: i64| profile[(k.clamp(k0, k1) - k0) as usize];
    let smooth: Vec<f64> = (k0..=k1)
        .map(|k| {
            (raw(k - 2) + 2.0 * raw(k - 1) + 3.0 * raw(k) + 2.0 * raw(k + 1) + raw(k + 2)) / 9.0
        })
        .collect();
    let a = |k: i64| smooth[(k - k0) as usize];
    // Noise of the profile: beyond the searched range there is no glass.
    let mut outer: Vec<f64> = (k0..(k0 + 6)).map(raw).collect();
    outer.sort_by(f64::total_cmp);
    let mid = outer[outer.len() / 2];
    let mut dev: Vec<f64> = outer.iter().map(|x| (x - mid).abs()).collect();
    dev.sort_by(f64::total_cmp);
    // Each profile sample sums 2·hw+1 pixels; the MAD of 6 samples alone is
    // a poor noise estimate, so it is floored by the pixels' own noise.
    let px_noise = {
        let mut d: Vec<f64> = flank.iter().map(|x| (x - bg).abs()).collect();
        d.sort_by(f64::total_cmp);
        1.4826 * d[d.len() / 2]
    };
    let sigma = (1.4826 * dev[dev.len() / 2])
        .max(px_noise * ((2 * hw + 1) as f64).sqrt())
        .max(1.0);
    // A first tip: where the profile first stays above 4 times its noise.
    let last = (r + 2).min(k1 - 2);
    let rough = ((-r)..=last).find(|&k| (k..k + 3).all(|j| a(j) >= 4.0 * sigma))?;
    let mut tip = rough as f64;
    let mut reference = 0.0;
    for _ in 0..3 {
        let kt = tip.round() as i64;
        let inside: Vec<f64> = ((kt + 3)..=(kt + 6)).filter(|k| *k <= k1).map(a).collect();
        if inside.is_empty() {
            return None;
        }
        reference = inside.iter().sum::<f64>() / inside.len() as f64;
        if reference < 6.0 * sigma {
            return None;
        }
        let level = LEVEL * reference;
        // The first sample from outside in that starts three at or above the level.
        let first = ((-r)..=last).find(|&k| (k..k + 3).all(|j| a(j) >= level))?;
        let (lo, hi) = (a(first - 1), a(first));
        let frac = if hi > lo {
            ((level - lo) / (hi - lo)).clamp(0.0, 1.0)
        } else {
            1.0
        };
        let next = (first - 1) as f64 + frac;
        let done = (next - tip).abs() < 1e-3;
        tip = next;
        if done {
            break;
        }
    }
    // Across: the darkness-weighted centre line 1–12 px inside the tip.
    let kt = tip.round() as i64;
    let floor = px_noise;
    let (mut sw, mut sk, mut sv, mut skk, mut skv) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for k in (kt + 1)..=(kt + 12).min(k1) {
        let (mut w, mut wv) = (0.0, 0.0);
        for v in -hw..=hw {
            let d = (bg - at(k as f64, v as f64) - floor).max(0.0);
            w += d;
            wv += d * v as f64;
        }
        if w <= 0.0 {
            continue;
        }
        let (kf, c) = (k as f64, wv / w);
        sw += w;
        sk += w * kf;
        sv += w * c;
        skk += w * kf * kf;
        skv += w * kf * c;
    }
    let across = if sw > 0.0 {
        let (mk, mv) = (sk / sw, sv / sw);
        let var = skk / sw - mk * mk;
        let slope = if var > 1e-9 {
            (skv / sw - mk * mv) / var
        } else {
            0.0
        };
        (mv + slope * (tip - mk)).clamp(-(hw as f64), hw as f64)
    } else {
        0.0
    };
    Some(EdgeSpreadTip {
        tip_px: [
            o[0] + tip * u[0] + across * n[0],
            o[1] + tip * u[1] + across * n[1],
        ],
        snr: reference / sigma,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 96×64 image of a sharp glass (round end of radius 0.6 px, half
    /// angle ~6°, dark borders and a lighter middle band as the simulator's
    /// fingers) pointing to −x with its tip at `tip`, its axis `deg` off +x;
    /// 8×8 supersampled coverage, light noise.
    fn glass_image(tip: [f64; 2], deg: f64, seed: u64) -> vision::GrayImage {
        let (c, s) = (deg.to_radians().cos(), deg.to_radians().sin());
        let mut rng = crate::sim::rng::Rng::stream(seed, &[0x7E5]);
        vision::GrayImage::from_fn(96, 64, |x, y| {
            let mut m = 0.0;
            for j in 0..8 {
                for i in 0..8 {
                    let px = x as f64 + (i as f64 + 0.5) / 8.0 - 0.5 - tip[0];
                    let py = y as f64 + (j as f64 + 0.5) / 8.0 - 0.5 - tip[1];
                    let (a, b) = (px * c + py * s, -px * s + py * c);
                    let rt = 0.6;
                    let v = if a < rt {
                        ((a - rt).powi(2) + b * b).sqrt() / rt
                    } else {
                        b.abs() / (rt + 0.1 * (a - rt))
                    };
                    if v <= 1.0 {
                        m += if v < 0.38 { 0.12 } else { -0.58 };
                    }
                }
            }
            let g = 150.0 * (1.0 + m / 64.0) + 1.5 * rng.gauss() as f64;
            image::Luma([g.round().clamp(0.0, 255.0) as u8])
        })
    }

    /// The tip along the axis does not jump with the glass's sub-pixel
    /// position across it (the last dark pixel does).
    #[test]
    fn edge_spread_tip_is_independent_of_the_pixel_phase() {
        for deg in [0.0, 6.0] {
            let mut along = Vec::new();
            for k in 0..10 {
                let tip = [40.3, 30.0 + 0.1 * k as f64];
                let img = glass_image(tip, deg, k);
                // Started 2 px off the axis and 3 px short of the tip.
                let e = tip_edge_spread(&img, [tip[0] + 3.0, tip[1] - 2.0], [1.0, 0.0], 6.0, 7, 3)
                    .expect("glass in view");
                along.push(e.tip_px[0] - tip[0]);
                assert!(
                    (e.tip_px[1] - tip[1]).abs() < 0.35,
                    "{deg}°, tip {tip:?}: across {:?}",
                    e.tip_px
                );
            }
            let mean = along.iter().sum::<f64>() / along.len() as f64;
            let spread = along.iter().map(|a| (a - mean).abs()).fold(0.0, f64::max);
            assert!(mean.abs() < 0.5, "{deg}°: along-axis bias {mean:.2} px");
            // The camera noise alone moves it by a few tenths of a pixel.
            assert!(spread < 0.5, "{deg}°: along-axis offsets {along:?}");
        }
    }

    #[test]
    fn edge_spread_reports_no_glass() {
        let img = vision::GrayImage::from_pixel(96, 64, image::Luma([150]));
        assert!(tip_edge_spread(&img, [40.0, 30.0], [1.0, 0.0], 6.0, 7, 3).is_none());
    }
}
