//! Named evaluation suites: which simulator, tasks, shifts and how many episodes
//! (`configs/suites/*.toml`, compiled into the binary so `--suite metaworld10` works from any
//! folder; a path to another TOML file of the same form works too).

use std::path::Path;

use serde::Deserialize;

use super::EvalError;
use crate::envs::Shift;

/// The suites shipped in `configs/suites/`, by name.
pub const BUILTIN: &[(&str, &str)] = &[
    (
        "metaworld10",
        include_str!("../../configs/suites/metaworld10.toml"),
    ),
    (
        "libero90",
        include_str!("../../configs/suites/libero90.toml"),
    ),
    (
        "libero-spatial",
        include_str!("../../configs/suites/libero-spatial.toml"),
    ),
    (
        "libero-object",
        include_str!("../../configs/suites/libero-object.toml"),
    ),
    (
        "libero-goal",
        include_str!("../../configs/suites/libero-goal.toml"),
    ),
    (
        "libero-10",
        include_str!("../../configs/suites/libero-10.toml"),
    ),
    (
        "cpu-smoke",
        include_str!("../../configs/suites/cpu-smoke.toml"),
    ),
    (
        "metaworld-robustness",
        include_str!("../../configs/suites/metaworld-robustness.toml"),
    ),
];

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Suite {
    /// Set from the file name (or the built-in name), not read from the file.
    #[serde(skip)]
    pub name: String,
    pub description: String,
    /// `metaworld` or `libero`.
    pub env: String,
    /// LIBERO's suite; with no `tasks`, all of its tasks.
    #[serde(default)]
    pub libero_suite: Option<String>,
    /// Task names (MetaWorld), or LIBERO names / indices; empty = the whole LIBERO suite.
    #[serde(default)]
    pub tasks: Vec<String>,
    /// The settings: `none` is in distribution, every other shift counts towards OOD.
    pub shifts: Vec<Shift>,
    pub episodes: usize,
    /// Steps per episode, when not the simulator's default.
    #[serde(default)]
    pub horizon: Option<usize>,
}

impl Suite {
    /// A built-in suite by name, or a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<Self, EvalError> {
        if let Some((name, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            return Self::parse(
                text,
                name,
                Path::new(&format!("configs/suites/{name}.toml")),
            );
        }
        let path = Path::new(name_or_path);
        if !path.is_file() {
            return Err(EvalError::Usage(format!(
                "unknown suite `{name_or_path}`: expected one of {} or a TOML file",
                BUILTIN
                    .iter()
                    .map(|(n, _)| *n)
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
        let text = std::fs::read_to_string(path).map_err(EvalError::io(path))?;
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        Self::parse(&text, &name, path)
    }

    fn parse(text: &str, name: &str, path: &Path) -> Result<Self, EvalError> {
        let mut s: Suite = toml::from_str(text).map_err(|e| EvalError::File {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        s.name = name.to_string();
        let bad = |message: String| EvalError::File {
            path: path.to_path_buf(),
            message,
        };
        if s.shifts.is_empty() || s.episodes == 0 {
            return Err(bad("`shifts` and `episodes` must not be empty or 0".into()));
        }
        if s.env == "metaworld" && (s.tasks.is_empty() || s.libero_suite.is_some()) {
            return Err(bad(
                "a MetaWorld suite lists its `tasks` and has no `libero_suite`".into(),
            ));
        }
        if s.env == "libero" && s.libero_suite.is_none() {
            return Err(bad("a LIBERO suite names its `libero_suite`".into()));
        }
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builtin_suite_parses_and_metaworld_names_are_real() {
        for (name, _) in BUILTIN {
            let s = Suite::load(name).unwrap();
            assert_eq!(&s.name, name);
            for t in &s.tasks {
                crate::envs::metaworld::instruction(t).unwrap();
            }
        }
        let mw = Suite::load("metaworld10").unwrap();
        assert_eq!((mw.tasks.len(), mw.shifts.len(), mw.episodes), (10, 4, 50));
        assert_eq!(mw.shifts[0], Shift::None);
        let smoke = Suite::load("cpu-smoke").unwrap();
        assert_eq!(
            (smoke.tasks.len(), smoke.shifts.len(), smoke.episodes),
            (2, 2, 10)
        );
        assert!(Suite::load("metaworld11")
            .unwrap_err()
            .to_string()
            .contains("cpu-smoke"));
    }
}
