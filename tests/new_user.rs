//! Issue 13, "tried as a new user would", held by the real binary: the venv found from any
//! directory, progress lines in a log, one clear line per error (Python ones included).

mod common;

use std::path::Path;

use common::{fixture, tmp_dir};

/// Run `storm` in `cwd` with `env` set (a `None` value removes the variable), stderr a pipe (not
/// a terminal, as in a log or CI). Returns (success, stdout, stderr).
fn storm_in(cwd: &Path, env: &[(&str, Option<&str>)], args: &[&str]) -> (bool, String, String) {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_storm"));
    c.current_dir(cwd).args(args);
    for (k, v) in env {
        match v {
            Some(v) => c.env(k, v),
            None => c.env_remove(k),
        };
    }
    let o = c.output().expect("storm runs");
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[track_caller]
fn one_line(err: &str) {
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
}

#[test]
fn the_venv_is_found_from_any_directory_and_the_search_is_reported() {
    let away = tmp_dir("ux-elsewhere");
    // No ./.venv here, no $STORM_VENV: the repository's venv is found.
    let (ok, out, err) = storm_in(
        &away,
        &[("STORM_VENV", None)],
        &["nouns", "open the top drawer"],
    );
    assert!(ok, "{err}");
    assert!(out.contains("drawer"), "{out}");
    // A named venv that is not one: the error says where it looked, and nothing else is tried.
    let (ok, _, err) = storm_in(
        &away,
        &[("STORM_VENV", Some("/nonexistent/venv"))],
        &["nouns", "open the drawer"],
    );
    assert!(
        !ok && err.contains("/nonexistent/venv ($STORM_VENV)") && err.contains("setup-python.sh"),
        "{err}"
    );
    one_line(&err);
    // LIBERO's venv is looked for under its own name and variable.
    let (ok, _, err) = storm_in(
        &away,
        &[("STORM_LIBERO_VENV", Some("/nonexistent/libero"))],
        &["tasks", "--env", "libero", "--suite", "libero_10"],
    );
    assert!(
        !ok && err.contains("/nonexistent/libero ($STORM_LIBERO_VENV)")
            && err.contains("setup-libero.sh"),
        "{err}"
    );
    one_line(&err);
}

#[test]
fn python_errors_are_one_line_and_verbose_shows_the_traceback() {
    let venv = storm::envs::python::resolve_venv(None).expect("venv from scripts/setup-python.sh");
    let venv = venv.display().to_string();
    // LIBERO asked of the MetaWorld venv: the missing package and the setup step, in one line.
    let args = [
        "tasks",
        "--env",
        "libero",
        "--suite",
        "libero_10",
        "--python-venv",
        &venv,
    ];
    let (ok, _, err) = storm_in(repo(), &[], &args);
    assert!(
        !ok && err.contains("libero") && err.contains("setup-libero.sh"),
        "{err}"
    );
    one_line(&err);
    let mut verbose = args.to_vec();
    verbose.push("--verbose");
    let (ok, _, err) = storm_in(repo(), &[], &verbose);
    assert!(!ok && err.contains("Traceback"), "{err}");
}

#[test]
fn wrong_inputs_get_the_right_message_once() {
    let dir = tmp_dir("ux-errors");
    let s = |p: &Path| p.display().to_string();
    let out = s(&dir.join("run"));
    // A missing config: the OS error once, not twice.
    let (ok, _, err) = storm_in(
        repo(),
        &[],
        &[
            "pretrain",
            "--config",
            "nope.toml",
            "--data",
            "x",
            "--out",
            &out,
        ],
    );
    assert!(!ok && err.contains("nope.toml"), "{err}");
    assert_eq!(err.matches("No such file").count(), 1, "{err}");
    one_line(&err);
    // --resume where there is no run.
    std::fs::create_dir_all(dir.join("empty")).unwrap();
    let (ok, _, err) = storm_in(
        repo(),
        &[],
        &[
            "pretrain",
            "--resume",
            "--data",
            "x",
            "--out",
            &s(&dir.join("empty")),
        ],
    );
    assert!(!ok && err.contains("no run to resume"), "{err}");
    one_line(&err);
    // A --data folder that does not exist is said so, not "no annotation file".
    let cfg = "configs/pretrain-cpu.toml";
    let missing = s(&dir.join("no-such-data"));
    let (ok, _, err) = storm_in(
        repo(),
        &[],
        &[
            "pretrain", "--config", cfg, "--data", &missing, "--out", &out,
        ],
    );
    assert!(
        !ok && err.contains("no-such-data") && err.contains("no such file or folder"),
        "{err}"
    );
    assert!(!err.contains("annotation"), "{err}");
    // A folder without annotations: pretrain has no --ann, so it is not suggested alone.
    let (ok, _, err) = storm_in(
        repo(),
        &[],
        &[
            "pretrain",
            "--config",
            cfg,
            "--data",
            &s(&dir.join("empty")),
            "--out",
            &out,
        ],
    );
    assert!(!ok && err.contains("data.ann"), "{err}");
    assert!(!err.contains("(or pass --ann)"), "{err}");
    // No empty dataset.
    let (ok, _, err) = storm_in(
        repo(),
        &[],
        &["synth", "--out", &s(&dir.join("s")), "--images", "0"],
    );
    assert!(!ok && err.contains("--images"), "{err}");
    assert!(!dir.join("s").exists());
    // An unknown env is an unknown env, whatever the policy.
    let (ok, _, err) = storm_in(
        repo(),
        &[],
        &[
            "rollout", "--env", "mujoco", "--policy", "expert", "--task", "reach-v3",
        ],
    );
    assert!(!ok && err.contains("unknown --env `mujoco`"), "{err}");
    one_line(&err);
}

#[test]
fn images_are_decoded_by_content_not_extension() {
    let dir = tmp_dir("ux-png-as-jpg");
    let img = dir.join("frame.jpg");
    std::fs::copy(fixture("coco-mini/images/000000000001.png"), &img).unwrap();
    let out = dir.join("f.safetensors");
    let (ok, _, err) = storm_in(
        repo(),
        &[],
        &[
            "features",
            "--model",
            &fixture("dinov2-tiny").display().to_string(),
            "--kind",
            "dinov2",
            "--input",
            &img.display().to_string(),
            "--out",
            &out.display().to_string(),
        ],
    );
    assert!(ok, "{err}");
    assert!(out.is_file());
}

#[test]
fn progress_reaches_a_log_with_the_header_first() {
    let dir = tmp_dir("ux-progress");
    let data = dir.join("synth");
    let s = |p: &Path| p.display().to_string();
    let env = [("STORM_PROGRESS_INTERVAL", Some("0"))];
    let (ok, _, err) = storm_in(
        repo(),
        &env,
        &[
            "synth",
            "--out",
            &s(&data),
            "--images",
            "60",
            "--size",
            "64",
        ],
    );
    assert!(ok, "{err}");
    assert!(err.contains("synth: 60/60 (100%)"), "{err}");
    assert!(err.contains("synth: 60/60 done in"), "{err}");
    let cache = s(&dir.join("cache"));
    let (ok, _, err) = storm_in(
        repo(),
        &[
            ("STORM_PROGRESS_INTERVAL", Some("0")),
            ("STORM_CACHE", Some(&cache)),
        ],
        &[
            "pretrain",
            "--config",
            "configs/pretrain-cpu.toml",
            "--data",
            &s(&data),
            "--out",
            &s(&dir.join("run")),
            "--steps",
            "3",
        ],
    );
    assert!(ok, "{err}");
    let lines: Vec<&str> = err.lines().collect();
    // The header comes before the model loading and caching, the step lines after.
    assert!(
        lines[0].starts_with("pretrain: 3 steps of batch 16"),
        "{err}"
    );
    let step = lines
        .iter()
        .position(|l| l.starts_with("pretrain loss") && l.contains(": 2/3 (67%)"))
        .unwrap_or_else(|| panic!("no step line: {err}"));
    assert!(
        lines[step].contains("/s") && lines[step].contains("ETA"),
        "{err}"
    );
    assert!(
        lines.iter().any(|l| l.contains("reading and caching")),
        "{err}"
    );
    // Not on a terminal: no bar drawing characters.
    assert!(!err.contains('\r') && !err.contains("\u{1b}["), "{err:?}");

    // discover's per-image values carry the image ids; its console output is labelled percent.
    let json = dir.join("disc.json");
    let (ok, out, err) = storm_in(
        repo(),
        &[],
        &[
            "discover",
            "--checkpoint",
            &s(&dir.join("run")),
            "--dataset",
            "coco",
            "--root",
            &s(&data),
            "--out",
            &s(&json),
            "--limit",
            "3",
            "--overlays",
            "1",
        ],
    );
    assert!(ok, "{err}");
    assert!(out.contains("percent"), "{out}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let ids = report["per_image"]["image_id"]
        .as_array()
        .expect("image ids");
    assert_eq!(ids.len(), 3);
    assert_eq!(
        ids.len(),
        report["per_image"]["fg_ari"].as_array().unwrap().len()
    );
    let first = ids[0].as_str().unwrap();
    let overlay = std::fs::read_dir(dir.join("disc-overlays"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .file_name();
    assert!(
        overlay.to_string_lossy().contains(first),
        "{overlay:?} vs {first}"
    );
    // Image | GT | slots, with titles above and a legend line per slot (5 slots) below.
    let (w, h) = image::image_dimensions(dir.join("disc-overlays").join(&overlay)).unwrap();
    assert_eq!(w, 3 * 224);
    assert!(h >= 224 + 5 * 7, "{h}");
}

#[test]
fn flags_act_where_they_are_listed_and_nowhere_else() {
    // Before the subcommand as before, or after it: the same venv is used.
    for args in [
        &["--python-venv", "/nonexistent/venv", "nouns", "drawer"][..],
        &["nouns", "--python-venv", "/nonexistent/venv", "drawer"][..],
    ] {
        let (ok, _, err) = storm_in(repo(), &[], args);
        assert!(
            !ok && err.contains("/nonexistent/venv (--python-venv)"),
            "{err}"
        );
    }
    // A flag the command has no use for is refused, not silently ignored.
    let (ok, _, err) = storm_in(repo(), &[], &["--device", "cpu", "nouns", "drawer"]);
    assert!(
        !ok && err.contains("--device does nothing for `storm nouns`"),
        "{err}"
    );
    let (ok, _, err) = storm_in(repo(), &[], &["nouns", "--device", "cpu", "drawer"]);
    assert!(!ok && err.contains("--device"), "{err}");
    let (_, out, _) = storm_in(repo(), &[], &["synth", "--help"]);
    assert!(
        !out.contains("--python-venv") && !out.contains("--device"),
        "{out}"
    );
}

#[test]
fn metaworld_experts_run_without_warnings() {
    let (ok, _, err) = storm_in(
        repo(),
        &[("STORM_PROGRESS_INTERVAL", Some("0"))],
        &[
            "rollout",
            "--env",
            "metaworld",
            "--task",
            "pick-place-v3",
            "--policy",
            "expert",
            "--episodes",
            "1",
            "--size",
            "32",
            "--horizon",
            "40",
        ],
    );
    assert!(ok, "{err}");
    assert!(
        !err.contains("Warning") && !err.contains("may be too high"),
        "{err}"
    );
    // Not a terminal: the rollout's progress still shows.
    assert!(err.contains("1/1"), "{err}");
}
