//! Depth slicing and defocus compositing: how a rasterised object ([`Layer`])
//! becomes its defocused transmission in one frame.
//!
//! An object whose depth varies is cut into slices `step` µm apart; a pixel at
//! depth z gives its modulation `m` to the two slices around z, in shares
//! linear in the distance (so the image changes smoothly with depth, with no
//! staircase in the focus curves). Slice s is blurred by the defocus of its
//! depth `s·step` from the focal plane, and the blurred slices sum to the
//! object's `T − 1` in that frame.
//!
//! Two economies keep this fast without changing the model:
//! - Slices are cut into 32×32 tiles and only tiles with content are blurred
//!   (a depth slice of a tilted surface is a thin band, of an inclined
//!   finger a short piece). Blurring is linear, so the tiles' blurs add up to
//!   the slice's blur exactly.
//! - A slice blurred by σ ≥ 2·2^L px is averaged down 2^L times, blurred
//!   there by `√(σ² − v_L)/2^L` and interpolated back up, where `v_L` is the
//!   variance the averaging and interpolation add themselves
//!   ([`pyramid_variance`]), so the total PSF keeps its σ.

use super::optics::{blur, downsample2, pyramid_variance, upsample_add, Optics, Patch, Rect};
use super::scene::{Grid, Layer};

/// Tile side, px (at every pyramid level).
const TILE: usize = 32;
/// The coarsest pyramid level (a factor of 64).
const MAX_LEVEL: usize = 6;

/// The pyramid level for a blur of σ px: the largest L with 2·2^L ≤ σ, but
/// with the coarse image at least 4 px a side.
fn level_for(sigma: f64, grid: &Grid) -> usize {
    let mut l = 0;
    while l < MAX_LEVEL
        && 2.0 * (1u64 << (l + 1)) as f64 <= sigma
        && grid.width.min(grid.height) >> (l + 1) >= 4
    {
        l += 1;
    }
    l
}

/// Size of the pyramid level-L image.
fn level_dims(grid: &Grid, l: usize) -> (usize, usize) {
    let mut d = (grid.width, grid.height);
    for _ in 0..l {
        d = (d.0.div_ceil(2), d.1.div_ceil(2));
    }
    d
}

/// One depth slice of a layer.
struct Slice {
    s: i64,
    /// Full-resolution tiles where the slice has content.
    tiles: Vec<Rect>,
    /// `levels[L]`: the slice averaged down to level L, cut into tiles with
    /// content; empty where no frame needs that level.
    levels: Vec<Vec<Patch>>,
}

/// A layer cut into depth slices, ready to be rendered at any focus.
pub struct Sliced {
    layer: Layer,
    step: f64,
    slices: Vec<Slice>,
}

impl Sliced {
    /// Slices a layer `step` µm apart and prepares the pyramid levels that
    /// frames focused anywhere in `focal` (µm, lowest and highest) will need.
    pub fn new(layer: Layer, step: f64, grid: &Grid, optics: &Optics, focal: (f64, f64)) -> Self {
        let r = layer.rect;
        let (mut zmin, mut zmax) = (f64::INFINITY, f64::NEG_INFINITY);
        for (&m, &z) in layer.m.iter().zip(&layer.z) {
            if m != 0.0 {
                zmin = zmin.min(z as f64);
                zmax = zmax.max(z as f64);
            }
        }
        let mut sliced = Sliced {
            layer,
            step,
            slices: Vec::new(),
        };
        if zmin > zmax {
            return sliced;
        }
        let s_lo = (zmin / step).floor() as i64;
        let n_slices = ((zmax / step).floor() as i64 + 2 - s_lo) as usize;
        // Which tiles each slice touches.
        let (tx, ty) = (grid.width.div_ceil(TILE), grid.height.div_ceil(TILE));
        let mut touched = vec![false; n_slices * tx * ty];
        let l = &sliced.layer;
        for j in 0..r.h {
            for i in 0..r.w {
                let k = j * r.w + i;
                if l.m[k] == 0.0 {
                    continue;
                }
                let t = l.z[k] as f64 / step;
                let s0 = t.floor() as i64;
                let f = t - s0 as f64;
                let tile = ((r.y0 + j) / TILE) * tx + (r.x0 + i) / TILE;
                for (s, w) in [(s0, 1.0 - f), (s0 + 1, f)] {
                    if w > 0.0 {
                        touched[(s - s_lo) as usize * tx * ty + tile] = true;
                    }
                }
            }
        }
        for n in 0..n_slices {
            let tiles: Vec<Rect> = (0..tx * ty)
                .filter(|&t| touched[n * tx * ty + t])
                .map(|t| {
                    let (x0, y0) = ((t % tx) * TILE, (t / tx) * TILE);
                    let tile = Rect {
                        x0,
                        y0,
                        w: TILE.min(grid.width - x0),
                        h: TILE.min(grid.height - y0),
                    };
                    intersect(&tile, &r)
                })
                .filter(|t| !t.is_empty())
                .collect();
            if tiles.is_empty() {
                continue;
            }
            let s = s_lo + n as i64;
            let mut slice = Slice {
                s,
                tiles,
                levels: vec![Vec::new(); MAX_LEVEL + 1],
            };
            // The pyramid levels some frame will use for this slice.
            let z = s as f64 * step;
            let near = if z < focal.0 {
                focal.0 - z
            } else if z > focal.1 {
                z - focal.1
            } else {
                0.0
            };
            let far = (z - focal.0).abs().max((z - focal.1).abs());
            let (l_lo, l_hi) = (
                level_for(optics.sigma_px(near), grid).max(1),
                level_for(optics.sigma_px(far), grid),
            );
            if l_hi >= l_lo {
                sliced.prepare_levels(&mut slice, l_lo, l_hi, grid);
            }
            sliced.slices.push(slice);
        }
        sliced
    }

    /// The part of `m` that slice `s` carries, over `rect`.
    fn slice_patch(&self, s: i64, rect: Rect) -> Patch {
        let l = &self.layer;
        let mut data = Vec::with_capacity(rect.w * rect.h);
        for y in rect.y0..rect.y0 + rect.h {
            let row = (y - l.rect.y0) * l.rect.w;
            for x in rect.x0..rect.x0 + rect.w {
                let k = row + x - l.rect.x0;
                let t = (l.z[k] as f64 / self.step - s as f64).abs();
                data.push(if t < 1.0 {
                    l.m[k] * (1.0 - t) as f32
                } else {
                    0.0
                });
            }
        }
        Patch { rect, data }
    }

    /// Fills `slice.levels[lo..=hi]` by successive halving.
    fn prepare_levels(&self, slice: &mut Slice, lo: usize, hi: usize, grid: &Grid) {
        let bbox = slice.tiles.iter().fold(Rect::default(), |a, t| a.union(t));
        let mut full = Patch {
            rect: bbox,
            data: vec![0.0; bbox.w * bbox.h],
        };
        for t in &slice.tiles {
            let p = self.slice_patch(slice.s, *t);
            for y in 0..t.h {
                let dst = (t.y0 - bbox.y0 + y) * bbox.w + t.x0 - bbox.x0;
                full.data[dst..dst + t.w].copy_from_slice(&p.data[y * t.w..(y + 1) * t.w]);
            }
        }
        let mut cur = full;
        for level in 1..=hi {
            let (w, h) = level_dims(grid, level - 1);
            cur = downsample2(&cur, w, h);
            if level >= lo {
                slice.levels[level] = tile_patch(&cur);
            }
        }
    }
}

fn intersect(a: &Rect, b: &Rect) -> Rect {
    let x0 = a.x0.max(b.x0);
    let y0 = a.y0.max(b.y0);
    let x1 = (a.x0 + a.w).min(b.x0 + b.w);
    let y1 = (a.y0 + a.h).min(b.y0 + b.h);
    if x1 <= x0 || y1 <= y0 {
        return Rect::default();
    }
    Rect {
        x0,
        y0,
        w: x1 - x0,
        h: y1 - y0,
    }
}

/// Cuts a patch into TILE×TILE pieces on the level's tile grid, keeping
/// those with content.
fn tile_patch(p: &Patch) -> Vec<Patch> {
    let r = p.rect;
    let mut out = Vec::new();
    let mut ty = r.y0 / TILE * TILE;
    while ty < r.y0 + r.h {
        let mut tx = r.x0 / TILE * TILE;
        while tx < r.x0 + r.w {
            let t = intersect(
                &Rect {
                    x0: tx,
                    y0: ty,
                    w: TILE,
                    h: TILE,
                },
                &r,
            );
            let mut data = Vec::with_capacity(t.w * t.h);
            for y in t.y0..t.y0 + t.h {
                let a = (y - r.y0) * r.w + t.x0 - r.x0;
                data.extend_from_slice(&p.data[a..a + t.w]);
            }
            if data.iter().any(|&v| v != 0.0) {
                out.push(Patch { rect: t, data });
            }
            tx += TILE;
        }
        ty += TILE;
    }
    out
}

/// Per-thread buffers for compositing: the full-resolution sum of blurred
/// slices and one coarse sum per pyramid level.
pub struct Scratch {
    acc: Vec<f32>,
    coarse: Vec<(Vec<f32>, Rect)>,
}

impl Scratch {
    pub fn new(grid: &Grid) -> Self {
        let coarse = (0..=MAX_LEVEL)
            .map(|l| {
                let (w, h) = level_dims(grid, l);
                (
                    if l == 0 { Vec::new() } else { vec![0.0; w * h] },
                    Rect::default(),
                )
            })
            .collect();
        Scratch {
            acc: vec![0.0; grid.width * grid.height],
            coarse,
        }
    }
}

fn add_patch(acc: &mut [f32], p: &Patch, width: usize) {
    for y in 0..p.rect.h {
        let a = (p.rect.y0 + y) * width + p.rect.x0;
        for (t, &v) in acc[a..a + p.rect.w]
            .iter_mut()
            .zip(&p.data[y * p.rect.w..(y + 1) * p.rect.w])
        {
            *t += v;
        }
    }
}

/// Multiplies `1 + acc` onto `img` over `rect` and clears `acc` there.
fn apply_transmission(img: &mut [f32], acc: &mut [f32], rect: Rect, width: usize) {
    for y in rect.y0..rect.y0 + rect.h {
        let a = y * width + rect.x0;
        for (p, t) in img[a..a + rect.w].iter_mut().zip(&mut acc[a..a + rect.w]) {
            *p *= (1.0 + *t).max(0.0);
            *t = 0.0;
        }
    }
}

/// Multiplies the object's transmission, defocused for a frame focused at
/// `focal_z` µm, onto `img`.
pub fn composite_defocused(
    img: &mut [f32],
    scratch: &mut Scratch,
    sl: &Sliced,
    focal_z: f64,
    optics: &Optics,
    grid: &Grid,
) {
    let (w, h) = (grid.width, grid.height);
    let mut touched = Rect::default();
    for slice in &sl.slices {
        let sigma = optics.sigma_px(slice.s as f64 * sl.step - focal_z);
        let level = level_for(sigma, grid);
        if level == 0 || slice.levels[level].is_empty() {
            for t in &slice.tiles {
                let out = blur(&sl.slice_patch(slice.s, *t), sigma, w, h);
                add_patch(&mut scratch.acc, &out, w);
                touched = touched.union(&out.rect);
            }
        } else {
            let f = 1usize << level;
            let sigma_l = (sigma * sigma - pyramid_variance(f)).max(0.0).sqrt() / f as f64;
            let (wl, hl) = level_dims(grid, level);
            let (buf, rect) = &mut scratch.coarse[level];
            for p in &slice.levels[level] {
                let out = blur(p, sigma_l, wl, hl);
                add_patch(buf, &out, wl);
                *rect = rect.union(&out.rect);
            }
        }
    }
    for (level, (buf, rect)) in scratch.coarse.iter_mut().enumerate().skip(1) {
        if rect.is_empty() {
            continue;
        }
        let (wl, hl) = level_dims(grid, level);
        let fine = upsample_add(buf, (wl, hl), *rect, 1 << level, &mut scratch.acc, (w, h));
        touched = touched.union(&fine);
        for y in rect.y0..rect.y0 + rect.h {
            buf[y * wl + rect.x0..y * wl + rect.x0 + rect.w].fill(0.0);
        }
        *rect = Rect::default();
    }
    apply_transmission(img, &mut scratch.acc, touched, w);
}

/// Multiplies the object's transmission with every part in focus onto `img`.
pub fn composite_focused(
    img: &mut [f32],
    scratch: &mut Scratch,
    layer: &Layer,
    optics: &Optics,
    grid: &Grid,
) {
    let patch = Patch {
        rect: layer.rect,
        data: layer.m.clone(),
    };
    let out = blur(&patch, optics.sigma_px(0.0), grid.width, grid.height);
    add_patch(&mut scratch.acc, &out, grid.width);
    apply_transmission(img, &mut scratch.acc, out.rect, grid.width);
}
