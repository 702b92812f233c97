//! Atomic writes: a file is staged as `NAME.tmp` and renamed into place.

use crate::error::{Error, Result};
use std::ffi::OsString;
use std::fs;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// [`Staged::commit`] (or [`commit_staged`]). Dropped without a commit, it
/// removes its temp file.
#[derive(Debug)]
pub struct Staged {
    tmp: PathBuf,
    dest: PathBuf,
    /// The written file until it is synced.
    unsynced: Option<File>,
    committed: bool,
}

impl Staged {
    /// The final path.
    pub fn path(&self) -> &Path {
        &self.dest
    }

    /// Waits until the file's content is on the disk (once).
    pub fn sync(&mut self) -> Result<()> {
        if let Some(file) = self.unsynced.take() {
            file.sync_all().map_err(|e| Error::io(&self.tmp, e))?;
        }
        Ok(())
    }

    /// Syncs the temp file and renames it into place.
    pub fn commit(mut self) -> Result<PathBuf> {
        self.sync()?;
        fs::rename(&self.tmp, &self.dest).map_err(|e| Error::io(&self.dest, e))?;
        self.committed = true;
        Ok(self.dest.clone())
    }
}

/// Commits every staged file: syncs each (unless `sync` is false), then
/// renames them all into place. If a sync or a rename fails, the files
/// already renamed are removed and the rest are dropped (their temps removed).
///
/// Without the sync a renamed file is still whole for any reader, and after
/// the process is killed, but an operating-system crash soon after may leave
/// it empty: what most tools that write files accept. With it, each file
/// costs a journal commit (0.3–1 ms here, one after the other however they
/// are issued).
pub fn commit_staged(mut staged: Vec<Staged>, sync: bool) -> Result<Vec<PathBuf>> {
    if sync {
        staged.iter_mut().try_for_each(Staged::sync)?;
    } else {
        staged.iter_mut().for_each(|s| s.unsynced = None);
    }
    let mut done = Vec::with_capacity(staged.len());
    for s in staged {
        match s.commit() {
            Ok(p) => done.push(p),
            Err(e) => {
                for p in &done {
                    let _ = fs::remove_file(p);
                }
                return Err(e);
            }
        }
    }
    Ok(done)
}

impl Drop for Staged {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_file(&self.tmp);
        }
    }
}

/// `path` with `.tmp` appended to its file name.
pub fn tmp_path(path: &Path) -> PathBuf {
    let mut name: OsString = path.file_name().map(Into::into).unwrap_or_default();
    name.push(".tmp");
    path.with_file_name(name)
}

/// Writes `NAME.tmp` with `write`; on any error the temp file is removed.
/// Commit the result to sync it and rename it to `NAME`.
pub fn stage(
    path: impl AsRef<Path>,
    write: impl FnOnce(&mut BufWriter<File>) -> Result<()>,
) -> Result<Staged> {
    let dest = path.as_ref().to_path_buf();
    let tmp = tmp_path(&dest);
    let file = File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let mut staged = Staged {
        tmp,
        dest,
        unsynced: None,
        committed: false,
    };
    let mut out = BufWriter::new(file);
    write(&mut out)?;
    let file = out
        .into_inner()
        .map_err(|e| Error::io(&staged.tmp, e.into_error()))?;
    staged.unsynced = Some(file);
    Ok(staged)
}

/// Stages `bytes` as the content of `path` (see [`stage`]).
pub fn stage_bytes(path: impl AsRef<Path>, bytes: &[u8]) -> Result<Staged> {
    let path = path.as_ref();
    stage(path, |w| {
        w.write_all(bytes).map_err(|source| Error::io(path, source))
    })
}

/// Writes `path` atomically (`NAME.tmp`, then a rename).
pub fn write_atomic(
    path: impl AsRef<Path>,
    write: impl FnOnce(&mut BufWriter<File>) -> Result<()>,
) -> Result<()> {
    stage(path, write)?.commit().map(|_| ())
}
