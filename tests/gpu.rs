//! The GPU path against the CPU path: integers (index, HEIGHT, peak, AIF) bit
//! for bit, `depth_um` and `confidence` within the tolerances of
//! `allfocus::verify::tolerance` (docs/design.md), through `verify`'s comparer. One shared GpuContext per test binary; with
//! no adapter every test prints a SKIP line and passes, unless
//! `ALLFOCUS_REQUIRE_GPU=1` makes a missing adapter fail.

use std::sync::{Arc, OnceLock};

use allfocus::align::warp::{warp, Tables, WarpParams};
use allfocus::align::Transform;
use allfocus::focus::FocusMeasure;
use allfocus::gpu::{GpuContext, GpuOptions, GpuStacker, Warper};
use allfocus::verify::compare_stacks;
use allfocus::{Backend, FocusParams, Frame, PixelFormat, StackConfig, StackResult, Stacker};
use proptest::prelude::*;

mod common;
use common::{Draw, Rng};

fn ctx() -> Option<Arc<GpuContext>> {
    static CTX: OnceLock<Result<Arc<GpuContext>, String>> = OnceLock::new();
    let ctx = CTX.get_or_init(|| GpuContext::new().map(Arc::new).map_err(|e| e.to_string()));
    match ctx {
        Ok(c) => Some(c.clone()),
        Err(e) if std::env::var("ALLFOCUS_REQUIRE_GPU").is_ok_and(|v| v == "1") => {
            panic!("ALLFOCUS_REQUIRE_GPU=1 but no GPU adapter: {e}")
        }
        Err(e) => {
            println!("SKIP: no GPU adapter (set ALLFOCUS_REQUIRE_GPU=1 to fail instead): {e}");
            None
        }
    }
}

/// Random frames with flat patches (ties everywhere) and few grey levels
/// (frequent equal IQMs across planes), or full-range noise.
fn frames(w: u32, h: u32, format: PixelFormat, n: usize, seed: u64, levels: u32) -> Vec<Frame> {
    let mut rng = Rng::new(seed);
    let len = (w * h) as usize * format.channels();
    let max = format.max_value();
    (0..n)
        .map(|_| {
            let flat = rng.next_u32().is_multiple_of(3);
            let step = (max / levels.max(1)).max(1);
            let v: Vec<u32> = (0..len)
                .map(|i| {
                    let x = (i / format.channels()) as u32 % w;
                    if flat && x < w / 2 {
                        step
                    } else {
                        (rng.next_u32() % (levels + 1)) * step
                    }
                })
                .collect();
            match format {
                PixelFormat::Gray8 => Frame::gray8(w, h, v.iter().map(|&x| x as u8).collect()),
                PixelFormat::Rgb8 => Frame::rgb8(w, h, v.iter().map(|&x| x as u8).collect()),
                PixelFormat::Gray16 => Frame::gray16(w, h, v.iter().map(|&x| x as u16).collect()),
            }
            .unwrap()
        })
        .collect()
}

fn sweep(s: &mut Stacker, frames: &[Frame], order: &[usize]) -> StackResult {
    for &k in order {
        s.push(&frames[k], k).unwrap();
    }
    s.finish().unwrap()
}

/// Integers exactly, `depth_um` and `confidence` within the library's
/// tolerances (`allfocus::verify::tolerance`, docs/design.md): the comparer
/// of `allfocus verify`. The error names the first differing pixels.
fn compare(
    gpu: &StackResult,
    cpu: &StackResult,
    config: &StackConfig,
    frames: &[Frame],
) -> Result<(), String> {
    let diffs = compare_stacks(cpu, gpu, config, frames);
    if diffs.is_empty() {
        return Ok(());
    }
    let lines: Vec<String> = diffs.iter().map(|d| format!("  {}", d.mismatch)).collect();
    Err(format!(
        "GPU != CPU ({}x{}):\n{}",
        cpu.width,
        cpu.height,
        lines.join("\n")
    ))
}

fn check(
    ctx: &Arc<GpuContext>,
    config: StackConfig,
    frames: &[Frame],
    order: &[usize],
    options: GpuOptions,
) -> Result<(), String> {
    let mut gpu = Stacker::with_gpu(config, ctx.clone(), options).map_err(|e| e.to_string())?;
    let mut cpu = Stacker::new(config, Backend::Cpu).unwrap();
    let g = sweep(&mut gpu, frames, order);
    let c = sweep(&mut cpu, frames, order);
    compare(&g, &c, &config, frames)
}

fn orders(n: usize, seed: u64) -> [Vec<usize>; 3] {
    let up: Vec<usize> = (0..n).collect();
    let down: Vec<usize> = (0..n).rev().collect();
    let mut shuffled = up.clone();
    let mut rng = Rng::new(seed);
    for i in (1..n).rev() {
        shuffled.swap(i, rng.next_u32() as usize % (i + 1));
    }
    [up, down, shuffled]
}

fn format_of(i: u8) -> PixelFormat {
    [PixelFormat::Gray8, PixelFormat::Gray16, PixelFormat::Rgb8][i as usize % 3]
}

/// The measure drawn, or MLAP where it would overflow 32 bits for the format
/// (tenengrad and variance refuse 16-bit input with a > 0).
fn measure_of(i: u8, focus: &FocusParams, format: PixelFormat) -> FocusMeasure {
    let m = FocusMeasure::ALL[i as usize % 4];
    if m.validate(focus, format).is_ok() {
        m
    } else {
        FocusMeasure::Mlap
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]

    /// Random stacks: sizes 1×1 to 200×150, N up to 64, all formats, all four
    /// measures (16-bit only with those that fit 32 bits), radii including
    /// a = 0 and the wide lanes, in all three push orders.
    #[test]
    fn gpu_equals_cpu(
        w in 1u32..=200,
        h in 1u32..=150,
        fmt in 0u8..3,
        meas in 0u8..4,
        n in 1usize..=64,
        r in 1u32..=2,
        a in 0u32..=4,
        levels in prop::sample::select(vec![1u32, 3, 255]),
        seed in any::<u64>(),
    ) {
        let Some(ctx) = ctx() else { return Ok(()) };
        // Keep lavapipe's work per case modest.
        let n = n.min((400_000 / (w * h) as usize).max(1));
        let format = format_of(fmt);
        let focus = FocusParams { dispersion_radius: r, area_radius: a };
        let measure = measure_of(meas, &focus, format);
        let config = StackConfig::new(w, h, format, n)
            .with_focus(focus)
            .with_measure(measure)
            .with_swing(37.5);
        prop_assume!(config.validate().is_ok());
        let fr = frames(w, h, format, n, seed, levels);
        for order in orders(n, seed) {
            if let Err(e) = check(&ctx, config, &fr, &order, GpuOptions::default()) {
                prop_assert!(false, "{format:?} {measure:?} r={r} a={a} N={n} order {:?}..: {e}", &order[..order.len().min(4)]);
            }
        }
    }
}

#[test]
fn fixed_cases_cover_every_format_and_lane() {
    let Some(ctx) = ctx() else { return };
    let cases = [
        (1, 1, PixelFormat::Gray8, 1, 2, 1),
        (1, 1, PixelFormat::Rgb8, 1, 0, 3),
        (7, 3, PixelFormat::Gray16, 1, 2, 5),
        (37, 23, PixelFormat::Gray8, 2, 4, 9),
        (64, 48, PixelFormat::Gray8, 1, 2, 30),
        (33, 17, PixelFormat::Rgb8, 2, 4, 17),
        (50, 40, PixelFormat::Gray16, 3, 3, 12),
        (3, 60, PixelFormat::Rgb8, 1, 1, 64),
    ];
    for (i, &(w, h, format, r, a, n)) in cases.iter().enumerate() {
        let focus = FocusParams {
            dispersion_radius: r,
            area_radius: a,
        };
        let config = StackConfig::new(w, h, format, n).with_focus(focus);
        for levels in [1, 2, 255] {
            let fr = frames(w, h, format, n, i as u64 * 31 + levels as u64, levels);
            for order in orders(n, i as u64) {
                check(&ctx, config, &fr, &order, GpuOptions::default())
                    .unwrap_or_else(|e| panic!("case {i} levels {levels}: {e}"));
            }
        }
    }
}

/// Every measure on every format it accepts, narrow and wide focus slots.
#[test]
fn fixed_cases_cover_every_measure() {
    let Some(ctx) = ctx() else { return };
    let cases = [
        (1, 1, PixelFormat::Gray8, 1, 2, 2),
        (5, 3, PixelFormat::Rgb8, 1, 0, 3),
        (37, 23, PixelFormat::Gray8, 2, 3, 9),
        (33, 17, PixelFormat::Rgb8, 3, 1, 17),
        (50, 40, PixelFormat::Gray16, 2, 2, 12),
        (9, 20, PixelFormat::Gray16, 1, 0, 5),
    ];
    let mut run = 0;
    for (i, &(w, h, format, r, a, n)) in cases.iter().enumerate() {
        let focus = FocusParams {
            dispersion_radius: r,
            area_radius: a,
        };
        for measure in FocusMeasure::ALL {
            let config = StackConfig::new(w, h, format, n)
                .with_focus(focus)
                .with_measure(measure);
            if config.validate().is_err() {
                assert_eq!(format, PixelFormat::Gray16, "{measure:?} case {i}");
                continue;
            }
            for levels in [1, 255] {
                let fr = frames(w, h, format, n, i as u64 * 17 + levels as u64, levels);
                for order in orders(n, i as u64) {
                    check(&ctx, config, &fr, &order, GpuOptions::default())
                        .unwrap_or_else(|e| panic!("case {i} {measure:?} levels {levels}: {e}"));
                }
            }
            run += 1;
        }
    }
    assert!(run >= 20, "{run} cases ran");
}

#[test]
fn banded_path_equals_unbanded() {
    let Some(ctx) = ctx() else { return };
    for (w, h, format, r, a, measure) in [
        (45, 70, PixelFormat::Gray8, 1, 2, FocusMeasure::Iqm),
        (30, 41, PixelFormat::Rgb8, 2, 4, FocusMeasure::Iqm),
        (21, 33, PixelFormat::Gray16, 1, 0, FocusMeasure::Iqm),
        (40, 60, PixelFormat::Gray8, 3, 3, FocusMeasure::Mlap),
        (33, 50, PixelFormat::Rgb8, 1, 2, FocusMeasure::Tenengrad),
        (28, 64, PixelFormat::Gray8, 1, 4, FocusMeasure::Variance),
        (21, 45, PixelFormat::Gray16, 2, 1, FocusMeasure::Mlap),
    ] {
        let focus = FocusParams {
            dispersion_radius: r,
            area_radius: a,
        };
        let config = StackConfig::new(w, h, format, 11)
            .with_focus(focus)
            .with_measure(measure);
        let fr = frames(w, h, format, 11, w as u64, 4);
        let order: Vec<usize> = (0..11).collect();
        let mut whole = Stacker::with_gpu(config, ctx.clone(), GpuOptions::default()).unwrap();
        let want = sweep(&mut whole, &fr, &order);
        // A binding this small holds a few rows: several bands, each with a halo.
        let tiny = GpuOptions {
            max_binding_bytes: Some(24 * 1024),
        };
        let bands = GpuStacker::new(ctx.clone(), &config, tiny)
            .unwrap()
            .band_count();
        assert!(bands >= 3, "{format:?} {measure:?} {w}x{h}: {bands} bands");
        let mut banded = Stacker::with_gpu(config, ctx.clone(), tiny).unwrap();
        let got = sweep(&mut banded, &fr, &order);
        assert_eq!(got, want, "{format:?} {measure:?} {w}x{h}");
        check(&ctx, config, &fr, &order, tiny).unwrap();
    }
    // One row that cannot fit is a DeviceLimit error, not a panic.
    let config = StackConfig::new(4000, 4, PixelFormat::Gray8, 3);
    let err = Stacker::with_gpu(
        config,
        ctx,
        GpuOptions {
            max_binding_bytes: Some(1024),
        },
    )
    .err()
    .expect("a 1 KiB binding cannot hold a 4000-pixel row");
    assert!(matches!(err, allfocus::Error::DeviceLimit { .. }), "{err}");
}

#[test]
fn consecutive_sweeps_equal_fresh_stackers() {
    let Some(ctx) = ctx() else { return };
    let config = StackConfig::new(61, 29, PixelFormat::Gray8, 20);
    let a = frames(61, 29, PixelFormat::Gray8, 20, 5, 7);
    let b = frames(61, 29, PixelFormat::Gray8, 20, 6, 255);
    let [up, down, shuffled] = orders(20, 3);
    let mut reused = Stacker::with_gpu(config, ctx.clone(), GpuOptions::default()).unwrap();
    for (fr, order) in [(&a, &up), (&b, &down), (&a, &shuffled), (&b, &up)] {
        let got = sweep(&mut reused, fr, order);
        let mut fresh = Stacker::with_gpu(config, ctx.clone(), GpuOptions::default()).unwrap();
        assert_eq!(got, sweep(&mut fresh, fr, order));
    }
    // A partial sweep: planes never pushed do not compete.
    let got = sweep(&mut reused, &a, &[3, 4, 5, 9]);
    let mut cpu = Stacker::new(config, Backend::Cpu).unwrap();
    compare(&got, &sweep(&mut cpu, &a, &[3, 4, 5, 9]), &config, &a).unwrap();
}

#[test]
fn context_from_a_callers_device() {
    if ctx().is_none() {
        return;
    }
    // Open a second device the way an application would, and hand it in.
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
    let instance = wgpu::Instance::new(desc);
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        force_fallback_adapter: false,
        ..Default::default()
    }))
    .expect("an adapter exists, GpuContext::new found one");
    let (device, queue) =
        pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor::default())).unwrap();
    let ctx = Arc::new(GpuContext::from_device(device, queue, adapter.get_info()));
    assert_eq!(ctx.limits, ctx.device.limits());
    let config = StackConfig::new(40, 30, PixelFormat::Rgb8, 6);
    let fr = frames(40, 30, PixelFormat::Rgb8, 6, 9, 255);
    check(
        &ctx,
        config,
        &fr,
        &[0, 1, 2, 3, 4, 5],
        GpuOptions::default(),
    )
    .unwrap();
}

#[test]
fn adapters_are_listed_and_auto_prefers_hardware() {
    let Some(ctx) = ctx() else { return };
    let list = allfocus::gpu::list_adapters();
    assert!(!list.is_empty());
    assert!(list.iter().all(|a| a.backend != "Gl"));
    match allfocus::gpu::auto_adapter() {
        allfocus::gpu::AutoPick::Hardware(h) => assert!(!h.is_software()),
        allfocus::gpu::AutoPick::Cpu(reason) => {
            assert!(ctx.is_software(), "{reason}");
            if allfocus::gpu::gpu_device_nodes().is_empty() && cfg!(target_os = "linux") {
                // No device a hardware GPU could be reached through: decided
                // without probing the adapters.
                assert!(reason.contains("no GPU device node"), "{reason}");
            } else {
                assert!(reason.contains(&ctx.info.name), "{reason}");
            }
        }
    }
}

/// The warps the GPU warp tests run: identity, pure shifts (whole and
/// fractional), a similarity of scale 1.03 and 1°, a rotation about the
/// centre with a shrink, shifts that take part of the frame and all of it
/// out of view, and an affine map with shear.
fn warp_transforms() -> Vec<(&'static str, Transform)> {
    vec![
        ("identity", Transform::IDENTITY),
        ("shift 3,-2", Transform::translation(3.0, -2.0)),
        ("shift 2.37,-1.61", Transform::translation(2.37, -1.61)),
        (
            "similarity 1.03 1°",
            Transform::similarity(1.03, 1f64.to_radians(), -0.8, 1.3),
        ),
        (
            "similarity 0.97 -2°",
            Transform::similarity(0.97, -2f64.to_radians(), 9.5, -6.25),
        ),
        ("partly out of view", Transform::translation(-30.0, 12.0)),
        ("out of view", Transform::translation(100.5, -80.25)),
        (
            "affine",
            Transform {
                m: [[1.02, 0.05, -1.7], [-0.03, 0.96, 2.2]],
            },
        ),
    ]
}

fn warp_tables(m: &Transform, src: (u32, u32), out: (u32, u32)) -> Tables {
    let params = WarpParams {
        width: out.0,
        height: out.1,
        src_width: src.0,
        src_height: src.1,
    };
    Tables::new(m, params).unwrap()
}

/// `warp.wgsl` through [`Warper`] equals the CPU warp bit for bit, in every
/// format, at odd sizes (37×23 → 41×29 and others, rows not whole words).
#[test]
fn warp_gpu_equals_cpu_bit_for_bit() {
    let Some(ctx) = ctx() else { return };
    let warper = Warper::new(ctx).unwrap();
    let mut checked = 0;
    for format in [PixelFormat::Gray8, PixelFormat::Gray16, PixelFormat::Rgb8] {
        for (src, out) in [
            ((37, 23), (41, 29)),
            ((41, 29), (37, 23)),
            ((1, 1), (3, 2)),
            ((64, 16), (64, 16)),
        ] {
            let f = &frames(src.0, src.1, format, 1, checked, format.max_value())[0];
            for (name, m) in warp_transforms() {
                let want = warp(f, &m, out.0, out.1).unwrap();
                let got = warper.warp(f, &warp_tables(&m, src, out)).unwrap();
                assert_eq!(got, want, "{format:?} {src:?} -> {out:?} {name}");
                checked += 1;
            }
        }
    }
    // A frame that is not the tables' source is an error.
    let f = &frames(8, 8, PixelFormat::Gray8, 1, 1, 255)[0];
    let t = warp_tables(&Transform::IDENTITY, (9, 8), (8, 8));
    assert!(warper.warp(f, &t).is_err());
}

/// `Stacker::push_warped` on the GPU (the warp writes each band's frame
/// slot, the selection skips what the frame does not cover) equals the GPU
/// fed the CPU warp's frames with their covers (`push_prewarped`) exactly,
/// and the CPU backend's `push_warped` within [`compare`]'s tolerance
/// (integers exactly), banded or not.
#[test]
fn warped_pushes_gpu_equal_cpu() {
    let Some(ctx) = ctx() else { return };
    let n = 8;
    for (format, measure) in [
        (PixelFormat::Gray8, FocusMeasure::Iqm),
        (PixelFormat::Gray16, FocusMeasure::Mlap),
        (PixelFormat::Rgb8, FocusMeasure::Tenengrad),
    ] {
        let (src, out) = ((37, 53), (41, 61));
        let config = StackConfig::new(out.0, out.1, format, n).with_measure(measure);
        let fr = frames(src.0, src.1, format, n, 17, 7);
        let ms = warp_transforms();
        let tables: Vec<Tables> = (0..n)
            .map(|k| warp_tables(&ms[k % ms.len()].1, src, out))
            .collect();
        let warped: Vec<Frame> = (0..n)
            .map(|k| warp(&fr[k], &ms[k % ms.len()].1, out.0, out.1).unwrap())
            .collect();
        let tiny = GpuOptions {
            max_binding_bytes: Some(24 * 1024),
        };
        for options in [GpuOptions::default(), tiny] {
            let mut gpu = Stacker::with_gpu(config, ctx.clone(), options).unwrap();
            let mut cpu = Stacker::new(config, Backend::Cpu).unwrap();
            for k in 0..n {
                gpu.push_warped(&fr[k], k, &tables[k]).unwrap();
                cpu.push_warped(&fr[k], k, &tables[k]).unwrap();
            }
            let (g, c) = (gpu.finish().unwrap(), cpu.finish().unwrap());
            let mut pre = Stacker::with_gpu(config, ctx.clone(), options).unwrap();
            for k in 0..n {
                pre.push_prewarped(&warped[k], k, &tables[k]).unwrap();
            }
            assert_eq!(
                g,
                pre.finish().unwrap(),
                "{format:?} {measure:?} {options:?}"
            );
            compare(&g, &c, &config, &warped).unwrap();
            // The uncovered pixels changed the selection; a plain sweep
            // after the covered one (the slots' covers reset) is the plain
            // sweep.
            let order: Vec<usize> = (0..n).collect();
            let plain = sweep(&mut gpu, &warped, &order);
            assert_ne!(
                plain.index, g.index,
                "{format:?}: the cover changed nothing"
            );
            let mut fresh = Stacker::with_gpu(config, ctx.clone(), options).unwrap();
            assert_eq!(plain, sweep(&mut fresh, &warped, &order), "{format:?}");
        }
        let bands = GpuStacker::new(ctx.clone(), &config, tiny)
            .unwrap()
            .band_count();
        assert!(bands >= 2, "{format:?}: {bands} bands");
        // Tables of another output size, or a frame not theirs, are errors.
        let mut gpu = Stacker::with_gpu(config, ctx.clone(), GpuOptions::default()).unwrap();
        let t = warp_tables(&Transform::IDENTITY, src, (out.0 - 1, out.1));
        assert!(gpu.push_warped(&fr[0], 0, &t).is_err());
        assert!(gpu.push_warped(&warped[0], 0, &tables[0]).is_err());
        assert_eq!(gpu.planes_pushed(), 0);
    }
}
