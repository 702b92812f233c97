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
