//! End-to-end tests of `allfocus batch`: good and bad stacks recorded, resume
//! after a killed run, Ctrl-C, shards and their merge, manifests.
#![cfg(feature = "cli")]

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant, SystemTime};

use serde_json::Value;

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

fn command(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_allfocus"));
    c.args(args)
        .env("XDG_RUNTIME_DIR", runtime_dir())
        .env_remove("RUST_LOG");
    c
}

fn allfocus(args: &[&str]) -> Output {
    command(args).output().unwrap()
}

fn spawn(args: &[&str]) -> Child {
    command(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Writes `n` textured w×h grey PNG frames into `dir`; frame k is sharp where
/// `(x + seed) / 8 % n == k`. Their mtime is set an hour back, so that any
/// output written later is newer whatever the file system's clock tick.
fn write_stack(dir: &Path, n: u32, w: u32, h: u32, seed: u32) {
    fs::create_dir_all(dir).unwrap();
    for k in 0..n {
        let img = image::GrayImage::from_fn(w, h, |x, y| {
            let hash = (x.wrapping_mul(73856093) ^ y.wrapping_mul(19349663) ^ seed)
                .wrapping_mul(2654435761);
            let noise = (hash >> 24) as i32 - 128;
            let amp = if (x + seed) / 8 % n == k { 100 } else { 10 };
            image::Luma([(128 + amp * noise / 128) as u8])
        });
        let p = dir.join(format!("f{k}.png"));
        img.save(&p).unwrap();
        age(&p);
    }
}

fn age(p: &Path) {
    let past = SystemTime::now() - Duration::from_secs(3600);
    fs::File::options()
        .write(true)
        .open(p)
        .unwrap()
        .set_modified(past)
        .unwrap();
}

fn report(path: &Path) -> Value {
    serde_json::from_str(&fs::read_to_string(path).unwrap()).unwrap()
}

/// name → row of a batch report.
fn rows(report: &Value) -> BTreeMap<String, Value> {
    report["stacks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["name"].as_str().unwrap().to_string(), r.clone()))
        .collect()
}

fn status(row: &Value) -> &str {
    row["status"].as_str().unwrap()
}

/// Every file under `dir`, relative, with its bytes; `summary.json` without
/// its timings (they differ from run to run).
fn tree(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for e in fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
                continue;
            }
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            if name.starts_with("batch") {
                continue;
            }
            let mut bytes = fs::read(&p).unwrap();
            if name == "summary.json" {
                let mut v: Value = serde_json::from_slice(&bytes).unwrap();
                v.as_object_mut().unwrap().remove("timings");
                bytes = serde_json::to_vec(&v).unwrap();
            }
            out.insert(p.strip_prefix(root).unwrap().to_path_buf(), bytes);
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

fn has_temp_files(dir: &Path) -> bool {
    tree(dir)
        .keys()
        .any(|p| p.to_string_lossy().ends_with(".tmp"))
}

/// A root of `count` stacks `sNN` (two of them nested under `day2/`).
fn many_stacks(root: &Path, count: u32, n: u32, w: u32, h: u32) -> Vec<String> {
    (0..count)
        .map(|i| {
            let name = if i % 5 == 4 {
                format!("day2/s{i:02}")
            } else {
                format!("s{i:02}")
            };
            write_stack(&root.join(&name), n, w, h, i);
            name
        })
        .collect()
}

#[test]
fn good_and_bad_stacks_are_each_recorded() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    write_stack(&root.join("good"), 5, 32, 24, 1);
    write_stack(&root.join("day2/good"), 5, 32, 24, 2);
    // A truncated PNG.
    write_stack(&root.join("corrupt"), 5, 32, 24, 3);
    let f = root.join("corrupt/f2.png");
    let bytes = fs::read(&f).unwrap();
    fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
    // One frame of another size.
    write_stack(&root.join("mismatched"), 5, 32, 24, 4);
    write_stack(&root.join("tmp-other"), 1, 30, 24, 5);
    fs::rename(
        root.join("tmp-other/f0.png"),
        root.join("mismatched/f4.png"),
    )
    .unwrap();
    fs::remove_dir(root.join("tmp-other")).unwrap();
    // A multi-page TIFF is a stack of its own; a folder without images none.
    let pages: Vec<allfocus::Frame> = (0..4)
        .map(|k| {
            let data = (0..32 * 24u32)
                .map(|i| (i.wrapping_mul(2654435761) >> (20 + k)) as u8)
                .collect();
            allfocus::Frame::gray8(32, 24, data).unwrap()
        })
        .collect();
    allfocus::io::write_multipage_tiff(root.join("day2/sweep.tif"), pages.iter().map(|f| f.view()))
        .unwrap();
    fs::create_dir_all(root.join("notes")).unwrap();
    fs::write(root.join("notes/readme.txt"), "not a stack").unwrap();

    // The output folder may lie inside ROOT: it is never taken as a stack.
    let out = root.join("results");
    let o = allfocus(&["batch", s(&root), "--out", s(&out), "--backend", "cpu"]);
    assert!(!o.status.success(), "a failed stack fails the batch");
    let err = stderr(&o);
    assert!(err.contains("failed: corrupt: "), "{err}");
    assert!(err.contains("failed: mismatched: "), "{err}");
    let last = err.lines().last().unwrap();
    assert!(last.starts_with("error: 2 of 5 stacks failed"), "{err}");
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.starts_with("batch: 5 stacks in "), "{table}");

    let rep = report(&out.join("batch.json"));
    assert_eq!(rep["counts"]["total"], 5);
    assert_eq!(rep["counts"]["ok"], 3);
    assert_eq!(rep["counts"]["failed"], 2);
    assert_eq!(rep["interrupted"], false);
    let r = rows(&rep);
    let names: Vec<&str> = r.keys().map(String::as_str).collect();
    assert_eq!(
        names,
        ["corrupt", "day2/good", "day2/sweep", "good", "mismatched"]
    );
    for name in ["good", "day2/good"] {
        let row = &r[name];
        assert_eq!(status(row), "ok");
        assert_eq!(
            (row["planes"].as_u64(), row["width"].as_u64()),
            (Some(5), Some(32))
        );
        assert_eq!(row["height"], 24);
        assert!(row["error"].is_null());
        for t in ["decode_s", "compute_s", "encode_s", "total_s"] {
            assert!(row[t].as_f64().unwrap() >= 0.0, "{t}");
        }
        assert!(out.join(name).join("summary.json").is_file());
    }
    assert_eq!(r["day2/sweep"]["planes"], 4);
    assert!(out.join("day2/sweep/aif.png").is_file());
    assert!(r["corrupt"]["error"].as_str().unwrap().contains("f2.png"));
    assert!(r["mismatched"]["error"]
        .as_str()
        .unwrap()
        .contains("does not match"));
    for name in ["corrupt", "mismatched"] {
        assert_eq!(status(&r[name]), "failed");
        assert!(!out.join(name).exists(), "no output for a failed stack");
    }
    assert!(!has_temp_files(&out));

    // The CSV has the same rows, the quoted error included.
    let csv = fs::read_to_string(out.join("batch.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next().unwrap(),
        "name,input,output,status,planes,width,height,decode_s,compute_s,encode_s,total_s,error,skipped"
    );
    assert_eq!(lines.clone().count(), 5);
    assert!(lines.any(|l| l.starts_with("good,") && l.contains(",ok,5,32,24,")));

    // A batch stack's outputs are those of `allfocus stack` on the same folder.
    let single = tmp.path().join("single");
    let o = allfocus(&[
        "stack",
        s(&root.join("good")),
        "--out",
        s(&single),
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(tree(&single), tree(&out.join("good")));

    // Resuming skips the good stacks and retries the bad ones.
    let o = allfocus(&[
        "batch",
        s(&root),
        "--out",
        s(&out),
        "--backend",
        "cpu",
        "--resume",
    ]);
    assert!(!o.status.success());
    let rep = report(&out.join("batch.json"));
    assert_eq!(rep["counts"]["skipped"], 3);
    assert_eq!(rep["counts"]["failed"], 2);
    assert_eq!(rows(&rep).len(), 5);
}

/// The number of `summary.json` files under `dir`.
#[test]
fn stacks_of_a_batch_give_what_stack_gives_alone() {
    // One job: every stack after the first reuses the stacker of the one
    // before (same size), a failed stack's among them.
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let names = many_stacks(&root, 4, 6, 37, 21);
    write_stack(&root.join("s01b"), 6, 37, 21, 9);
    let f = root.join("s01b/f3.png");
    let bytes = fs::read(&f).unwrap();
    fs::write(&f, &bytes[..bytes.len() / 3]).unwrap();
    write_stack(&root.join("s02b"), 6, 40, 21, 7); // another size
    let out = tmp.path().join("out");
    let o = allfocus(&[
        "batch",
        s(&root),
        "--out",
        s(&out),
        "--backend",
        "cpu",
        "--jobs",
        "1",
    ]);
    assert!(!o.status.success(), "s01b fails");
    for name in names.iter().map(String::as_str).chain(["s02b"]) {
        let alone = tmp.path().join("alone").join(name);
        let o = allfocus(&[
            "stack",
            s(&root.join(name)),
            "--out",
            s(&alone),
            "--backend",
            "cpu",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        for file in [
            "aif.png",
            "height.png",
            "index.png",
            "depth.tif",
            "confidence.tif",
        ] {
            assert_eq!(
                fs::read(out.join(name).join(file)).unwrap(),
                fs::read(alone.join(file)).unwrap(),
                "{name}/{file}"
            );
        }
    }
}

fn summaries(dir: &Path) -> usize {
    let Ok(entries) = fs::read_dir(dir) else {
        return 0;
    };
    entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .map(|p| {
            if p.is_dir() {
                summaries(&p)
            } else {
                usize::from(p.ends_with("summary.json"))
            }
        })
        .sum()
}

/// Waits until `count` stacks under `out` have their `summary.json` (or the
/// child ended).
fn wait_for_outputs(child: &mut Child, out: &Path, count: usize) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while Instant::now() < deadline {
        if child.try_wait().unwrap().is_some() {
            return;
        }
        if summaries(out) >= count {
            return;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[test]
fn resume_after_a_killed_run_gives_the_uninterrupted_outputs() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let names = many_stacks(&root, 30, 6, 96, 64);
    let reference = tmp.path().join("reference");
    let o = allfocus(&[
        "batch",
        s(&root),
        "--out",
        s(&reference),
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));

    let out = tmp.path().join("out");
    let args = [
        "batch",
        s(&root),
        "--out",
        s(&out),
        "--backend",
        "cpu",
        "--jobs",
        "1",
    ];
    let mut child = spawn(&args);
    wait_for_outputs(&mut child, &out, 5);
    let finished_early = child.try_wait().unwrap().is_some();
    child.kill().unwrap();
    child.wait().unwrap();
    if !finished_early {
        assert!(
            !out.join("batch.json").exists(),
            "killed before the report was written"
        );
    }

    let mut resume = args.to_vec();
    resume.push("--resume");
    let o = allfocus(&resume);
    assert!(o.status.success(), "{}", stderr(&o));
    let r = rows(&report(&out.join("batch.json")));
    assert_eq!(r.len(), names.len());
    let skipped = r.values().filter(|row| status(row) == "skipped").count();
    let ok = r.values().filter(|row| status(row) == "ok").count();
    assert_eq!(skipped + ok, names.len());
    assert!(skipped >= 5, "the stacks done before the kill are skipped");
    if !finished_early {
        assert!(ok >= 1, "the rest are stacked");
    }
    for row in r.values().filter(|row| status(row) == "skipped") {
        assert_eq!(row["planes"], 6);
        assert_eq!(row["width"], 96);
    }
    assert!(!has_temp_files(&out));
    assert_eq!(tree(&out), tree(&reference));

    // A second resume skips everything; new parameters redo everything; a
    // changed input redoes its stack only.
    let o = allfocus(&resume);
    assert!(o.status.success());
    let rep = report(&out.join("batch.json"));
    assert_eq!(rep["counts"]["skipped"].as_u64(), Some(names.len() as u64));
    let f = root.join("s03/f1.png");
    fs::write(&f, fs::read(&f).unwrap()).unwrap();
    let o = allfocus(&resume);
    assert!(o.status.success());
    let r = rows(&report(&out.join("batch.json")));
    assert_eq!(status(&r["s03"]), "ok");
    assert_eq!(r.values().filter(|row| status(row) == "ok").count(), 1);
    let mut changed = resume.clone();
    changed.extend(["--area-radius", "1"]);
    let o = allfocus(&changed);
    assert!(o.status.success());
    let rep = report(&out.join("batch.json"));
    assert_eq!(rep["counts"]["ok"].as_u64(), Some(names.len() as u64));
    changed.extend(["--measure", "mlap"]);
    let o = allfocus(&changed);
    assert!(o.status.success());
    let rep = report(&out.join("batch.json"));
    assert_eq!(rep["counts"]["ok"].as_u64(), Some(names.len() as u64));
    assert_eq!(rep["parameters"]["measure"], "mlap");
    // Other alignment settings make a result stale too.
    for flags in [
        &["--align-model", "translation"][..],
        &["--align-reference", "2"],
        &["--crop"],
        &["--align", "none"],
    ] {
        changed.extend(flags.iter().copied());
        let o = allfocus(&changed);
        assert!(o.status.success(), "{flags:?}: {}", stderr(&o));
        let rep = report(&out.join("batch.json"));
        assert_eq!(
            rep["counts"]["ok"].as_u64(),
            Some(names.len() as u64),
            "{flags:?}"
        );
    }
    let o = allfocus(&changed);
    assert!(o.status.success());
    let rep = report(&out.join("batch.json"));
    assert_eq!(rep["counts"]["skipped"].as_u64(), Some(names.len() as u64));
}

#[cfg(unix)]
#[test]
fn interrupt_finishes_the_stacks_in_flight_and_records_the_rest() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let names = many_stacks(&root, 30, 6, 96, 64);
    let out = tmp.path().join("out");
    let mut child = spawn(&[
        "batch",
        s(&root),
        "--out",
        s(&out),
        "--backend",
        "cpu",
        "--jobs",
        "1",
    ]);
    wait_for_outputs(&mut child, &out, 5);
    // The shell's builtin `kill`: no procps needed.
    let sent = Command::new("sh")
        .args(["-c", &format!("kill -INT {}", child.id())])
        .status()
        .unwrap();
    assert!(sent.success());
    let o = child.wait_with_output().unwrap();
    let rep = report(&out.join("batch.json"));
    let r = rows(&rep);
    assert_eq!(r.len(), names.len(), "every stack has a row");
    let not_run: Vec<&String> = r.keys().filter(|n| status(&r[*n]) == "not_run").collect();
    if not_run.is_empty() {
        // The batch ended before the signal arrived.
        assert!(o.status.success());
        return;
    }
    assert!(!o.status.success());
    assert_eq!(rep["interrupted"], true);
    let err = stderr(&o);
    assert!(
        err.lines()
            .last()
            .unwrap()
            .starts_with("error: interrupted: "),
        "{err}"
    );
    for (name, row) in &r {
        match status(row) {
            "ok" => assert!(out.join(name).join("summary.json").is_file()),
            "not_run" => assert!(!out.join(name).exists(), "{name} has outputs"),
            other => panic!("{name}: unexpected status {other}"),
        }
    }
    assert!(!has_temp_files(&out));
}

#[test]
fn shards_partition_the_stacks_and_merge_back() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let mut names = many_stacks(&root, 8, 3, 16, 12);
    names.sort();
    let out = tmp.path().join("out");
    // 1-based indices, as `sbatch --array=1-3` gives: 3/3 is shard 0.
    let mut seen = Vec::new();
    for i in 1..=3 {
        let shard = format!("{i}/3");
        let o = allfocus(&[
            "batch",
            s(&root),
            "--out",
            s(&out),
            "--shard",
            &shard,
            "--backend",
            "cpu",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let rep = report(&out.join(format!("batch.shard-{i}-of-3.json")));
        assert_eq!(rep["shard"]["index"], i);
        assert_eq!(rep["batch_stacks"], 8);
        let mine: Vec<String> = rows(&rep).into_keys().collect();
        let want: Vec<String> = names
            .iter()
            .enumerate()
            .filter(|(k, _)| k % 3 == i % 3)
            .map(|(_, n)| n.clone())
            .collect();
        assert_eq!(
            mine, want,
            "shard {shard}: positions {i} mod 3 in name order"
        );
        assert!(out.join(format!("batch.shard-{i}-of-3.csv")).is_file());
        seen.extend(mine);
    }
    seen.sort();
    assert_eq!(seen, names, "no stack twice, none missing");

    let merged = tmp.path().join("merged");
    let o = allfocus(&["batch", "--merge", s(&out), "--out", s(&merged)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rep = report(&merged.join("batch.json"));
    assert_eq!(rep["merged_from"].as_array().unwrap().len(), 3);
    assert_eq!(rep["counts"]["ok"], 8);
    let merged_names: Vec<String> = rep["stacks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(merged_names, names, "sorted by name");
    let csv = fs::read_to_string(merged.join("batch.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 8);

    // The same shard twice, or a shard missing, is refused.
    let file = |i: u32| out.join(format!("batch.shard-{i}-of-3.json"));
    let (f1, f2, f3) = (file(1), file(2), file(3));
    let o = allfocus(&[
        "batch",
        "--merge",
        s(&f1),
        s(&f2),
        s(&f3),
        s(&f1),
        "--out",
        s(&merged),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).starts_with("error: "), "{}", stderr(&o));
    let o = allfocus(&["batch", "--merge", s(&f1), s(&f2), "--out", s(&merged)]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("missing"), "{}", stderr(&o));
    // 0/3 covers the same stacks as 3/3: merging both finds them twice.
    let o = allfocus(&[
        "batch",
        s(&root),
        "--out",
        s(&out),
        "--shard",
        "0/3",
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success());
    let o = allfocus(&["batch", "--merge", s(&out), "--out", s(&merged)]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("same shard"), "{}", stderr(&o));
}

#[test]
fn manifests_list_stacks_explicitly() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_stack(&data.join("a/x"), 3, 16, 12, 1);
    write_stack(&data.join("b/x"), 3, 16, 12, 2);
    write_stack(&data.join("c"), 3, 16, 12, 3);
    let text = tmp.path().join("stacks.txt");
    fs::write(&text, "# two stacks\ndata/a/x\n\n  data/b/x  \n").unwrap();
    let out = tmp.path().join("out");
    let o = allfocus(&["batch", s(&text), "--out", s(&out), "--backend", "cpu"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let names: Vec<String> = rows(&report(&out.join("batch.json"))).into_keys().collect();
    assert_eq!(
        names,
        ["a/x", "b/x"],
        "named relative to their common folder"
    );

    let json = tmp.path().join("stacks.json");
    let c = data.join("c");
    fs::write(
        &json,
        serde_json::json!([{"input": "data/a/x", "name": "first"}, s(&c), "data/missing"])
            .to_string(),
    )
    .unwrap();
    let out = tmp.path().join("out2");
    let o = allfocus(&["batch", s(&json), "--out", s(&out), "--backend", "cpu"]);
    assert!(!o.status.success(), "the missing stack fails");
    let r = rows(&report(&out.join("batch.json")));
    assert_eq!(status(&r["first"]), "ok");
    assert_eq!(status(&r["c"]), "ok");
    assert_eq!(status(&r["missing"]), "failed");
    assert!(out.join("first/aif.png").is_file());
}

/// Each stack's folder is read as a numbered series, as `stack` reads it:
/// a stray reference image is skipped and named in the report.
#[test]
fn batch_skips_strays_per_stack_and_reports_them() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("exp");
    write_stack(&root.join("a"), 4, 40, 24, 1);
    write_stack(&root.join("b"), 4, 40, 24, 2);
    fs::copy(root.join("a/f0.png"), root.join("a/reference.png")).unwrap();
    let out = tmp.path().join("res");
    let o = allfocus(&["batch", s(&root), "--out", s(&out)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r = rows(&report(&out.join("batch.json")));
    assert_eq!(r["a"]["planes"], 4);
    assert_eq!(r["a"]["skipped"].as_array().unwrap().len(), 1);
    assert!(r["a"]["skipped"][0]
        .as_str()
        .unwrap()
        .ends_with("reference.png"));
    assert!(r["b"]["skipped"].as_array().unwrap().is_empty());
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("a: skipped 1 file") && stdout.contains("reference.png"),
        "{stdout}"
    );
    let csv = fs::read_to_string(out.join("batch.csv")).unwrap();
    assert!(
        csv.lines()
            .any(|l| l.starts_with("a,") && l.ends_with(",reference.png")),
        "{csv}"
    );
}
