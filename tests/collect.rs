//! `storm collect` end to end through the binary, against the real MetaWorld: demonstrations
//! written and read back, resume, several workers, and no half-written episode after a crash.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use storm::data::episodes::{summarize, EpisodeStore};

fn storm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_storm"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("storm-collect-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn collect(out: &Path, extra: &[&str]) -> Output {
    let mut c = storm();
    c.args(["collect", "--tasks", "reach-v3", "--size", "64", "--out"])
        .arg(out)
        .args(extra);
    c.output().expect("run storm")
}

fn ok(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "storm failed: {err}");
    err
}

fn episode_files(root: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(root.join("data/reach-v3"))
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.path()).collect())
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn two_demos_are_written_read_back_and_resumed() {
    let out = tmp("two");
    ok(&collect(&out, &["--episodes", "2"]));
    let store = EpisodeStore::open(&out).unwrap();
    assert_eq!(store.len(), 2);
    assert_eq!(store.info.env, "metaworld");
    assert_eq!(store.info.render["preset"], "fast");
    for i in 0..2 {
        let ep = store.load(i).unwrap();
        let t = ep.meta.length;
        assert_eq!(ep.meta.task, "reach-v3");
        assert_eq!(ep.meta.slot, i);
        assert_eq!(ep.meta.instruction, "reach the goal with the gripper");
        assert_eq!(ep.meta.policy, "metaworld.policies.SawyerReachV3Policy");
        assert_eq!(ep.images("corner4").unwrap().dims(), &[t, 64, 64, 3]);
        assert_eq!(ep.actions().unwrap().dims(), &[t, 4]);
        assert_eq!(ep.proprio().unwrap().dims(), &[t, 4]);
        assert_eq!(
            ep.tensor("observation.environment_state").unwrap().dims(),
            &[t, 39]
        );
        // Only successful runs are kept, and they stop at the first success.
        let succ: Vec<u8> = ep.tensor("next.success").unwrap().to_vec1().unwrap();
        assert_eq!(succ.iter().position(|&s| s == 1), Some(t - 1));
        assert_eq!(ep.meta.success_step, Some(t - 1));
        // Proprioception is obs[0:4] of the stored state.
        let p: Vec<Vec<f32>> = ep.proprio().unwrap().to_vec2().unwrap();
        let s: Vec<Vec<f64>> = ep
            .tensor("observation.environment_state")
            .unwrap()
            .to_vec2()
            .unwrap();
        assert_eq!(
            p[0],
            s[0][..4].iter().map(|&x| x as f32).collect::<Vec<_>>()
        );
    }
    let (a, b) = (store.load(0).unwrap(), store.load(1).unwrap());
    assert_ne!(a.meta.seed, b.meta.seed);
    let summary = summarize(&out).unwrap();
    assert!(summary.contains("| reach-v3 | 2 |"), "{summary}");

    // Resume: nothing to redo, files untouched; asking for more adds only the new slot.
    let before: Vec<_> = episode_files(&out)
        .iter()
        .map(|p| std::fs::metadata(p).unwrap().modified().unwrap())
        .collect();
    let err = ok(&collect(&out, &["--episodes", "2"]));
    assert!(err.contains("resuming: 2 of 2"), "{err}");
    let after: Vec<_> = episode_files(&out)
        .iter()
        .map(|p| std::fs::metadata(p).unwrap().modified().unwrap())
        .collect();
    assert_eq!(before, after);
    // A dataset never mixes render settings.
    let mixed = collect(&out, &["--episodes", "2", "--render", "default"]);
    assert!(!mixed.status.success());
    assert!(String::from_utf8_lossy(&mixed.stderr).contains("render config"));
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn workers_split_the_slots() {
    let out = tmp("workers");
    ok(&collect(
        &out,
        &[
            "--episodes",
            "3",
            "--workers",
            "2",
            "--shift",
            "distractors:easy",
        ],
    ));
    let store = EpisodeStore::open(&out).unwrap();
    assert_eq!(store.len(), 3);
    assert_eq!(store.info.shift, "distractors:easy");
    let slots: Vec<usize> = store.entries.iter().map(|e| e.meta.slot).collect();
    assert_eq!(slots, [0, 1, 2]);
    assert!(store
        .entries
        .iter()
        .all(|e| e.meta.shift_params["objects"].as_array().map(Vec::len) == Some(1)));
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn a_killed_collection_leaves_only_whole_episodes_and_resumes() {
    let out = tmp("killed");
    let mut child = storm()
        .args([
            "collect",
            "--tasks",
            "reach-v3",
            "--size",
            "64",
            "--episodes",
            "4",
            "--out",
        ])
        .arg(&out)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while episode_files(&out)
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .count()
        < 1
    {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no episode after 2 minutes"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL: no destructor or cleanup runs
    child.wait().unwrap();
    // Whatever was on disk at the kill is either a complete episode or a hidden temporary.
    let store = EpisodeStore::open(&out).unwrap();
    assert!((1..4).contains(&store.len()), "{} episodes", store.len());
    for i in 0..store.len() {
        store.load(i).unwrap();
    }
    ok(&collect(&out, &["--episodes", "4"]));
    let store = EpisodeStore::open(&out).unwrap();
    assert_eq!(store.len(), 4);
    let leftovers: Vec<_> = episode_files(&out)
        .into_iter()
        .filter(|p| p.to_string_lossy().contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn bad_requests_fail_before_touching_the_output() {
    let out = tmp("bad");
    let o = storm()
        .args(["collect", "--tasks", "reach-v3,nope-v3", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("unknown MetaWorld task `nope-v3`") && err.contains("reach-v3"),
        "{err}"
    );
    assert!(!out.exists());
    let o = storm()
        .args(["collect", "--env", "libero", "--tasks", "0", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("LIBERO has none"));
    assert!(!out.exists());

    let o = storm()
        .args([
            "--python-venv",
            "/nonexistent/venv",
            "nouns",
            "open the drawer",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("/nonexistent/venv") && err.contains("setup-python.sh"),
        "{err}"
    );

    let o = storm()
        .args([
            "collect",
            "--tasks",
            "reach-v3",
            "--shift",
            "lighting:purple",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("lighting:dark|bright|coloured|side"));
}

#[test]
fn nouns_and_doctor_commands() {
    let o = storm()
        .args(["nouns", "push the mug under the coffee machine"])
        .output()
        .unwrap();
    ok(&o);
    assert_eq!(
        String::from_utf8_lossy(&o.stdout),
        "mug\ncoffee machine\nrobot arm\n"
    );
    let o = storm().arg("doctor").output().unwrap();
    ok(&o);
    let text = String::from_utf8_lossy(&o.stdout);
    for want in [
        "metaworld   3.1.1",
        "mujoco      3.3.0",
        "spacy model en_core_web_sm",
        "render      ok",
        "id scene    identical to MetaWorld's own model (max |diff| 0)",
    ] {
        assert!(text.contains(want), "{want} not in\n{text}");
    }
}

#[test]
fn rollout_counts_expert_successes_and_logs_every_episode() {
    let dir = tmp("rollout");
    let log = dir.join("r.jsonl");
    let o = storm()
        .args([
            "rollout",
            "--task",
            "reach-v3",
            "--episodes",
            "2",
            "--policy",
            "expert",
            "--size",
            "32",
            "--log",
        ])
        .arg(&log)
        .output()
        .unwrap();
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("2/2 episodes succeeded"));
    let lines = common::read_jsonl(&log);
    assert_eq!(lines.len(), 3);
    assert!(lines[..2].iter().all(|l| l["success"] == true));
    assert_eq!(lines[2]["success_rate"], 1.0);
    // The arm held still never reaches: the same protocol counts failures.
    let out = dir.join("zero");
    let o = storm()
        .args([
            "rollout",
            "--task",
            "reach-v3",
            "--episodes",
            "2",
            "--policy",
            "zero",
            "--horizon",
            "5",
            "--size",
            "32",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("0/2 episodes succeeded"));
    let store = EpisodeStore::open(&out).unwrap();
    assert_eq!(store.len(), 2);
    assert_eq!(store.load(1).unwrap().actions().unwrap().dims(), &[5, 4]);
    let _ = std::fs::remove_dir_all(&dir);
}
