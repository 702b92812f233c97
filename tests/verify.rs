//! `allfocus verify` end to end: a passing run's JUnit and JSON, a GPU
//! result perturbed on purpose (the hidden, test-only switch) caught and
//! reported with its images, the user's frames, and no adapter (an error,
//! or a skip with `--allow-no-gpu`). With no adapter the GPU tests print a
//! SKIP line and pass, unless `ALLFOCUS_REQUIRE_GPU=1` makes them fail.
#![cfg(feature = "cli")]

use std::path::Path;
use std::process::{Command, Output};

use allfocus::verify::{Report, Status};
use allfocus::Frame;

fn allfocus(args: &[&str], env: &[(&str, &str)], runtime: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_allfocus"))
        .args(args)
        .env("XDG_RUNTIME_DIR", runtime)
        .env_remove("RUST_LOG")
        .envs(env.iter().copied())
        .output()
        .unwrap()
}

fn runtime_dir() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o700)).unwrap();
    }
    dir
}

/// Whether `allfocus info` sees an adapter (with `env`); without one a
/// GPU test skips, or fails under `ALLFOCUS_REQUIRE_GPU=1`.
fn has_adapter(env: &[(&str, &str)], runtime: &Path) -> bool {
    let o = allfocus(&["info", "--json"], env, runtime);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let info: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    !info["adapters"].as_array().unwrap().is_empty()
}

fn gpu_or_skip(runtime: &Path) -> bool {
    if has_adapter(&[], runtime) {
        return true;
    }
    if std::env::var("ALLFOCUS_REQUIRE_GPU").is_ok_and(|v| v == "1") {
        panic!("ALLFOCUS_REQUIRE_GPU=1 but no GPU adapter");
    }
    println!("SKIP: no GPU adapter (set ALLFOCUS_REQUIRE_GPU=1 to fail instead)");
    false
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A minimal well-formedness check of XML: declaration, balanced tags,
/// quoted attributes, escaped text. Returns the start tags' names.
fn xml_tags(x: &str) -> Vec<String> {
    let body = x
        .strip_prefix("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n")
        .expect("declaration");
    let (mut open, mut tags) = (Vec::<String>::new(), Vec::new());
    let mut rest = body;
    while let Some(lt) = rest.find('<') {
        let text = &rest[..lt];
        assert!(!text.contains('>'), "unescaped > in {text:?}");
        for amp in text.match_indices('&') {
            let ent = &text[amp.0..];
            assert!(
                ["&amp;", "&lt;", "&gt;", "&quot;", "&apos;"]
                    .iter()
                    .any(|e| ent.starts_with(e)),
                "{ent:?}"
            );
        }
        let gt = rest[lt..].find('>').expect("a closed tag") + lt;
        let tag = &rest[lt + 1..gt];
        assert!(!tag.contains('<'), "{tag:?}");
        assert_eq!(tag.matches('"').count() % 2, 0, "{tag:?}");
        if let Some(name) = tag.strip_prefix('/') {
            assert_eq!(open.pop().as_deref(), Some(name), "mismatched </{name}>");
        } else {
            let name = tag
                .split_whitespace()
                .next()
                .unwrap()
                .trim_end_matches('/')
                .to_string();
            if !tag.ends_with('/') {
                open.push(name.clone());
            }
            tags.push(name);
        }
        rest = &rest[gt + 1..];
    }
    assert!(open.is_empty(), "unclosed {open:?}");
    assert!(rest.trim().is_empty());
    tags
}

#[test]
fn a_passing_run_writes_junit_and_json() {
    let rt = runtime_dir();
    if !gpu_or_skip(rt.path()) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let junit = dir.path().join("verify.xml");
    let out = dir.path().join("out");
    let o = allfocus(
        &[
            "verify",
            "--random",
            "14",
            "--seed",
            "5",
            "--sizes",
            "40,90",
            "--json",
            "--junit",
            junit.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        &[],
        rt.path(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let report: Report = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (report.status, report.passed, report.failed),
        (Status::Pass, 14, 0)
    );
    assert_eq!(report.seed, Some(5));
    assert_eq!(report.stages, ["stack", "warp", "warped-stack"]);
    assert!(report.not_covered.iter().any(|n| n.stage == "depth-filter"));
    let cases = &report.adapters[0].cases;
    assert!(
        cases.iter().any(|c| c.bands.is_some_and(|b| b >= 2)),
        "no banded case"
    );
    let x = std::fs::read_to_string(&junit).unwrap();
    let tags = xml_tags(&x);
    assert_eq!(tags.iter().filter(|t| *t == "testcase").count(), 14);
    assert!(!tags.iter().any(|t| t == "failure" || t == "error"), "{x}");
    // Nothing differs, so no images.
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0);
}

#[test]
fn a_perturbed_gpu_result_is_caught_and_reported() {
    let rt = runtime_dir();
    if !gpu_or_skip(rt.path()) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let junit = dir.path().join("verify.xml");
    let o = allfocus(
        &[
            "verify",
            "--random",
            "3",
            "--sizes",
            "30",
            "--formats",
            "gray8",
            "--json",
            "--junit",
            junit.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--test-only-perturb-gpu-readback",
        ],
        &[],
        rt.path(),
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.lines()
            .last()
            .unwrap()
            .starts_with("error: verify: 3 of 3 cases"),
        "{err}"
    );
    let report: Report = serde_json::from_slice(&o.stdout).unwrap();
    assert!(report.perturbed);
    assert_eq!((report.status, report.failed), (Status::Fail, 3));
    for c in &report.adapters[0].cases {
        assert_eq!(c.status, Status::Fail, "{c:?}");
        // One pixel: the centre of the AIF (or of the first warped frame).
        let m = &c.mismatches[..];
        assert_eq!(m.len(), 1, "{m:?}");
        assert!(
            m[0].output == "aif" || m[0].output.starts_with("warped"),
            "{m:?}"
        );
        assert_eq!(m[0].count, 1);
        let p = &m[0].first[0];
        assert_eq!((p.cpu[0] as u32) ^ 1, p.gpu[0] as u32);
        assert!(err.contains(&format!("FAIL {}", c.name)), "{err}");
        assert!(err.contains(&format!("(x={}, y={})", p.x, p.y)), "{err}");
        for side in ["cpu", "gpu", "diff"] {
            let f = out
                .join(&c.name)
                .join(format!("{}_{side}.png", m[0].output));
            assert!(f.is_file(), "{} missing", f.display());
        }
        let diff =
            allfocus::io::read_image(out.join(&c.name).join(format!("{}_diff.png", m[0].output)))
                .unwrap();
        let view = diff.view();
        let marked: Vec<usize> = (0..(diff.width() * diff.height()) as usize)
            .filter(|&i| view.focus_value(i) == 255)
            .collect();
        assert_eq!(marked, [(p.y * diff.width() + p.x) as usize]);
    }
    let tags = xml_tags(&std::fs::read_to_string(&junit).unwrap());
    assert_eq!(tags.iter().filter(|t| *t == "failure").count(), 3);
}

#[test]
fn the_users_frames_are_verified() {
    let rt = runtime_dir();
    if !gpu_or_skip(rt.path()) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut paths = Vec::new();
    for k in 0..4u32 {
        let v = (0..48 * 32)
            .map(|i: u32| ((i * 7 + k * 13) % 255) as u16 * 200)
            .collect();
        let p = dir.path().join(format!("f{k}.png"));
        allfocus::io::write_png(&p, &Frame::gray16(48, 32, v).unwrap()).unwrap();
        paths.push(p.to_str().unwrap().to_string());
    }
    let out = dir.path().join("out");
    let mut args = vec!["verify", "--json", "--out", out.to_str().unwrap()];
    args.extend(paths.iter().map(|s| s.as_str()));
    let o = allfocus(&args, &[], rt.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let report: Report = serde_json::from_slice(&o.stdout).unwrap();
    let names: Vec<&str> = report.adapters[0]
        .cases
        .iter()
        .map(|c| c.name.as_str())
        .collect();
    assert!(
        names.contains(&"frames-stack-iqm-up") && names.contains(&"frames-warp"),
        "{names:?}"
    );
    assert_eq!(report.failed, 0);
}

/// Bad input is one `error:` line; so is a missing adapter, unless
/// `--allow-no-gpu` makes it a reported skip (never a pass).
#[test]
fn bad_input_and_no_adapter() {
    let rt = runtime_dir();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let out = out.to_str().unwrap();
    for args in [
        &["verify", "--out", out][..],
        &["verify", "--random", "2", "--sizes", "0", "--out", out],
        &["verify", "/does/not/exist.png", "--out", out],
    ] {
        let o = allfocus(args, &[], rt.path());
        assert!(!o.status.success());
        let err = stderr(&o);
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(err.starts_with("error: "), "{err}");
    }
    // The Vulkan loader told of no driver: wgpu sees no adapter.
    let none = [
        ("VK_ICD_FILENAMES", "/nonexistent.json"),
        ("VK_DRIVER_FILES", "/nonexistent.json"),
    ];
    if !cfg!(target_os = "linux") || has_adapter(&none, rt.path()) {
        println!("SKIP: cannot hide the adapters here");
        return;
    }
    let junit = dir.path().join("skip.xml");
    let o = allfocus(&["verify", "--random", "2", "--out", out], &none, rt.path());
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.starts_with("error: verify needs a GPU adapter") && err.contains("no GPU adapter"),
        "{err}"
    );
    let o = allfocus(
        &[
            "verify",
            "--random",
            "2",
            "--allow-no-gpu",
            "--json",
            "--junit",
            junit.to_str().unwrap(),
            "--out",
            out,
        ],
        &none,
        rt.path(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).starts_with("skip: no GPU adapter"),
        "{}",
        stderr(&o)
    );
    let report: Report = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (report.status, report.passed, report.skipped),
        (Status::Skipped, 0, 1)
    );
    let tags = xml_tags(&std::fs::read_to_string(&junit).unwrap());
    assert!(tags.iter().any(|t| t == "skipped"), "{tags:?}");
}
