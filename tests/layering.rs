//! The dependency rule of the README's architecture section: imports point one way.
//! Each folder of `src/` may use `crate::` paths only into the folders listed for it.

use std::path::Path;

/// (folder, folders it may import besides itself and `util`).
#[rustfmt::skip]
const RULES: &[(&str, &[&str])] = &[
    ("util", &[]),
    ("nn", &[]),
    ("data", &[]),
    ("checkpoint", &[]),
    ("viz", &[]),
    ("backbones", &["nn"]),
    ("slots", &["nn"]),
    ("envs", &["data"]),
    ("pipeline", &["nn", "data", "checkpoint", "backbones", "slots"]),
    ("policy", &["nn", "data", "checkpoint", "slots", "backbones", "pipeline", "envs"]),
    ("eval", &["nn", "data", "checkpoint", "backbones", "slots", "pipeline", "policy", "envs", "viz"]),
    ("serve", &["nn", "data", "backbones", "policy", "envs"]),
    ("train", &["nn", "data", "checkpoint", "backbones", "slots", "pipeline", "policy", "eval", "viz"]),
];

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
    for (folder, allowed) in RULES {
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
