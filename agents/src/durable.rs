//! Durable writes: the one copy, for every file of the workspace that must survive a crash or a
//! power cut whole (checkpoints and their tensors, the replay log's record of retired segments,
//! the actor's spool, the CLI's results and report, tokens).
//!
//! A file is replaced through a temporary file beside it (`.NAME.tmp`, one per target name):
//! written, `fsync`ed, then renamed over the target, so a reader never sees half of it; on an
//! error before the rename the temporary file is removed (a full disk would only fill more) and
//! the target is as it was. The new name survives a power cut once the folder is `fsync`ed too
//! ([`sync_dir`]); [`write_atomic`] does both.

use std::io::Write;
use std::path::{Path, PathBuf};

/// A durable write that failed, with the file it was for.
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", path.display())]
pub struct WriteError {
    /// The target file, or the folder whose `fsync` failed.
    pub path: PathBuf,
    /// Whether the new file had been renamed into place (only the folder's `fsync` failed:
    /// every reader sees the new file, but a power cut may bring the old one back).
    pub renamed: bool,
    /// The cause.
    #[source]
    pub source: std::io::Error,
}

/// The folder of `path` (`.` for a bare name).
fn parent_of(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

/// The temporary file a replacement of `path` writes first.
fn temporary(path: &Path) -> PathBuf {
    parent_of(path).join(format!(
        ".{}.tmp",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("out")
    ))
}

fn replace(path: &Path, bytes: &[u8], private: bool) -> Result<(), WriteError> {
    let tmp = temporary(path);
    let failed = |source| WriteError {
        path: path.to_path_buf(),
        renamed: false,
        source,
    };
    let mut open = std::fs::OpenOptions::new();
    open.write(true).create(true).truncate(true);
    if private {
        use std::os::unix::fs::OpenOptionsExt;
        // Made with the mode, so it is never readable by others, not even for a moment; a
        // temporary file left by a crash may have another mode, so it goes first.
        let _ = std::fs::remove_file(&tmp);
        open.create_new(true).mode(0o600);
    }
    let written = open
        .open(&tmp)
        .and_then(|mut f| f.write_all(bytes).and_then(|()| f.sync_all()))
        .and_then(|()| std::fs::rename(&tmp, path));
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(failed(e));
    }
    Ok(())
}

/// Replaces `path` with `bytes` up to the rename, without the folder's `fsync`: when it returns
/// `Ok`, `path` holds `bytes` for every reader, though a power cut may still bring back the old
/// file. On an error nothing was renamed (and the temporary file is removed).
pub fn replace_file(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    replace(path, bytes, false)
}

/// Makes the names in `dir` durable: a rename or a removal there survives a power cut once this
/// returns.
pub fn sync_dir(dir: &Path) -> Result<(), WriteError> {
    let failed = |source| WriteError {
        path: dir.to_path_buf(),
        renamed: true,
        source,
    };
    #[cfg(test)]
    if faults::dir_sync_fails() {
        return Err(failed(std::io::Error::other(
            "injected: the folder's fsync failed",
        )));
    }
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(failed)
}

/// [`replace_file`], then [`sync_dir`] of its folder: `path` holds `bytes` for every reader and
/// after a power cut.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    replace_file(path, bytes)?;
    sync_dir(parent_of(path))
}

/// [`write_atomic`] of a file readable by its owner only (mode 0600 from the moment it is made):
/// a token.
pub fn write_private(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    replace(path, bytes, true)?;
    sync_dir(parent_of(path))
}

/// Faults the unit tests inject into these writes.
#[cfg(test)]
pub(crate) mod faults {
    use std::cell::Cell;

    thread_local! {
        /// `n > 0`: the `n`-th [`super::sync_dir`] from now on this thread fails (0: none).
        pub(crate) static DIR_SYNC_FAILS_AT: Cell<u32> = const { Cell::new(0) };
    }

    /// Counts one folder `fsync`: whether it is the one to fail.
    pub(crate) fn dir_sync_fails() -> bool {
        DIR_SYNC_FAILS_AT.with(|n| match n.get() {
            0 => false,
            k => {
                n.set(k - 1);
                k == 1
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("hexgait-durable-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_replaced_file_holds_the_new_bytes_and_leaves_no_temporary_file() {
        let d = scratch("replace");
        let p = d.join("a.json");
        std::fs::write(&p, b"old").unwrap();
        write_atomic(&p, b"new").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new");
        assert_eq!(
            std::fs::read_dir(&d).unwrap().count(),
            1,
            "a temporary file is left"
        );
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_write_that_fails_before_the_rename_leaves_the_old_file_and_says_so() {
        let d = scratch("fails");
        // The target is a folder: the rename over it fails after the temporary file is written.
        let p = d.join("taken");
        std::fs::create_dir(&p).unwrap();
        std::fs::write(p.join("inside"), b"kept").unwrap();
        let e = write_atomic(&p, b"new").unwrap_err();
        assert!(!e.renamed && e.path == p, "{e:?}");
        assert_eq!(std::fs::read(p.join("inside")).unwrap(), b"kept");
        assert!(!temporary(&p).exists(), "the temporary file is left");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_failed_folder_fsync_is_reported_as_after_the_rename() {
        let d = scratch("dirsync");
        let p = d.join("a.json");
        faults::DIR_SYNC_FAILS_AT.with(|n| n.set(1));
        let e = write_atomic(&p, b"new").unwrap_err();
        faults::DIR_SYNC_FAILS_AT.with(|n| n.set(0));
        assert!(e.renamed && e.path == d, "{e:?}");
        assert_eq!(std::fs::read(&p).unwrap(), b"new");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_private_file_has_mode_0600() {
        use std::os::unix::fs::PermissionsExt;
        let d = scratch("private");
        let p = d.join("token");
        write_private(&p, b"secret\n").unwrap();
        let mode = std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        assert_eq!(std::fs::read(&p).unwrap(), b"secret\n");
        std::fs::remove_dir_all(&d).unwrap();
    }
}
