//! Which stacks a batch holds: a ROOT folder walked recursively, or a
//! manifest listing them (docs/batch.md describes both).

use std::collections::BTreeMap;
use std::fs;
use std::io::BufReader;
use std::path::{Component, Path, PathBuf};

use allfocus::io::{is_image_path, natural_cmp};
use anyhow::{bail, Context, Result};
use serde::Deserialize;

use allfocus::output::SUMMARY_JSON;

/// One stack of a batch.
#[derive(Debug, Clone)]
pub struct StackSpec {
    /// The stack's name: its path relative to ROOT, `/`-separated.
    pub name: String,
    /// Its output sub-folder, relative to `--out`.
    pub rel: PathBuf,
    /// What the stacker reads: a folder, a multi-page TIFF, or the single-page
    /// images of a folder that also holds multi-page TIFFs.
    pub inputs: Vec<PathBuf>,
    /// The folder or the TIFF, as shown in `batch.json`.
    pub input: PathBuf,
}

/// The stacks of `path`: a folder is walked, a file is a manifest. `skip` is
/// the output folder, never taken as input. Sorted by name; names are unique.
pub fn find_stacks(path: &Path, skip: &Path) -> Result<Vec<StackSpec>> {
    let meta = fs::metadata(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut stacks = if meta.is_dir() {
        scan_root(path, skip)?
    } else {
        read_manifest(path)?
    };
    stacks.sort_by(|a, b| natural_cmp(&a.name, &b.name));
    check_unique(&stacks)?;
    Ok(stacks)
}

/// Two stacks must not share an output folder.
fn check_unique(stacks: &[StackSpec]) -> Result<()> {
    let mut seen: BTreeMap<&Path, &StackSpec> = BTreeMap::new();
    for s in stacks {
        if let Some(other) = seen.insert(&s.rel, s) {
            bail!(
                "{} and {} would both be written to {}: rename one (or give names in a JSON manifest)",
                other.input.display(),
                s.input.display(),
                s.name
            );
        }
    }
    Ok(())
}

/// `/`-joined components of a relative path.
fn name_of(rel: &Path) -> String {
    rel.components()
        .map(|c| c.as_os_str().to_string_lossy())
        .collect::<Vec<_>>()
        .join("/")
}

/// Whether a TIFF file holds more than one page. A file that cannot be read
/// as TIFF counts as one page (its stack then fails with a clear error).
fn is_multipage_tiff(path: &Path) -> bool {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    if !(ext.eq_ignore_ascii_case("tif") || ext.eq_ignore_ascii_case("tiff")) {
        return false;
    }
    let Ok(file) = fs::File::open(path) else {
        return false;
    };
    tiff::decoder::Decoder::new(BufReader::new(file)).is_ok_and(|d| d.more_images())
}

/// Walks `root` (see docs/batch.md): every folder with single-page images is
/// one stack, every multi-page TIFF another. Hidden entries, symbolic links to
/// folders, `skip` and folders holding an allfocus `summary.json` (outputs of
/// an earlier run) are not entered.
fn scan_root(root: &Path, skip: &Path) -> Result<Vec<StackSpec>> {
    let skip = skip.canonicalize().ok();
    let root_name = root
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("root"));
    let mut stacks = Vec::new();
    let mut todo = vec![(root.to_path_buf(), PathBuf::new())];
    while let Some((dir, rel)) = todo.pop() {
        if skip.is_some() && dir.canonicalize().ok() == skip {
            continue;
        }
        let entries =
            fs::read_dir(&dir).with_context(|| format!("cannot read {}", dir.display()))?;
        let mut images = Vec::new();
        let mut multipage = Vec::new();
        let mut subdirs = Vec::new();
        let mut is_output = false;
        for entry in entries {
            let entry = entry.with_context(|| format!("cannot read {}", dir.display()))?;
            let name = entry.file_name();
            if name.to_string_lossy().starts_with('.') {
                continue;
            }
            let path = entry.path();
            let kind = entry.file_type()?;
            if kind.is_dir() {
                subdirs.push((path, rel.join(&name)));
            } else if name == SUMMARY_JSON {
                is_output = true;
            } else if (kind.is_file() || (kind.is_symlink() && path.is_file()))
                && is_image_path(&path)
            {
                if is_multipage_tiff(&path) {
                    multipage.push(path);
                } else {
                    images.push(path);
                }
            }
        }
        if is_output {
            continue;
        }
        let dir_rel = if rel.as_os_str().is_empty() {
            root_name.clone()
        } else {
            rel.clone()
        };
        if !images.is_empty() {
            // `stack DIR` lists the folder itself; with multi-page TIFFs beside
            // the frames, the frames are passed one by one, in the same order.
            let inputs = if multipage.is_empty() {
                vec![dir.clone()]
            } else {
                images.sort_by(|a, b| {
                    natural_cmp(
                        &a.file_name().unwrap_or_default().to_string_lossy(),
                        &b.file_name().unwrap_or_default().to_string_lossy(),
                    )
                });
                images
            };
            stacks.push(StackSpec {
                name: name_of(&dir_rel),
                rel: dir_rel,
                inputs,
                input: dir.clone(),
            });
        }
        for tif in multipage {
            let stem = tif.file_stem().map(PathBuf::from).unwrap_or_default();
            let rel = rel.join(stem);
            stacks.push(StackSpec {
                name: name_of(&rel),
                rel,
                inputs: vec![tif.clone()],
                input: tif,
            });
        }
        todo.extend(subdirs);
    }
    if stacks.is_empty() {
        bail!(
            "no stacks found under {}: expected sub-folders of images or multi-page TIFFs",
            root.display()
        );
    }
    Ok(stacks)
}

/// A JSON manifest: a list of entries, or `{"stacks": [...]}`.
#[derive(Deserialize)]
#[serde(untagged)]
enum JsonManifest {
    List(Vec<JsonEntry>),
    Object { stacks: Vec<JsonEntry> },
}

#[derive(Deserialize)]
#[serde(untagged)]
enum JsonEntry {
    Path(PathBuf),
    Stack {
        input: PathBuf,
        name: Option<String>,
    },
}

/// Reads a manifest: JSON when it starts with `[` or `{`, else one stack path
/// per line (blank lines and `#` comments skipped). Relative paths are taken
/// from the manifest's folder.
fn read_manifest(path: &Path) -> Result<Vec<StackSpec>> {
    if is_image_path(path) {
        bail!(
            "{}: a batch takes a folder of stacks or a manifest file; for one stack use `allfocus stack`",
            path.display()
        );
    }
    let text = fs::read_to_string(path)
        .with_context(|| format!("cannot read manifest {}", path.display()))?;
    let base = path.parent().unwrap_or(Path::new(""));
    let trimmed = text.trim_start();
    let entries: Vec<(PathBuf, Option<String>)> =
        if trimmed.starts_with('[') || trimmed.starts_with('{') {
            let m: JsonManifest = serde_json::from_str(&text)
                .with_context(|| format!("manifest {}", path.display()))?;
            let list = match m {
                JsonManifest::List(l) | JsonManifest::Object { stacks: l } => l,
            };
            list.into_iter()
                .map(|e| match e {
                    JsonEntry::Path(p) => (p, None),
                    JsonEntry::Stack { input, name } => (input, name),
                })
                .collect()
        } else {
            text.lines()
                .map(str::trim)
                .filter(|l| !l.is_empty() && !l.starts_with('#'))
                .map(|l| (PathBuf::from(l), None))
                .collect()
        };
    if entries.is_empty() {
        bail!("manifest {} lists no stacks", path.display());
    }
    let entries: Vec<(PathBuf, Option<String>)> = entries
        .into_iter()
        .map(|(p, n)| (base.join(p), n))
        .collect();
    let absolute: Vec<PathBuf> = entries
        .iter()
        .map(|(p, _)| lexical_absolute(p))
        .collect::<Result<_>>()?;
    let common = common_parent(&absolute);
    let mut stacks = Vec::with_capacity(entries.len());
    for ((input, name), abs) in entries.into_iter().zip(absolute) {
        let rel = match name {
            Some(n) => {
                let rel = PathBuf::from(&n);
                if n.is_empty() || !rel.components().all(|c| matches!(c, Component::Normal(_))) {
                    bail!(
                        "manifest {}: stack name {n:?} must be a relative path without `..`",
                        path.display()
                    );
                }
                rel
            }
            None => {
                let rel = abs.strip_prefix(&common).unwrap_or(&abs).to_path_buf();
                if is_image_path(&rel) {
                    rel.with_extension("")
                } else {
                    rel
                }
            }
        };
        stacks.push(StackSpec {
            name: name_of(&rel),
            rel,
            inputs: vec![input.clone()],
            input,
        });
    }
    Ok(stacks)
}

/// An absolute path with `.` and `..` resolved lexically (symbolic links
/// kept), for naming only.
fn lexical_absolute(p: &Path) -> Result<PathBuf> {
    let abs = std::path::absolute(p).with_context(|| format!("bad path {}", p.display()))?;
    let mut out = PathBuf::new();
    for c in abs.components() {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            other => out.push(other),
        }
    }
    Ok(out)
}

/// The deepest folder holding every path's parent.
fn common_parent(paths: &[PathBuf]) -> PathBuf {
    let mut common: Option<PathBuf> = None;
    for p in paths {
        let parent = p.parent().unwrap_or(Path::new("/")).to_path_buf();
        common = Some(match common {
            None => parent,
            Some(c) => c
                .components()
                .zip(parent.components())
                .take_while(|(a, b)| a == b)
                .map(|(a, _)| a)
                .collect(),
        });
    }
    common.unwrap_or_default()
}
