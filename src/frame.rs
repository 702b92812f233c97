//! Pixel formats and frames. A [`Frame`] owns its pixels; a [`FrameView`] borrows
//! them (for example straight from a camera's buffer) so that pushing a frame into
//! the stacker copies nothing.

use crate::error::{Error, Result};

/// The pixel formats the engine stacks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PixelFormat {
    /// 8-bit grey.
    Gray8,
    /// 16-bit grey (any camera bit depth up to 16, stored in the low bits).
    Gray16,
    /// 8-bit RGB, interleaved. Focus is measured on its luma, see [`luma`].
    Rgb8,
}

impl PixelFormat {
    /// Samples (not bytes) per pixel.
    pub fn channels(self) -> usize {
        match self {
            PixelFormat::Gray8 | PixelFormat::Gray16 => 1,
            PixelFormat::Rgb8 => 3,
        }
    }

    /// The largest value the focus measure sees for this format (luma for RGB).
    pub fn max_value(self) -> u32 {
        match self {
            PixelFormat::Gray8 | PixelFormat::Rgb8 => 255,
            PixelFormat::Gray16 => 65535,
        }
    }

    /// A stable numeric code, used in the GPU parameters.
    pub fn code(self) -> u32 {
        match self {
            PixelFormat::Gray8 => 0,
            PixelFormat::Gray16 => 1,
            PixelFormat::Rgb8 => 2,
        }
    }

    /// The format of a [`PixelFormat::code`].
    pub fn from_code(code: u32) -> Option<PixelFormat> {
        [PixelFormat::Gray8, PixelFormat::Gray16, PixelFormat::Rgb8]
            .into_iter()
            .find(|f| f.code() == code)
    }

    /// Bytes per pixel: 1, 2 (Gray16, in the machine's byte order in memory)
    /// or 3.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Gray8 => 1,
            PixelFormat::Gray16 => 2,
            PixelFormat::Rgb8 => 3,
        }
    }
}

/// Luma of an 8-bit RGB pixel, the integer BT.601 weights of docs/design.md
/// ("Exact semantics of the core"):
/// `Y = (77·R + 150·G + 29·B + 128) >> 8`.
#[inline(always)]
pub fn luma(r: u8, g: u8, b: u8) -> u8 {
    ((77 * r as u32 + 150 * g as u32 + 29 * b as u32 + 128) >> 8) as u8
}

/// Owned pixel storage, one variant per format.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Pixels {
    Gray8(Vec<u8>),
    Gray16(Vec<u16>),
    /// Interleaved R, G, B.
    Rgb8(Vec<u8>),
}

/// Borrowed pixel storage, one variant per format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelSlice<'a> {
    Gray8(&'a [u8]),
    Gray16(&'a [u16]),
    /// Interleaved R, G, B.
    Rgb8(&'a [u8]),
}

impl PixelSlice<'_> {
    pub fn format(&self) -> PixelFormat {
        match self {
            PixelSlice::Gray8(_) => PixelFormat::Gray8,
            PixelSlice::Gray16(_) => PixelFormat::Gray16,
            PixelSlice::Rgb8(_) => PixelFormat::Rgb8,
        }
    }

    /// Number of samples (pixels × channels).
    pub fn len(&self) -> usize {
        match self {
            PixelSlice::Gray8(s) | PixelSlice::Rgb8(s) => s.len(),
            PixelSlice::Gray16(s) => s.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// An owned W×H frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    width: u32,
    height: u32,
    pixels: Pixels,
}

/// A borrowed W×H frame, tightly packed (row stride = width).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameView<'a> {
    width: u32,
    height: u32,
    pixels: PixelSlice<'a>,
}

fn check_dims(width: u32, height: u32, format: PixelFormat, len: usize) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(Error::ZeroSize { width, height });
    }
    let want = (width as usize)
        .checked_mul(height as usize)
        .and_then(|n| n.checked_mul(format.channels()))
        .ok_or_else(|| Error::InvalidParameter(format!("frame {width}x{height} is too large")))?;
    if want != len {
        return Err(Error::BufferLength { want, got: len });
    }
    Ok(())
}

impl Frame {
    /// Wraps pixels as a frame, checking that the buffer length fits W×H.
    pub fn new(width: u32, height: u32, pixels: Pixels) -> Result<Self> {
        let frame = Frame {
            width,
            height,
            pixels,
        };
        check_dims(width, height, frame.format(), frame.view().pixels.len())?;
        Ok(frame)
    }

    pub fn gray8(width: u32, height: u32, data: Vec<u8>) -> Result<Self> {
        Self::new(width, height, Pixels::Gray8(data))
    }

    pub fn gray16(width: u32, height: u32, data: Vec<u16>) -> Result<Self> {
        Self::new(width, height, Pixels::Gray16(data))
    }

    pub fn rgb8(width: u32, height: u32, data: Vec<u8>) -> Result<Self> {
        Self::new(width, height, Pixels::Rgb8(data))
    }

    /// A frame of zeros.
    pub fn zeros(width: u32, height: u32, format: PixelFormat) -> Result<Self> {
        let n = (width as usize) * (height as usize);
        let pixels = match format {
            PixelFormat::Gray8 => Pixels::Gray8(vec![0; n]),
            PixelFormat::Gray16 => Pixels::Gray16(vec![0; n]),
            PixelFormat::Rgb8 => Pixels::Rgb8(vec![0; n * 3]),
        };
        Self::new(width, height, pixels)
    }

    pub fn width(&self) -> u32 {
        self.width
    }
    pub fn height(&self) -> u32 {
        self.height
    }
    pub fn format(&self) -> PixelFormat {
        self.view().pixels.format()
    }
    pub fn pixels(&self) -> &Pixels {
        &self.pixels
    }
    pub fn pixels_mut(&mut self) -> &mut Pixels {
        &mut self.pixels
    }
    pub fn into_pixels(self) -> Pixels {
        self.pixels
    }

    pub fn view(&self) -> FrameView<'_> {
        let pixels = match &self.pixels {
            Pixels::Gray8(v) => PixelSlice::Gray8(v),
            Pixels::Gray16(v) => PixelSlice::Gray16(v),
            Pixels::Rgb8(v) => PixelSlice::Rgb8(v),
        };
        FrameView {
            width: self.width,
            height: self.height,
            pixels,
        }
    }
}

impl<'a> FrameView<'a> {
    /// Borrows pixels as a frame, checking that the slice length fits W×H.
    pub fn new(width: u32, height: u32, pixels: PixelSlice<'a>) -> Result<Self> {
        check_dims(width, height, pixels.format(), pixels.len())?;
        Ok(FrameView {
            width,
            height,
            pixels,
        })
    }

    pub fn width(&self) -> u32 {
        self.width
    }
    pub fn height(&self) -> u32 {
        self.height
    }
    pub fn format(&self) -> PixelFormat {
        self.pixels.format()
    }
    pub fn pixels(&self) -> PixelSlice<'a> {
        self.pixels
    }

    /// The value the focus measure sees at pixel index `i` (luma for RGB).
    #[inline]
    pub fn focus_value(&self, i: usize) -> u32 {
        match self.pixels {
            PixelSlice::Gray8(s) => s[i] as u32,
            PixelSlice::Gray16(s) => s[i] as u32,
            PixelSlice::Rgb8(s) => luma(s[3 * i], s[3 * i + 1], s[3 * i + 2]) as u32,
        }
    }

    pub fn to_frame(&self) -> Frame {
        let pixels = match self.pixels {
            PixelSlice::Gray8(s) => Pixels::Gray8(s.to_vec()),
            PixelSlice::Gray16(s) => Pixels::Gray16(s.to_vec()),
            PixelSlice::Rgb8(s) => Pixels::Rgb8(s.to_vec()),
        };
        Frame {
            width: self.width,
            height: self.height,
            pixels,
        }
    }
}

impl<'a> From<&'a Frame> for FrameView<'a> {
    fn from(f: &'a Frame) -> Self {
        f.view()
    }
}
