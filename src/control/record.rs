//! Recording a run: each step's AIF with overlays (the tips, the sphere, the
//! state) as a PNG sequence and one animated PNG (APNG) at the AIF rate.

use std::path::{Path, PathBuf};

use super::run::StepRecord;
use crate::error::{Error, Result};
use crate::frame::{Frame, Pixels};
use crate::io;

/// 3×5 glyphs, one row per byte, bit 2 the left column.
const GLYPHS: &[(char, [u8; 5])] = &[
    ('A', [2, 5, 7, 5, 5]),
    ('B', [6, 5, 6, 5, 6]),
    ('C', [3, 4, 4, 4, 3]),
    ('D', [6, 5, 5, 5, 6]),
    ('E', [7, 4, 6, 4, 7]),
    ('F', [7, 4, 6, 4, 4]),
    ('G', [3, 4, 5, 5, 3]),
    ('H', [5, 5, 7, 5, 5]),
    ('I', [7, 2, 2, 2, 7]),
    ('J', [1, 1, 1, 5, 2]),
    ('K', [5, 5, 6, 5, 5]),
    ('L', [4, 4, 4, 4, 7]),
    ('M', [5, 7, 7, 5, 5]),
    ('N', [6, 5, 5, 5, 5]),
    ('O', [2, 5, 5, 5, 2]),
    ('P', [6, 5, 6, 4, 4]),
    ('Q', [2, 5, 5, 6, 3]),
    ('R', [6, 5, 6, 5, 5]),
    ('S', [3, 4, 2, 1, 6]),
    ('T', [7, 2, 2, 2, 2]),
    ('U', [5, 5, 5, 5, 7]),
    ('V', [5, 5, 5, 5, 2]),
    ('W', [5, 5, 7, 7, 5]),
    ('X', [5, 5, 2, 5, 5]),
    ('Y', [5, 5, 2, 2, 2]),
    ('Z', [7, 1, 2, 4, 7]),
    ('0', [7, 5, 5, 5, 7]),
    ('1', [2, 6, 2, 2, 7]),
    ('2', [6, 1, 2, 4, 7]),
    ('3', [6, 1, 2, 1, 6]),
    ('4', [5, 5, 7, 1, 1]),
    ('5', [7, 4, 6, 1, 6]),
    ('6', [3, 4, 7, 5, 7]),
    ('7', [7, 1, 2, 2, 2]),
    ('8', [7, 5, 7, 5, 7]),
    ('9', [7, 5, 7, 1, 6]),
    ('-', [0, 0, 7, 0, 0]),
    ('.', [0, 0, 0, 0, 2]),
    (':', [0, 2, 0, 2, 0]),
];

struct Canvas {
    w: i64,
    h: i64,
    rgb: Vec<u8>,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && x < self.w && y < self.h {
            let k = 3 * (y * self.w + x) as usize;
            self.rgb[k..k + 3].copy_from_slice(&c);
        }
    }

    fn cross(&mut self, x: f64, y: f64, c: [u8; 3]) {
        let (x, y) = (x.round() as i64, y.round() as i64);
        for d in -6..=6 {
            self.put(x + d, y, c);
            self.put(x, y + d, c);
        }
    }

    fn circle(&mut self, x: f64, y: f64, r: f64, c: [u8; 3]) {
        let n = (r * 8.0).max(16.0) as usize;
        for i in 0..n {
            let a = i as f64 / n as f64 * std::f64::consts::TAU;
            self.put(
                (x + r * a.cos()).round() as i64,
                (y + r * a.sin()).round() as i64,
                c,
            );
        }
    }

    /// Text at 2× scale on a dark band.
    fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3]) {
        let s = s.to_ascii_uppercase();
        let width = 8 * s.chars().count() as i64 + 2;
        for yy in y - 2..y + 12 {
            for xx in x - 2..x + width {
                self.put(xx, yy, [0, 0, 0]);
            }
        }
        for (i, ch) in s.chars().enumerate() {
            let Some((_, rows)) = GLYPHS.iter().find(|(g, _)| *g == ch) else {
                continue;
            };
            for (j, row) in rows.iter().enumerate() {
                for b in 0..3 {
                    if row & (4 >> b) != 0 {
                        for (sx, sy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                            self.put(x + 8 * i as i64 + 2 * b + sx, y + 2 * j as i64 + sy, c);
                        }
                    }
                }
            }
        }
    }
}

/// The AIF of one step with its overlays: left tip red, right tip blue, the
/// spheres green, the state and time on top.
pub fn overlay(aif: &Frame, rec: &StepRecord, um_per_px: f64) -> Result<Frame> {
    let (w, h) = (aif.width(), aif.height());
    let grey: Vec<u8> = match aif.pixels() {
        Pixels::Gray8(v) => v.clone(),
        Pixels::Gray16(v) => v.iter().map(|&p| (p >> 8) as u8).collect(),
        Pixels::Rgb8(v) => v.chunks_exact(3).map(|p| p[1]).collect(),
    };
    let mut c = Canvas {
        w: w as i64,
        h: h as i64,
        rgb: grey.iter().flat_map(|&g| [g, g, g]).collect(),
    };
    let px = |v: f64| v / um_per_px - 0.5;
    let obs = &rec.observation;
    for s in &obs.spheres {
        c.circle(
            px(s.center_um[0]),
            px(s.center_um[1]),
            s.diameter_um / 2.0 / um_per_px,
            [40, 220, 40],
        );
    }
    if let Some(p) = obs.left {
        c.cross(px(p[0]), px(p[1]), [230, 40, 40]);
    }
    if let Some(p) = obs.right {
        c.cross(px(p[0]), px(p[1]), [60, 120, 255]);
    }
    let label = format!("{} {:.2}S", rec.state, obs.time_s);
    c.text(4, 4, &label, [255, 255, 0]);
    Frame::rgb8(w, h, c.rgb)
}

/// Collects the overlays of a run and writes them out.
#[derive(Debug)]
pub struct Recorder {
    dir: PathBuf,
    um_per_px: f64,
    frames: Vec<Frame>,
    /// AIF period, s (the animation's frame delay).
    pub period_s: f64,
}

impl Recorder {
    /// Records into `dir` (created if missing).
    pub fn new(dir: impl AsRef<Path>, um_per_px: f64, period_s: f64) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        Ok(Recorder {
            dir,
            um_per_px,
            frames: Vec::new(),
            period_s,
        })
    }

    /// Adds a step: writes `step_NNNN.png` (atomically) and keeps it for the
    /// animation.
    pub fn add(&mut self, rec: &StepRecord, aif: Option<&Frame>) -> Result<()> {
        let Some(aif) = aif else {
            return Ok(());
        };
        let f = overlay(aif, rec, self.um_per_px)?;
        io::write_png(self.dir.join(format!("step_{:04}.png", rec.step)), &f)?;
        self.frames.push(f);
        Ok(())
    }

    /// Writes `pick.png`, an APNG of every step, atomically; returns its path.
    pub fn finish(self) -> Result<Option<PathBuf>> {
        let Some(first) = self.frames.first() else {
            return Ok(None);
        };
        let (w, h) = (first.width(), first.height());
        let path = self.dir.join("pick.png");
        let n = self.frames.len() as u32;
        let delay_ms = (self.period_s * 1000.0).round().clamp(1.0, 65535.0) as u16;
        let png_err = |e: png::EncodingError| Error::Unsupported {
            path: path.clone(),
            message: e.to_string(),
        };
        io::write_atomic(&path, |out| {
            let mut enc = png::Encoder::new(out, w, h);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_animated(n, 0).map_err(png_err)?;
            enc.set_frame_delay(delay_ms, 1000).map_err(png_err)?;
            let mut writer = enc.write_header().map_err(png_err)?;
            for f in &self.frames {
                if let Pixels::Rgb8(data) = f.pixels() {
                    writer.write_image_data(data).map_err(png_err)?;
                }
            }
            writer.finish().map_err(png_err)
        })?;
        Ok(Some(path))
    }
}
