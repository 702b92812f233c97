//! The WGSL sources as the device compiles them: each shader is specialised
//! in one way only, by `const` declarations for one sweep prepended as text
//! (WGSL cannot size a private array by a pipeline override), followed by
//! `shaders/common.wgsl` (the structs and constants every shader shares) and
//! the shader itself. The unit tests check the WGSL structs' layout (naga's
//! layouter) and constants against the Rust types, and validate every shader
//! as the host specialises it.

use std::fmt::Write;

use super::layout::bytes_per_pixel_code;
use crate::stack::SweepParams;

/// The structs and constants every shader shares.
const COMMON: &str = include_str!("../../shaders/common.wgsl");
pub(super) const IQM: &str = include_str!("../../shaders/iqm.wgsl");
pub(super) const SELECT: &str = include_str!("../../shaders/select.wgsl");
pub(super) const FINALIZE: &str = include_str!("../../shaders/finalize.wgsl");
pub(super) const MEASURE: &str = include_str!("../../shaders/measure.wgsl");
pub(super) const WARP: &str = include_str!("../../shaders/warp.wgsl");

/// The value of a specialisation constant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Value {
    U32(u32),
    Bool(bool),
}

/// `shader` specialised by `constants`: their `const` declarations, then
/// [`COMMON`], then the shader.
pub(super) fn source(shader: &str, constants: &[(&str, Value)]) -> String {
    let mut src = String::with_capacity(COMMON.len() + shader.len() + 64 * constants.len());
    for (name, v) in constants {
        let _ = match v {
            Value::U32(v) => writeln!(src, "const {name}: u32 = {v}u;"),
            Value::Bool(v) => writeln!(src, "const {name}: bool = {v};"),
        };
    }
    src.push_str(COMMON);
    src.push_str(shader);
    src
}

/// `iqm.wgsl`'s constants: r, a, the format, NARROW and its window arrays
/// sized for these radii (arrays sized for the largest radii make lavapipe
/// compile the kernel ~4x slower).
pub(super) fn iqm_constants(p: &SweepParams, narrow: bool) -> Vec<(&'static str, Value)> {
    let (r, a) = (p.dispersion_radius as i32, p.area_radius as i32);
    let bpp = bytes_per_pixel_code(p.format) as i32;
    let (kmin, kmax) = ((-bpp * (a + r)) >> 2, (bpp * (4 + a + r) - 1) >> 2);
    let sizes = [
        ("MAX_WR", 2 * r + 1),
        ("MAX_WC", 4 + 2 * (a + r)),
        ("MAX_DC", 4 + 2 * a),
        ("MAX_WORDS", kmax - kmin + 1),
        ("MAX_RING", 2 * a + 1),
    ];
    let mut c = vec![
        ("R", Value::U32(p.dispersion_radius)),
        ("A", Value::U32(p.area_radius)),
        ("FORMAT", Value::U32(p.format)),
        ("NARROW", Value::Bool(narrow)),
    ];
    c.extend(sizes.map(|(name, v)| (name, Value::U32(v as u32))));
    c
}

/// `measure.wgsl`'s constants: the measure, a, the format and NARROW.
pub(super) fn measure_constants(p: &SweepParams, narrow: bool) -> Vec<(&'static str, Value)> {
    vec![
        ("MEASURE", Value::U32(p.measure)),
        ("A", Value::U32(p.area_radius)),
        ("FORMAT", Value::U32(p.format)),
        ("NARROW", Value::Bool(narrow)),
    ]
}

/// `select.wgsl`'s constants: NARROW.
pub(super) fn select_constants(narrow: bool) -> Vec<(&'static str, Value)> {
    vec![("NARROW", Value::Bool(narrow))]
}

#[cfg(test)]
mod tests {
    use std::mem::{offset_of, size_of};

    use super::*;
    use crate::align::warp::WarpParams;
    use crate::focus::{FocusMeasure, FocusParams};
    use crate::frame::PixelFormat;
    use crate::gpu::layout::*;
    use crate::stack::StackConfig;

    fn parse(src: &str) -> naga::Module {
        naga::front::wgsl::parse_str(src).unwrap_or_else(|e| panic!("{}", e.emit_to_string(src)))
    }

    fn validate(src: &str) -> naga::Module {
        let module = parse(src);
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::empty(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{}", e.emit_to_string(src)));
        module
    }

    /// Every struct of `common.wgsl` against its Rust `Pod` type: the WGSL
    /// members (name, offset from naga's layouter) and size.
    fn check_layouts(module: &naga::Module) {
        let mut layouter = naga::proc::Layouter::default();
        layouter.update(module.to_ctx()).unwrap();
        // (struct, size, [(member, offset)]) of a Rust type.
        type Layout = (&'static str, usize, Vec<(&'static str, usize)>);
        macro_rules! layout {
            ($t:ident: $($f:ident),*) => {
                (stringify!($t), size_of::<$t>(), vec![$((stringify!($f), offset_of!($t, $f))),*])
            };
        }
        let mut batch: Layout = layout!(BatchParams: count, _pad, frames);
        // `_pad: [u32; 3]` is three members in WGSL: a uniform array's stride is 16.
        let pad = offset_of!(BatchParams, _pad);
        batch.2.splice(
            1..2,
            [("_pad0", pad), ("_pad1", pad + 4), ("_pad2", pad + 8)],
        );
        let expected: [Layout; 6] = [
            layout!(SweepParams: width, height, planes, format, dispersion_radius,
                area_radius, plane_um, measure),
            layout!(BandParams: y0, rows, py0, seg_rows, stride, row_words, slot_words, iqm_words),
            layout!(PushParams: plane, inv_plane, neighbour, slot),
            batch,
            layout!(WarpParams: width, height, src_width, src_height),
            layout!(WarpBand: y0, rows, row_words, format),
        ];
        let mut seen = 0;
        for (handle, ty) in module.types.iter() {
            let naga::TypeInner::Struct { members, .. } = &ty.inner else {
                continue;
            };
            let name = ty.name.as_deref().unwrap_or_default();
            let (_, size, fields) = expected
                .iter()
                .find(|(n, _, _)| *n == name)
                .unwrap_or_else(|| panic!("WGSL struct {name} has no Rust twin in this test"));
            let got: Vec<(&str, usize)> = members
                .iter()
                .map(|m| (m.name.as_deref().unwrap_or_default(), m.offset as usize))
                .collect();
            assert_eq!(&got, fields, "{name}: WGSL members (name, offset) vs Rust");
            assert_eq!(layouter[handle].size as usize, *size, "{name}: size");
            seen += 1;
        }
        assert_eq!(seen, expected.len(), "every Rust struct has its WGSL twin");
        // The batch's frames: PushParams × BATCH, packed.
        let frames = module
            .types
            .iter()
            .find_map(|(_, t)| match &t.inner {
                naga::TypeInner::Array {
                    base,
                    size: naga::ArraySize::Constant(n),
                    stride,
                } if module.types[*base].name.as_deref() == Some("PushParams") => {
                    Some((n.get() as usize, *stride as usize))
                }
                _ => None,
            })
            .expect("BatchParams.frames");
        assert_eq!(frames, (BATCH, size_of::<PushParams>()));
    }

    #[test]
    fn wgsl_structs_match_the_rust_layouts() {
        check_layouts(&parse(COMMON));
        // And as every shader sees them.
        let p = StackConfig::new(9, 9, PixelFormat::Gray8, 3).sweep_params();
        for (src, c) in [
            (IQM, iqm_constants(&p, false)),
            (MEASURE, measure_constants(&p, false)),
            (SELECT, select_constants(false)),
            (FINALIZE, vec![]),
            (WARP, vec![]),
        ] {
            check_layouts(&validate(&source(src, &c)));
        }
    }

    #[test]
    fn wgsl_constants_match_the_host() {
        let module = parse(COMMON);
        let u32_of = |name: &str| {
            let c = module
                .constants
                .iter()
                .find(|(_, c)| c.name.as_deref() == Some(name))
                .unwrap_or_else(|| panic!("const {name} in common.wgsl"))
                .1;
            match module.global_expressions[c.init] {
                naga::Expression::Literal(naga::Literal::U32(v)) => v,
                ref e => panic!("{name}: {e:?}"),
            }
        };
        assert_eq!(u32_of("BATCH") as usize, BATCH);
        assert_eq!(u32_of("UNKNOWN"), crate::stack::UNKNOWN);
        assert_eq!(u32_of("NO_SLOT"), NO_SLOT);
        for (name, v) in [
            ("F_BEST_IQM", F_BEST_IQM),
            ("F_BEST_INV", F_BEST_INV),
            ("F_SUM_LO", F_SUM_LO),
            ("F_SUM_HI", F_SUM_HI),
            ("F_AIF", F_AIF),
            ("F_LEFT", F_LEFT),
            ("F_RIGHT", F_RIGHT),
            ("F_PREV", F_PREV),
            ("O_META", O_META),
            ("O_PEAK", O_PEAK),
            ("O_DEPTH", O_DEPTH),
            ("O_CONF", O_CONF),
            ("O_AIF", O_AIF),
            ("MLAP", FocusMeasure::Mlap.code()),
            ("TENENGRAD", FocusMeasure::Tenengrad.code()),
            ("VARIANCE", FocusMeasure::Variance.code()),
        ] {
            assert_eq!(u32_of(name), v, "{name}");
        }
    }

    #[test]
    fn every_shader_validates_as_the_host_specialises_it() {
        let formats = [PixelFormat::Gray8, PixelFormat::Gray16, PixelFormat::Rgb8];
        for (r, a) in [(1, 2), (1, 0), (2, 4), (8, 16)] {
            for format in formats {
                for narrow in [false, true] {
                    let focus = FocusParams {
                        dispersion_radius: r,
                        area_radius: a,
                    };
                    let config = StackConfig::new(9, 9, format, 3).with_focus(focus);
                    let p = config.sweep_params();
                    let module = validate(&source(IQM, &iqm_constants(&p, narrow)));
                    assert!(module.entry_points.iter().any(|e| e.name == "main"));
                    for m in [
                        FocusMeasure::Mlap,
                        FocusMeasure::Tenengrad,
                        FocusMeasure::Variance,
                    ] {
                        let p = config.with_measure(m).sweep_params();
                        let module = validate(&source(MEASURE, &measure_constants(&p, narrow)));
                        for entry in ["point", "main"] {
                            assert!(module.entry_points.iter().any(|e| e.name == entry));
                        }
                    }
                    validate(&source(SELECT, &select_constants(narrow)));
                }
            }
        }
        validate(&source(FINALIZE, &[]));
        validate(&source(WARP, &[]));
    }

    #[test]
    fn every_shader_file_is_tested() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
        let mut files: Vec<String> = std::fs::read_dir(&dir)
            .expect("shaders/ exists")
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".wgsl"))
            .collect();
        files.sort();
        // A new shader goes here, in `source`'s callers and in the tests above.
        let known =
            ["common", "finalize", "iqm", "measure", "select", "warp"].map(|n| format!("{n}.wgsl"));
        assert_eq!(files, known);
    }

    #[test]
    fn iqm_arrays_are_sized_for_the_radii() {
        // The paper's 3×3 / 5×5 window (the default is wider).
        let p = StackConfig::new(9, 9, PixelFormat::Gray8, 3)
            .with_focus(FocusParams::PAPER)
            .sweep_params();
        let src = source(IQM, &iqm_constants(&p, false));
        for line in [
            "const R: u32 = 1u;",
            "const A: u32 = 2u;",
            "const FORMAT: u32 = 0u;",
            "const NARROW: bool = false;",
            "const MAX_WR: u32 = 3u;",
            "const MAX_WC: u32 = 10u;",
            "const MAX_DC: u32 = 8u;",
            "const MAX_WORDS: u32 = 3u;",
            "const MAX_RING: u32 = 5u;",
        ] {
            assert!(src.lines().any(|l| l == line), "{line}");
        }
    }
}
