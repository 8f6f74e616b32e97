//! The dependency rule of docs/architecture.md#the-dependency-rule: imports point one way.
//! Each folder of `src/` may use `crate::` paths only into the folders listed for it.

use std::path::Path;

/// (folder, its level, folders it may import besides itself and `util`). Each import points to
/// a lower level, and each module's documentation opens with its level (`//! Level N: ...`).
#[rustfmt::skip]
const RULES: &[(&str, u8, &[&str])] = &[
    ("util", 0, &[]),
    ("nn", 1, &[]),
    ("data", 1, &[]),
    ("checkpoint", 1, &[]),
    ("viz", 1, &[]),
    ("backbones", 2, &["nn"]),
    ("slots", 2, &["nn"]),
    ("envs", 2, &["data"]),
    ("pipeline", 3, &["nn", "data", "checkpoint", "backbones", "slots"]),
    ("policy", 4, &["nn", "data", "checkpoint", "slots", "backbones", "pipeline", "envs"]),
    ("eval", 5, &["nn", "data", "checkpoint", "backbones", "slots", "pipeline", "policy", "envs", "viz"]),
    ("train", 6, &["nn", "data", "checkpoint", "backbones", "slots", "pipeline", "policy", "eval", "viz"]),
    ("serve", 5, &["nn", "data", "backbones", "policy", "envs"]),
    ("cli", 7, &[]),
];

#[test]
fn every_module_says_its_level_and_imports_only_lower_levels() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let level = |m: &str| RULES.iter().find(|r| r.0 == m).map(|r| r.1);
    for (folder, lvl, allowed) in RULES {
        for a in *allowed {
            let l = level(a).unwrap_or_else(|| panic!("{folder} may import unknown module {a}"));
            assert!(
                l < *lvl,
                "{folder} (level {lvl}) may import {a} (level {l}): not lower"
            );
        }
        let doc = if src.join(folder).is_dir() {
            src.join(folder).join("mod.rs")
        } else {
            src.join(format!("{folder}.rs"))
        };
        let text = std::fs::read_to_string(&doc).unwrap();
        let first = text.lines().next().unwrap_or("");
        assert!(
            first.starts_with(&format!("//! Level {lvl}:")),
            "{}: its first line should say `//! Level {lvl}: ...`, it says {first:?}",
            doc.display()
        );
    }
}

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn imports_point_one_way() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut violations = Vec::new();
    for (folder, _, allowed) in RULES {
        if *folder == "cli" {
            continue;
        }
        let dir = src.join(folder);
        let single = src.join(format!("{folder}.rs"));
        let mut files = Vec::new();
        if dir.is_dir() {
            rust_files(&dir, &mut files);
        }
        if single.is_file() {
            files.push(single);
        }
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap();
            for (i, line) in text.lines().enumerate() {
                let mut rest = line;
                while let Some(pos) = rest.find("crate::") {
                    let after = &rest[pos + 7..];
                    let target: String = after
                        .chars()
                        .take_while(|c| c.is_alphanumeric() || *c == '_')
                        .collect();
                    let ok =
                        target == *folder || target == "util" || allowed.contains(&target.as_str());
                    if !ok {
                        violations.push(format!(
                            "{}:{}: {} imports crate::{target}",
                            f.display(),
                            i + 1,
                            folder
                        ));
                    }
                    rest = after;
                }
            }
        }
    }
    // `cli` is imported by nothing but main.rs.
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    for f in files {
        if f.starts_with(src.join("cli")) || f.ends_with("main.rs") || f.ends_with("lib.rs") {
            continue;
        }
        let text = std::fs::read_to_string(&f).unwrap();
        if text.contains("crate::cli") {
            violations.push(format!("{} imports crate::cli", f.display()));
        }
        for banned in ["clap::", "anyhow::"] {
            if text.contains(banned) {
                violations.push(format!("{} uses {banned} (only cli/ may)", f.display()));
            }
        }
    }
    assert!(
        violations.is_empty(),
        "dependency rule broken:\n{}",
        violations.join("\n")
    );
}
