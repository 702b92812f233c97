//! Microscopy metadata of TIFF z-stacks: the plane step and the pixel size
//! of an ImageJ hyperstack (`spacing`, `unit` and the X resolution) or an
//! OME-TIFF (`PhysicalSizeZ`/`PhysicalSizeX` with their units), in µm.

use std::path::Path;

use tiff::tags::Tag;

use super::decode::{file_is_tiff, open_tiff};
use crate::error::Result;

/// What a z-stack's file says about its geometry (µm); `None` where it is
/// silent.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct StackMetadata {
    /// The focal step between planes.
    pub plane_um: Option<f64>,
    /// The pixel size in the object plane.
    pub um_per_px: Option<f64>,
}

/// µm per `unit` (nm, µm / um / micron, mm, cm, m); `None` for others.
pub fn unit_um(unit: &str) -> Option<f64> {
    match unit.trim().to_ascii_lowercase().as_str() {
        "nm" | "nanometer" | "nanometre" => Some(1e-3),
        "um" | "µm" | "μm" | "micron" | "microns" | "micrometer" | "micrometre" => Some(1.0),
        "\\u00b5m" => Some(1.0),
        "mm" | "millimeter" | "millimetre" => Some(1e3),
        "cm" => Some(1e4),
        "m" => Some(1e6),
        _ => None,
    }
}

/// The value of `key="…"` in an XML start tag.
fn xml_attr<'a>(tag: &'a str, key: &str) -> Option<&'a str> {
    let pat = format!("{key}=\"");
    let mut from = 0;
    while let Some(i) = tag[from..].find(&pat) {
        let start = from + i;
        // A whole attribute name, not the end of a longer one.
        let whole = start == 0 || !tag.as_bytes()[start - 1].is_ascii_alphanumeric();
        let v = &tag[start + pat.len()..];
        if whole {
            return v.find('"').map(|end| &v[..end]);
        }
        from = start + pat.len();
    }
    None
}

/// An OME-XML description's `Pixels` physical sizes.
pub fn parse_ome(xml: &str) -> StackMetadata {
    let Some(start) = xml.find("<Pixels ").or_else(|| xml.find(":Pixels ")) else {
        return StackMetadata::default();
    };
    let tag = &xml[start..];
    let tag = &tag[..tag.find('>').unwrap_or(tag.len())];
    let size = |axis: &str| {
        let v: f64 = xml_attr(tag, &format!("PhysicalSize{axis}"))?
            .parse()
            .ok()?;
        // OME's default unit is the micrometre.
        let unit = xml_attr(tag, &format!("PhysicalSize{axis}Unit")).unwrap_or("µm");
        let um = v * unit_um(unit)?;
        (um.is_finite() && um > 0.0).then_some(um)
    };
    StackMetadata {
        plane_um: size("Z"),
        um_per_px: size("X"),
    }
}

/// An ImageJ description's `spacing` and `unit`, with the X resolution
/// (pixels per unit) for the pixel size.
pub fn parse_imagej(desc: &str, x_resolution: Option<f64>) -> StackMetadata {
    let value = |key: &str| {
        desc.lines()
            .filter_map(|l| l.split_once('='))
            .find(|(k, _)| k.trim() == key)
            .map(|(_, v)| v.trim())
    };
    let unit = value("unit").and_then(unit_um).unwrap_or(1.0);
    let positive = |v: f64| (v.is_finite() && v > 0.0).then_some(v);
    StackMetadata {
        plane_um: value("spacing")
            .and_then(|v| v.parse::<f64>().ok())
            .and_then(|v| positive(v * unit)),
        um_per_px: value("unit")
            .and(x_resolution)
            .and_then(|r| positive(unit / r)),
    }
}

/// The metadata of a TIFF file (its first page); default (all `None`) for
/// other files and for TIFFs without ImageJ or OME descriptions.
pub fn tiff_metadata(path: impl AsRef<Path>) -> Result<StackMetadata> {
    let path = path.as_ref();
    if !file_is_tiff(path)? {
        return Ok(StackMetadata::default());
    }
    let mut dec = open_tiff(path)?;
    let Ok(desc) = dec.get_tag_ascii_string(Tag::ImageDescription) else {
        return Ok(StackMetadata::default());
    };
    if desc.contains("<OME") || desc.contains(":OME") {
        return Ok(parse_ome(&desc));
    }
    if desc.starts_with("ImageJ=") {
        let xres = match dec.find_tag(Tag::XResolution) {
            Ok(Some(tiff::decoder::ifd::Value::Rational(n, d))) if d != 0 => {
                Some(n as f64 / d as f64)
            }
            _ => None,
        };
        return Ok(parse_imagej(&desc, xres));
    }
    Ok(StackMetadata::default())
}

/// The metadata of a stack's inputs: that of its one TIFF input (a
/// multi-page z-stack), else none.
pub fn stack_metadata<P: AsRef<Path>>(inputs: &[P]) -> Result<StackMetadata> {
    match inputs {
        [one] if one.as_ref().is_file() => tiff_metadata(one),
        _ => Ok(StackMetadata::default()),
    }
}

/// SWING (µm) from the inputs' metadata: N × the plane step of one
/// multi-page TIFF z-stack that records it (ImageJ or OME), else `None`.
/// `allfocus stack`, `batch` and the Python package take it when no SWING
/// is given.
pub fn metadata_swing_um<P: AsRef<Path>>(inputs: &[P]) -> Result<Option<f32>> {
    let Some(plane_um) = stack_metadata(inputs)?.plane_um else {
        return Ok(None);
    };
    let pages = super::decode::tiff_page_count(inputs[0].as_ref())?;
    Ok(Some((plane_um * pages as f64) as f32))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ome_sizes_are_converted_to_um() {
        let xml = r#"<?xml?><OME><Image><Pixels DimensionOrder="XYZCT" PhysicalSizeX="0.2" PhysicalSizeXUnit="µm" PhysicalSizeZ="500" PhysicalSizeZUnit="nm" SizeZ="3"></Pixels></Image></OME>"#;
        let m = parse_ome(xml);
        assert_eq!(m.um_per_px, Some(0.2));
        assert!((m.plane_um.unwrap() - 0.5).abs() < 1e-12);
        let mm = parse_ome(r#"<Pixels PhysicalSizeZ="0.002" PhysicalSizeZUnit="mm">"#);
        assert!((mm.plane_um.unwrap() - 2.0).abs() < 1e-12);
        assert_eq!(parse_ome("<Pixels SizeZ=\"3\">"), StackMetadata::default());
    }

    #[test]
    fn imagej_spacing_and_resolution() {
        let d = "ImageJ=1.11a\nimages=30\nslices=30\nunit=micron\nspacing=2.5\n";
        let m = parse_imagej(d, Some(4.0));
        assert_eq!(m.plane_um, Some(2.5));
        assert_eq!(m.um_per_px, Some(0.25));
        let nm = parse_imagej("ImageJ=1\nunit=nm\nspacing=250\n", None);
        assert!((nm.plane_um.unwrap() - 0.25).abs() < 1e-12);
        assert_eq!(nm.um_per_px, None);
    }
}
