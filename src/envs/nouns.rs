//! Instruction nouns for slot conditioning (paper §III-C): spaCy's English pipeline over the
//! instruction, compound nouns kept whole, then "robot arm" so the embodiment always gets a slot
//! (`python/storm_envs/nouns.py`). Results are cached per instruction, on both sides.

use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

use pyo3::prelude::*;

use super::python::{import, py_error, with_gil};
use super::EnvError;

/// Always the last noun.
pub const ROBOT: &str = "robot arm";

/// The nouns of `instruction`, in order of appearance, without repeats, then [`ROBOT`]. Needs
/// [`super::python::start`] first.
pub fn nouns(instruction: &str) -> Result<Vec<String>, EnvError> {
    static CACHE: OnceLock<Mutex<HashMap<String, Vec<String>>>> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    if let Some(hit) = cache.lock().expect("nouns cache").get(instruction) {
        return Ok(hit.clone());
    }
    let out = with_gil(|py| {
        let m = import(py, "storm_envs.nouns")?;
        m.call_method1("nouns", (instruction,))
            .and_then(|r| r.extract::<Vec<String>>())
            .map_err(|e| {
                py_error(
                    py,
                    e,
                    &format!("extracting the nouns of {instruction:?}"),
                    None,
                )
            })
    })?;
    cache
        .lock()
        .expect("nouns cache")
        .insert(instruction.to_string(), out.clone());
    Ok(out)
}

/// The spaCy pipeline in use, e.g. "en_core_web_sm 3.8.0".
pub fn pipeline() -> Result<String, EnvError> {
    with_gil(|py| {
        let m = import(py, "storm_envs.nouns")?;
        m.call_method0("pipeline_name")
            .and_then(|r| r.extract::<String>())
            .map_err(|e| py_error(py, e, "loading the spaCy pipeline", None))
    })
}
