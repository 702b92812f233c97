//! The C ABI: the header is what cbindgen makes of src/ffi.rs, the C example
//! builds with the system compiler against the cdylib and runs, and the
//! functions reject bad input with codes rather than crashing.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::ptr;

use allfocus::ffi::*;

fn manifest() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `ALLFOCUS_BLESS=1` rewrites include/allfocus.h instead of comparing.
#[test]
fn header_matches_cbindgen_output() {
    let root = manifest();
    let config = cbindgen::Config::from_file(root.join("cbindgen.toml")).expect("cbindgen.toml");
    let bindings = cbindgen::Builder::new()
        .with_config(config)
        .with_src(root.join("src/ffi.rs"))
        .generate()
        .expect("cbindgen could not generate the header from src/ffi.rs");
    let mut fresh = Vec::new();
    bindings.write(&mut fresh);
    let path = root.join("include/allfocus.h");
    if std::env::var_os("ALLFOCUS_BLESS").is_some() {
        std::fs::write(&path, &fresh).expect("write include/allfocus.h");
        return;
    }
    let current = std::fs::read(&path).unwrap_or_default();
    assert!(
        current == fresh,
        "include/allfocus.h is stale (src/ffi.rs or cbindgen.toml changed): \
         regenerate it with `ALLFOCUS_BLESS=1 cargo test --test ffi` and commit it"
    );
}

fn cdylib_name() -> &'static str {
    if cfg!(target_os = "macos") {
        "liballfocus.dylib"
    } else if cfg!(windows) {
        "allfocus.dll"
    } else {
        "liballfocus.so"
    }
}

/// The folder holding the cdylib that cargo built with the library for this
/// test: target/<profile>/deps/ beside the test executable (`cargo test`),
/// or target/<profile>/ where `cargo build` copies it.
fn cdylib_dir() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let deps = exe.parent()?.to_path_buf();
    let profile = deps.parent().map(Path::to_path_buf);
    [Some(deps), profile]
        .into_iter()
        .flatten()
        .find(|d| d.join(cdylib_name()).exists())
}

#[test]
fn c_example_builds_and_runs() {
    if Command::new("cc").arg("--version").output().is_err() {
        println!("SKIP: no C compiler (`cc`) on PATH");
        return;
    }
    if cfg!(windows) {
        println!("SKIP: the C example's build line is for Unix");
        return;
    }
    let root = manifest();
    let lib_dir = cdylib_dir().unwrap_or_else(|| {
        panic!(
            "no {} beside the test executable or in target/<profile>/ \
             (cargo builds it with the library: [lib] crate-type includes cdylib)",
            cdylib_name()
        )
    });
    let out_dir = tempfile::tempdir().unwrap();
    let exe = out_dir.path().join("acquisition");
    let rpath = format!("-Wl,-rpath,{}", lib_dir.display());
    let build = Command::new("cc")
        .args(["-std=c99", "-Wall", "-Wextra", "-Werror", "-O1"])
        .arg("-I")
        .arg(root.join("include"))
        .arg(root.join("examples/c/acquisition.c"))
        .arg("-L")
        .arg(&lib_dir)
        .args(["-lallfocus", &rpath, "-o"])
        .arg(&exe)
        .output()
        .expect("run cc");
    assert!(
        build.status.success(),
        "cc failed:\n{}",
        String::from_utf8_lossy(&build.stderr)
    );
    // cargo's LD_LIBRARY_PATH for tests lists target/<profile>/ too, which
    // would win over the rpath; point it at the cdylib just built.
    let run = Command::new(&exe)
        .env("LD_LIBRARY_PATH", &lib_dir)
        .env("DYLD_LIBRARY_PATH", &lib_dir)
        .output()
        .expect("run the C example");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "the C example failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    println!("{stdout}");
    let line = |prefix: &str| {
        stdout
            .lines()
            .find(|l| l.starts_with(prefix))
            .unwrap_or_else(|| panic!("no line starting {prefix:?} in:\n{stdout}"))
            .to_string()
    };
    for (sweep, direction) in [(0, "up"), (1, "down")] {
        let l = line(&format!("sweep {sweep} "));
        assert!(l.contains(&format!("direction {direction}")), "{l}");
        assert!(l.contains("planes 30/30"), "{l}");
        let score: f64 = l.rsplit(' ').next().unwrap().parse().unwrap();
        assert!(score > 0.95, "index maps disagree with the scene: {l}");
    }
    assert_eq!(
        line("poll after close"),
        format!("poll after close -> {AF_ERR_STOPPED}")
    );
    assert_eq!(
        line("frames_in="),
        "frames_in=60 stacked=60 dropped=0 sweeps_out=2"
    );
    assert_eq!(line("shed_sweeps="), "shed_sweeps=0");
    assert!(line("push to a null pipeline").starts_with(&format!(
        "push to a null pipeline -> {AF_ERR_NULL} (pipeline is a null pointer)"
    )));
    assert!(line("push after close").starts_with(&format!("push after close -> {AF_ERR_STOPPED}")));
    assert!(line("push with a short stride").starts_with(&format!(
        "push with a short stride -> {AF_ERR_INVALID} (invalid parameter: row stride"
    )));
    assert!(
        line("create with width 0").starts_with(&format!("create with width 0 -> {AF_ERR_SIZE}"))
    );
    assert!(
        line("create with a missing align table").starts_with(&format!(
            "create with a missing align table -> {AF_ERR_OTHER} (I/O error on no-such-table.json"
        ))
    );
    assert_eq!(line("done"), "done");
}

fn default_config() -> AfConfig {
    let mut c = std::mem::MaybeUninit::<AfConfig>::uninit();
    // SAFETY: a valid pointer to writable memory.
    assert_eq!(
        unsafe { af_config_default(c.as_mut_ptr(), 32, 24, AF_FORMAT_GRAY16, 10, 20.0) },
        AF_OK
    );
    // SAFETY: af_config_default initialised it.
    unsafe { c.assume_init() }
}

fn last_error() -> String {
    // SAFETY: af_last_error returns a valid NUL-terminated string.
    unsafe { std::ffi::CStr::from_ptr(af_last_error()) }
        .to_string_lossy()
        .into_owned()
}

#[test]
fn null_and_invalid_arguments_return_codes() {
    // SAFETY: every call passes null or valid pointers, as the ABI allows.
    unsafe {
        assert_eq!(
            af_config_default(ptr::null_mut(), 1, 1, 0, 1, 1.0),
            AF_ERR_NULL
        );
        assert!(last_error().contains("null"));
        let mut handle: *mut AfPipeline = ptr::null_mut();
        assert_eq!(af_pipeline_create(ptr::null(), &mut handle), AF_ERR_NULL);
        assert!(handle.is_null());
        let mut bad = default_config();
        bad.format = 7;
        assert_eq!(af_pipeline_create(&bad, &mut handle), AF_ERR_INVALID);
        assert!(last_error().contains("pixel format 7"), "{}", last_error());
        let mut bad = default_config();
        bad.back_pressure = 3;
        assert_eq!(af_pipeline_create(&bad, &mut handle), AF_ERR_INVALID);
        let mut bad = default_config();
        bad.ring_frames = 2;
        assert_eq!(af_pipeline_create(&bad, &mut handle), AF_ERR_INVALID);
        let mut bad = default_config();
        bad.swing_um = f32::NAN;
        assert_eq!(af_pipeline_create(&bad, &mut handle), AF_ERR_INVALID);
        assert!(handle.is_null());
        let mut out = std::mem::zeroed::<AfResult>();
        assert_eq!(af_pipeline_poll(ptr::null_mut(), &mut out), AF_ERR_NULL);
        assert_eq!(af_pipeline_wait(ptr::null_mut(), 0, &mut out), AF_ERR_NULL);
        assert_eq!(
            af_pipeline_stats(ptr::null_mut(), ptr::null_mut()),
            AF_ERR_NULL
        );
        assert_eq!(af_pipeline_close(ptr::null_mut()), AF_ERR_NULL);
        assert_eq!(af_pipeline_end_sweep(ptr::null_mut()), AF_ERR_NULL);
        af_pipeline_destroy(ptr::null_mut());
    }
}

#[test]
fn gray16_frames_round_trip_through_the_abi() {
    let config = default_config();
    let (w, h) = (config.width as usize, config.height as usize);
    // SAFETY: valid pointers throughout; the handle is destroyed once.
    unsafe {
        let mut p: *mut AfPipeline = ptr::null_mut();
        assert_eq!(af_pipeline_create(&config, &mut p), AF_OK);
        // Rows of 32 u16 padded to 70 bytes; plane k is brightest noise at k = 6.
        let stride = 70;
        let d = config.swing_um / config.planes as f32;
        let mut buf = vec![0u8; stride * h];
        for k in 0..config.planes {
            for y in 0..h {
                for x in 0..w {
                    let amp = if k == 6 { 3000 } else { 100 * k as u16 };
                    let v: u16 = 20000 + if (x + y) % 2 == 0 { amp } else { 0 };
                    buf[y * stride + 2 * x..][..2].copy_from_slice(&v.to_ne_bytes());
                }
            }
            let z = (k as f32 + 0.5) * d;
            assert_eq!(
                af_pipeline_push(p, buf.as_ptr(), buf.len(), stride, z),
                AF_OK
            );
        }
        let mut r = std::mem::zeroed::<AfResult>();
        assert_eq!(af_pipeline_wait(p, 10_000, &mut r), AF_OK);
        assert_eq!((r.width, r.height, r.planes_pushed), (32, 24, 10));
        assert_eq!(r.format, AF_FORMAT_GRAY16);
        assert_eq!(r.aif_bytes, w * h * 2);
        assert_eq!(r.end, AF_END_COMPLETE);
        let index = std::slice::from_raw_parts(r.index, w * h);
        assert!(index.iter().all(|&k| k == 6), "{:?}", &index[..8]);
        // Too short a buffer is an error, not a read past its end.
        assert_eq!(
            af_pipeline_push(p, buf.as_ptr(), 10, stride, 1.0),
            AF_ERR_SIZE
        );
        assert!(last_error().contains("samples") || last_error().contains("bytes"));
        // Out of range: dropped, not an error.
        assert_eq!(
            af_pipeline_push(p, buf.as_ptr(), buf.len(), stride, -50.0),
            AF_DROPPED
        );
        let mut s = AfStats::default();
        assert_eq!(af_pipeline_stats(p, &mut s), AF_OK);
        assert_eq!((s.frames_in, s.frames_stacked, s.out_of_range), (11, 10, 1));
        assert_eq!(af_pipeline_poll(p, &mut r), AF_NO_RESULT);
        af_pipeline_destroy(p);
    }
}

#[test]
fn an_align_table_warps_every_frame_before_stacking() {
    use allfocus::align::table::AlignTable;
    use allfocus::align::{AlignModel, Transform};
    let config = default_config();
    let (w, h, n) = (
        config.width as usize,
        config.height as usize,
        config.planes as usize,
    );
    let dir = tempfile::tempdir().unwrap();
    let path =
        |name: &str| std::ffi::CString::new(dir.path().join(name).to_str().unwrap()).unwrap();
    // Reference pixel x is frame pixel x + 1: an exact one-pixel shift.
    let shift = |planes: usize| {
        AlignTable::new(
            AlignModel::Translation,
            planes / 2,
            w as u32,
            h as u32,
            vec![Transform::translation(1.0, 0.0); planes],
        )
        .unwrap()
    };
    shift(n).save(dir.path().join("t.json")).unwrap();
    shift(n + 1).save(dir.path().join("wrong_n.json")).unwrap();
    std::fs::write(dir.path().join("corrupt.json"), "{\"format\":").unwrap();
    // Plane 6 is sharp everywhere, its columns unlike one another.
    let value = |k: usize, x: usize, y: usize| -> u16 {
        let amp = if k == 6 { 3000 } else { 100 * k as u16 };
        20000 + if (x + y).is_multiple_of(2) { amp } else { 0 } + 7 * x as u16
    };
    // SAFETY: valid pointers throughout; each handle is destroyed once.
    unsafe {
        let mut p: *mut AfPipeline = ptr::null_mut();
        let t = path("t.json");
        assert_eq!(
            af_pipeline_create_with_align_table(&config, t.as_ptr(), &mut p),
            AF_OK
        );
        let d = config.swing_um / config.planes as f32;
        let mut buf = vec![0u8; w * h * 2];
        for k in 0..n {
            for y in 0..h {
                for x in 0..w {
                    buf[(y * w + x) * 2..][..2].copy_from_slice(&value(k, x, y).to_ne_bytes());
                }
            }
            let z = (k as f32 + 0.5) * d;
            assert_eq!(
                af_pipeline_push(p, buf.as_ptr(), buf.len(), w * 2, z),
                AF_OK
            );
        }
        let mut r = std::mem::zeroed::<AfResult>();
        assert_eq!(af_pipeline_wait(p, 10_000, &mut r), AF_OK);
        assert_eq!(r.planes_pushed, 10);
        let aif = std::slice::from_raw_parts(r.aif.cast::<u16>(), w * h);
        for y in 0..h {
            for x in 0..w {
                // The last column no plane covers: it takes no part in any
                // plane's selection, the tie goes to the first plane pushed,
                // whose warp repeats the frame's border there.
                let want = if x + 1 < w {
                    value(6, x + 1, y)
                } else {
                    value(0, w - 1, y)
                };
                assert_eq!(aif[y * w + x], want, "({x}, {y})");
            }
        }
        af_pipeline_destroy(p);

        for (name, code, message) in [
            (
                "wrong_n.json",
                AF_ERR_INVALID,
                "11 planes of 32x24, the stack has 10",
            ),
            ("corrupt.json", AF_ERR_OTHER, "not an alignment table"),
            ("missing.json", AF_ERR_OTHER, "I/O error"),
        ] {
            let mut p: *mut AfPipeline = ptr::dangling_mut();
            let t = path(name);
            assert_eq!(
                af_pipeline_create_with_align_table(&config, t.as_ptr(), &mut p),
                code,
                "{name}"
            );
            assert!(p.is_null());
            assert!(last_error().contains(message), "{name}: {}", last_error());
        }
        let mut p: *mut AfPipeline = ptr::null_mut();
        assert_eq!(
            af_pipeline_create_with_align_table(&config, ptr::null(), &mut p),
            AF_ERR_NULL
        );
        assert!(last_error().contains("table_path"));
    }
}

#[test]
fn the_latency_bound_is_set_and_shed_sweeps_read_through_the_abi() {
    let mut config = default_config();
    config.back_pressure = AF_DROP_NEWEST_FRAME;
    // SAFETY: valid pointers or null, as the ABI allows; destroyed once.
    unsafe {
        let mut shed = 7u64;
        assert_eq!(
            af_pipeline_set_max_latency_ms(ptr::null_mut(), 5),
            AF_ERR_NULL
        );
        assert_eq!(
            af_pipeline_shed_sweeps(ptr::null_mut(), &mut shed),
            AF_ERR_NULL
        );
        let mut p: *mut AfPipeline = ptr::null_mut();
        assert_eq!(af_pipeline_create(&config, &mut p), AF_OK);
        assert_eq!(af_pipeline_shed_sweeps(p, ptr::null_mut()), AF_ERR_NULL);
        for ms in [
            10_000,
            AF_MAX_LATENCY_NONE,
            AF_MAX_LATENCY_TWO_SWEEPS,
            60_000,
        ] {
            assert_eq!(af_pipeline_set_max_latency_ms(p, ms), AF_OK, "{ms}");
        }
        // Beyond a day: rejected, the bound in force stays.
        assert_eq!(
            af_pipeline_set_max_latency_ms(p, 100_000_000),
            AF_ERR_INVALID
        );
        assert!(last_error().contains("max latency"), "{}", last_error());
        let (w, h) = (config.width as usize, config.height as usize);
        let buf = vec![0u8; w * h * 2];
        let d = config.swing_um / config.planes as f32;
        for k in 0..config.planes {
            let z = (k as f32 + 0.5) * d;
            assert_eq!(
                af_pipeline_push(p, buf.as_ptr(), buf.len(), w * 2, z),
                AF_OK
            );
        }
        let mut r = std::mem::zeroed::<AfResult>();
        assert_eq!(af_pipeline_wait(p, 10_000, &mut r), AF_OK);
        // One sweep well within 60 s: nothing shed.
        assert!(r.latency_us < 60e6);
        assert_eq!(af_pipeline_close(p), AF_OK);
        assert_eq!(af_pipeline_shed_sweeps(p, &mut shed), AF_OK);
        let mut s = AfStats::default();
        assert_eq!(af_pipeline_stats(p, &mut s), AF_OK);
        assert_eq!((shed, s.sweeps_dropped, s.sweeps_out), (0, 0, 1));
        af_pipeline_destroy(p);
    }
}
