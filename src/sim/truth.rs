//! Ground truth of a simulated stack, and its files.
//!
//! `truth.json` holds everything but the images: pixel size, sweep (SWING,
//! FRAME, N, the nominal plane and actual focal z of every frame in file
//! order), the optics, and the 3D geometry of the fingers, pipette, spheres
//! and surface. Coordinates: x, y in µm from the image's top-left corner
//! (pixel centres at (i + 0.5)·um_per_px), z in µm above plane 0, the
//! stacker's `depth_um` convention. Positions of moving objects are those at
//! `truth_time_s`, the middle of the sweep.
//!
//! Beside it: `truth_aif.png` (the image with everything in focus, no noise,
//! in the frames' format), `truth_depth.tif` (f32 µm, NaN where no object
//! surface is) and `truth_mask.png` (255 where the depth is defined: exactly
//! one object surface, within the sweep's reach `[0, (N−1)·d]`).

use std::io::Cursor;
use std::path::{Path, PathBuf};

use super::optics::Optics;
use super::sweep::Direction;
use super::Scene;
use crate::error::{Error, Result};
use crate::frame::{Frame, PixelFormat, Pixels};

pub const TRUTH_JSON: &str = "truth.json";
pub const TRUTH_AIF: &str = "truth_aif.png";
pub const TRUTH_DEPTH: &str = "truth_depth.tif";
pub const TRUTH_MASK: &str = "truth_mask.png";

/// A glass element's truth (finger, needle or pipette).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GlassTruth {
    /// `left`/`right` (paper B), `upper`/`lower` (paper A), `pipette`.
    pub name: String,
    /// End point of the glass's silhouette in the image (x, y) and the z of
    /// its axis there, µm.
    pub tip_um: [f64; 3],
    /// Angle of the axis to the object plane, degrees (paper B §3.1.4).
    pub inclination_deg: f64,
    /// In-image angle of the axis from the tip toward the base, degrees from
    /// +x toward +y (90: the base is straight below the tip).
    pub direction_deg: f64,
    pub tip_radius_um: f64,
    pub velocity_um_s: [f64; 3],
}

/// A microsphere's truth.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SphereTruth {
    pub center_um: [f64; 3],
    pub radius_um: f64,
    pub velocity_um_s: [f64; 3],
}

/// The specimen surface's z range, µm.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SurfaceTruth {
    pub z_min_um: f64,
    pub z_max_um: f64,
}

/// The occlusion scene's near plate: the half-plane `x < edge_x_um` and a
/// disc, at `z_um` (µm).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OccluderTruth {
    pub z_um: f64,
    pub edge_x_um: f64,
    pub disc_centre_um: [f64; 2],
    pub disc_radius_um: f64,
}

/// Everything known about a simulated stack. Serialises (without the three
/// images) to `truth.json`; [`Truth::load`] reads the images back too.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Truth {
    pub scene: Scene,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    /// 8, 12 or 16.
    pub bit_depth: u8,
    pub um_per_px: f64,
    pub swing_um: f64,
    /// FRAME of paper B Eq. (2)–(3).
    pub frame: u32,
    /// N = 30·FRAME.
    pub planes: usize,
    /// d = SWING/N.
    pub plane_um: f64,
    pub direction: Direction,
    /// The nominal plane of each frame, in file order (push frame i as plane
    /// `plane_index[i]`).
    pub plane_index: Vec<usize>,
    /// The actual focal z of each frame, in file order (nominal + vibration).
    pub plane_z_um: Vec<f64>,
    pub frame_time_s: Vec<f64>,
    /// The time the positions below describe (the sweep's middle).
    pub truth_time_s: f64,
    pub optics: Optics,
    pub depth_of_field_um: f64,
    /// z of the glass plate the spheres rest on.
    pub plate_z_um: Option<f64>,
    pub surface: Option<SurfaceTruth>,
    pub fingers: Vec<GlassTruth>,
    pub pipette: Option<GlassTruth>,
    pub spheres: Vec<SphereTruth>,
    /// The occlusion scene's near plate (absent for the other scenes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub occluder: Option<OccluderTruth>,
    /// Pixels where `depth_mask` is set.
    pub mask_pixels: usize,
    /// The all-in-focus image, noise-free, in the frames' format.
    #[serde(skip, default = "placeholder_frame")]
    pub aif: Frame,
    /// Depth in µm per pixel (NaN where there is no object surface).
    #[serde(skip)]
    pub depth_um: Vec<f32>,
    /// Where the depth is defined (see the module docs).
    #[serde(skip)]
    pub depth_mask: Vec<bool>,
    /// Each frame's known motion (`simulate --breathing/--drift/--rotation`),
    /// in file order: the 2×3 map from a pixel of the middle plane (k = N/2,
    /// where the truth images are) to that frame's pixel. Empty when the
    /// frames do not move.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub transforms: Vec<[[f64; 3]; 2]>,
    /// Each plane's brightness gain (`simulate --flicker`), plane order;
    /// empty without flicker.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub gains: Vec<f64>,
}

impl Truth {
    /// The truth of a result written with `--crop`: its images cut to
    /// `rect` (`[x, y, width, height]` in reference pixels, as summary.json
    /// records it). Positions keep the reference frame's coordinates.
    pub fn cropped(&self, rect: [u32; 4]) -> Result<Truth> {
        let [x0, y0, cw, ch] = rect;
        if cw == 0 || ch == 0 || x0 + cw > self.width || y0 + ch > self.height {
            return Err(Error::InvalidParameter(format!(
                "crop rectangle {rect:?} is not inside the {}x{} truth",
                self.width, self.height
            )));
        }
        let cut = |v: &[f32]| crate::align::cut(v, self.width, rect, 1);
        let depth_mask = crate::align::cut(&self.depth_mask, self.width, rect, 1);
        Ok(Truth {
            width: cw,
            height: ch,
            aif: crate::align::cut_frame(&self.aif, rect)?,
            depth_um: cut(&self.depth_um),
            mask_pixels: depth_mask.iter().filter(|&&m| m).count(),
            depth_mask,
            ..self.clone()
        })
    }
}

fn placeholder_frame() -> Frame {
    Frame::gray8(1, 1, vec![0]).expect("a 1x1 frame is valid")
}

impl Truth {
    /// The pixel size and sweep of the stack, as [`crate::locate`] takes them.
    pub fn geometry(&self) -> crate::locate::Geometry {
        crate::locate::Geometry {
            um_per_px: self.um_per_px,
            swing_um: self.swing_um,
            planes: self.planes,
        }
    }

    /// The frames' pixel format.
    pub fn format(&self) -> PixelFormat {
        if self.bit_depth == 8 {
            PixelFormat::Gray8
        } else {
            PixelFormat::Gray16
        }
    }

    /// The largest value a pixel can take at this bit depth.
    pub fn max_value(&self) -> u32 {
        1u32.checked_shl(self.bit_depth as u32)
            .map_or(u32::MAX, |v| v - 1)
    }

    /// Checks what a hand-edited `truth.json` could get wrong.
    fn validate(&self, path: &Path) -> Result<()> {
        let fail = |message: String| {
            Err(Error::Decode {
                path: path.to_path_buf(),
                message,
            })
        };
        if ![8, 12, 16].contains(&self.bit_depth) {
            return fail(format!("bit_depth {} (8, 12 or 16)", self.bit_depth));
        }
        if self.width == 0 || self.height == 0 || self.planes == 0 {
            return fail(format!(
                "{}x{} with {} planes",
                self.width, self.height, self.planes
            ));
        }
        if self.plane_index.len() != self.plane_z_um.len()
            || self.plane_index.iter().any(|&k| k >= self.planes)
        {
            return fail("plane_index and plane_z_um must list one valid plane per frame".into());
        }
        Ok(())
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("truth serialises")
    }

    /// The JSON part only; the images are left as placeholders.
    pub fn from_json(text: &str) -> Result<Truth> {
        let path = PathBuf::from(TRUTH_JSON);
        let t: Truth = serde_json::from_str(text).map_err(|e| Error::Decode {
            path: path.clone(),
            message: e.to_string(),
        })?;
        t.validate(&path)?;
        Ok(t)
    }

    /// Reads only `truth.json` from a directory written by
    /// [`super::write_stack`]; the images are left as placeholders.
    pub fn load_json(dir: impl AsRef<Path>) -> Result<Truth> {
        let json_path = dir.as_ref().join(TRUTH_JSON);
        let text = std::fs::read_to_string(&json_path).map_err(|e| Error::io(&json_path, e))?;
        let t: Truth = serde_json::from_str(&text).map_err(|e| Error::Decode {
            path: json_path.clone(),
            message: e.to_string(),
        })?;
        t.validate(&json_path)?;
        Ok(t)
    }

    /// Reads `truth.json` and the truth images from a directory written by
    /// [`super::write_stack`].
    pub fn load(dir: impl AsRef<Path>) -> Result<Truth> {
        let dir = dir.as_ref();
        let mut t = Truth::load_json(dir)?;
        let n = t.width as usize * t.height as usize;
        let aif_path = dir.join(TRUTH_AIF);
        let img = read_image(&aif_path)?;
        t.aif = match t.format() {
            PixelFormat::Gray8 => {
                Frame::gray8(img.width(), img.height(), img.into_luma8().into_raw())?
            }
            _ => Frame::gray16(img.width(), img.height(), img.into_luma16().into_raw())?,
        };
        let mask_path = dir.join(TRUTH_MASK);
        t.depth_mask = read_image(&mask_path)?
            .into_luma8()
            .into_raw()
            .iter()
            .map(|&v| v > 127)
            .collect();
        t.depth_um = read_depth(&dir.join(TRUTH_DEPTH))?;
        if t.aif.width() != t.width
            || t.aif.height() != t.height
            || t.depth_mask.len() != n
            || t.depth_um.len() != n
        {
            return Err(Error::Decode {
                path: dir.to_path_buf(),
                message: format!(
                    "truth images do not match the {}x{} of {TRUTH_JSON}",
                    t.width, t.height
                ),
            });
        }
        Ok(t)
    }

    /// Writes `truth.json`, `truth_aif.png`, `truth_depth.tif`, `truth_mask.png`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        write_atomic(&dir.join(TRUTH_JSON), self.to_json().as_bytes())?;
        write_atomic(
            &dir.join(TRUTH_AIF),
            &encode_png(&self.aif, &dir.join(TRUTH_AIF))?,
        )?;
        let mask: Vec<u8> = self
            .depth_mask
            .iter()
            .map(|&m| if m { 255 } else { 0 })
            .collect();
        let mask = Frame::gray8(self.width, self.height, mask)?;
        write_atomic(
            &dir.join(TRUTH_MASK),
            &encode_png(&mask, &dir.join(TRUTH_MASK))?,
        )?;
        let tif_path = dir.join(TRUTH_DEPTH);
        let mut buf = Cursor::new(Vec::new());
        let tiff_err =
            |e: tiff::TiffError| Error::io(&tif_path, std::io::Error::other(e.to_string()));
        tiff::encoder::TiffEncoder::new(&mut buf)
            .map_err(tiff_err)?
            .write_image::<tiff::encoder::colortype::Gray32Float>(
                self.width,
                self.height,
                &self.depth_um,
            )
            .map_err(tiff_err)?;
        write_atomic(&tif_path, buf.get_ref())
    }
}

fn read_image(path: &Path) -> Result<image::DynamicImage> {
    image::open(path).map_err(|e| Error::Decode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

fn read_depth(path: &Path) -> Result<Vec<f32>> {
    let decode = |e: tiff::TiffError| Error::Decode {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut dec = tiff::decoder::Decoder::new(std::io::BufReader::new(file)).map_err(decode)?;
    match dec.read_image().map_err(decode)? {
        tiff::decoder::DecodingResult::F32(v) => Ok(v),
        _ => Err(Error::Decode {
            path: path.to_path_buf(),
            message: "expected a 32-bit float TIFF".into(),
        }),
    }
}

/// PNG bytes of a grey frame (8 or 16 bits).
pub(crate) fn encode_png(frame: &Frame, path: &Path) -> Result<Vec<u8>> {
    let (w, h) = (frame.width(), frame.height());
    let mut buf = Cursor::new(Vec::new());
    let res = match frame.pixels() {
        Pixels::Gray8(v) => image::GrayImage::from_raw(w, h, v.clone())
            .map(|i| i.write_to(&mut buf, image::ImageFormat::Png)),
        Pixels::Gray16(v) => image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, v.clone())
            .map(|i| i.write_to(&mut buf, image::ImageFormat::Png)),
        Pixels::Rgb8(v) => image::RgbImage::from_raw(w, h, v.clone())
            .map(|i| i.write_to(&mut buf, image::ImageFormat::Png)),
    };
    match res {
        Some(Ok(())) => Ok(buf.into_inner()),
        Some(Err(e)) => Err(Error::io(path, std::io::Error::other(e.to_string()))),
        None => Err(Error::InvalidParameter(
            "frame buffer does not match its size".into(),
        )),
    }
}

/// Writes a file under a temporary name beside it, then renames it into
/// place, so a reader never sees a half-written file.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    let tmp = path.with_file_name(format!(".{name}.tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}
