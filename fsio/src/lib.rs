//! # preco-fsio
//!
//! The one way preco replaces a file that must never be seen half written
//! (checkpoints, weights, metrics, pictures, job state, replay results):
//! [`write_atomic`].
//!
//! A crate of its own because its writers (policy, telemetry, render, the
//! coordinator and the CLI) share no lower preco crate, and none of those
//! that exist has file I/O as its job.
//!
//! ```
//! let dir = std::env::temp_dir().join(format!("preco-fsio-doc-{}", std::process::id()));
//! let path = dir.join("a").join("note.txt");
//! preco_fsio::write_atomic_creating_dirs(&path, b"first").unwrap();
//! preco_fsio::write_atomic(&path, b"second").unwrap();
//! assert_eq!(std::fs::read(&path).unwrap(), b"second");
//! # std::fs::remove_dir_all(&dir).unwrap();
//! ```

#![warn(missing_docs)]

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Why a file could not be written: what was being done, to which file
/// (always the file asked for, never the temporary one), and the cause.
#[derive(Debug, thiserror::Error)]
#[error("{action} {}: {source}", path.display())]
pub struct WriteError {
    /// The step that failed ("create the directory of", "create a temporary
    /// file for", "write", "sync", "rename into place", "sync the directory of").
    pub action: &'static str,
    /// The file being written.
    pub path: PathBuf,
    /// The underlying error.
    #[source]
    pub source: io::Error,
}

/// Replaces `path` with `bytes` so that readers, and the file after a crash,
/// see either the old contents or all of the new ones: the bytes go to a
/// temporary file in the same directory, which is synced, then renamed over
/// `path`; the directory is synced too (on unix), so the rename itself
/// survives a crash. The directory must exist; on failure the temporary file
/// is removed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    let err = |action: &'static str| {
        move |source| WriteError {
            action,
            path: path.to_path_buf(),
            source,
        }
    };
    let name = path.file_name().ok_or_else(|| {
        err("write")(io::Error::new(
            io::ErrorKind::InvalidInput,
            "the path has no file name",
        ))
    })?;
    let dir = parent_dir(path);
    // Unique within the process too, so concurrent writers of one file never
    // share a temporary file.
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(
        ".tmp{}-{}",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ));
    let tmp = dir.join(tmp_name);
    let mut file = File::create(&tmp).map_err(err("create a temporary file for"))?;
    let written = (|| {
        file.write_all(bytes).map_err(err("write"))?;
        file.sync_all().map_err(err("sync"))?;
        drop(file);
        fs::rename(&tmp, path).map_err(err("rename into place"))
    })();
    if written.is_err() {
        // Best effort: leave no temporary file behind.
        let _ = fs::remove_file(&tmp);
    }
    written?;
    sync_dir(dir).map_err(err("sync the directory of"))
}

/// [`write_atomic`], creating the missing directories above `path` first.
pub fn write_atomic_creating_dirs(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    fs::create_dir_all(parent_dir(path)).map_err(|source| WriteError {
        action: "create the directory of",
        path: path.to_path_buf(),
        source,
    })?;
    write_atomic(path, bytes)
}

/// The directory `path` is in (`.` for a bare file name).
fn parent_dir(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

#[cfg(unix)]
fn sync_dir(dir: &Path) -> io::Result<()> {
    File::open(dir)?.sync_all()
}

#[cfg(not(unix))]
fn sync_dir(_dir: &Path) -> io::Result<()> {
    // Directories cannot be opened as files here; the rename is all there is.
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("preco-fsio-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn names(dir: &Path) -> Vec<String> {
        let mut n: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        n.sort();
        n
    }

    #[test]
    fn replaces_the_file_and_leaves_no_temporary_file() {
        let dir = scratch("replace");
        let path = dir.join("f.bin");
        write_atomic(&path, b"old").unwrap();
        write_atomic(&path, b"new contents").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"new contents");
        assert_eq!(names(&dir), ["f.bin"]);
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_missing_directory_is_an_error_naming_the_file() {
        let dir = scratch("missing");
        let path = dir.join("no-such-dir").join("f.bin");
        let e = write_atomic(&path, b"x").unwrap_err();
        assert_eq!(e.path, path);
        assert_eq!(e.source.kind(), io::ErrorKind::NotFound);
        assert!(e.to_string().contains("no-such-dir/f.bin"), "{e}");
        assert!(names(&dir).is_empty());
        // The creating variant makes the directory.
        write_atomic_creating_dirs(&path, b"x").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"x");
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_failed_rename_removes_the_temporary_file() {
        let dir = scratch("rename");
        // A non-empty directory where the file should go: rename fails.
        let path = dir.join("taken");
        fs::create_dir_all(path.join("inside")).unwrap();
        let e = write_atomic(&path, b"x").unwrap_err();
        assert_eq!(e.action, "rename into place");
        assert!(e.to_string().contains("taken"), "{e}");
        assert_eq!(names(&dir), ["taken"]);
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_path_without_a_file_name_is_an_error() {
        let e = write_atomic(Path::new("/"), b"x").unwrap_err();
        assert_eq!(e.source.kind(), io::ErrorKind::InvalidInput);
    }

    #[test]
    fn a_bare_file_name_is_written_in_the_current_directory() {
        assert_eq!(parent_dir(Path::new("f.txt")), Path::new("."));
        assert_eq!(parent_dir(Path::new("a/f.txt")), Path::new("a"));
    }
}
