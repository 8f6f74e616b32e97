//! Atomic file writes: a reader never sees a half-written file, whatever happens to the writer.
//!
//! Every file this crate writes goes through [`atomic_write`]: the bytes go to a temporary file in
//! the same directory, are flushed to disk, and only then renamed over the destination (a rename
//! within one file system is atomic on POSIX).

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::Tensor;

/// Write `bytes` to `path` atomically, creating the parent directory if needed.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    atomic_write_with(path, |f| f.write_all(bytes))
}

/// Like [`atomic_write`], with the content produced by a closure writing into the temporary file.
pub fn atomic_write_with(
    path: &Path,
    fill: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        fill(&mut f)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Save named tensors as one safetensors file, atomically. Tensors are written in their own dtype.
pub fn save_safetensors(path: &Path, tensors: &HashMap<String, Tensor>) -> candle_core::Result<()> {
    // candle serialises to a Vec first, so the temporary file is written in one go.
    let bytes = safetensors_bytes(path, tensors)?;
    atomic_write(path, &bytes)
        .map_err(|e| candle_core::Error::Msg(format!("writing {}: {e}", path.display())))
}

/// The bytes of a safetensors file holding `tensors` (for writers that also record their sum);
/// `path` only names the file in the error.
pub fn safetensors_bytes(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
) -> candle_core::Result<Vec<u8>> {
    let data: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, v)| (k.as_str(), v)).collect();
    safetensors::tensor::serialize(data, None)
        .map_err(|e| candle_core::Error::Msg(format!("serialising {}: {e}", path.display())))
}

/// An advisory lock (`flock`) on `DIR/<name>`, held until dropped; the file holds the holder's
/// process id so that a refused process can name it. The kernel releases the lock when the
/// holder exits, however it exits, so a crashed run never leaves its folder locked.
#[derive(Debug)]
pub struct DirLock {
    _file: std::fs::File,
}

#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{dir} is in use by another storm process (pid {pid}, lock {path}): wait for it to finish or use another folder")]
    Held {
        dir: PathBuf,
        path: PathBuf,
        pid: String,
    },
}

impl DirLock {
    /// Take the lock `dir/name` or fail at once, naming the process that holds it.
    pub fn try_exclusive(dir: &Path, name: &str) -> Result<Self, LockError> {
        Self::take(dir, name, false)
    }

    /// Take the lock `dir/name`, waiting for its holder (for short critical sections).
    pub fn exclusive(dir: &Path, name: &str) -> Result<Self, LockError> {
        Self::take(dir, name, true)
    }

    fn take(dir: &Path, name: &str, wait: bool) -> Result<Self, LockError> {
        use std::os::fd::AsRawFd;
        let path = dir.join(name);
        let io = |source| LockError::Io {
            path: path.clone(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(io)?;
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        let op = if wait {
            libc::LOCK_EX
        } else {
            libc::LOCK_EX | libc::LOCK_NB
        };
        loop {
            // SAFETY: flock on a file descriptor this function owns.
            if unsafe { libc::flock(file.as_raw_fd(), op) } == 0 {
                break;
            }
            let e = std::io::Error::last_os_error();
            match e.kind() {
                std::io::ErrorKind::Interrupted => continue,
                std::io::ErrorKind::WouldBlock => {
                    let pid = std::fs::read_to_string(&path).unwrap_or_default();
                    let pid = pid.trim();
                    return Err(LockError::Held {
                        dir: dir.to_path_buf(),
                        path: path.clone(),
                        pid: if pid.is_empty() { "unknown" } else { pid }.to_string(),
                    });
                }
                _ => return Err(io(e)),
            }
        }
        file.set_len(0).map_err(io)?;
        file.write_all(std::process::id().to_string().as_bytes())
            .map_err(io)?;
        Ok(Self { _file: file })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("storm-fs-{}", std::process::id()));
        let path = dir.join("a.txt");
        atomic_write(&path, b"one").unwrap();
        atomic_write(&path, b"two").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        let failed = atomic_write_with(&path, |_| Err(std::io::Error::other("boom")));
        assert!(failed.is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        let leftovers: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
            .collect();
        assert!(leftovers.is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_second_lock_holder_is_refused_with_the_first_ones_pid() {
        let dir = std::env::temp_dir().join(format!("storm-lock-{}", std::process::id()));
        let held = DirLock::try_exclusive(&dir, ".lock").unwrap();
        // flock locks belong to an open file, so a second open in this process conflicts too.
        let err = DirLock::try_exclusive(&dir, ".lock")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(&format!("pid {}", std::process::id())),
            "{err}"
        );
        drop(held);
        let _again = DirLock::try_exclusive(&dir, ".lock").unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
