//! End-to-end tests of the `allfocus` binary: outputs, formats, error
//! handling (one `error:` line, nothing written), bench and info.
#![cfg(feature = "cli")]

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use allfocus::io::{read_image, read_tiff_f32, write_multipage_tiff, write_png};
use allfocus::{Backend, Frame, PixelFormat, Pixels, StackConfig, Stacker};
use serde_json::Value;

const W: u32 = 120;
const H: u32 = 20;
const N: usize = 5;
/// Band b (x in [12b, 12b+12)) is sharpest in frame b.
const BAND: u32 = W / N as u32;

/// A private, valid XDG_RUNTIME_DIR so that Mesa stays quiet on stderr.
fn runtime_dir() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            fs::set_permissions(dir.path(), fs::Permissions::from_mode(0o700)).unwrap();
        }
        dir
    })
    .path()
}

fn allfocus(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_allfocus"))
        .args(args)
        .env("XDG_RUNTIME_DIR", runtime_dir())
        .env_remove("RUST_LOG")
        .output()
        .unwrap()
}

/// [`allfocus`], which must succeed.
fn allfocus_ok(args: &[&str]) -> Output {
    let o = allfocus(args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

fn path_str(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn noise(x: u32, y: u32) -> i32 {
    let h = (x.wrapping_mul(73856093) ^ y.wrapping_mul(19349663)).wrapping_mul(2654435761);
    (h >> 24) as i32 - 128
}

/// Grey value of frame `k` at (x, y): the same noise everywhere, with ten
/// times the contrast in band k, so every band has one clear best frame.
fn value(k: usize, x: u32, y: u32, max: i32) -> i32 {
    let amp = if (x / BAND) as usize == k { 100 } else { 10 };
    let v = 128 + amp * noise(x, y) / 128;
    v * max / 255
}

fn frame(k: usize, format: PixelFormat) -> Frame {
    let coords = (0..H).flat_map(|y| (0..W).map(move |x| (x, y)));
    match format {
        PixelFormat::Gray8 => Frame::gray8(
            W,
            H,
            coords.map(|(x, y)| value(k, x, y, 255) as u8).collect(),
        ),
        PixelFormat::Gray16 => Frame::gray16(
            W,
            H,
            coords.map(|(x, y)| value(k, x, y, 65535) as u16).collect(),
        ),
        PixelFormat::Rgb8 => Frame::rgb8(
            W,
            H,
            coords
                .flat_map(|(x, y)| {
                    let v = value(k, x, y, 255) as u8;
                    [v, v / 2, 255 - v]
                })
                .collect(),
        ),
    }
    .unwrap()
}

/// Writes the N frames as PNG files named so that only a natural sort gets
/// them in order (s8, s9, s10, s11, s12).
fn write_frames(dir: &Path, format: PixelFormat) -> Vec<PathBuf> {
    fs::create_dir_all(dir).unwrap();
    (0..N)
        .map(|k| {
            let p = dir.join(format!("s{}.png", k + 8));
            write_png(&p, &frame(k, format)).unwrap();
            p
        })
        .collect()
}

/// Pixels at least 3 px inside band b (IQM with r = 1, a = 2 reaches 3 px).
/// Pixels whose whole focus window (r + a of the default measure, plus one
/// for the refinement's neighbours) lies inside band b.
fn interior(b: usize) -> impl Iterator<Item = usize> {
    let f = allfocus::FocusParams::default();
    let margin = f.dispersion_radius + f.area_radius + 1;
    assert!(
        2 * margin < BAND,
        "bands too narrow for the default focus window"
    );
    let x0 = b as u32 * BAND + margin;
    let x1 = (b as u32 + 1) * BAND - margin;
    (0..H).flat_map(move |y| (x0..x1).map(move |x| (y * W + x) as usize))
}

fn gray16(f: &Frame) -> &[u16] {
    match f.pixels() {
        Pixels::Gray16(v) => v,
        other => panic!("expected 16-bit grey, got {other:?}"),
    }
}

fn gray8(f: &Frame) -> &[u8] {
    match f.pixels() {
        Pixels::Gray8(v) => v,
        other => panic!("expected 8-bit grey, got {other:?}"),
    }
}

fn summary(out: &Path) -> Value {
    serde_json::from_str(&fs::read_to_string(out.join("summary.json")).unwrap()).unwrap()
}

/// Checks the six outputs; `plane_of(b)` is the plane band b must get.
fn check_outputs(
    out: &Path,
    aif_name: &str,
    format: PixelFormat,
    plane_of: impl Fn(usize) -> usize,
) {
    let mut names: Vec<String> = fs::read_dir(out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    let mut want = vec![
        aif_name,
        "confidence.tif",
        "depth.tif",
        "height.png",
        "index.png",
        "summary.json",
    ];
    // With the depth regularised (the default), three more.
    let regularized = out.join("depth_raw.tif").exists();
    if regularized {
        want.extend(["depth_raw.tif", "mask.png", "depth_color.png"]);
    }
    want.sort();
    assert_eq!(names, want, "exactly the outputs, no temp files");

    let aif = read_image(out.join(aif_name)).unwrap();
    assert_eq!((aif.width(), aif.height(), aif.format()), (W, H, format));
    let index = read_image(out.join("index.png")).unwrap();
    assert_eq!((index.width(), index.height()), (W, H));
    let height = read_image(out.join("height.png")).unwrap();
    assert_eq!((height.width(), height.height()), (W, H));
    let (dw, dh, depth) = read_tiff_f32(out.join("depth.tif")).unwrap();
    assert_eq!((dw, dh), (W, H));
    // The paper's depth, which the bands pin down exactly.
    let depth = if regularized {
        read_tiff_f32(out.join("depth_raw.tif")).unwrap().2
    } else {
        depth
    };
    let (cw, ch, confidence) = read_tiff_f32(out.join("confidence.tif")).unwrap();
    assert_eq!((cw, ch), (W, H));
    assert!(confidence.iter().all(|c| (0.0..1.0).contains(c)));

    let s = summary(out);
    let swing = s["parameters"]["swing_um"].as_f64().unwrap() as f32;
    let d = swing / N as f32;
    let blended = s["parameters"]["fusion"] == "depth";
    for b in 0..N {
        let k = plane_of(b);
        let source = frame(b, format);
        for i in interior(b) {
            assert_eq!(gray16(&index)[i] as usize, k, "index, band {b}, pixel {i}");
            assert_eq!(gray8(&height)[i] as usize, 256 * k / N, "HEIGHT, band {b}");
            assert!(
                (depth[i] - k as f32 * d).abs() < 1e-3 * swing,
                "depth {} at band {b}",
                depth[i]
            );
            let c = format.channels();
            let (got, want) = (pixel(&aif, i, c), pixel(&source, i, c));
            if blended {
                // The depth-guided blend: the sharp frame, with at most a
                // small share of its neighbour (the sub-plane depth).
                let close = got
                    .iter()
                    .zip(&want)
                    .all(|(&g, &w)| g.abs_diff(w) <= format.max_value() / 50);
                assert!(close, "AIF of band {b}: {got:?}, its sharp frame {want:?}");
            } else {
                assert_eq!(got, want, "AIF takes band {b} from its sharp frame");
            }
        }
    }
}

fn pixel(f: &Frame, i: usize, c: usize) -> Vec<u32> {
    match f.pixels() {
        Pixels::Gray8(v) | Pixels::Rgb8(v) => {
            v[i * c..(i + 1) * c].iter().map(|&x| x as u32).collect()
        }
        Pixels::Gray16(v) => vec![v[i] as u32],
    }
}

#[test]
fn stack_directory_writes_all_outputs_and_summary() {
    let tmp = tempfile::tempdir().unwrap();
    write_frames(&tmp.path().join("frames"), PixelFormat::Gray8);
    let out = tmp.path().join("out/nested");
    let o = allfocus(&[
        "stack",
        path_str(&tmp.path().join("frames")),
        "--out",
        path_str(&out),
        "--backend",
        "cpu",
        "--swing",
        "20",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    check_outputs(&out, "aif.png", PixelFormat::Gray8, |b| b);

    let s = summary(&out);
    assert_eq!(s["width"], W);
    assert_eq!(s["height"], H);
    assert_eq!(s["planes"], N);
    assert_eq!(s["format"], "gray8");
    assert_eq!(s["backend"], "cpu");
    assert!(s["adapter"].is_null());
    assert_eq!(s["backend_reason"], "requested");
    let p = &s["parameters"];
    assert_eq!(p["dispersion_radius"], 1);
    assert_eq!(p["area_radius"], 7);
    assert_eq!(p["measure"], "iqm");
    assert_eq!(p["swing_um"], 20.0);
    assert_eq!(p["plane_um"], 4.0);
    assert_eq!(p["descending"], false);
    for t in ["setup_s", "decode_s", "compute_s", "encode_s", "total_s"] {
        assert!(s["timings"][t].as_f64().unwrap() >= 0.0, "{t}");
    }
    let inputs: Vec<&str> = s["inputs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(inputs.len(), N);
    for (k, input) in inputs.iter().enumerate() {
        assert!(
            input.ends_with(&format!("s{}.png", k + 8)),
            "natural order: {inputs:?}"
        );
    }
}

#[test]
fn descending_reverses_the_plane_index() {
    let tmp = tempfile::tempdir().unwrap();
    let files = write_frames(&tmp.path().join("frames"), PixelFormat::Gray8);
    let out = tmp.path().join("out");
    let mut args = vec![
        "stack",
        "--out",
        path_str(&out),
        "--backend",
        "cpu",
        "--descending",
    ];
    args.extend(files.iter().map(|p| path_str(p)));
    let o = allfocus(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    check_outputs(&out, "aif.png", PixelFormat::Gray8, |b| N - 1 - b);
    let s = summary(&out);
    assert_eq!(s["parameters"]["descending"], true);
    assert_eq!(
        s["parameters"]["swing_um"], N as f64,
        "default SWING: 1 µm per plane"
    );
}

#[test]
fn multipage_tiff_16_bit_input() {
    let tmp = tempfile::tempdir().unwrap();
    let frames: Vec<Frame> = (0..N).map(|k| frame(k, PixelFormat::Gray16)).collect();
    let stack = tmp.path().join("stack.tif");
    write_multipage_tiff(&stack, frames.iter().map(|f| f.view())).unwrap();
    let out = tmp.path().join("out");
    let o = allfocus(&[
        "stack",
        path_str(&stack),
        "--out",
        path_str(&out),
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    check_outputs(&out, "aif.tif", PixelFormat::Gray16, |b| b);
    let s = summary(&out);
    assert_eq!(s["format"], "gray16");
    assert_eq!(s["planes"], N);
    assert_eq!(s["inputs"].as_array().unwrap().len(), 1);
}

#[test]
fn rgba_png_input_gives_rgb_aif() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("frames");
    fs::create_dir(&dir).unwrap();
    for k in 0..N {
        let Pixels::Rgb8(rgb) = frame(k, PixelFormat::Rgb8).into_pixels() else {
            unreachable!()
        };
        let rgba: Vec<u8> = rgb
            .chunks(3)
            .flat_map(|p| [p[0], p[1], p[2], 200])
            .collect();
        image::RgbaImage::from_raw(W, H, rgba)
            .unwrap()
            .save(dir.join(format!("f{k}.png")))
            .unwrap();
    }
    let out = tmp.path().join("out");
    let o = allfocus(&[
        "stack",
        path_str(&dir),
        "--out",
        path_str(&out),
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    check_outputs(&out, "aif.png", PixelFormat::Rgb8, |b| b);
    assert_eq!(summary(&out)["format"], "rgb8");
}

/// Runs a failing command; checks one `error:` line and no outputs.
fn assert_fails(case: &str, args: &[&str], out: &Path) {
    let o = allfocus(args);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{case}: should fail");
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "{case}: one line on stderr, got {stderr:?}");
    assert!(lines[0].starts_with("error: "), "{case}: {stderr:?}");
    assert!(
        lines[0].len() > "error: ".len() + 10,
        "{case}: say something: {stderr:?}"
    );
    let left: Vec<_> = fs::read_dir(out)
        .map(|d| d.map(|e| e.unwrap().path()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "{case}: left {left:?}");
}

#[test]
fn bad_inputs_fail_cleanly() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let good = write_frames(&t.join("good"), PixelFormat::Gray8);
    let good: Vec<&str> = good.iter().map(|p| path_str(p)).collect();
    let out_buf = t.join("out");
    let out = path_str(&out_buf);

    // Mismatched sizes and formats.
    let small = t.join("small.png");
    write_png(
        &small,
        &Frame::gray8(W - 1, H, vec![7; ((W - 1) * H) as usize]).unwrap(),
    )
    .unwrap();
    let rgb = t.join("rgb.png");
    write_png(&rgb, &frame(0, PixelFormat::Rgb8)).unwrap();
    // No frames.
    let empty = t.join("empty");
    fs::create_dir(&empty).unwrap();
    let no_images = t.join("no_images");
    fs::create_dir(&no_images).unwrap();
    fs::write(no_images.join("notes.txt"), "not an image").unwrap();
    // Corrupt files.
    let bytes = fs::read(good[0]).unwrap();
    let truncated = t.join("truncated.png");
    fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let garbage = t.join("garbage.png");
    fs::write(&garbage, b"\x89PNG\r\n\x1a\n this is not a png").unwrap();
    let text = t.join("text.png");
    fs::write(&text, "hello").unwrap();
    // A zero-sized frame (a hand-made TIFF page header of 0x4).
    let zero = t.join("zero.tif");
    fs::write(&zero, zero_width_tiff()).unwrap();
    // --out naming a file.
    let file_out = t.join("file_out");
    fs::write(&file_out, "x").unwrap();
    let missing = t.join("missing.png");

    let with = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = vec![
            "stack".into(),
            "--out".into(),
            out.into(),
            "--backend".into(),
            "cpu".into(),
        ];
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let cases: Vec<(&str, Vec<String>)> = vec![
        (
            "mismatched sizes",
            with(&[good[0], good[1], path_str(&small)]),
        ),
        ("mismatched formats", with(&[good[0], path_str(&rgb)])),
        ("empty directory", with(&[path_str(&empty)])),
        ("directory without images", with(&[path_str(&no_images)])),
        ("truncated PNG", with(&[good[0], path_str(&truncated)])),
        ("corrupt PNG", with(&[path_str(&garbage), good[1]])),
        ("text named .png", with(&[good[0], path_str(&text)])),
        ("zero-sized frame", with(&[path_str(&zero)])),
        ("unreadable path", with(&[good[0], path_str(&missing)])),
        ("missing directory", with(&[path_str(&t.join("nope"))])),
        ("no input", with(&[])),
        ("r = 0", with(&[good[0], "--dispersion-radius", "0"])),
        ("r too big", with(&[good[0], "-r", "9"])),
        ("a too big", with(&[good[0], "--area-radius", "17"])),
        ("r negative", with(&[good[0], "-r", "-1"])),
        ("swing 0", with(&[good[0], "--swing", "0"])),
        ("swing -1", with(&[good[0], "--swing", "-1"])),
        ("swing NaN", with(&[good[0], "--swing", "NaN"])),
        ("swing not a number", with(&[good[0], "--swing", "far"])),
        ("unknown backend", with(&[good[0], "--backend", "tpu"])),
        ("unknown flag", with(&[good[0], "--frobnicate"])),
        (
            "--out is a file",
            vec![
                "stack".into(),
                good[0].into(),
                "--out".into(),
                path_str(&file_out).into(),
            ],
        ),
        ("missing --out", vec!["stack".into(), good[0].into()]),
        (
            "--out holds the inputs",
            vec![
                "stack".into(),
                good[0].into(),
                "--out".into(),
                path_str(&t.join("good")).into(),
            ],
        ),
    ];
    for (case, args) in &cases {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        assert_fails(case, &args, &out_buf);
    }
    assert_eq!(
        fs::read_dir(t.join("good")).unwrap().count(),
        N,
        "inputs untouched"
    );
}

/// A TIFF whose one page claims to be 0x4 pixels.
fn zero_width_tiff() -> Vec<u8> {
    let entries: [(u16, u16, u32); 8] = [
        (256, 3, 0),
        (257, 3, 4),
        (258, 3, 8),
        (259, 3, 1),
        (262, 3, 1),
        (273, 4, 8),
        (278, 3, 4),
        (279, 4, 0),
    ];
    let mut b = b"II*\0\x08\0\0\0".to_vec();
    b.extend((entries.len() as u16).to_le_bytes());
    for (tag, ty, value) in entries {
        b.extend(tag.to_le_bytes());
        b.extend(ty.to_le_bytes());
        b.extend(1u32.to_le_bytes());
        b.extend(value.to_le_bytes());
    }
    b.extend(0u32.to_le_bytes());
    b
}

#[test]
fn failure_keeps_earlier_outputs_untouched() {
    let tmp = tempfile::tempdir().unwrap();
    let files = write_frames(&tmp.path().join("frames"), PixelFormat::Gray8);
    let out = tmp.path().join("out");
    let ok = allfocus(&[
        "stack",
        path_str(&tmp.path().join("frames")),
        "--out",
        path_str(&out),
        "--backend",
        "cpu",
    ]);
    assert!(ok.status.success());
    let before = fs::read(out.join("index.png")).unwrap();
    let written = fs::read_dir(&out).unwrap().count();
    assert_eq!(written, 9, "the nine outputs of the defaults");
    let bad = tmp.path().join("bad.png");
    fs::write(&bad, "nope").unwrap();
    let o = allfocus(&[
        "stack",
        path_str(&files[0]),
        path_str(&bad),
        "--out",
        path_str(&out),
        "--backend",
        "cpu",
    ]);
    assert!(!o.status.success());
    assert_eq!(fs::read(out.join("index.png")).unwrap(), before);
    assert_eq!(
        fs::read_dir(&out).unwrap().count(),
        written,
        "no temp files left"
    );
}

#[test]
fn gpu_backend_matches_cpu_when_required() {
    // Only where CI promises a (software) GPU; elsewhere the GPU may be absent.
    if std::env::var("ALLFOCUS_REQUIRE_GPU").as_deref() != Ok("1") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    write_frames(&tmp.path().join("frames"), PixelFormat::Gray8);
    let frames = tmp.path().join("frames");
    for backend in ["cpu", "gpu"] {
        let out = tmp.path().join(backend);
        let o = allfocus(&[
            "stack",
            path_str(&frames),
            "--out",
            path_str(&out),
            "--backend",
            backend,
        ]);
        assert!(
            o.status.success(),
            "{backend}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let s = summary(&tmp.path().join("gpu"));
    assert_eq!(s["backend"], "gpu");
    assert!(s["adapter"].is_string());
    for f in ["index.png", "height.png", "aif.png"] {
        assert_eq!(
            read_image(tmp.path().join("cpu").join(f)).unwrap(),
            read_image(tmp.path().join("gpu").join(f)).unwrap(),
            "{f}: GPU and CPU agree exactly"
        );
    }
}

/// A moving simulated stack: `--backend gpu` warps on the device in the
/// stream (`Stacker::push_warped`), `--backend cpu` on the CPU, and with the
/// stream's own AIF (`--fusion select --depth-filter none`) both write the
/// same bytes. Skipped where no GPU adapter opens, unless
/// ALLFOCUS_REQUIRE_GPU=1.
#[test]
fn aligned_stack_on_the_gpu_equals_the_cpu() {
    let tmp = tempfile::tempdir().unwrap();
    let sim = tmp.path().join("moving");
    allfocus_ok(&[
        "simulate",
        "--scene",
        "surface",
        "--size",
        "96x80",
        "--frame",
        "1",
        "--breathing",
        "0.5",
        "--drift",
        "1",
        "--rotation",
        "0.02",
        "--out",
        path_str(&sim),
    ]);
    let stack = |backend: &str| {
        let out = tmp.path().join(backend);
        let o = allfocus(&[
            "stack",
            path_str(&sim),
            "--out",
            path_str(&out),
            "--backend",
            backend,
            "--align",
            "on",
            "--fusion",
            "select",
            "--depth-filter",
            "none",
        ]);
        (o, out)
    };
    let (o, gpu) = stack("gpu");
    if !o.status.success() && std::env::var("ALLFOCUS_REQUIRE_GPU").as_deref() != Ok("1") {
        println!("SKIP: no GPU: {}", String::from_utf8_lossy(&o.stderr));
        return;
    }
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (o, cpu) = stack("cpu");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(summary(&gpu)["backend"], "gpu");
    assert_eq!(summary(&gpu)["alignment"]["warped"], true);
    for f in ["index.png", "aif.png", "height.png"] {
        assert_eq!(
            fs::read(cpu.join(f)).unwrap(),
            fs::read(gpu.join(f)).unwrap(),
            "{f}: GPU and CPU agree exactly"
        );
    }
}

#[test]
fn bench_json_shape() {
    let o = allfocus(&[
        "bench",
        "--json",
        "--size",
        "64",
        "--planes",
        "4",
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8(o.stdout).unwrap();
    assert_eq!(
        stdout.trim().lines().count(),
        1,
        "one JSON object: {stdout}"
    );
    let v: Value = serde_json::from_str(&stdout).unwrap();
    let results = v["results"].as_array().unwrap();
    assert_eq!(results.len(), 1);
    let r = &results[0];
    assert_eq!(r["backend"], "cpu");
    assert!(r["adapter"].is_null());
    assert_eq!(
        (
            r["width"].as_u64(),
            r["height"].as_u64(),
            r["planes"].as_u64()
        ),
        (Some(64), Some(64), Some(4))
    );
    let fps = r["frames_per_s"].as_f64().unwrap();
    let ns = r["ns_per_pixel"].as_f64().unwrap();
    assert!(fps > 0.0 && ns > 0.0);
    // ns_per_pixel = sweep time / (W·H·N), frames_per_s = N / sweep time.
    let sweep = 4.0 / fps;
    assert!((ns - sweep * 1e9 / (64.0 * 64.0 * 4.0)).abs() < 1e-6 * ns);
}

#[test]
fn bench_gpu_never_fails_the_bench() {
    let o = allfocus(&[
        "bench",
        "--json",
        "--size",
        "32",
        "--planes",
        "3",
        "--backend",
        "all",
        "--format",
        "rgb8",
        "--min-time",
        "0.1",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let results = v["results"].as_array().unwrap();
    assert_eq!(results.len(), 2);
    assert_eq!(results[0]["backend"], "cpu");
    assert_eq!(results[1]["backend"], "gpu");
    assert!(results[1]["frames_per_s"].is_number() || results[1]["error"].is_string());
}

#[test]
fn info_runs() {
    let o = allfocus(&["info"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("auto picks"));
    let o = allfocus(&["info", "--json"]);
    assert!(o.status.success());
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let adapters = v["adapters"].as_array().unwrap();
    assert!(v["auto"]["reason"].is_string());
    assert!(["cpu", "gpu"].contains(&v["auto"]["backend"].as_str().unwrap()));
    if std::env::var("ALLFOCUS_REQUIRE_GPU").as_deref() == Ok("1") {
        assert!(!adapters.is_empty(), "CI requires a GPU adapter");
    }
}

#[test]
fn demo_writes_frames_results_and_colour_depth() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let o = allfocus(&["demo", "--out", path_str(&out), "--backend", "cpu"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for k in [0, 59] {
        assert!(out.join(format!("frames/frame_{k:03}.png")).is_file());
    }
    for f in ["truth.json", "truth_aif.png", "truth_depth.tif"] {
        assert!(out.join("frames").join(f).is_file(), "{f}");
    }
    for f in [
        "aif.png",
        "height.png",
        "index.png",
        "depth.tif",
        "confidence.tif",
        "summary.json",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let color = read_image(out.join("depth_color.png")).unwrap();
    assert_eq!(color.format(), PixelFormat::Rgb8);
    let side = read_image(out.join("side_by_side.png")).unwrap();
    assert_eq!(
        (side.width(), side.height()),
        (3 * color.width(), color.height())
    );
    let s = summary(&out);
    assert_eq!(s["planes"], 60);
    assert_eq!(s["parameters"]["swing_um"], 80.0);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("PSNR") && text.contains("RMSE"), "{text}");
}

#[test]
fn help_and_version_succeed() {
    for args in [
        &["--help"][..],
        &["--version"],
        &["stack", "--help"],
        &["bench", "--help"],
        &["simulate", "--help"],
        &["eval", "--help"],
    ] {
        let o = allfocus(args);
        assert!(o.status.success(), "{args:?}");
        assert!(!o.stdout.is_empty());
    }
}

#[test]
fn simulate_then_stack_then_eval() {
    let tmp = tempfile::tempdir().unwrap();
    let (sim, res) = (tmp.path().join("sim"), tmp.path().join("res"));
    let o = allfocus(&[
        "simulate",
        "--scene",
        "surface",
        "--size",
        "96x64",
        "--frame",
        "1",
        "--swing",
        "30",
        "--direction",
        "down",
        "--seed",
        "5",
        "--out",
        path_str(&sim),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let truth: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(sim.join("truth.json")).unwrap()).unwrap();
    for key in [
        "um_per_px",
        "swing_um",
        "planes",
        "plane_z_um",
        "fingers",
        "pipette",
        "spheres",
    ] {
        assert!(truth.get(key).is_some(), "truth.json lacks {key}");
    }
    assert_eq!(truth["plane_z_um"].as_array().unwrap().len(), 30);
    // A simulate folder stacks as it is: its frames only, in its direction, over its SWING.
    let o = allfocus(&[
        "stack",
        path_str(&sim),
        "--out",
        path_str(&res),
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(summary(&res)["parameters"]["swing_um"], 30.0);
    let o = allfocus(&[
        "eval",
        "--truth",
        path_str(&sim),
        "--result",
        path_str(&res),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // A down-sweep stacked upside down would be off by most of the SWING.
    assert!(
        report["depth"]["rmse_um"].as_f64().unwrap() < 3.0,
        "{report}"
    );
    assert!(
        report["aif"]["psnr_db"].as_f64().unwrap() > 25.0,
        "{report}"
    );
    let o = allfocus(&["simulate", "--scene", "nope", "--out", path_str(&sim)]);
    assert!(!o.status.success());
}

/// A folder's numbered series is the stack: a stray reference image and a
/// thumbnail are skipped with a warning, `--all-files` takes them, two
/// series are an error unless `--series` picks one, gaps warn and `--strict`
/// fails on them.
#[test]
fn folder_inputs_are_read_as_a_numbered_series() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("frames");
    write_frames(&dir, PixelFormat::Gray8);
    write_png(dir.join("sAIF.png"), &frame(0, PixelFormat::Gray8)).unwrap();
    write_png(dir.join("thumb.png"), &frame(1, PixelFormat::Gray8)).unwrap();
    let out = tmp.path().join("out");
    let o = allfocus(&["stack", path_str(&dir), "--out", path_str(&out)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("warning:") && err.contains("sAIF.png") && err.contains("thumb.png"),
        "{err}"
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("5 planes: s8.png … s12.png"), "{stdout}");
    let s = summary(&out);
    assert_eq!(s["planes"], 5);
    let planes = s["plane_files"].as_array().unwrap();
    assert_eq!(planes.len(), 5);
    for (k, p) in planes.iter().enumerate() {
        assert_eq!(p["plane"], k);
        assert!(p["file"]
            .as_str()
            .unwrap()
            .ends_with(&format!("s{}.png", k + 8)));
    }
    assert_eq!(s["skipped"].as_array().unwrap().len(), 2);
    assert_eq!(s["series"][0], "s#.png");
    check_outputs(&out, "aif.png", PixelFormat::Gray8, |b| b);

    let all = tmp.path().join("all");
    allfocus_ok(&[
        "stack",
        path_str(&dir),
        "--all-files",
        "--out",
        path_str(&all),
    ]);
    assert_eq!(summary(&all)["planes"], 7);

    // A second series of the same size: an error naming both.
    for k in 0..N {
        write_png(
            dir.join(format!("t{}.png", k + 1)),
            &frame(k, PixelFormat::Gray8),
        )
        .unwrap();
    }
    let two = tmp.path().join("two");
    assert_fails(
        "two series",
        &["stack", path_str(&dir), "--out", path_str(&two)],
        &two,
    );
    allfocus_ok(&[
        "stack",
        path_str(&dir),
        "--series",
        "t",
        "--out",
        path_str(&two),
    ]);
    assert_eq!(summary(&two)["series"][0], "t#.png");

    // A gap: a warning, and with --strict an error.
    fs::remove_file(dir.join("t3.png")).unwrap();
    let gap = tmp.path().join("gap");
    let o = allfocus_ok(&[
        "stack",
        path_str(&dir),
        "--series",
        "t",
        "--out",
        path_str(&gap),
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("missing: 3"));
    let strict = tmp.path().join("strict");
    assert_fails(
        "gap with --strict",
        &[
            "stack",
            path_str(&dir),
            "--series",
            "t",
            "--strict",
            "--out",
            path_str(&strict),
        ],
        &strict,
    );
}

/// The defaults regularise the depth and blend the AIF from the planes
/// around it: better depth and AIF than the paper's selection on a simulated
/// scene, the same bits whatever the thread count; `--fusion select
/// --depth-filter none` writes exactly what the stacker gives (today's
/// outputs, as the library's `Stacker` makes them).
#[test]
fn depth_filter_and_fusion_beat_the_selection_and_the_exact_path_stays() {
    let tmp = tempfile::tempdir().unwrap();
    let sim = tmp.path().join("sim");
    allfocus_ok(&[
        "simulate",
        "--scene",
        "spheres",
        "--size",
        "192x160",
        "--frame",
        "1",
        "--seed",
        "4",
        "--out",
        path_str(&sim),
    ]);
    let stack = |out: &str, extra: &[&str], threads: &str| {
        let out = tmp.path().join(out);
        let mut args = vec![
            "stack",
            path_str(&sim),
            "--out",
            path_str(&out),
            "--backend",
            "cpu",
        ];
        args.extend_from_slice(extra);
        let o = Command::new(env!("CARGO_BIN_EXE_allfocus"))
            .args(&args)
            .env("RAYON_NUM_THREADS", threads)
            .env("XDG_RUNTIME_DIR", runtime_dir())
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    };
    let best = stack("best", &[], "2");
    let exact = stack(
        "exact",
        &["--fusion", "select", "--depth-filter", "none"],
        "2",
    );
    for f in ["depth_raw.tif", "mask.png", "depth_color.png"] {
        assert!(best.join(f).is_file(), "{f}");
        assert!(!exact.join(f).exists(), "{f} with --depth-filter none");
    }
    let p = &summary(&best)["parameters"];
    assert_eq!(p["depth_filter"], "edge-aware");
    assert_eq!(p["fusion"], "depth");
    assert_eq!(p["depth_filter_params"]["halo_radius_px"], 20);
    assert!(summary(&exact)["parameters"]["depth_filter_params"].is_null());

    let e = eval_json(&sim, &best);
    let x = eval_json(&sim, &exact);
    let rmse = |v: &Value, k: &str| v[k]["rmse_um"].as_f64().unwrap();
    let psnr = |v: &Value| v["aif"]["psnr_db"].as_f64().unwrap();
    assert_eq!(
        rmse(&e, "depth_raw"),
        rmse(&x, "depth"),
        "depth_raw.tif is the paper's"
    );
    assert!(
        rmse(&e, "depth") < 0.5 * rmse(&x, "depth"),
        "regularised {} µm, paper {} µm",
        rmse(&e, "depth"),
        rmse(&x, "depth")
    );
    assert!(
        psnr(&e) > psnr(&x),
        "fusion {} dB, select {} dB",
        psnr(&e),
        psnr(&x)
    );
    let trusted = e["trusted_fraction"].as_f64().unwrap();
    assert!(trusted > 0.0 && trusted < 1.0, "{trusted}");
    assert!(rmse(&e, "depth_trusted") <= rmse(&e, "depth") * 1.5);

    // One thread or three: the same bits.
    let one = stack("one", &[], "1");
    let three = stack("three", &[], "3");
    for f in ["aif.png", "depth.tif", "mask.png", "depth_raw.tif"] {
        let b = fs::read(best.join(f)).unwrap();
        assert_eq!(b, fs::read(one.join(f)).unwrap(), "{f}, 1 thread");
        assert_eq!(b, fs::read(three.join(f)).unwrap(), "{f}, 3 threads");
    }

    // The exact path is the stacker's result, as the library makes it.
    let frames: Vec<PathBuf> = (0..30)
        .map(|k| sim.join(format!("frame_{k:03}.png")))
        .collect();
    let frames: Vec<Frame> = frames.iter().map(|p| read_image(p).unwrap()).collect();
    let swing = summary(&exact)["parameters"]["swing_um"].as_f64().unwrap() as f32;
    let config = StackConfig::new(192, 160, frames[0].format(), 30).with_swing(swing);
    let mut stacker = Stacker::new(config, Backend::Cpu).unwrap();
    let descending = summary(&exact)["parameters"]["descending"] == true;
    for (i, f) in frames.iter().enumerate() {
        stacker
            .push(f, if descending { 29 - i } else { i })
            .unwrap();
    }
    let r = stacker.finish().unwrap();
    assert_eq!(read_image(exact.join("aif.png")).unwrap(), r.aif);
    assert_eq!(
        read_tiff_f32(exact.join("depth.tif")).unwrap().2,
        r.depth_um
    );
    assert_eq!(
        read_image(exact.join("index.png")).unwrap().pixels(),
        &Pixels::Gray16(r.index.clone())
    );
}

fn eval_json(sim: &Path, res: &Path) -> Value {
    let o = allfocus_ok(&[
        "eval",
        "--truth",
        path_str(sim),
        "--result",
        path_str(res),
        "--json",
    ]);
    serde_json::from_slice(&o.stdout).unwrap()
}

/// A simulated stack whose light flickers (±10 % a plane): `--align-exposure`
/// finds each plane's gain (align.json), brings the AIF back near the
/// steady stack's and far above the uncorrected one, with and without a
/// warp; `--align none --align-exposure` corrects brightness alone.
#[test]
fn align_exposure_undoes_flicker() {
    let tmp = tempfile::tempdir().unwrap();
    let sim = |name: &str, extra: &[&str]| {
        let dir = tmp.path().join(name);
        let mut args = vec![
            "simulate", "--scene", "surface", "--size", "192x160", "--frame", "1", "--seed", "3",
        ];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--out", path_str(&dir)]);
        allfocus_ok(&args);
        dir
    };
    let stack = |input: &Path, out: &str, extra: &[&str]| {
        let out = tmp.path().join(out);
        let mut args = vec!["stack", path_str(input), "--out", path_str(&out)];
        args.extend_from_slice(extra);
        allfocus_ok(&args);
        out
    };
    let psnr = |sim: &Path, r: &Path| eval_json(sim, r)["aif"]["psnr_db"].as_f64().unwrap();
    let steady = sim("steady", &[]);
    let flicker = sim("flicker", &["--flicker", "10"]);
    let gains: Vec<f64> =
        serde_json::from_str::<Value>(&fs::read_to_string(flicker.join("truth.json")).unwrap())
            .unwrap()["gains"]
            .as_array()
            .unwrap()
            .iter()
            .map(|g| g.as_f64().unwrap())
            .collect();
    assert_eq!(gains.len(), 30);
    let base = psnr(&steady, &stack(&steady, "steady_r", &[]));
    let raw = psnr(&flicker, &stack(&flicker, "raw", &[]));
    for (name, extra) in [
        ("auto", vec!["--align-exposure"]),
        ("none", vec!["--align", "none", "--align-exposure"]),
    ] {
        let out = stack(&flicker, name, &extra);
        let fixed = psnr(&flicker, &out);
        assert!(
            fixed > raw + 5.0 && fixed > base - 1.5,
            "{name}: {fixed} dB against {raw} uncorrected, {base} steady"
        );
        let s = summary(&out);
        assert_eq!(s["alignment"]["exposure"], true);
        let a: Value =
            serde_json::from_str(&fs::read_to_string(out.join("align.json")).unwrap()).unwrap();
        // The gain that undoes plane k's flicker at mid-grey.
        for k in [0usize, 7, 22, 29] {
            let p = &a["planes"][k];
            let (g, o) = (p["gain"].as_f64().unwrap(), p["offset"].as_f64().unwrap());
            let corrected = (g * 128.0 * gains[k] + o) / 128.0;
            assert!(
                (corrected - 1.0).abs() < 0.03,
                "plane {k}: {g} {o}, gain {}",
                gains[k]
            );
        }
    }
    // With a warp too.
    let both = sim(
        "both",
        &["--flicker", "10", "--breathing", "0.5", "--drift", "1"],
    );
    let moving = sim("moving", &["--breathing", "0.5", "--drift", "1"]);
    let warped = psnr(&both, &stack(&both, "both_r", &["--align-exposure"]));
    let unflickered = psnr(&moving, &stack(&moving, "moving_r", &[]));
    let uncorrected = psnr(&both, &stack(&both, "both_raw", &[]));
    assert!(
        warped > uncorrected + 3.0 && warped > unflickered - 1.5,
        "{warped} dB against {uncorrected} uncorrected, {unflickered} without flicker"
    );
}

/// A simulated stack that breathes, drifts and turns: `--align auto` (the
/// default) estimates and warps, recovers the known motion, and beats the
/// unaligned AIF; a still stack gives `--align none`'s bytes; `align`
/// writes the aligned frames and align.json.
#[test]
fn alignment_recovers_known_motion_and_leaves_still_stacks_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let sim = |name: &str, motion: &[&str]| {
        let dir = tmp.path().join(name);
        let mut args = vec![
            "simulate", "--scene", "surface", "--size", "256x192", "--frame", "1", "--seed", "7",
        ];
        args.extend_from_slice(motion);
        args.extend_from_slice(&["--out", path_str(&dir)]);
        allfocus_ok(&args);
        dir
    };
    let stack = |input: &Path, out: &str, extra: &[&str]| {
        let out = tmp.path().join(out);
        let mut args = vec!["stack", path_str(input), "--out", path_str(&out)];
        args.extend_from_slice(extra);
        allfocus_ok(&args);
        out
    };
    let moving = sim(
        "moving",
        &["--breathing", "0.5", "--drift", "1", "--rotation", "0.02"],
    );
    let truth: Value =
        serde_json::from_str(&fs::read_to_string(moving.join("truth.json")).unwrap()).unwrap();
    assert_eq!(truth["transforms"].as_array().unwrap().len(), 30);
    let aligned = stack(&moving, "aligned", &["--align", "auto"]);
    let s = summary(&aligned);
    assert_eq!(s["alignment"]["warped"], true);
    assert_eq!(s["alignment"]["reference"], 15);
    let a: Value =
        serde_json::from_str(&fs::read_to_string(aligned.join("align.json")).unwrap()).unwrap();
    assert_eq!(a["planes"].as_array().unwrap().len(), 30);
    assert_eq!(
        a["planes"][15]["matrix"],
        serde_json::json!([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    );
    // Plane 0 is 15 planes below the reference: 0.5 % smaller each.
    let scale0 = a["planes"][0]["scale"].as_f64().unwrap();
    assert!((scale0 - 1.005f64.powi(-15)).abs() < 0.003, "{scale0}");
    let e = eval_json(&moving, &aligned);
    let corner = e["alignment"]["corner_rms_px"].as_f64().unwrap();
    assert!(corner < 1.0, "corner error {corner} px");
    let unaligned = stack(&moving, "unaligned", &["--align", "none"]);
    let psnr = |v: &Value| v["aif"]["psnr_db"].as_f64().unwrap();
    let u = eval_json(&moving, &unaligned);
    assert!(
        psnr(&e) > psnr(&u) + 5.0,
        "aligned {} dB, unaligned {} dB",
        psnr(&e),
        psnr(&u)
    );
    assert!(u.get("alignment").is_none());

    // --crop writes the common rectangle and records it.
    let cropped = stack(&moving, "cropped", &["--align", "auto", "--crop"]);
    let rect = summary(&cropped)["alignment"]["crop"].clone();
    let (w, h) = (rect[2].as_u64().unwrap(), rect[3].as_u64().unwrap());
    assert!(w < 256 && h < 192 && w > 150 && h > 100, "{rect}");
    assert_eq!(summary(&cropped)["width"], w);
    assert_eq!(
        read_image(cropped.join("aif.png")).unwrap().width() as u64,
        w
    );
    // eval scores a cropped result on the same rectangle of the truth.
    let ec = eval_json(&moving, &cropped);
    assert_eq!(ec["width"].as_u64().unwrap(), w);
    assert!(
        psnr(&ec) > psnr(&e) - 0.5,
        "cropped {} dB, whole {} dB",
        psnr(&ec),
        psnr(&e)
    );

    // A still stack: auto looks, finds nothing, and stacks as none does.
    let still = sim("still", &[]);
    let auto = stack(&still, "auto", &["--align", "auto"]);
    let none = stack(&still, "none", &["--align", "none"]);
    assert_eq!(summary(&auto)["alignment"]["warped"], false);
    for f in [
        "aif.png",
        "index.png",
        "height.png",
        "depth.tif",
        "confidence.tif",
    ] {
        assert_eq!(
            fs::read(auto.join(f)).unwrap(),
            fs::read(none.join(f)).unwrap(),
            "{f}"
        );
    }

    // `align` writes the aligned frames and the same transforms.
    let dir = tmp.path().join("frames");
    allfocus_ok(&["align", path_str(&moving), "--out", path_str(&dir)]);
    assert!(dir.join("aligned_000.png").is_file() && dir.join("aligned_029.png").is_file());
    let b: Value =
        serde_json::from_str(&fs::read_to_string(dir.join("align.json")).unwrap()).unwrap();
    assert_eq!(b["planes"][0]["matrix"], a["planes"][0]["matrix"]);
}

/// `align --calibrate` writes a per-plane table from one sweep; `live
/// --sim --sim-breathing` streams a breathing camera through it; a table of
/// another N, a corrupt one, or a directory for --out is one `error:` line.
#[test]
fn calibrated_table_drives_live_and_wrong_tables_fail() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("sweep");
    allfocus_ok(&[
        "simulate",
        "--size",
        "96x96",
        "--frame",
        "1",
        "--breathing",
        "0.5",
        "--out",
        path_str(&frames),
    ]);
    let table = tmp.path().join("table.json");
    let o = allfocus_ok(&[
        "align",
        "--calibrate",
        path_str(&frames),
        "--out",
        path_str(&table),
    ]);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("max corner shift per plane"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let t: Value = serde_json::from_str(&fs::read_to_string(&table).unwrap()).unwrap();
    assert_eq!(
        (&t["format"], &t["planes"], &t["width"], &t["height"]),
        (
            &Value::from("allfocus-align-table"),
            &Value::from(30),
            &Value::from(96),
            &Value::from(96)
        )
    );
    assert_eq!(t["matrices"].as_array().unwrap().len(), 30);
    let live = |frame: &str, table: &Path| {
        allfocus(&[
            "live",
            "--sim",
            "--size",
            "96",
            "--frame",
            frame,
            "--sim-breathing",
            "0.5",
            "--align-table",
            path_str(table),
            "--seconds",
            "1",
            "--json",
        ])
    };
    let o = live("1", &table);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["aligned"], true, "{report}");
    assert!(report["sweeps"].as_u64().unwrap() > 0, "{report}");

    let one_error = |o: &Output, what: &str| {
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
        assert_eq!(lines.len(), 1, "{err}");
        assert!(lines[0].contains(what), "{err}");
    };
    // N = 60 against a table of 30 planes.
    one_error(&live("2", &table), "30 planes of 96x96");
    let corrupt = tmp.path().join("corrupt.json");
    fs::write(&corrupt, "{\"format\": \"allfocus-align-table\"").unwrap();
    one_error(&live("1", &corrupt), "not an alignment table");
    let o = allfocus(&[
        "align",
        "--calibrate",
        path_str(&frames),
        "--out",
        path_str(tmp.path()),
    ]);
    one_error(&o, "not a directory");
}

/// `live --max-latency-ms`: the bound in the report (two sweep periods by
/// default, none for 0 or under `--policy block`), `shed_sweeps` top-level
/// and inside `stats.sweeps_dropped`, bad values one error.
#[test]
fn live_reports_its_latency_bound_and_shed_sweeps() {
    let live = |extra: &[&str]| {
        let mut args = vec![
            "live",
            "--sim",
            "--size",
            "64",
            "--frame",
            "1",
            "--seconds",
            "0.3",
            "--json",
        ];
        args.extend_from_slice(extra);
        allfocus(&args)
    };
    for (extra, bound) in [
        (&[][..], Some(60.0)),
        (&["--max-latency-ms", "25"][..], Some(25.0)),
        (&["--max-latency-ms", "0"][..], None),
        (&["--max-latency-ms", "25", "--policy", "block"][..], None),
    ] {
        let o = live(extra);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let r: Value = serde_json::from_slice(&o.stdout).unwrap();
        let got = r["max_latency_ms"].as_f64();
        assert_eq!(got.is_some(), bound.is_some(), "{extra:?}: {r}");
        if let (Some(got), Some(want)) = (got, bound) {
            assert!((got - want).abs() < 1e-3, "{extra:?}: {r}");
        }
        let shed = r["shed_sweeps"].as_u64().unwrap();
        assert!(
            shed <= r["stats"]["sweeps_dropped"].as_u64().unwrap(),
            "{r}"
        );
        assert_eq!(r["stats"]["shed_sweeps"].as_u64(), Some(shed));
        if bound.is_none() {
            assert_eq!(shed, 0, "{extra:?}: {r}");
        }
    }
    let o = live(&["--max-latency-ms", "nan"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--max-latency-ms") && err.contains("max latency"),
        "{err}"
    );
}
