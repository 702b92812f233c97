//! The cases `verify` runs: random and simulated stacks drawn from a seed
//! ([`random_case`]), or the user's own frames ([`frame_cases`]).

use std::sync::Arc;

use crate::align::warp::{Tables, WarpParams};
use crate::align::Transform;
use crate::error::{Error, Result};
use crate::focus::{FocusMeasure, FocusParams};
use crate::frame::{Frame, PixelFormat};
use crate::sim::rng::Rng;
use crate::sim::DemoScene;
use crate::stack::StackConfig;

use super::{Case, Stage};

/// Pixel-frames (W·H·N) a random case stacks at most, so that `verify
/// --random 200` stays within a couple of minutes on lavapipe.
pub const PIXEL_FRAMES: usize = 2_000_000;

/// Frames of a random warp case (one `Warper` call each).
const WARP_FRAMES: usize = 3;

/// The IQM's (r, a) a random case draws: the default, paper A's and a few
/// more. `iqm.wgsl` is specialised (and unrolled) for r and a, and a
/// software driver compiles a wide window slowly (r = 3, a = 3: about 25 s
/// of CPU on lavapipe, cold), so the random cases keep to a few, each
/// compiled once per format (the driver's cache keeps them).
const IQM_RADII: [(u32, u32); 5] = [(1, 7), (1, 2), (1, 0), (1, 1), (2, 1)];

/// What `--random N --seed S --sizes … --formats …` asks for.
#[derive(Debug, Clone, PartialEq)]
pub struct RandomSpec {
    pub count: usize,
    pub seed: u64,
    /// Frame sides: a side up to 64 stands for any W, H in 1..=side; a
    /// larger one for W = side, H in [¾ side, side] (or transposed). Large
    /// sides are drawn less often (weight 1 / max(side, 64)).
    pub sizes: Vec<u32>,
    pub formats: Vec<PixelFormat>,
}

impl RandomSpec {
    pub const DEFAULT_SIZES: [u32; 4] = [64, 200, 517, 1024];

    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(Error::InvalidParameter(format!("verify: {m}")));
        if self.sizes.is_empty() || self.sizes.contains(&0) {
            return bad("--sizes needs sides of at least 1 px");
        }
        if self.sizes.iter().any(|&s| s > 8192) {
            return bad("--sizes: sides above 8192 px are not drawn");
        }
        if self.formats.is_empty() {
            return bad("--formats needs at least one format");
        }
        Ok(())
    }
}

/// The frames' content.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Content {
    /// Full-range noise.
    Noise,
    /// Few grey levels and flat patches: equal focus values everywhere.
    Ties,
    /// Flat, saturated and black areas beside noise.
    FlatSaturated,
    /// The simulated surface of `allfocus bench` ([`DemoScene`]).
    Simulated,
    /// Noise, some planes exact copies of others (ties across planes).
    Duplicated,
}

const CONTENTS: [Content; 5] = [
    Content::Noise,
    Content::Ties,
    Content::FlatSaturated,
    Content::Simulated,
    Content::Duplicated,
];

/// The push order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Order {
    Up,
    Down,
    Shuffled,
    /// A shuffled subset, one plane pushed a second time (both backends
    /// must refuse it and go on).
    Partial,
}

const ORDERS: [Order; 4] = [Order::Up, Order::Down, Order::Shuffled, Order::Partial];

/// Stages cycled through (the stack most often).
const STAGES: [Stage; 7] = [
    Stage::Stack,
    Stage::Stack,
    Stage::Warp,
    Stage::Stack,
    Stage::WarpedStack,
    Stage::Stack,
    Stage::Stack,
];

fn below(rng: &mut Rng, n: u64) -> u64 {
    rng.next_u64() % n.max(1)
}

fn pick<T: Copy>(rng: &mut Rng, v: &[T]) -> T {
    v[below(rng, v.len() as u64) as usize]
}

/// A side of `spec.sizes`, large ones less often.
fn side(rng: &mut Rng, sizes: &[u32]) -> u32 {
    let weight = |s: u32| 1.0 / s.max(64) as f64;
    let total: f64 = sizes.iter().map(|&s| weight(s)).sum();
    let mut u = rng.f64() * total;
    for &s in sizes {
        u -= weight(s);
        if u < 0.0 {
            return s;
        }
    }
    sizes[sizes.len() - 1]
}

fn dims(rng: &mut Rng, s: u32) -> (u32, u32) {
    if s <= 64 {
        return (
            1 + below(rng, s as u64) as u32,
            1 + below(rng, s as u64) as u32,
        );
    }
    let h = s - below(rng, (s / 4 + 1) as u64) as u32;
    if rng.next_u64() & 1 == 0 {
        (s, h)
    } else {
        (h, s)
    }
}

/// Case `i` of `spec` (deterministic in the seed and `i`). The stage, the
/// content, the push order and banding cycle with `i`, so that a few dozen
/// cases cover them all; the rest is drawn.
pub fn random_case(spec: &RandomSpec, i: usize) -> Result<Case> {
    let mut rng = Rng::stream(spec.seed, &[i as u64]);
    let stage = STAGES[i % STAGES.len()];
    let content = CONTENTS[i % CONTENTS.len()];
    let order = ORDERS[i % ORDERS.len()];
    let banded = stage != Stage::Warp && i % 3 == 1;
    let format = pick(&mut rng, &spec.formats);
    let s = side(&mut rng, &spec.sizes);
    let (w, h) = dims(&mut rng, s);
    let pixels = (w * h) as usize;
    let most = (PIXEL_FRAMES / pixels).clamp(1, 48);
    let mut n = if i.is_multiple_of(11) {
        1
    } else {
        2 + below(&mut rng, 47) as usize
    };
    n = n.min(most);
    if stage == Stage::Warp {
        n = n.min(WARP_FRAMES);
    }
    let measure = pick(&mut rng, &FocusMeasure::ALL);
    let (dispersion_radius, area_radius) = match measure {
        FocusMeasure::Iqm => pick(&mut rng, &IQM_RADII),
        _ => (
            1 + below(&mut rng, 3) as u32,
            pick(&mut rng, &[0, 1, 2, 3, 4, 7]),
        ),
    };
    let focus = FocusParams {
        dispersion_radius,
        area_radius,
    };
    let measure = if measure.validate(&focus, format).is_ok() {
        measure
    } else {
        FocusMeasure::Mlap
    };
    let swing = 1.0 + below(&mut rng, 100) as f32;
    let config = StackConfig::new(w, h, format, n)
        .with_focus(focus)
        .with_measure(measure)
        .with_swing(swing);
    config.validate()?;
    let warped = matches!(stage, Stage::Warp | Stage::WarpedStack);
    let (sw, sh) = if warped {
        let d = |rng: &mut Rng, v: u32| (v as i64 + below(rng, 7) as i64 - 3).max(1) as u32;
        (d(&mut rng, w), d(&mut rng, h))
    } else {
        (w, h)
    };
    let frames = content_frames(&mut rng, content, sw, sh, format, n, swing)?;
    let warps = if warped {
        (0..n)
            .map(|_| {
                let m = random_transform(&mut rng);
                Tables::new(&m, warp_params((sw, sh), (w, h)))
            })
            .collect::<Result<Vec<_>>>()?
    } else {
        Vec::new()
    };
    let pushes = push_order(&mut rng, order, n);
    let name = format!(
        "{i:04}-{}-{}-{w}x{h}-n{n}-{}-r{}a{}-{}-{}{}",
        stage.name(),
        format_name(format),
        measure.name(),
        focus.dispersion_radius,
        focus.area_radius,
        order_name(order),
        content_name(content),
        if banded { "-banded" } else { "" }
    );
    Ok(Case {
        name,
        stage,
        config,
        frames: frames.into(),
        order: pushes,
        warps: warps.into(),
        banded,
    })
}

/// The cases of the user's frames (plane k = the k-th frame): the stack in
/// every push order and with every measure that fits the format, banded,
/// then the warp and a warped stack under a small similarity.
pub fn frame_cases(frames: Vec<Frame>) -> Result<Vec<Case>> {
    let first = frames.first().ok_or(Error::EmptyStack)?;
    let (w, h, format) = (first.width(), first.height(), first.format());
    for f in &frames {
        if (f.width(), f.height()) != (w, h) {
            return Err(Error::SizeMismatch {
                want_w: w,
                want_h: h,
                got_w: f.width(),
                got_h: f.height(),
            });
        }
        if f.format() != format {
            return Err(Error::FormatMismatch {
                want: format,
                got: f.format(),
            });
        }
    }
    let n = frames.len();
    let base = StackConfig::new(w, h, format, n);
    base.validate()?;
    let frames: Arc<[Frame]> = frames.into();
    let mut rng = Rng::new(n as u64);
    let up = push_order(&mut rng, Order::Up, n);
    let case = |name: String, stage, config, order: &[usize], banded, warps: &Arc<[Tables]>| Case {
        name,
        stage,
        config,
        frames: frames.clone(),
        order: order.to_vec(),
        warps: warps.clone(),
        banded,
    };
    let none: Arc<[Tables]> = Vec::new().into();
    let mut cases = Vec::new();
    for order in ORDERS {
        let o = push_order(&mut rng, order, n);
        let name = format!("frames-stack-iqm-{}", order_name(order));
        cases.push(case(name, Stage::Stack, base, &o, false, &none));
    }
    cases.push(case(
        "frames-stack-iqm-up-banded".into(),
        Stage::Stack,
        base,
        &up,
        true,
        &none,
    ));
    for m in &FocusMeasure::ALL[1..] {
        let config = base.with_measure(*m);
        if config.validate().is_ok() {
            let name = format!("frames-stack-{}-up", m.name());
            cases.push(case(name, Stage::Stack, config, &up, false, &none));
        }
    }
    let m = Transform::similarity(1.01, 0.5f64.to_radians(), 0.37, -0.61);
    let t = Tables::new(&m, warp_params((w, h), (w, h)))?;
    let warps: Arc<[Tables]> = vec![t; n].into();
    let few: Vec<usize> = (0..n.min(WARP_FRAMES)).collect();
    cases.push(case(
        "frames-warp".into(),
        Stage::Warp,
        base,
        &few,
        false,
        &warps,
    ));
    cases.push(case(
        "frames-warped-stack-iqm-up".into(),
        Stage::WarpedStack,
        base,
        &up,
        false,
        &warps,
    ));
    Ok(cases)
}

fn warp_params(src: (u32, u32), out: (u32, u32)) -> WarpParams {
    WarpParams {
        width: out.0,
        height: out.1,
        src_width: src.0,
        src_height: src.1,
    }
}

/// A small similarity (scale ±3 %, ±2°, a few px), an affine map with shear
/// one time in four, or a shift taking the frame partly out of view.
fn random_transform(rng: &mut Rng) -> Transform {
    match below(rng, 8) {
        0 | 1 => Transform {
            m: [
                [
                    rng.range(0.97, 1.03),
                    rng.range(-0.05, 0.05),
                    rng.range(-3.0, 3.0),
                ],
                [
                    rng.range(-0.05, 0.05),
                    rng.range(0.97, 1.03),
                    rng.range(-3.0, 3.0),
                ],
            ],
        },
        2 => Transform::translation(rng.range(-40.0, 40.0), rng.range(-40.0, 40.0)),
        _ => Transform::similarity(
            rng.range(0.97, 1.03),
            rng.range(-2.0, 2.0).to_radians(),
            rng.range(-3.0, 3.0),
            rng.range(-3.0, 3.0),
        ),
    }
}

fn push_order(rng: &mut Rng, order: Order, n: usize) -> Vec<usize> {
    let mut shuffled: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        shuffled.swap(i, below(rng, i as u64 + 1) as usize);
    }
    match order {
        Order::Up => (0..n).collect(),
        Order::Down => (0..n).rev().collect(),
        Order::Shuffled => shuffled,
        Order::Partial => {
            shuffled.truncate(n.div_ceil(2));
            let again = shuffled[below(rng, shuffled.len() as u64) as usize];
            shuffled.push(again);
            shuffled
        }
    }
}

fn content_frames(
    rng: &mut Rng,
    content: Content,
    w: u32,
    h: u32,
    format: PixelFormat,
    n: usize,
    swing: f32,
) -> Result<Vec<Frame>> {
    if content == Content::Simulated {
        let scene = DemoScene::new(w, h, n, swing, rng.next_u64());
        return (0..n).map(|k| scene.render(k, format)).collect();
    }
    let max = format.max_value();
    let ch = format.channels();
    let len = (w * h) as usize * ch;
    let levels = match content {
        Content::Ties => 1 + below(rng, 3) as u32,
        _ => max,
    };
    let step = (max / levels).max(1);
    let mut frames: Vec<Frame> = Vec::with_capacity(n);
    for k in 0..n {
        if content == Content::Duplicated && k > 0 && below(rng, 3) == 0 {
            let copy = below(rng, k as u64) as usize;
            frames.push(frames[copy].clone());
            continue;
        }
        let flat = content == Content::Ties && below(rng, 3) == 0;
        let saturated = below(rng, 2) == 0;
        let v: Vec<u32> = (0..len)
            .map(|i| {
                let x = (i / ch) as u32 % w;
                let noise = (below(rng, levels as u64 + 1) as u32 * step).min(max);
                match content {
                    Content::Ties if flat && x < w / 2 => step,
                    Content::FlatSaturated if 3 * x < w => max / 2,
                    Content::FlatSaturated if 3 * x < 2 * w => {
                        if saturated {
                            max
                        } else {
                            0
                        }
                    }
                    _ => noise,
                }
            })
            .collect();
        frames.push(frame_of(w, h, format, v)?);
    }
    Ok(frames)
}

fn frame_of(w: u32, h: u32, format: PixelFormat, v: Vec<u32>) -> Result<Frame> {
    match format {
        PixelFormat::Gray8 => Frame::gray8(w, h, v.into_iter().map(|x| x as u8).collect()),
        PixelFormat::Rgb8 => Frame::rgb8(w, h, v.into_iter().map(|x| x as u8).collect()),
        PixelFormat::Gray16 => Frame::gray16(w, h, v.into_iter().map(|x| x as u16).collect()),
    }
}

/// `gray8`, `gray16`, `rgb8`, as `--formats` spells them.
pub fn format_name(f: PixelFormat) -> &'static str {
    match f {
        PixelFormat::Gray8 => "gray8",
        PixelFormat::Gray16 => "gray16",
        PixelFormat::Rgb8 => "rgb8",
    }
}

fn order_name(o: Order) -> &'static str {
    match o {
        Order::Up => "up",
        Order::Down => "down",
        Order::Shuffled => "shuffled",
        Order::Partial => "partial",
    }
}

fn content_name(c: Content) -> &'static str {
    match c {
        Content::Noise => "noise",
        Content::Ties => "ties",
        Content::FlatSaturated => "flat-saturated",
        Content::Simulated => "simulated",
        Content::Duplicated => "duplicated",
    }
}
