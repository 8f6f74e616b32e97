//! Machine-readable logs: one JSON object per line, flushed as written, so a crashed or
//! interrupted run leaves a log that is complete up to its last step.

use std::io::Write;
use std::path::{Path, PathBuf};

pub struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    /// Open for appending, first dropping every line whose `"step"` is greater than `keep_upto`
    /// (the steps a resumed run will redo), so the log never holds a step twice.
    pub fn open(path: &Path, keep_upto: Option<u64>) -> std::io::Result<Self> {
        if let Some(limit) = keep_upto {
            if let Ok(text) = std::fs::read_to_string(path) {
                let kept: Vec<&str> = text
                    .lines()
                    .filter(|l| {
                        serde_json::from_str::<serde_json::Value>(l)
                            .ok()
                            .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                            .is_none_or(|s| s <= limit)
                    })
                    .collect();
                let mut out = kept.join("\n");
                if !out.is_empty() {
                    out.push('\n');
                }
                crate::util::fs::atomic_write(path, out.as_bytes())?;
            }
        } else if path.exists() {
            std::fs::remove_file(path)?;
        }
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }

    /// Open for appending, keeping every line already there: a record of finished work that a
    /// resumed run extends.
    pub fn append(path: &Path) -> std::io::Result<Self> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn write(&mut self, value: &serde_json::Value) -> std::io::Result<()> {
        self.write_line(&serde_json::to_string(value).expect("json serialises"))
    }

    /// Append one line already rendered as JSON (a record that carries its own checksum).
    pub fn write_line(&mut self, json: &str) -> std::io::Result<()> {
        let mut line = json.to_string();
        line.push('\n');
        self.file.write_all(line.as_bytes())?;
        self.file.flush()
    }
}
