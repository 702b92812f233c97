//! The camera: exposure, gain, shot and read noise, quantisation to 8, 12 or
//! 16 bits (12-bit values are stored in the low bits of Gray16).
//!
//! The optical image arrives as a relative intensity (1 = the unobstructed
//! illumination at the field centre). Electrons: `e = I·exposure·full_well`.
//! Shot noise is Poisson, approximated by a Gaussian of variance `e`; read
//! noise is Gaussian with `read_noise_e` RMS; both are drawn as one Gaussian of
//! variance `e + read²`. The well saturates at `full_well_e`. Output:
//! `DN = round(e / full_well · (2^bits − 1) · gain + offset_dn)`, clamped.

use super::rng::Rng;
use crate::error::{Error, Result};
use crate::frame::Frame;

/// Sensor parameters; defaults resemble a high-speed CMOS camera.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Camera {
    /// Electrons at saturation.
    pub full_well_e: f64,
    /// Fraction of the full well the bare background reaches (exposure time
    /// × light level).
    pub exposure: f64,
    /// Digital gain on top of the full-scale mapping.
    pub gain: f64,
    /// Read noise, electrons RMS.
    pub read_noise_e: f64,
    /// Black level, DN.
    pub offset_dn: f64,
}

impl Default for Camera {
    fn default() -> Self {
        Camera {
            full_well_e: 16_000.0,
            exposure: 0.6,
            gain: 1.0,
            read_noise_e: 20.0,
            offset_dn: 0.0,
        }
    }
}

impl Camera {
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str, v: f64| {
            Err(Error::InvalidParameter(format!(
                "camera: {what} = {v} is out of range"
            )))
        };
        if !(self.full_well_e.is_finite() && self.full_well_e >= 1.0 && self.full_well_e <= 1e9) {
            return bad("full_well_e", self.full_well_e);
        }
        if !(self.exposure.is_finite() && self.exposure > 0.0 && self.exposure <= 100.0) {
            return bad("exposure", self.exposure);
        }
        if !(self.gain.is_finite() && self.gain > 0.0 && self.gain <= 1000.0) {
            return bad("gain", self.gain);
        }
        if !(self.read_noise_e.is_finite()
            && self.read_noise_e >= 0.0
            && self.read_noise_e <= self.full_well_e)
        {
            return bad("read_noise_e", self.read_noise_e);
        }
        if !(self.offset_dn.is_finite() && self.offset_dn.abs() <= 65_535.0) {
            return bad("offset_dn", self.offset_dn);
        }
        Ok(())
    }

    /// Digitises a relative-intensity image; `noise` is the frame's own
    /// random stream, `None` for a noise-free image.
    pub fn expose(
        &self,
        intensity: &[f32],
        width: u32,
        height: u32,
        bit_depth: u8,
        mut noise: Option<&mut Rng>,
    ) -> Result<Frame> {
        let max_dn = ((1u32 << bit_depth) - 1) as f64;
        let fw = self.full_well_e;
        let scale = max_dn * self.gain / fw;
        let read2 = self.read_noise_e * self.read_noise_e;
        let mut dn = |i: f32| -> f64 {
            let mut e = i.max(0.0) as f64 * self.exposure * fw;
            if let Some(rng) = noise.as_deref_mut() {
                e += (e + read2).sqrt() * rng.gauss() as f64;
            }
            (e.clamp(0.0, fw) * scale + self.offset_dn)
                .round()
                .clamp(0.0, max_dn)
        };
        if bit_depth == 8 {
            Frame::gray8(
                width,
                height,
                intensity.iter().map(|&i| dn(i) as u8).collect(),
            )
        } else {
            Frame::gray16(
                width,
                height,
                intensity.iter().map(|&i| dn(i) as u16).collect(),
            )
        }
    }
}
