//! Where storm keeps what it computes once and reuses (feature caches, downloaded wheels).

use std::path::PathBuf;

/// `$STORM_CACHE`, else `$XDG_CACHE_HOME/storm`, else `~/.cache/storm`.
pub fn default_cache_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("STORM_CACHE") {
        return PathBuf::from(p);
    }
    if let Some(p) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(p).join("storm");
    }
    std::env::var_os("HOME")
        .map(|h| PathBuf::from(h).join(".cache/storm"))
        .unwrap_or_else(|| PathBuf::from(".storm-cache"))
}
