//! `allfocus locate` and `allfocus track` end to end: outputs with
//! `truth.json`'s fields, the three kinds of input, one-line errors.
#![cfg(feature = "cli")]

use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;

fn allfocus(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_allfocus"))
        .args(args)
        .env_remove("RUST_LOG")
        .output()
        .unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn ok(out: &Output) {
    assert!(
        out.status.success(),
        "stdout: {}\nstderr: {}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn dist(a: &Value, b: &Value) -> f64 {
    let v = |x: &Value, i: usize| x[i].as_f64().unwrap();
    (v(a, 0) - v(b, 0)).hypot(v(a, 1) - v(b, 1))
}

#[test]
fn locate_a_simulated_hand_matches_its_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    ok(&allfocus(&[
        "simulate",
        "--scene",
        "microhand",
        "--seed",
        "2",
        "--size",
        "384x384",
        "--sphere-diameter",
        "40",
        "--out",
        s(&scene),
    ]));
    let out = tmp.path().join("loc");
    ok(&allfocus(&["locate", s(&scene), "--out", s(&out)]));
    let report = json(&out.join("locate.json"));
    let truth = json(&scene.join("truth.json"));
    assert_eq!(report["method"], "ltpm");
    assert_eq!(report["layout"], "vertical");
    let fingers = report["fingers"].as_array().unwrap();
    assert_eq!(fingers.len(), 2, "{report}");
    for f in fingers {
        let t = truth["fingers"]
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["name"] == f["name"])
            .unwrap();
        assert!(dist(&f["tip_um"], &t["tip_um"]) < 1.5, "{f} vs {t}");
        let dz = f["tip_um"][2].as_f64().unwrap() - t["tip_um"][2].as_f64().unwrap();
        assert!(dz.abs() < 2.0, "{dz}");
        assert!(f["inclination_deg"].is_number());
        assert!(f["pattern"].is_string());
    }
    let sphere = &report["spheres"][0];
    let ts = &truth["spheres"][0];
    assert!(dist(&sphere["center_um"], &ts["center_um"]) < 2.0);
    assert!(
        (sphere["radius_um"].as_f64().unwrap() - ts["radius_um"].as_f64().unwrap()).abs() < 2.0
    );
    assert!(out.join("overlay.png").is_file());

    // The same sweep from a `stack` result folder (LTPM and spheres only).
    let stacked = tmp.path().join("stacked");
    ok(&allfocus(&[
        "stack",
        s(&scene),
        "--backend",
        "cpu",
        "--out",
        s(&stacked),
    ]));
    let out2 = tmp.path().join("loc2");
    ok(&allfocus(&[
        "locate",
        s(&stacked),
        "--um-per-px",
        &truth["um_per_px"].to_string(),
        "--out",
        s(&out2),
    ]));
    let r2 = json(&out2.join("locate.json"));
    assert_eq!(r2["fingers"].as_array().unwrap().len(), 2);
    for (a, b) in fingers.iter().zip(r2["fingers"].as_array().unwrap()) {
        assert!(dist(&a["tip_um"], &b["tip_um"]) < 0.5);
    }
    // The silhouette method needs the focal images.
    let out3 = tmp.path().join("loc3");
    let bad = allfocus(&[
        "locate",
        s(&stacked),
        "--method",
        "silhouette",
        "--out",
        s(&out3),
    ]);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("focal images"), "{err}");
}

#[test]
fn locate_needles_by_silhouette_and_template() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("needles");
    ok(&allfocus(&[
        "simulate",
        "--scene",
        "needles",
        "--seed",
        "5",
        "--size",
        "384x384",
        "--frame",
        "4",
        "--out",
        s(&scene),
    ]));
    let truth = json(&scene.join("truth.json"));
    for method in ["silhouette", "template"] {
        let out = tmp.path().join(method);
        ok(&allfocus(&[
            "locate",
            s(&scene),
            "--method",
            method,
            "--fingers",
            "--out",
            s(&out),
        ]));
        let r = json(&out.join("locate.json"));
        assert_eq!(r["layout"], "horizontal");
        let names: Vec<&str> = r["fingers"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["name"].as_str().unwrap())
            .collect();
        assert_eq!(names, ["upper", "lower"], "{r}");
        for f in r["fingers"].as_array().unwrap() {
            let t = truth["fingers"]
                .as_array()
                .unwrap()
                .iter()
                .find(|t| t["name"] == f["name"])
                .unwrap();
            assert!(
                dist(&f["tip_um"], &t["tip_um"]) < 1.5,
                "{method}: {f} vs {t}"
            );
            let dz = f["tip_um"][2].as_f64().unwrap() - t["tip_um"][2].as_f64().unwrap();
            assert!(dz.abs() < 2.5, "{method}: z off by {dz}");
        }
        // LTPM is for paper B's layout: here it reports why, not a guess.
        assert!(r["not_found"].as_object().unwrap().is_empty());
    }
    let out = tmp.path().join("ltpm");
    ok(&allfocus(&[
        "locate",
        s(&scene),
        "--method",
        "ltpm",
        "--fingers",
        "--out",
        s(&out),
    ]));
    let r = json(&out.join("locate.json"));
    assert!(r["fingers"].as_array().unwrap().is_empty());
    assert!(r["not_found"]["fingers"].is_string());
}

#[test]
fn locate_errors_are_one_line_and_write_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let missing = tmp.path().join("missing");
    for args in [
        vec!["locate", s(&missing), "--out", s(&out)],
        vec!["locate", s(&missing), "--um-per-px", "-1", "--out", s(&out)],
    ] {
        let r = allfocus(&args);
        assert!(!r.status.success());
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(!out.join("locate.json").exists());
    }
}

#[test]
fn track_a_short_simulated_run() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("track");
    ok(&allfocus(&[
        "track",
        "--sim",
        "--frames",
        "4",
        "--size",
        "384x384",
        "--speed",
        "60",
        "--out",
        s(&out),
    ]));
    let summary = json(&out.join("track.json"));
    assert_eq!(summary["sweeps"], 4);
    assert!(
        summary["success_rate"].as_f64().unwrap() >= 0.75,
        "{summary}"
    );
    assert!(summary["search_ms"]["p50"].as_f64().unwrap() > 0.0);
    let csv = std::fs::read_to_string(out.join("track.csv")).unwrap();
    assert_eq!(csv.lines().count(), 5);
}

/// `locate` on a `stack --crop` result reports positions in the reference
/// frame's coordinates: the same tips and sphere, within a pixel, as on the
/// uncropped result, and the rectangle in locate.json.
#[test]
fn locate_on_a_cropped_result_reports_reference_coordinates() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    ok(&allfocus(&[
        "simulate",
        "--scene",
        "microhand",
        "--seed",
        "2",
        "--size",
        "384x384",
        "--sphere-diameter",
        "40",
        "--breathing",
        "0.3",
        "--drift",
        "0.5",
        "--out",
        s(&scene),
    ]));
    let um = json(&scene.join("truth.json"))["um_per_px"]
        .as_f64()
        .unwrap();
    let located = |name: &str, extra: &[&str]| {
        let stacked = tmp.path().join(name);
        let mut args = vec!["stack", s(&scene), "--backend", "cpu", "--out", s(&stacked)];
        args.extend_from_slice(extra);
        ok(&allfocus(&args));
        let out = tmp.path().join(format!("{name}_loc"));
        let um = um.to_string();
        ok(&allfocus(&[
            "locate",
            s(&stacked),
            "--um-per-px",
            &um,
            "--out",
            s(&out),
        ]));
        (
            json(&stacked.join("summary.json")),
            json(&out.join("locate.json")),
        )
    };
    let (_, whole) = located("whole", &[]);
    let (summary, cropped) = located("cropped", &["--crop"]);
    let rect = &summary["alignment"]["crop"];
    assert!(rect[0].as_u64().unwrap() > 0, "{rect}");
    assert_eq!(&cropped["crop"], rect);
    assert!(whole.get("crop").is_none());
    assert_eq!(cropped["width"], summary["width"]);
    let fingers = |r: &Value| r["fingers"].as_array().unwrap().clone();
    assert_eq!(fingers(&whole).len(), 2, "{whole}");
    assert_eq!(fingers(&cropped).len(), 2, "{cropped}");
    for (a, b) in fingers(&whole).iter().zip(&fingers(&cropped)) {
        assert_eq!(a["name"], b["name"]);
        assert!(dist(&a["tip_px"], &b["tip_px"]) < 1.0, "{a} vs {b}");
        assert!(dist(&a["tip_um"], &b["tip_um"]) < um, "{a} vs {b}");
    }
    let (a, b) = (&whole["spheres"][0], &cropped["spheres"][0]);
    assert!(dist(&a["center_px"], &b["center_px"]) < 1.0, "{a} vs {b}");
    assert!(dist(&a["center_um"], &b["center_um"]) < um, "{a} vs {b}");
}
