//! Which files of a folder are the planes of its focal stack.
//!
//! A folder of real data rarely holds only its frames: a reference image
//! (`BoxesAIF.png` beside `Boxes1.png … Boxes30.png`), a published result
//! (`expected.jpg` beside `pcb_001.jpg … pcb_007.jpg`), a thumbnail or a
//! calibration frame. Taking every image as a plane gives a quietly wrong
//! AIF, so a folder is read as a **numbered series**: the image files whose
//! names share a prefix and a suffix around one run of digits, ordered by
//! that number (the natural order of their names when the runs are equally
//! padded). The dominant series is the stack; every other image of the
//! folder is skipped and reported in [`Discovery::skipped`], for the caller
//! to warn about.
//!
//! - A name may hold several digit runs (`stack2_z001.png`): each run is
//!   tried, and the file belongs to the series of the run that varies.
//! - Two series of similar size (the second at least half the first, e.g.
//!   two channels `ch1_z01…` and `ch2_z01…`) are [`Error::InvalidParameter`]
//!   listing them, unless [`DiscoverOptions::series`] names one by prefix.
//! - Gaps in the numbering are reported ([`Discovery::gaps`]);
//!   [`DiscoverOptions::strict`] makes them an error.
//! - A folder without a series of at least two files (names without
//!   numbers) and [`DiscoverOptions::all_files`] take every image, in
//!   natural order of names, as before.
//!
//! Suffixes compare case-insensitively (`.JPG` and `.jpg` are one series);
//! other extensions make other series (a `.jpg` thumbnail of a `.png`
//! series is a stray).

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

use super::{is_image_path, natural_cmp, IMAGE_EXTENSIONS};

/// How a folder's planes are chosen.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DiscoverOptions {
    /// Every image of the folder is a plane (natural order of names), as
    /// before numbered series were recognised.
    pub all_files: bool,
    /// Picks the series whose prefix (the part of the name before the
    /// number) is this, when a folder holds several.
    pub series: Option<String>,
    /// Gaps in the numbering are an error instead of a warning.
    pub strict: bool,
}

/// The planes found in one folder and what was left out.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Discovery {
    /// The folder.
    pub dir: PathBuf,
    /// The frame files, in plane order of the input (before `--descending`).
    pub files: Vec<PathBuf>,
    /// Image files of the folder that are not part of the series.
    pub skipped: Vec<PathBuf>,
    /// The series: its prefix and suffix around the number; `None` when
    /// every image was taken (no series, or [`DiscoverOptions::all_files`]).
    pub series: Option<(String, String)>,
    /// Numbers missing between the series' first and last.
    pub gaps: Vec<u64>,
    /// Numbers that more than one file carries (`img1` and `img01`).
    pub duplicates: Vec<u64>,
}

impl Discovery {
    /// The series as a pattern, `PREFIX#SUFFIX` (`#` for the number).
    pub fn pattern(&self) -> Option<String> {
        self.series.as_ref().map(|(p, s)| format!("{p}#{s}"))
    }

    /// One line for the skipped files (`None` if none): what was skipped
    /// and how to include it.
    pub fn skipped_warning(&self) -> Option<String> {
        if self.skipped.is_empty() {
            return None;
        }
        let names: Vec<String> = self.skipped.iter().map(|p| file_name(p)).collect();
        Some(format!(
            "{}: skipped {} file{} not in the series {}: {} (pass files explicitly, or --all-files)",
            self.dir.display(),
            names.len(),
            if names.len() == 1 { "" } else { "s" },
            self.pattern().unwrap_or_default(),
            names.join(", ")
        ))
    }

    /// One line for gaps and repeated numbers in the series (`None` if none).
    pub fn gap_warning(&self) -> Option<String> {
        let mut parts = Vec::new();
        if !self.gaps.is_empty() {
            parts.push(format!("numbers missing: {}", number_list(&self.gaps)));
        }
        if !self.duplicates.is_empty() {
            parts.push(format!(
                "numbers taken by several files: {}",
                number_list(&self.duplicates)
            ));
        }
        (!parts.is_empty()).then(|| {
            format!(
                "{}: series {} has {}",
                self.dir.display(),
                self.pattern().unwrap_or_default(),
                parts.join("; ")
            )
        })
    }
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// `1, 2, 5-9` (at most 20 entries shown).
fn number_list(numbers: &[u64]) -> String {
    let mut runs: Vec<(u64, u64)> = Vec::new();
    for &n in numbers {
        match runs.last_mut() {
            Some((_, end)) if *end + 1 == n => *end = n,
            _ => runs.push((n, n)),
        }
    }
    let shown: Vec<String> = runs
        .iter()
        .take(20)
        .map(|&(a, b)| {
            if a == b {
                a.to_string()
            } else {
                format!("{a}-{b}")
            }
        })
        .collect();
    let more = if runs.len() > 20 { ", …" } else { "" };
    format!("{}{more}", shown.join(", "))
}

/// The image files of `dir` (hidden files and sub-folders left out).
fn image_files(dir: &Path) -> Result<Vec<(String, PathBuf)>> {
    let mut files = Vec::new();
    for entry in fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let path = entry.path();
        if name.starts_with('.') || !is_image_path(&path) || !path.is_file() {
            continue;
        }
        files.push((name, path));
    }
    if files.is_empty() {
        return Err(Error::Decode {
            path: dir.to_path_buf(),
            message: format!(
                "the directory holds no image files ({})",
                IMAGE_EXTENSIONS.join(", ")
            ),
        });
    }
    files.sort_by(|a, b| natural_cmp(&a.0, &b.0));
    Ok(files)
}

/// The digit runs of `name`: (start, end) byte ranges.
fn digit_runs(name: &str) -> Vec<(usize, usize)> {
    let bytes = name.as_bytes();
    let mut runs = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i].is_ascii_digit() {
            let start = i;
            while i < bytes.len() && bytes[i].is_ascii_digit() {
                i += 1;
            }
            runs.push((start, i));
        } else {
            i += 1;
        }
    }
    runs
}

/// A series key: the prefix as written and the suffix in lower case.
type Key = (String, String);

/// Every series the names could form: key → (index into `names`, number).
fn candidate_series(names: &[&str]) -> BTreeMap<Key, Vec<(usize, u64)>> {
    let mut series: BTreeMap<Key, Vec<(usize, u64)>> = BTreeMap::new();
    for (i, name) in names.iter().enumerate() {
        for (start, end) in digit_runs(name) {
            // Runs too long for a u64 are not frame numbers.
            let Ok(number) = name[start..end].parse::<u64>() else {
                continue;
            };
            let key = (name[..start].to_string(), name[end..].to_ascii_lowercase());
            series.entry(key).or_default().push((i, number));
        }
    }
    series
}

/// The largest series among files not yet `taken`, at least two files:
/// ties go to the key first in order (stable across runs).
fn largest<'a>(
    series: &'a BTreeMap<Key, Vec<(usize, u64)>>,
    taken: &[bool],
) -> Option<(&'a Key, Vec<(usize, u64)>)> {
    series
        .iter()
        .map(|(k, members)| {
            let free: Vec<(usize, u64)> = members
                .iter()
                .copied()
                .filter(|&(i, _)| !taken[i])
                .collect();
            (k, free)
        })
        .filter(|(_, free)| free.len() >= 2)
        .fold(
            None,
            |best: Option<(&Key, Vec<(usize, u64)>)>, (k, free)| match &best {
                Some((_, b)) if b.len() >= free.len() => best,
                _ => Some((k, free)),
            },
        )
}

fn describe(key: &Key, count: usize) -> String {
    format!("{}#{} ({count} files)", key.0, key.1)
}

/// The planes of the folder `dir`: see the module doc.
pub fn discover(dir: &Path, opts: &DiscoverOptions) -> Result<Discovery> {
    let files = image_files(dir)?;
    let everything = |series| Discovery {
        dir: dir.to_path_buf(),
        files: files.iter().map(|(_, p)| p.clone()).collect(),
        series,
        ..Discovery::default()
    };
    if opts.all_files {
        return Ok(everything(None));
    }
    let names: Vec<&str> = files.iter().map(|(n, _)| n.as_str()).collect();
    let series = candidate_series(&names);

    let chosen = match &opts.series {
        Some(prefix) => {
            let exact: Vec<_> = series
                .iter()
                .filter(|(k, m)| &k.0 == prefix && m.len() >= 2)
                .collect();
            let matching: Vec<_> = if exact.is_empty() {
                series
                    .iter()
                    .filter(|(k, m)| k.0.starts_with(prefix.as_str()) && m.len() >= 2)
                    .collect()
            } else {
                exact
            };
            match matching.as_slice() {
                [(k, m)] => ((*k).clone(), (*m).clone()),
                [] => {
                    return Err(Error::InvalidParameter(format!(
                        "{}: no numbered series has the prefix {prefix:?}; it holds {}",
                        dir.display(),
                        list_series(&series, names.len())
                    )))
                }
                many => {
                    let listed: Vec<String> =
                        many.iter().map(|(k, m)| describe(k, m.len())).collect();
                    return Err(Error::InvalidParameter(format!(
                        "{}: --series {prefix:?} matches several series: {}",
                        dir.display(),
                        listed.join(", ")
                    )));
                }
            }
        }
        None => {
            let mut taken = vec![false; names.len()];
            let Some((key, members)) = largest(&series, &taken) else {
                // No numbered series: every image, as before.
                return Ok(everything(None));
            };
            let (key, members) = (key.clone(), members);
            for &(i, _) in &members {
                taken[i] = true;
            }
            if let Some((other, rest)) = largest(&series, &taken) {
                if 2 * rest.len() >= members.len() {
                    return Err(Error::InvalidParameter(format!(
                        "{}: several numbered series of similar size: {}, {}; pick one with --series PREFIX, or pass the files explicitly",
                        dir.display(),
                        describe(&key, members.len()),
                        describe(other, rest.len())
                    )));
                }
            }
            (key, members)
        }
    };

    let (key, mut members) = chosen;
    // A file counts once even if two of its runs fit the key (`a1b1` with
    // prefix `a1b`… cannot happen, but `x1_1` with key ("x1_", "") and …).
    members.sort_by(|a, b| {
        a.1.cmp(&b.1)
            .then_with(|| natural_cmp(names[a.0], names[b.0]))
    });
    members.dedup_by_key(|m| m.0);
    let mut in_series = vec![false; names.len()];
    for &(i, _) in &members {
        in_series[i] = true;
    }
    let numbers: Vec<u64> = members.iter().map(|m| m.1).collect();
    let mut gaps = Vec::new();
    let mut duplicates = Vec::new();
    for pair in numbers.windows(2) {
        if pair[1] == pair[0] {
            if duplicates.last() != Some(&pair[0]) {
                duplicates.push(pair[0]);
            }
        } else {
            // At most a million gaps listed: absurd numbering is still reported.
            gaps.extend((pair[0] + 1..pair[1]).take(1_000_000));
        }
    }
    let discovery = Discovery {
        dir: dir.to_path_buf(),
        files: members.iter().map(|m| files[m.0].1.clone()).collect(),
        skipped: (0..names.len())
            .filter(|&i| !in_series[i])
            .map(|i| files[i].1.clone())
            .collect(),
        series: Some(key),
        gaps,
        duplicates,
    };
    if opts.strict && (!discovery.gaps.is_empty() || !discovery.duplicates.is_empty()) {
        return Err(Error::InvalidParameter(format!(
            "{} (--strict)",
            discovery.gap_warning().unwrap_or_default()
        )));
    }
    Ok(discovery)
}

/// The series of a folder, for an error message.
fn list_series(series: &BTreeMap<Key, Vec<(usize, u64)>>, files: usize) -> String {
    let mut listed: Vec<(&Key, usize)> = series
        .iter()
        .filter(|(_, m)| m.len() >= 2)
        .map(|(k, m)| (k, m.len()))
        .collect();
    listed.sort_by_key(|l| std::cmp::Reverse(l.1));
    if listed.is_empty() {
        return format!("{files} images and no numbered series");
    }
    listed
        .iter()
        .take(8)
        .map(|(k, n)| describe(k, *n))
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn folder(names: &[&str]) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for n in names {
            fs::write(dir.path().join(n), b"x").unwrap();
        }
        dir
    }

    fn names(paths: &[PathBuf]) -> Vec<String> {
        paths.iter().map(|p| file_name(p)).collect()
    }

    fn run(names_in: &[&str], opts: &DiscoverOptions) -> Result<Discovery> {
        let dir = folder(names_in);
        discover(dir.path(), opts)
    }

    #[test]
    fn a_stray_reference_image_is_skipped() {
        let mut files: Vec<String> = (1..=30).map(|i| format!("Boxes{i}.png")).collect();
        files.push("BoxesAIF.png".into());
        files.push("BoxesD.mat".into());
        let refs: Vec<&str> = files.iter().map(String::as_str).collect();
        let d = run(&refs, &DiscoverOptions::default()).unwrap();
        assert_eq!(d.files.len(), 30);
        assert_eq!(names(&d.files)[0], "Boxes1.png");
        assert_eq!(names(&d.files)[9], "Boxes10.png");
        assert_eq!(names(&d.files)[29], "Boxes30.png");
        assert_eq!(names(&d.skipped), ["BoxesAIF.png"]);
        assert_eq!(d.pattern().as_deref(), Some("Boxes#.png"));
        assert!(d.gaps.is_empty());
        let w = d.skipped_warning().unwrap();
        assert!(
            w.contains("BoxesAIF.png") && w.contains("--all-files"),
            "{w}"
        );
    }

    #[test]
    fn the_pcb_folder_skips_the_published_result() {
        let mut files: Vec<String> = (1..=7).map(|i| format!("pcb_{i:03}.jpg")).collect();
        files.push("expected.jpg".into());
        let refs: Vec<&str> = files.iter().map(String::as_str).collect();
        let d = run(&refs, &DiscoverOptions::default()).unwrap();
        assert_eq!(
            names(&d.files),
            (1..=7)
                .map(|i| format!("pcb_{i:03}.jpg"))
                .collect::<Vec<_>>()
        );
        assert_eq!(names(&d.skipped), ["expected.jpg"]);
    }

    #[test]
    fn a_thumbnail_and_other_extensions_are_strays() {
        let d = run(
            &[
                "z01.png",
                "z02.png",
                "z03.png",
                "z04.png",
                "thumb.png",
                "z02.jpg",
            ],
            &DiscoverOptions::default(),
        )
        .unwrap();
        assert_eq!(
            names(&d.files),
            ["z01.png", "z02.png", "z03.png", "z04.png"]
        );
        assert_eq!(names(&d.skipped), ["thumb.png", "z02.jpg"]);
    }

    #[test]
    fn suffixes_compare_without_case() {
        let d = run(&["a1.JPG", "a2.jpg", "a3.Jpg"], &DiscoverOptions::default()).unwrap();
        assert_eq!(d.files.len(), 3);
        assert!(d.skipped.is_empty());
    }

    #[test]
    fn two_series_of_similar_size_are_an_error_unless_one_is_picked() {
        let mut files: Vec<String> = Vec::new();
        for c in 1..=2 {
            for z in 1..=10 {
                files.push(format!("ch{c}_z{z:02}.png"));
            }
        }
        let refs: Vec<&str> = files.iter().map(String::as_str).collect();
        let e = run(&refs, &DiscoverOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("ch1_z#.png") && e.contains("ch2_z#.png"), "{e}");
        assert!(e.contains("--series"), "{e}");
        let d = run(
            &refs,
            &DiscoverOptions {
                series: Some("ch2_z".into()),
                ..DiscoverOptions::default()
            },
        )
        .unwrap();
        assert_eq!(d.files.len(), 10);
        assert!(names(&d.files).iter().all(|n| n.starts_with("ch2_z")));
        assert_eq!(d.skipped.len(), 10);
        let e = run(
            &refs,
            &DiscoverOptions {
                series: Some("nope".into()),
                ..DiscoverOptions::default()
            },
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("nope") && e.contains("ch1_z#.png"), "{e}");
    }

    #[test]
    fn a_small_second_series_is_skipped() {
        let mut files: Vec<String> = (1..=20).map(|i| format!("f{i}.tif")).collect();
        files.extend(["calib1.tif".to_string(), "calib2.tif".to_string()]);
        let refs: Vec<&str> = files.iter().map(String::as_str).collect();
        let d = run(&refs, &DiscoverOptions::default()).unwrap();
        assert_eq!(d.files.len(), 20);
        assert_eq!(names(&d.skipped), ["calib1.tif", "calib2.tif"]);
    }

    #[test]
    fn gaps_warn_and_strict_makes_them_an_error() {
        let files: Vec<String> = (1..=30)
            .filter(|&i| i != 17)
            .map(|i| format!("s{i}.png"))
            .collect();
        let refs: Vec<&str> = files.iter().map(String::as_str).collect();
        let d = run(&refs, &DiscoverOptions::default()).unwrap();
        assert_eq!(d.files.len(), 29);
        assert_eq!(d.gaps, [17]);
        assert!(d.gap_warning().unwrap().contains("missing: 17"));
        let strict = DiscoverOptions {
            strict: true,
            ..DiscoverOptions::default()
        };
        let e = run(&refs, &strict).unwrap_err().to_string();
        assert!(e.contains("17") && e.contains("--strict"), "{e}");
        let whole: Vec<String> = (1..=5).map(|i| format!("s{i}.png")).collect();
        let refs: Vec<&str> = whole.iter().map(String::as_str).collect();
        assert!(run(&refs, &strict).is_ok());
    }

    #[test]
    fn padded_and_unpadded_numbers_order_by_value() {
        let d = run(
            &["img010.png", "img9.png", "img008.png", "img11.png"],
            &DiscoverOptions::default(),
        )
        .unwrap();
        assert_eq!(
            names(&d.files),
            ["img008.png", "img9.png", "img010.png", "img11.png"]
        );
        assert!(d.gaps.is_empty());
        let d = run(
            &["a1.png", "a01.png", "a2.png"],
            &DiscoverOptions::default(),
        )
        .unwrap();
        assert_eq!(d.duplicates, [1]);
        assert!(d.gap_warning().unwrap().contains("several files: 1"));
    }

    #[test]
    fn the_varying_digit_run_is_the_plane_number() {
        let mut files: Vec<String> = (1..=12).map(|i| format!("stack2_z{i:03}.png")).collect();
        files.push("stack2_overview.png".into());
        let refs: Vec<&str> = files.iter().map(String::as_str).collect();
        let d = run(&refs, &DiscoverOptions::default()).unwrap();
        assert_eq!(d.pattern().as_deref(), Some("stack2_z#.png"));
        assert_eq!(d.files.len(), 12);
        assert_eq!(names(&d.files)[11], "stack2_z012.png");
        assert_eq!(names(&d.skipped), ["stack2_overview.png"]);
    }

    #[test]
    fn names_without_numbers_and_all_files_take_everything() {
        let d = run(
            &["top.png", "middle.png", "bottom.png"],
            &DiscoverOptions::default(),
        )
        .unwrap();
        assert_eq!(names(&d.files), ["bottom.png", "middle.png", "top.png"]);
        assert_eq!(d.series, None);
        let mut files: Vec<String> = (1..=4).map(|i| format!("f{i}.png")).collect();
        files.push("ref.png".into());
        let refs: Vec<&str> = files.iter().map(String::as_str).collect();
        let all = DiscoverOptions {
            all_files: true,
            ..DiscoverOptions::default()
        };
        let d = run(&refs, &all).unwrap();
        assert_eq!(d.files.len(), 5);
        assert!(d.skipped.is_empty());
    }

    #[test]
    fn an_empty_folder_is_an_error() {
        let dir = folder(&["notes.txt"]);
        let e = discover(dir.path(), &DiscoverOptions::default()).unwrap_err();
        assert!(e.to_string().contains("no image files"), "{e}");
    }
}
