//! The embedded interpreter; `envs` is the crate's only pyo3 user
//! (docs/architecture.md#the-dependency-rule).
//!
//! Start-up, once per process ([`start`]):
//! 1. `MUJOCO_GL` (default `egl`) and the matching `PYOPENGL_PLATFORM` go into the process
//!    environment *before* Python starts: mujoco reads them at import time, and a headless
//!    machine has no display for the default GLFW backend.
//! 2. The venv is chosen ([`resolve`]): `--python-venv`, else `$STORM_VENV` (LIBERO:
//!    `$STORM_LIBERO_VENV`), else `.venv` (`.venv-libero`) in the current directory, then in the
//!    binary's repository; it must have been made from the same Python minor version that pyo3
//!    links (recorded by build.rs).
//! 3. Its site-packages go to the front of `sys.path` through `site.addsitedir` (so `.pth` files
//!    work) and the base interpreter's own site-packages are dropped, so nothing installed
//!    globally can shadow the pinned versions.
//! 4. The `storm_envs` package is created from the sources compiled into this binary
//!    (`python/storm_envs/*.py`); `STORM_PYTHON_SRC=DIR` imports it from `DIR` instead, for
//!    editing the Python side without rebuilding.
//!
//! Every Python exception becomes [`EnvError::Python`]: one line for the user (a missing package
//! names the setup script that installs it) and the formatted traceback for `--verbose`.

use std::ffi::CString;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use pyo3::prelude::*;
use pyo3::types::PyList;

use super::EnvError;

/// The Python minor version pyo3 was built against, e.g. "3.11" (from build.rs).
pub const PYTHON_VERSION: &str = env!("STORM_PYO3_PYTHON_VERSION");

/// `python/storm_envs/` as compiled into the binary, in import order (each module imports only
/// earlier ones).
const MODULES: &[(&str, &str)] = &[
    (
        "storm_envs",
        include_str!("../../python/storm_envs/__init__.py"),
    ),
    (
        "storm_envs.render",
        include_str!("../../python/storm_envs/render.py"),
    ),
    (
        "storm_envs.shifts",
        include_str!("../../python/storm_envs/shifts.py"),
    ),
    (
        "storm_envs.metaworld_env",
        include_str!("../../python/storm_envs/metaworld_env.py"),
    ),
    (
        "storm_envs.libero_env",
        include_str!("../../python/storm_envs/libero_env.py"),
    ),
    (
        "storm_envs.nouns",
        include_str!("../../python/storm_envs/nouns.py"),
    ),
    (
        "storm_envs.doctor",
        include_str!("../../python/storm_envs/doctor.py"),
    ),
    (
        "storm_envs.hdf5_io",
        include_str!("../../python/storm_envs/hdf5_io.py"),
    ),
    (
        "storm_envs.video",
        include_str!("../../python/storm_envs/video.py"),
    ),
];

/// Where the interpreter found its packages.
#[derive(Debug, Clone)]
pub struct Runtime {
    pub venv: PathBuf,
    pub site_packages: PathBuf,
}

static RUNTIME: OnceLock<Result<Runtime, String>> = OnceLock::new();

/// Which of the project's venvs a command runs in: the simulators' (`scripts/setup-python.sh`)
/// or LIBERO's own (`scripts/setup-libero.sh`; robosuite 1.4 cannot share a venv with MetaWorld).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Venv {
    Main,
    Libero,
}

impl Venv {
    /// The folder name inside the repository.
    pub fn dir_name(self) -> &'static str {
        match self {
            Venv::Main => ".venv",
            Venv::Libero => ".venv-libero",
        }
    }
    /// The variable that names it explicitly.
    pub fn env_var(self) -> &'static str {
        match self {
            Venv::Main => "STORM_VENV",
            Venv::Libero => "STORM_LIBERO_VENV",
        }
    }
    /// The script that makes it.
    pub fn setup(self) -> &'static str {
        match self {
            Venv::Main => "scripts/setup-python.sh",
            Venv::Libero => "scripts/setup-libero.sh",
        }
    }
}

/// Where to look for `which`, in order, each with what put it there. An explicit choice (the
/// `--python-venv` flag, else the venv's variable) is the only candidate: it is never silently
/// replaced by another one. Otherwise: `./<name>`, then `<name>` in the repository the running
/// binary sits in (`REPO/target/*/storm`), then in the repository it was built from, so a
/// command works from any directory.
pub fn venv_candidates(
    explicit: Option<&Path>,
    which: Venv,
    env_value: Option<std::ffi::OsString>,
    exe: Option<&Path>,
) -> Vec<(PathBuf, String)> {
    if let Some(p) = explicit {
        return vec![(p.to_path_buf(), "--python-venv".into())];
    }
    if let Some(v) = env_value.filter(|v| !v.is_empty()) {
        return vec![(PathBuf::from(v), format!("${}", which.env_var()))];
    }
    let name = which.dir_name();
    let mut out = vec![(PathBuf::from(name), "the current directory".to_string())];
    let exe_repo = exe.and_then(|e| {
        e.ancestors()
            .skip(1)
            .find(|d| d.join("Cargo.toml").is_file() && d.join("python/storm_envs").is_dir())
            .map(Path::to_path_buf)
    });
    if let Some(repo) = exe_repo {
        out.push((repo.join(name), "the binary's repository".into()));
    }
    let built = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(name);
    if !out.iter().any(|(p, _)| same_path(p, &built)) {
        out.push((built, "the repository it was built from".into()));
    }
    out
}

/// The main venv: `explicit` (the `--python-venv` flag), else `$STORM_VENV`, else the first of
/// `./.venv` and the repository's `.venv` that exists.
pub fn resolve_venv(explicit: Option<&Path>) -> Result<PathBuf, EnvError> {
    resolve(explicit, Venv::Main)
}

/// `which` venv, found as [`venv_candidates`] says; the error lists every place looked at.
pub fn resolve(explicit: Option<&Path>, which: Venv) -> Result<PathBuf, EnvError> {
    let exe = std::env::current_exe().ok();
    let candidates = venv_candidates(
        explicit,
        which,
        std::env::var_os(which.env_var()),
        exe.as_deref(),
    );
    for (c, _) in &candidates {
        if c.join("pyvenv.cfg").is_file() {
            return Ok(c.clone());
        }
    }
    Err(EnvError::NoVenv {
        tried: candidates
            .iter()
            .map(|(p, why)| format!("{} ({why})", p.display()))
            .collect(),
        setup: which.setup(),
        env_var: which.env_var(),
    })
}

/// Check that `venv` is a venv of the linked Python version; return its site-packages.
pub fn venv_site_packages(venv: &Path) -> Result<PathBuf, EnvError> {
    let bad = |reason: String| EnvError::BadVenv {
        path: venv.to_path_buf(),
        reason,
    };
    let cfg = std::fs::read_to_string(venv.join("pyvenv.cfg"))
        .map_err(|e| bad(format!("cannot read pyvenv.cfg: {e}")))?;
    let version = cfg
        .lines()
        .filter_map(|l| l.split_once('='))
        .find(|(k, _)| matches!(k.trim(), "version" | "version_info"))
        .map(|(_, v)| v.trim().to_string())
        .ok_or_else(|| bad("pyvenv.cfg has no version line".into()))?;
    if !(version == PYTHON_VERSION || version.starts_with(&format!("{PYTHON_VERSION}."))) {
        return Err(bad(format!(
            "made with Python {version}, but this binary embeds Python {PYTHON_VERSION}; \
             recreate it with that interpreter (scripts/setup-python.sh with PYTHON=python{PYTHON_VERSION})"
        )));
    }
    let site = venv
        .join("lib")
        .join(format!("python{PYTHON_VERSION}"))
        .join("site-packages");
    if !site.is_dir() {
        return Err(bad(format!("no {}", site.display())));
    }
    Ok(site)
}

/// Start the interpreter on `venv` (see the module doc). Idempotent; the first call decides the
/// venv for the whole process, and a later call naming another venv is an error.
pub fn start(explicit_venv: Option<&Path>) -> Result<&'static Runtime, EnvError> {
    start_in(explicit_venv, Venv::Main)
}

/// [`start`] on `which` of the project's venvs when none is named explicitly.
pub fn start_in(explicit_venv: Option<&Path>, which: Venv) -> Result<&'static Runtime, EnvError> {
    let wanted = resolve(explicit_venv, which)?;
    let wanted = wanted.canonicalize().unwrap_or(wanted);
    let site = venv_site_packages(&wanted)?;
    let result = RUNTIME.get_or_init(|| init(&wanted, &site).map_err(|e| e.to_string()));
    match result {
        Ok(rt) if same_path(&rt.venv, &wanted) => Ok(rt),
        Ok(rt) => Err(EnvError::BadVenv {
            path: wanted,
            reason: format!("Python already started on {}", rt.venv.display()),
        }),
        Err(message) => Err(EnvError::BadVenv {
            path: wanted,
            reason: message.clone(),
        }),
    }
}

/// The runtime if [`start`] succeeded earlier in this process.
pub fn runtime() -> Option<&'static Runtime> {
    RUNTIME.get().and_then(|r| r.as_ref().ok())
}

fn same_path(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    }
}

fn init(venv: &Path, site: &Path) -> Result<Runtime, EnvError> {
    // Before the interpreter exists: Python snapshots the environment at start-up, and mujoco
    // picks its GL backend at import.
    let gl = std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".to_string());
    std::env::set_var("MUJOCO_GL", &gl);
    if std::env::var_os("PYOPENGL_PLATFORM").is_none() && matches!(gl.as_str(), "egl" | "osmesa") {
        std::env::set_var("PYOPENGL_PLATFORM", &gl);
    }
    Python::attach(|py| -> Result<(), EnvError> {
        let sys = py
            .import("sys")
            .map_err(|e| py_error(py, e, "importing sys", None))?;
        let site_mod = py
            .import("site")
            .map_err(|e| py_error(py, e, "importing site", None))?;
        let path = sys
            .getattr("path")
            .and_then(|p| p.cast_into::<PyList>().map_err(PyErr::from))
            .map_err(|e| py_error(py, e, "reading sys.path", None))?;
        let before: Vec<String> = path
            .extract::<Vec<String>>()
            .map_err(|e| py_error(py, e, "reading sys.path", None))?;
        site_mod
            .call_method1("addsitedir", (site.to_string_lossy().as_ref(),))
            .map_err(|e| py_error(py, e, "adding the venv's site-packages", None))?;
        let after: Vec<String> = path
            .extract::<Vec<String>>()
            .map_err(|e| py_error(py, e, "reading sys.path", None))?;
        let added: Vec<&String> = after.iter().filter(|p| !before.contains(p)).collect();
        let mut new_path: Vec<String> = added.iter().map(|s| s.to_string()).collect();
        // Keep the standard library; drop the base interpreter's site-packages (and the user
        // site), which would otherwise shadow or mix with the venv's pinned packages.
        new_path.extend(
            before
                .iter()
                .filter(|p| !p.contains("site-packages") && !p.contains("dist-packages"))
                .cloned(),
        );
        // So that anything spawning "python" from inside (multiprocessing) gets the venv's.
        sys.setattr(
            "executable",
            venv.join("bin/python").to_string_lossy().as_ref(),
        )
        .map_err(|e| py_error(py, e, "setting sys.executable", None))?;
        if let Ok(src) = std::env::var("STORM_PYTHON_SRC") {
            new_path.insert(0, src);
        }
        sys.setattr(
            "path",
            PyList::new(py, &new_path).map_err(|e| py_error(py, e, "setting sys.path", None))?,
        )
        .map_err(|e| py_error(py, e, "setting sys.path", None))?;
        if std::env::var_os("STORM_PYTHON_SRC").is_none() {
            load_embedded(py)?;
        }
        Ok(())
    })?;
    Ok(Runtime {
        venv: venv.to_path_buf(),
        site_packages: site.to_path_buf(),
    })
}

fn load_embedded(py: Python<'_>) -> Result<(), EnvError> {
    let mut package: Option<Bound<'_, PyModule>> = None;
    for (name, code) in MODULES {
        let file = format!("<storm>/python/{}.py", name.replace('.', "/"));
        let c = |s: &str| CString::new(s).expect("no NUL in embedded sources");
        let module = match &package {
            None => {
                // A package needs __path__ for `from storm_envs import render` to resolve
                // submodules; they are all in sys.modules already, so an empty list suffices.
                let m = PyModule::from_code(py, &c(code), &c(&file), &c(name))
                    .map_err(|e| py_error(py, e, "loading storm_envs", None))?;
                m.setattr("__path__", PyList::empty(py))
                    .map_err(|e| py_error(py, e, "loading storm_envs", None))?;
                m
            }
            Some(pkg) => {
                let m = PyModule::from_code(py, &c(code), &c(&file), &c(name))
                    .map_err(|e| py_error(py, e, &format!("loading {name}"), None))?;
                let short = name.rsplit('.').next().unwrap_or(name);
                pkg.setattr(short, &m)
                    .map_err(|e| py_error(py, e, &format!("loading {name}"), None))?;
                m
            }
        };
        if package.is_none() {
            package = Some(module);
        }
    }
    Ok(())
}

/// Import one `storm_envs` module (after [`start`]).
pub fn import<'py>(py: Python<'py>, module: &str) -> Result<Bound<'py, PyModule>, EnvError> {
    py.import(module)
        .map_err(|e| py_error(py, e, &format!("importing {module}"), None))
}

/// A Python exception as [`EnvError::Python`], with `traceback.format_exception`'s text.
pub fn py_error(py: Python<'_>, err: PyErr, context: &str, task: Option<&str>) -> EnvError {
    let message = err.value(py).to_string();
    let kind = err
        .get_type(py)
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "Exception".into());
    let traceback = py
        .import("traceback")
        // The traceback lives in the PyErr, not necessarily on the exception object yet.
        .and_then(|tb| {
            tb.call_method1(
                "format_exception",
                (err.get_type(py), err.value(py), err.traceback(py)),
            )
        })
        .and_then(|lines| lines.extract::<Vec<String>>())
        .map(|lines| lines.concat())
        .unwrap_or_else(|_| "(no traceback)".into());
    // One line: Python's own message may span several.
    let message = message.split_whitespace().collect::<Vec<_>>().join(" ");
    let message = match (kind.as_str(), missing_module(&err, py)) {
        (_, Some(module)) => missing_module_hint(&module),
        ("FileNotFoundError", _) => format!("no such file: {message}"),
        _ => format!("Python raised {kind}: {message}"),
    };
    EnvError::Python {
        context: context.to_string(),
        task: task.map(str::to_string),
        message,
        traceback: traceback.trim_end().to_string(),
    }
}

/// The top-level package a `ModuleNotFoundError` names (`libero.libero` → `libero`).
fn missing_module(err: &PyErr, py: Python<'_>) -> Option<String> {
    if !err.is_instance_of::<pyo3::exceptions::PyModuleNotFoundError>(py) {
        return None;
    }
    let name: String = err.value(py).getattr("name").ok()?.extract().ok()?;
    Some(name.split('.').next().unwrap_or(&name).to_string())
}

/// A missing package is a setup step not done: say which venv and which script provide it.
fn missing_module_hint(module: &str) -> String {
    let venv = runtime()
        .map(|r| r.venv.display().to_string())
        .unwrap_or_else(|| "the venv".into());
    let which = match module {
        "libero" | "robosuite" | "bddl" | "robomimic" => Venv::Libero,
        _ => Venv::Main,
    };
    match which {
        Venv::Libero => format!(
            "Python package `{module}` is not installed in {venv}: LIBERO runs in its own venv \
             (bash {} makes {}; it is found there, or pass --python-venv DIR)",
            which.setup(),
            which.dir_name()
        ),
        Venv::Main => format!(
            "Python package `{module}` is not installed in {venv}: run bash {} (or pass \
             --python-venv DIR)",
            which.setup()
        ),
    }
}

/// Run `f` with the GIL held.
pub fn with_gil<R>(f: impl for<'py> FnOnce(Python<'py>) -> R) -> R {
    Python::attach(f)
}

/// `storm doctor`'s report (versions, GL backend, a real headless render): (all ok, text).
pub fn doctor_report() -> Result<(bool, String), EnvError> {
    with_gil(|py| {
        let m = import(py, "storm_envs.doctor")?;
        m.call_method0("report")
            .and_then(|r| r.extract::<(bool, String)>())
            .map_err(|e| py_error(py, e, "running the doctor", None))
    })
}
