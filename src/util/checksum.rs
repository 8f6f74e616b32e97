//! Sizes and CRC-32 checksums of the files storm writes and later reads back (checkpoints,
//! feature-cache shards, episodes), so that a truncated or corrupted file is named as such
//! instead of being read as numbers.
//!
//! An atomic write (`util::fs`) already guarantees that a crash leaves the old file or the new
//! one; what it cannot rule out is damage afterwards: a copy cut short, a full disk met by a
//! tool other than storm, a bit flipped on the medium. The size catches truncation, the CRC the
//! rest. CRC-32 (not a cryptographic hash) because the threat is accident, not an adversary, and
//! it runs at memory speed.

use std::io::Read;
use std::path::Path;

use serde::{Deserialize, Serialize};

/// The size and CRC-32 of one file's bytes, as stored in an index or manifest.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileSum {
    pub bytes: u64,
    pub crc32: u32,
}

/// Why a file does not match its [`FileSum`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Damage {
    #[error("cannot be read ({0})")]
    Unreadable(String),
    #[error("is {actual} bytes, expected {expected} (truncated or overwritten)")]
    Size { actual: u64, expected: u64 },
    #[error("checksum {actual:08x}, expected {expected:08x} (corrupted)")]
    Checksum { actual: u32, expected: u32 },
}

/// CRC-32 (IEEE) of `bytes`.
pub fn crc32(bytes: &[u8]) -> u32 {
    crc32fast::hash(bytes)
}

impl FileSum {
    pub fn of_bytes(bytes: &[u8]) -> Self {
        Self {
            bytes: bytes.len() as u64,
            crc32: crc32(bytes),
        }
    }

    /// The sum of the file at `path`, read in blocks (shards can be large).
    pub fn of_file(path: &Path) -> std::io::Result<Self> {
        let mut f = std::fs::File::open(path)?;
        let mut hasher = crc32fast::Hasher::new();
        let mut buf = vec![0u8; 1 << 20];
        let mut bytes = 0u64;
        loop {
            let n = f.read(&mut buf)?;
            if n == 0 {
                break;
            }
            hasher.update(&buf[..n]);
            bytes += n as u64;
        }
        Ok(Self {
            bytes,
            crc32: hasher.finalize(),
        })
    }

    /// Whether `bytes` are the bytes this sum was taken of.
    pub fn check_bytes(&self, bytes: &[u8]) -> Result<(), Damage> {
        self.compare(Self::of_bytes(bytes))
    }

    /// Whether the file at `path` still has the bytes this sum was taken of. The size is
    /// compared first, from the metadata, so a truncated file is found without reading it.
    pub fn check_file(&self, path: &Path) -> Result<(), Damage> {
        let len = std::fs::metadata(path)
            .map_err(|e| Damage::Unreadable(e.to_string()))?
            .len();
        if len != self.bytes {
            return Err(Damage::Size {
                actual: len,
                expected: self.bytes,
            });
        }
        self.compare(Self::of_file(path).map_err(|e| Damage::Unreadable(e.to_string()))?)
    }

    fn compare(&self, actual: Self) -> Result<(), Damage> {
        if actual.bytes != self.bytes {
            return Err(Damage::Size {
                actual: actual.bytes,
                expected: self.bytes,
            });
        }
        if actual.crc32 != self.crc32 {
            return Err(Damage::Checksum {
                actual: actual.crc32,
                expected: self.crc32,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sum_tells_truncation_from_corruption() {
        // The standard CRC-32 check value (IEEE 802.3): crc32("123456789") = cbf43926.
        assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
        let dir = std::env::temp_dir().join(format!("storm-sum-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("f.bin");
        let data: Vec<u8> = (0..3_000_000u32).map(|i| (i * 7 % 251) as u8).collect();
        std::fs::write(&path, &data).unwrap();
        let sum = FileSum::of_file(&path).unwrap();
        assert_eq!(sum, FileSum::of_bytes(&data));
        assert_eq!(sum.check_file(&path), Ok(()));
        std::fs::write(&path, &data[..data.len() - 1]).unwrap();
        assert!(matches!(sum.check_file(&path), Err(Damage::Size { .. })));
        let mut flipped = data.clone();
        flipped[1_234_567] ^= 0x10;
        std::fs::write(&path, &flipped).unwrap();
        assert!(matches!(
            sum.check_file(&path),
            Err(Damage::Checksum { .. })
        ));
        assert!(matches!(
            sum.check_bytes(&flipped),
            Err(Damage::Checksum { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
