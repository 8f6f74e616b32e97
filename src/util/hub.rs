//! Weight resolution: `--model` names a directory, a file, or a hub id `org/name`.
//!
//! A hub id is looked up in the local Hugging Face cache exactly as `huggingface_hub` lays it out:
//! `<cache>/models--org--name/snapshots/<commit in refs/main>/`, where `<cache>` is `$HF_HUB_CACHE`,
//! else `$HF_HOME/hub`, else `~/.cache/huggingface/hub`. We never download: our machines have no
//! network, and a silent download is the wrong surprise for a training job. When nothing is found
//! the error lists every path tried and the command that fetches the files.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ResolveError {
    #[error(
        "could not find model `{spec}`; tried:\n{}\nDownload it on a machine with network access, e.g. \
         `huggingface-cli download {spec}` (or `hf download {spec}`), then copy the cache or pass the \
         snapshot directory to --model",
        .tried.iter().map(|p| format!("  {}", p.display())).collect::<Vec<_>>().join("\n")
    )]
    NotFound { spec: String, tried: Vec<PathBuf> },
}

/// The cache roots to search, most specific first.
pub fn cache_roots() -> Vec<PathBuf> {
    let mut roots = Vec::new();
    if let Some(p) = std::env::var_os("HF_HUB_CACHE") {
        roots.push(PathBuf::from(p));
    }
    if let Some(p) = std::env::var_os("HF_HOME") {
        roots.push(PathBuf::from(p).join("hub"));
    }
    if let Some(home) = std::env::var_os("HOME") {
        roots.push(PathBuf::from(home).join(".cache/huggingface/hub"));
    }
    roots.dedup();
    roots
}

/// Resolve a model spec to an existing directory or file.
pub fn resolve_model(spec: &str) -> Result<PathBuf, ResolveError> {
    resolve_in(spec, &cache_roots())
}

/// [`resolve_model`] against explicit cache roots (what the tests use).
pub fn resolve_in(spec: &str, roots: &[PathBuf]) -> Result<PathBuf, ResolveError> {
    let direct = Path::new(spec);
    if direct.exists() {
        return Ok(direct.to_path_buf());
    }
    snapshot_in(spec, "models", roots).map_err(|mut tried| {
        tried.insert(0, direct.to_path_buf());
        ResolveError::NotFound {
            spec: spec.to_string(),
            tried,
        }
    })
}

/// The snapshot of hub id `spec` (`org/name`) of repository `kind` (`models`, `datasets`) in the
/// first of `roots` that has it: `<root>/<kind>--org--name/snapshots/<commit in refs/main>/`. The
/// error lists every path tried.
pub fn snapshot_in(spec: &str, kind: &str, roots: &[PathBuf]) -> Result<PathBuf, Vec<PathBuf>> {
    let mut tried = Vec::new();
    // A hub id has exactly one slash and no path-like pieces.
    let parts: Vec<&str> = spec.split('/').collect();
    if parts.len() == 2
        && parts
            .iter()
            .all(|p| !p.is_empty() && *p != "." && *p != "..")
    {
        let repo = format!("{kind}--{}--{}", parts[0], parts[1]);
        for root in roots {
            let base = root.join(&repo);
            let refs = base.join("refs/main");
            match std::fs::read_to_string(&refs) {
                Ok(commit) => {
                    let snap = base.join("snapshots").join(commit.trim());
                    if snap.is_dir() {
                        return Ok(snap);
                    }
                    tried.push(snap);
                }
                Err(_) => {
                    tried.push(refs);
                    // A cache copied without refs/: accept a single snapshot.
                    if let Ok(entries) = std::fs::read_dir(base.join("snapshots")) {
                        let snaps: Vec<PathBuf> = entries
                            .filter_map(|e| e.ok().map(|e| e.path()))
                            .filter(|p| p.is_dir())
                            .collect();
                        if snaps.len() == 1 {
                            return Ok(snaps[0].clone());
                        }
                    }
                }
            }
        }
    }
    Err(tried)
}

/// The cache root a new snapshot goes into: the first of [`cache_roots`], the one
/// [`resolve_model`] looks in first.
pub fn install_root() -> Option<PathBuf> {
    cache_roots().into_iter().next()
}

#[derive(Debug, thiserror::Error)]
pub enum InstallError {
    #[error("`{0}` is not a hub id of the form org/name")]
    BadId(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Install `files` (name, bytes) as snapshot `reference` of hub id `id` under `root`, laid out as
/// `huggingface_hub` does (`models--org--name/snapshots/<ref>/`, `refs/main` naming it), so that
/// [`resolve_model`] finds it. The snapshot is written into a temporary directory and renamed into
/// place, then `refs/main` is replaced atomically: a reader sees the old snapshot or the new one,
/// never a half-written one. Returns the snapshot directory.
pub fn install_snapshot(
    root: &Path,
    id: &str,
    reference: &str,
    files: &[(&str, &[u8])],
) -> Result<PathBuf, InstallError> {
    let parts: Vec<&str> = id.split('/').collect();
    let valid = |p: &str| {
        !p.is_empty() && p != "." && p != ".." && !p.contains(['\\', ' ']) && !p.contains("--")
    };
    if parts.len() != 2 || !parts.iter().all(|p| valid(p)) || !valid(reference) {
        return Err(InstallError::BadId(id.to_string()));
    }
    let base = root.join(format!("models--{}--{}", parts[0], parts[1]));
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| InstallError::Io { path, source }
    };
    let snapshots = base.join("snapshots");
    std::fs::create_dir_all(&snapshots).map_err(io(&snapshots))?;
    let tmp = snapshots.join(format!(".tmp-{reference}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let result = (|| {
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        for (name, bytes) in files {
            let p = tmp.join(name);
            crate::util::fs::atomic_write(&p, bytes).map_err(io(&p))?;
        }
        let snap = snapshots.join(reference);
        // A rename cannot replace a non-empty directory: move the old copy aside first.
        let old = snapshots.join(format!(".old-{reference}-{}", std::process::id()));
        if snap.exists() {
            std::fs::rename(&snap, &old).map_err(io(&snap))?;
        }
        std::fs::rename(&tmp, &snap).map_err(io(&snap))?;
        let _ = std::fs::remove_dir_all(&old);
        let refs = base.join("refs/main");
        crate::util::fs::atomic_write(&refs, reference.as_bytes()).map_err(io(&refs))?;
        Ok(snap)
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_snapshot_through_refs_main_and_lists_paths_otherwise() {
        let root = std::env::temp_dir().join(format!("storm-hub-{}", std::process::id()));
        let snap = root.join("models--facebook--dinov2-small/snapshots/abc123");
        std::fs::create_dir_all(&snap).unwrap();
        std::fs::create_dir_all(root.join("models--facebook--dinov2-small/refs")).unwrap();
        std::fs::write(
            root.join("models--facebook--dinov2-small/refs/main"),
            "abc123\n",
        )
        .unwrap();
        let got = resolve_in("facebook/dinov2-small", std::slice::from_ref(&root)).unwrap();
        assert_eq!(got, snap);

        let err = resolve_in("facebook/dinov2-giant", std::slice::from_ref(&root)).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("models--facebook--dinov2-giant/refs/main"),
            "{msg}"
        );
        assert!(
            msg.contains("huggingface-cli download facebook/dinov2-giant"),
            "{msg}"
        );
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn installed_snapshot_is_found_and_replaced_whole() {
        let root = std::env::temp_dir().join(format!("storm-hub-install-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let snap = install_snapshot(&root, "org/model", "r1", &[("config.json", b"{}")]).unwrap();
        assert_eq!(
            resolve_in("org/model", std::slice::from_ref(&root)).unwrap(),
            snap
        );
        // Re-installing the same reference replaces the directory: the stale file goes.
        std::fs::write(snap.join("stale"), b"x").unwrap();
        install_snapshot(&root, "org/model", "r1", &[("config.json", b"{\"a\":1}")]).unwrap();
        assert!(!snap.join("stale").exists());
        assert_eq!(
            std::fs::read(snap.join("config.json")).unwrap(),
            b"{\"a\":1}"
        );
        let snap2 = install_snapshot(&root, "org/model", "r2", &[("config.json", b"{}")]).unwrap();
        assert_eq!(
            resolve_in("org/model", std::slice::from_ref(&root)).unwrap(),
            snap2
        );
        assert!(install_snapshot(&root, "no-slash", "r", &[]).is_err());
        assert!(install_snapshot(&root, "a/../b", "r", &[]).is_err());
        std::fs::remove_dir_all(&root).unwrap();
    }
}
