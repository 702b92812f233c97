//! Comparing one output of the two backends: integers exactly, floats within
//! [`super::tolerance`]; the differing pixels counted, the first few named.

use crate::frame::{FrameView, PixelSlice};
use crate::stack::{StackConfig, StackResult};

use super::tolerance;

/// Differing pixels a report names (the count covers them all).
pub const FIRST: usize = 8;

/// One output's pixels, borrowed.
#[derive(Debug, Clone, Copy)]
pub enum Data<'a> {
    U8(&'a [u8]),
    U16(&'a [u16]),
    U32(&'a [u32]),
    F32(&'a [f32]),
    Image(FrameView<'a>),
}

impl Data<'_> {
    fn channels(&self) -> usize {
        match self {
            Data::Image(f) => f.format().channels(),
            _ => 1,
        }
    }

    fn samples(&self) -> usize {
        match self {
            Data::U8(s) => s.len(),
            Data::U16(s) => s.len(),
            Data::U32(s) => s.len(),
            Data::F32(s) => s.len(),
            Data::Image(f) => f.pixels().len(),
        }
    }

    /// Sample `i` (channel-interleaved for images); exact for every type.
    fn sample(&self, i: usize) -> f64 {
        match self {
            Data::U8(s) => s[i] as f64,
            Data::U16(s) => s[i] as f64,
            Data::U32(s) => s[i] as f64,
            Data::F32(s) => s[i] as f64,
            Data::Image(f) => match f.pixels() {
                PixelSlice::Gray8(s) => s[i] as f64,
                PixelSlice::Gray16(s) => s[i] as f64,
                PixelSlice::Rgb8(s) => s[i] as f64,
            },
        }
    }

    fn pixel(&self, p: usize) -> Vec<f64> {
        let c = self.channels();
        (p * c..(p + 1) * c).map(|i| self.sample(i)).collect()
    }
}

/// How an output is compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rule {
    Exact,
    /// [`tolerance::depth_within`].
    Depth,
    /// [`tolerance::confidence_within`].
    Confidence,
}

impl Rule {
    pub fn describe(self) -> &'static str {
        match self {
            Rule::Exact => "exact",
            Rule::Depth => "1e-3 plane (0.501 where the fit is ill-conditioned)",
            Rule::Confidence => "1e-5",
        }
    }
}

/// One named output of a backend.
#[derive(Debug, Clone)]
pub struct Output<'a> {
    pub name: String,
    pub data: Data<'a>,
    pub rule: Rule,
    pub width: u32,
    pub height: u32,
}

/// The outputs of a sweep, in the order they are compared.
pub fn stack_outputs(r: &StackResult) -> Vec<Output<'_>> {
    let out = |name: &str, data, rule| Output {
        name: name.to_string(),
        data,
        rule,
        width: r.width,
        height: r.height,
    };
    vec![
        out("index", Data::U16(&r.index), Rule::Exact),
        out("aif", Data::Image(r.aif.view()), Rule::Exact),
        out("height", Data::U8(&r.height_map), Rule::Exact),
        out("peak", Data::U32(&r.peak), Rule::Exact),
        out("depth_um", Data::F32(&r.depth_um), Rule::Depth),
        out("confidence", Data::F32(&r.confidence), Rule::Confidence),
    ]
}

/// A frame as an output.
pub fn frame_output(name: String, f: FrameView<'_>) -> Output<'_> {
    Output {
        name,
        width: f.width(),
        height: f.height(),
        data: Data::Image(f),
        rule: Rule::Exact,
    }
}

/// One differing pixel: position and both values (one per channel).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PixelDiff {
    pub x: u32,
    pub y: u32,
    pub cpu: Vec<f64>,
    pub gpu: Vec<f64>,
}

/// An output that differs beyond its tolerance.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Mismatch {
    pub output: String,
    pub tolerance: String,
    /// Pixels that differ (all of them where the sizes differ).
    pub count: usize,
    /// The first [`FIRST`] of them, in row order.
    pub first: Vec<PixelDiff>,
    /// Set where the two outputs do not even have the same size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// A mismatch with its per-pixel mask (true: differs), for the difference image.
#[derive(Debug, Clone)]
pub struct Difference {
    pub mismatch: Mismatch,
    pub mask: Vec<bool>,
}

/// What the depth rule needs: the sweep, the frames as measured (plane k at
/// `frames[k]`) and the CPU's best planes.
#[derive(Debug, Clone, Copy)]
pub struct DepthCheck<'a> {
    pub config: &'a StackConfig,
    pub frames: &'a [crate::frame::Frame],
    pub index: &'a [u16],
}

/// Compares `gpu` with `cpu` (same name and rule); `None` when they agree.
pub fn compare(
    cpu: &Output<'_>,
    gpu: &Output<'_>,
    depth: Option<DepthCheck<'_>>,
) -> Option<Difference> {
    let (c, g) = (&cpu.data, &gpu.data);
    let pixels = (cpu.width * cpu.height) as usize;
    let same_shape = (cpu.width, cpu.height) == (gpu.width, gpu.height)
        && c.channels() == g.channels()
        && c.samples() == g.samples()
        && c.samples() == pixels * c.channels();
    if !same_shape {
        return Some(Difference {
            mismatch: Mismatch {
                output: cpu.name.clone(),
                tolerance: cpu.rule.describe().into(),
                count: pixels.max((gpu.width * gpu.height) as usize),
                first: Vec::new(),
                note: Some(format!(
                    "sizes differ: cpu {}x{}x{}, gpu {}x{}x{}",
                    cpu.width,
                    cpu.height,
                    c.channels(),
                    gpu.width,
                    gpu.height,
                    g.channels()
                )),
            },
            mask: vec![true; pixels],
        });
    }
    let within = |p: usize, cv: f64, gv: f64| match cpu.rule {
        Rule::Exact => cv == gv,
        Rule::Confidence => tolerance::confidence_within(cv as f32, gv as f32),
        Rule::Depth => match depth {
            Some(d) => tolerance::depth_within(
                d.config,
                d.frames,
                d.index.get(p).copied().unwrap_or(0) as usize,
                p,
                cv as f32,
                gv as f32,
            ),
            None => cv.to_bits() == gv.to_bits(),
        },
    };
    let ch = c.channels();
    let mask: Vec<bool> = (0..pixels)
        .map(|p| (p * ch..(p + 1) * ch).any(|i| !within(p, c.sample(i), g.sample(i))))
        .collect();
    let count = mask.iter().filter(|&&m| m).count();
    if count == 0 {
        return None;
    }
    let w = cpu.width as usize;
    let first = (0..pixels)
        .filter(|&p| mask[p])
        .take(FIRST)
        .map(|p| PixelDiff {
            x: (p % w) as u32,
            y: (p / w) as u32,
            cpu: c.pixel(p),
            gpu: g.pixel(p),
        })
        .collect();
    Some(Difference {
        mismatch: Mismatch {
            output: cpu.name.clone(),
            tolerance: cpu.rule.describe().into(),
            count,
            first,
            note: None,
        },
        mask,
    })
}

/// Compares two sweeps' outputs (see [`compare`]).
pub fn compare_stacks(
    cpu: &StackResult,
    gpu: &StackResult,
    config: &StackConfig,
    frames: &[crate::frame::Frame],
) -> Vec<Difference> {
    let depth = DepthCheck {
        config,
        frames,
        index: &cpu.index,
    };
    stack_outputs(cpu)
        .iter()
        .zip(stack_outputs(gpu).iter())
        .filter_map(|(c, g)| compare(c, g, Some(depth)))
        .collect()
}

impl std::fmt::Display for Mismatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = |s: &[f64]| {
            let t: Vec<String> = s.iter().map(|x| x.to_string()).collect();
            if t.len() == 1 {
                t[0].clone()
            } else {
                format!("[{}]", t.join(", "))
            }
        };
        write!(
            f,
            "{}: {} pixel{} differ{} (tolerance {})",
            self.output,
            self.count,
            if self.count == 1 { "" } else { "s" },
            if self.count == 1 { "s" } else { "" },
            self.tolerance
        )?;
        if let Some(note) = &self.note {
            write!(f, ", {note}")?;
        }
        for (i, d) in self.first.iter().enumerate() {
            let sep = if i == 0 { "; first at" } else { "," };
            write!(
                f,
                "{sep} (x={}, y={}): cpu {}, gpu {}",
                d.x,
                d.y,
                v(&d.cpu),
                v(&d.gpu)
            )?;
        }
        Ok(())
    }
}
