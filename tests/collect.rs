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

/// `collect --masks` on a real drawer-open episode: the masks line up with the frames (the arm's
/// pixels are the Sawyer's red), follow the arm as it moves, carry their entity table, and
/// `discover --dataset episodes` scores them, conditioned on the instruction's nouns.
#[test]
fn instance_masks_are_recorded_and_scored_by_discover() {
    let out = tmp("masks");
    let o = storm()
        .args([
            "collect",
            "--tasks",
            "drawer-open-v3",
            "--episodes",
            "1",
            "--size",
            "112",
        ])
        .arg("--masks")
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    ok(&o);
    let store = EpisodeStore::open(&out).unwrap();
    assert!(store.info.masks.is_some());
    assert!(store
        .info
        .features
        .contains_key("observation.masks.corner4"));
    let path = store.path(0).unwrap();
    let ents = storm::data::episodes::read_mask_entities(&path)
        .unwrap()
        .unwrap();
    let id = |name: &str| {
        ents.iter()
            .find(|e| e.name == name)
            .unwrap_or_else(|| panic!("no entity `{name}` in {ents:?}"))
            .id
    };
    let (arm, drawer, table) = (id("robot arm"), id("drawer"), id("table"));
    assert!(ents[0].bodies.iter().any(|b| b == "rightclaw"));
    let ep = store.load(0).unwrap();
    let masks = ep.masks("corner4").unwrap();
    let (t, h, w) = masks.dims3().unwrap();
    assert_eq!((h, w), (112, 112));
    let ids: Vec<u8> = masks.flatten_all().unwrap().to_vec1().unwrap();
    let rgb: Vec<u8> = ep
        .images("corner4")
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let n = h * w;
    for f in [0, t - 1] {
        let frame = &ids[f * n..(f + 1) * n];
        for e in [arm, drawer, table] {
            assert!(frame.contains(&e), "frame {f}: entity {e} not visible");
        }
        // The Sawyer is red: where the mask says "robot arm", red dominates green.
        let (mut r, mut g, mut c) = (0f64, 0f64, 0f64);
        for (p, &v) in frame.iter().enumerate() {
            if v == arm {
                r += rgb[(f * n + p) * 3] as f64;
                g += rgb[(f * n + p) * 3 + 1] as f64;
                c += 1.0;
            }
        }
        assert!(
            r / c > g / c + 40.0,
            "frame {f}: arm pixels R {} G {}",
            r / c,
            g / c
        );
    }
    let arm_px =
        |f: usize| -> Vec<bool> { ids[f * n..(f + 1) * n].iter().map(|&v| v == arm).collect() };
    let moved = arm_px(0)
        .iter()
        .zip(arm_px(t - 1))
        .filter(|(a, b)| **a != *b)
        .count();
    assert!(
        moved > 50,
        "the arm's mask did not follow the arm ({moved} pixels changed)"
    );

    // A dataset with masks is not extended without them.
    let o = storm()
        .args([
            "collect",
            "--tasks",
            "drawer-open-v3",
            "--episodes",
            "2",
            "--size",
            "112",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("different features"));

    // An untrained module (0 steps) is enough to check the scoring path end to end.
    let synth = out.join("synth");
    let run = out.join("run");
    let s = |p: &Path| p.display().to_string();
    let (good, _, err) = common::storm(&[
        "synth",
        "--out",
        &s(&synth),
        "--images",
        "60",
        "--size",
        "128",
    ]);
    assert!(good, "{err}");
    let o = storm()
        .args([
            "pretrain",
            "--config",
            "configs/pretrain-cpu.toml",
            "--quiet",
            "--steps",
            "0",
        ])
        .args(["--data", &s(&synth), "--out", &s(&run)])
        .env("STORM_CACHE", out.join("cache"))
        .output()
        .unwrap();
    ok(&o);
    let report = out.join("disc.json");
    let (good, stdout, err) = common::storm(&[
        "discover",
        "--checkpoint",
        &s(&run),
        "--dataset",
        "episodes",
        "--root",
        &s(&out),
        "--out",
        &s(&report),
        "--frame-stride",
        "20",
        "--overlays",
        "1",
    ]);
    assert!(good, "{err}");
    assert!(stdout.contains("\"robot arm\" binding hits"), "{stdout}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let frames = t.div_ceil(20);
    assert_eq!(j["counts"]["images"], frames);
    assert_eq!(j["robot_arm_conditioned"], frames);
    assert_eq!(
        j["episodes"]["nouns"]["drawer-open-v3"],
        serde_json::json!(["drawer", "robot arm"])
    );
    for key in [
        "fg_ari",
        "mbo_instance",
        "binding_hits",
        "robot_arm_binding_hits",
    ] {
        let v = j[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} missing: {j}"));
        assert!((0.0..=1.0).contains(&v), "{key} = {v}");
    }

    // The k-means baseline on the same frames and features: scored, never bound.
    let km = out.join("kmeans.json");
    let (good, stdout, err) = common::storm(&[
        "discover",
        "--checkpoint",
        &s(&run),
        "--dataset",
        "episodes",
        "--root",
        &s(&out),
        "--out",
        &s(&km),
        "--frame-stride",
        "20",
        "--overlays",
        "0",
        "--method",
        "kmeans",
    ]);
    assert!(good, "{err}");
    assert!(stdout.contains("k-means, K = "), "{stdout}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&km).unwrap()).unwrap();
    assert_eq!(j["counts"]["images"], frames);
    assert!(j["binding_hits"].is_null() && j["robot_arm_binding_hits"].is_null());
    assert_eq!(j["discovery"]["method"]["kmeans"]["init"], "k-means++");
    for key in ["fg_ari", "mbo_instance"] {
        let v = j[key].as_f64().unwrap_or_else(|| panic!("{key}: {j}"));
        assert!((0.0..=1.0).contains(&v), "{key} = {v}");
    }

    // `rollout --out --masks` records them too.
    let ro = out.join("rollout");
    let (good, _, err) = common::storm(&[
        "rollout",
        "--task",
        "reach-v3",
        "--episodes",
        "1",
        "--policy",
        "expert",
        "--size",
        "64",
        "--out",
        &s(&ro),
        "--masks",
    ]);
    assert!(good, "{err}");
    let rs = EpisodeStore::open(&ro).unwrap();
    let rep = rs.load(0).unwrap();
    assert_eq!(rep.masks("corner4").unwrap().dims()[1..], [64, 64]);
    assert_eq!(
        rep.masks("corner4").unwrap().dims()[0],
        rep.images("corner4").unwrap().dims()[0]
    );

    // Episodes without masks: one clear error.
    let plain = tmp("no-masks");
    ok(&collect(&plain, &["--episodes", "1"]));
    let (good, _, err) = common::storm(&[
        "discover",
        "--checkpoint",
        &s(&run),
        "--dataset",
        "episodes",
        "--root",
        &s(&plain),
        "--out",
        &s(&out.join("x.json")),
    ]);
    assert!(!good);
    assert!(err.contains("without instance masks"), "{err}");
    let _ = std::fs::remove_dir_all(&out);
    let _ = std::fs::remove_dir_all(&plain);
}
