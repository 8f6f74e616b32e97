//! LeRobot v3 datasets against lerobot itself.
//!
//! - `tests/fixtures/lerobot-{av1,h264}`: written by lerobot 0.4.4's `LeRobotDataset.create` /
//!   `add_frame` / `save_episode` / `finalize` (scripts/lerobot-fixtures.py), with what lerobot's
//!   `ds[i]` returned for every frame (`expected.safetensors`, pyav backend). storm's reader must
//!   return the same frames, actions, states and tasks.
//! - storm's export is read back by storm, and, where lerobot's venv exists
//!   (scripts/setup-lerobot.sh, `./.venv-lerobot` or `$STORM_LEROBOT_VENV`), loaded by lerobot's
//!   own `LeRobotDataset`; `STORM_REQUIRE_LEROBOT=1` makes a missing venv a failure.
//! - refusals: each one line naming the file.
//!
//! Video needs an FFmpeg binary (`data::lerobot::Ffmpeg::locate`): the simulators' venv
//! (scripts/setup-python.sh) ships one.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use common::{storm, tmp_dir};
use storm::data::episodes::{
    DatasetInfo, EpisodeBuffer, EpisodeMeta, EpisodeStore, EpisodeWriter, Frame, Image,
};
use storm::data::lerobot::{self, Codec, ExportOptions, Ffmpeg, LerobotDataset, LerobotEpisode};

/// A lerobot-written dataset: the committed fixture, or one just made by
/// scripts/check-lerobot.sh (`$STORM_LEROBOT_FIXTURES`).
fn fixture(name: &str) -> PathBuf {
    match std::env::var_os("STORM_LEROBOT_FIXTURES") {
        Some(d) => PathBuf::from(d).join(name),
        None => common::fixture(name),
    }
}

fn ffmpeg() -> Ffmpeg {
    Ffmpeg::locate(None).expect("an ffmpeg binary (run scripts/setup-python.sh)")
}

/// What lerobot's `ds[i]` returned, for every frame in order.
struct Expected {
    tensors: HashMap<String, Tensor>,
    task: Vec<String>,
}

fn expected(path: &Path) -> Expected {
    let bytes = std::fs::read(path).unwrap();
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let task = serde_json::from_str(&header.metadata().as_ref().unwrap()["task"]).unwrap();
    Expected { tensors, task }
}

fn read_all(root: &Path) -> Vec<LerobotEpisode> {
    let ds = LerobotDataset::open(root).unwrap();
    let ff = ffmpeg();
    let mut data = None;
    (0..ds.episodes.len())
        .map(|i| ds.episode(i, Some(&ff), &mut data).unwrap())
        .collect()
}

fn flat<T: candle_core::WithDType>(t: &Tensor) -> Vec<T> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// storm's episodes, concatenated, against lerobot's items; returns the largest pixel difference
/// of each camera.
fn compare(eps: &[LerobotEpisode], want: &Expected) -> HashMap<String, u8> {
    let cat_f32 =
        |f: &dyn Fn(&LerobotEpisode) -> Vec<f32>| eps.iter().flat_map(f).collect::<Vec<f32>>();
    let cat_i64 =
        |f: &dyn Fn(&LerobotEpisode) -> Vec<i64>| eps.iter().flat_map(f).collect::<Vec<i64>>();
    // Exact: lerobot's float32 values, bit for bit.
    assert_eq!(
        cat_f32(&|e| e.action.clone()),
        flat::<f32>(&want.tensors["action"])
    );
    assert_eq!(
        cat_f32(&|e| e.state.clone()),
        flat::<f32>(&want.tensors["observation.state"])
    );
    assert_eq!(
        cat_f32(&|e| e.timestamp.clone()),
        flat::<f32>(&want.tensors["timestamp"])
    );
    assert_eq!(
        cat_i64(&|e| e.frame_index.clone()),
        flat::<i64>(&want.tensors["frame_index"])
    );
    assert_eq!(
        cat_i64(&|e| e.task_index.clone()),
        flat::<i64>(&want.tensors["task_index"])
    );
    assert_eq!(
        cat_i64(&|e| vec![e.episode_index; e.len()]),
        flat::<i64>(&want.tensors["episode_index"])
    );
    let tasks: Vec<String> = eps.iter().flat_map(|e| e.task.clone()).collect();
    assert_eq!(tasks, want.task);
    let mut diffs = HashMap::new();
    for (c, cam) in eps[0].cameras.iter().enumerate() {
        let got: Vec<u8> = eps.iter().flat_map(|e| e.cameras[c].rgb.clone()).collect();
        let exp: Vec<u8> = flat(&want.tensors[&cam.key]);
        assert_eq!(got.len(), exp.len(), "{}", cam.key);
        let max = got
            .iter()
            .zip(&exp)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        diffs.insert(cam.key.clone(), max);
    }
    diffs
}

#[test]
fn lerobot_written_datasets_read_as_lerobot_returns_them() {
    for name in ["lerobot-av1", "lerobot-h264"] {
        let root = fixture(name);
        let eps = read_all(&root);
        assert_eq!(eps.iter().map(|e| e.len()).collect::<Vec<_>>(), [6, 8, 5]);
        let diffs = compare(&eps, &expected(&root.join("expected.safetensors")));
        // PNG image features decode exactly; video frames are the same decoder's output
        // (FFmpeg's libdav1d / h264, picked by the same timestamps) converted to RGB by the same
        // swscale bilinear path as PyAV's `to_rgb()`.
        for (key, d) in &diffs {
            println!("{name} {key}: largest pixel difference {d}");
            assert_eq!(
                *d, 0,
                "{name} {key}: frames differ from lerobot's by up to {d}"
            );
        }
        let ds = LerobotDataset::open(&root).unwrap();
        assert_eq!(ds.tasks, ["push the block to the left", "open the drawer"]);
    }
}

#[test]
fn import_and_open_store_give_the_episode_store_what_lerobot_holds() {
    let root = fixture("lerobot-av1");
    let eps = read_all(&root);
    let dir = tmp_dir("lerobot-import");
    let report = lerobot::import(&root, &dir.join("out"), Some(&ffmpeg())).unwrap();
    assert_eq!((report.episodes, report.frames), (3, 19));
    assert_eq!(report.cameras, ["front", "wrist"]);
    let check = |store: &EpisodeStore| {
        assert_eq!(store.info.cameras, ["front", "wrist"]);
        assert_eq!(store.info.fps, 10.0);
        // Index order is by task then slot; match episodes by their LeRobot index (the seed).
        for i in 0..store.len() {
            let ep = store.load(i).unwrap();
            let src = &eps[ep.meta.seed as usize];
            assert_eq!(ep.meta.instruction, src.task[0]);
            assert_eq!(flat::<f32>(ep.actions().unwrap()), src.action);
            assert_eq!(flat::<f32>(ep.proprio().unwrap()), src.state);
            assert_eq!(flat::<u8>(ep.images("front").unwrap()), src.cameras[0].rgb);
            assert_eq!(flat::<u8>(ep.images("wrist").unwrap()), src.cameras[1].rgb);
            assert_eq!(ep.images("front").unwrap().dims(), &[src.len(), 64, 64, 3]);
        }
    };
    check(&EpisodeStore::open(&dir.join("out")).unwrap());
    // The loaders' entry point: converted once into the cache, then reused as it is.
    let cache = dir.join("cache");
    let store = lerobot::open_store(&root, &cache).unwrap();
    check(&store);
    let folders: Vec<_> = std::fs::read_dir(cache.join("lerobot"))
        .unwrap()
        .flatten()
        .collect();
    assert_eq!(folders.len(), 1, "one converted copy, no temporaries");
    let stamp = |p: &Path| {
        std::fs::metadata(p.join("key.json"))
            .unwrap()
            .modified()
            .unwrap()
    };
    let before = stamp(&folders[0].path());
    check(&lerobot::open_store(&root, &cache).unwrap());
    assert_eq!(
        stamp(&folders[0].path()),
        before,
        "an unchanged dataset is not converted again"
    );
    // A storm folder passes through unchanged.
    assert_eq!(
        lerobot::open_store(&dir.join("out"), &cache).unwrap().len(),
        3
    );
    // A hub id is looked up in the Hugging Face cache layout.
    let hub = dir.join("hub");
    let snap = hub.join("datasets--storm--fixture/snapshots/abc");
    copy_dir(&root, &snap);
    std::fs::create_dir_all(hub.join("datasets--storm--fixture/refs")).unwrap();
    std::fs::write(hub.join("datasets--storm--fixture/refs/main"), "abc").unwrap();
    let found =
        storm::util::hub::snapshot_in("storm/fixture", "datasets", std::slice::from_ref(&hub))
            .unwrap();
    assert_eq!(found, snap);
    std::fs::remove_dir_all(&dir).unwrap();
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

/// A storm episode dataset of two tasks, three episodes, 48x64 frames drawn smoothly (a codec's
/// kind of content), 4-d state, 7-d environment state, 3-d actions.
fn storm_dataset(root: &Path) -> Vec<(Vec<u8>, Vec<f32>, Vec<f32>)> {
    let (h, w) = (48, 64);
    let info = DatasetInfo::new(
        "test",
        20.0,
        serde_json::json!({}),
        "none",
        &["cam".into()],
        (h, w),
        4,
        7,
        0,
        3,
    );
    let writer = EpisodeWriter::create_or_open(root, info).unwrap();
    let mut out = Vec::new();
    for (e, (task, len)) in [("reach", 9), ("push", 12), ("reach", 7)]
        .into_iter()
        .enumerate()
    {
        let mut b = EpisodeBuffer::new();
        let (mut frames, mut acts, mut props) = (Vec::new(), Vec::new(), Vec::new());
        for t in 0..len {
            let rgb: Vec<u8> = (0..h * w * 3)
                .map(|i| {
                    let (y, x, c) = (i / 3 / w, i / 3 % w, i % 3);
                    // At most 126 + 47 + 22 + 40 + 20 = 255: no wrap-around edges.
                    (x * 2 + y + t * 2 + c * 20 + e * 10) as u8
                })
                .collect();
            let proprio: Vec<f32> = (0..4)
                .map(|k| (t * 4 + k) as f32 * 0.173 - e as f32)
                .collect();
            let action: Vec<f32> = (0..3).map(|k| ((t + k) as f32).sin() * 0.37).collect();
            let frame = Frame {
                images: vec![Image {
                    camera: "cam".into(),
                    height: h,
                    width: w,
                    rgb: rgb.clone(),
                }],
                proprio: proprio.clone(),
                state: (0..7).map(|k| k as f64 * 1e-3 + t as f64).collect(),
                sim_state: vec![],
            };
            b.push(&frame, &action, 0.1 * t as f32, t + 1 == len)
                .unwrap();
            frames.extend(rgb);
            acts.extend(action);
            props.extend(proprio);
        }
        let meta = EpisodeMeta {
            task: task.into(),
            instruction: format!("{task} the target"),
            slot: e,
            seed: e as u64,
            failed_seeds: vec![],
            shift: "none".into(),
            shift_params: serde_json::json!({}),
            length: 0,
            success_step: None,
            policy: "test".into(),
        };
        writer.write(&b, meta).unwrap();
        out.push((frames, acts, props));
    }
    writer.write_index().unwrap();
    out
}

fn lerobot_venv() -> Option<PathBuf> {
    let v = std::env::var_os("STORM_LEROBOT_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv-lerobot"));
    if v.join("bin/python").is_file() {
        return Some(v);
    }
    assert!(
        std::env::var_os("STORM_REQUIRE_LEROBOT").is_none(),
        "STORM_REQUIRE_LEROBOT is set but {} has no lerobot venv (scripts/setup-lerobot.sh)",
        v.display()
    );
    eprintln!(
        "no lerobot venv at {} (scripts/setup-lerobot.sh): lerobot's own loading of storm's export is not checked here",
        v.display()
    );
    None
}

/// lerobot's `LeRobotDataset(repo_id, root)` over `root`, every item dumped next to it.
fn lerobot_load(venv: &Path, root: &Path) -> Expected {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/lerobot-fixtures.py");
    let out = std::process::Command::new(venv.join("bin/python"))
        .arg(&script)
        .arg("--expected")
        .arg(root)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "lerobot could not load {}: {}",
        root.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    expected(&root.join("expected.safetensors"))
}

#[test]
fn storm_export_is_what_lerobot_loads() {
    let dir = tmp_dir("lerobot-export");
    let src = storm_dataset(&dir.join("storm"));
    let store = EpisodeStore::open(&dir.join("storm")).unwrap();
    // Episodes go out in the store's order (task, then slot): push, reach, reach.
    let order: Vec<usize> = store.entries.iter().map(|e| e.meta.slot).collect();
    let venv = lerobot_venv();
    for (name, opts) in [
        (
            "av1",
            ExportOptions {
                codec: Codec::Av1,
                lossless: false,
            },
        ),
        (
            "h264",
            ExportOptions {
                codec: Codec::H264,
                lossless: false,
            },
        ),
        (
            "png",
            ExportOptions {
                codec: Codec::Av1,
                lossless: true,
            },
        ),
    ] {
        let out = dir.join(format!("lerobot-{name}"));
        let r = lerobot::export(&dir.join("storm"), &out, &opts, Some(&ffmpeg())).unwrap();
        assert_eq!((r.episodes, r.frames, r.tasks), (3, 28, 2));
        let eps = read_all(&out);
        let mut worst = 0u8;
        let mut total_diff = 0u64;
        let mut pixels = 0u64;
        for (ep, &slot) in eps.iter().zip(&order) {
            let (frames, acts, props) = &src[slot];
            assert_eq!(&ep.action, acts, "{name}: actions exact");
            assert_eq!(&ep.state, props, "{name}: states exact");
            assert_eq!(ep.environment_state_dim, 7);
            for (a, b) in ep.cameras[0].rgb.iter().zip(frames) {
                worst = worst.max(a.abs_diff(*b));
                total_diff += a.abs_diff(*b) as u64;
                pixels += 1;
            }
        }
        let mean = total_diff as f64 / pixels as f64;
        println!("{name}: frames within {worst} (mean abs difference {mean:.2}) of storm's");
        if opts.lossless {
            assert_eq!(worst, 0, "{name}: PNG frames are exact");
        } else {
            // crf 30 on smooth 48x64 content (measured: AV1 within 4, mean 0.54; H.264 within
            // 10, mean 2.29).
            assert!(
                mean < 3.0 && worst <= 16,
                "{name}: within {worst}, mean {mean}"
            );
        }
        if let Some(v) = &venv {
            let want = lerobot_load(v, &out);
            let diffs = compare(&eps, &want);
            for (key, d) in diffs {
                assert_eq!(
                    d, 0,
                    "{name} {key}: lerobot decodes storm's video as storm does"
                );
            }
        }
        // A rerun replaces the dataset in place.
        lerobot::export(&dir.join("storm"), &out, &opts, Some(&ffmpeg())).unwrap();
    }
    // Never over a folder that is not a LeRobot dataset.
    let e = lerobot::export(
        &dir.join("storm"),
        &dir.join("storm"),
        &ExportOptions::default(),
        None,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("not a LeRobot dataset"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn edit_info(root: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = root.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

fn refusal(root: &Path) -> String {
    let ff = ffmpeg();
    let r = LerobotDataset::open(root).and_then(|ds| {
        let mut data = None;
        for i in 0..ds.episodes.len() {
            ds.episode(i, Some(&ff), &mut data)?;
        }
        Ok(())
    });
    let e = r.expect_err("should be refused").to_string();
    assert!(!e.contains('\n'), "one line: {e}");
    e
}

#[test]
fn bad_datasets_are_refused_in_one_line_naming_the_file() {
    let dir = tmp_dir("lerobot-refusals");
    let fresh = |name: &str| {
        let d = dir.join(name);
        copy_dir(&fixture("lerobot-av1"), &d);
        d
    };
    let info = |d: &Path| d.join("meta/info.json").display().to_string();

    let d = fresh("version");
    edit_info(&d, |v| v["codebase_version"] = "v2.1".into());
    let e = refusal(&d);
    assert!(
        e.contains(&info(&d)) && e.contains("v2.1") && e.contains("v3.0"),
        "{e}"
    );

    let d = fresh("missing");
    edit_info(&d, |v| {
        v.as_object_mut().unwrap().remove("fps");
    });
    let e = refusal(&d);
    assert!(e.contains(&info(&d)) && e.contains("`fps`"), "{e}");

    let d = fresh("shape");
    edit_info(&d, |v| {
        v["features"]["action"]["shape"] = serde_json::json!([5])
    });
    let e = refusal(&d);
    let data = d
        .join("data/chunk-000/file-000.parquet")
        .display()
        .to_string();
    assert!(
        e.contains(&data) && e.contains("`action`") && e.contains("[5]"),
        "{e}"
    );

    // A video cut after 10 of its 19 frames: the last episode has no frames left.
    let d = fresh("short");
    let video = d.join("videos/observation.images.front/chunk-000/file-000.mp4");
    let cut = d.join("cut.mp4");
    let st = std::process::Command::new(&ffmpeg().path)
        .args(["-loglevel", "error", "-i"])
        .arg(&video)
        .args(["-frames:v", "10", "-c", "copy"])
        .arg(&cut)
        .status()
        .unwrap();
    assert!(st.success());
    std::fs::rename(&cut, &video).unwrap();
    let e = refusal(&d);
    assert!(
        e.contains(&video.display().to_string()) && e.contains("shorter than episode 1"),
        "{e}"
    );
    // Nothing was converted into the cache from a refused dataset.
    let d = fresh("cache-version");
    edit_info(&d, |v| v["codebase_version"] = "v2.1".into());
    let cache = dir.join("cache");
    let e = lerobot::open_store(&d, &cache).err().unwrap().to_string();
    assert!(e.contains("v2.1"), "{e}");
    assert!(!cache.join("lerobot").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn cli_imports_and_exports() {
    let dir = tmp_dir("lerobot-cli");
    let out = dir.join("episodes");
    let fx = fixture("lerobot-h264");
    let (ok, stdout, stderr) = storm(&[
        "data",
        "import",
        "--lerobot",
        fx.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    assert!(
        stdout.contains("imported 3 episodes (19 frames, cameras front)"),
        "{stdout}"
    );
    let back = dir.join("lerobot");
    let (ok, stdout, stderr) = storm(&[
        "data",
        "export",
        "--lerobot",
        back.to_str().unwrap(),
        "--from",
        out.to_str().unwrap(),
        "--codec",
        "h264",
    ]);
    assert!(ok, "{stderr}");
    assert!(
        stdout.contains("exported 3 episodes (19 frames, 2 tasks)"),
        "{stdout}"
    );
    let (ok, _, stderr) = storm(&["data", "import", "--out", out.to_str().unwrap()]);
    assert!(
        !ok && stderr.contains("--hdf5") && stderr.contains("--lerobot"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `storm collect --format lerobot`: MetaWorld's scripted expert (the simulators' venv,
/// scripts/setup-python.sh) straight into a LeRobot dataset, equal to the storm episodes it was
/// exported from.
#[test]
fn collect_writes_a_lerobot_dataset() {
    let dir = tmp_dir("lerobot-collect");
    let out = dir.join("reach");
    let (ok, _, stderr) = storm(&[
        "collect",
        "--tasks",
        "reach-v3",
        "--size",
        "64",
        "--episodes",
        "1",
        "--out",
        out.to_str().unwrap(),
        "--format",
        "lerobot",
    ]);
    assert!(ok, "{stderr}");
    let store = EpisodeStore::open(&dir.join("reach.storm-episodes")).unwrap();
    let ep = store.load(0).unwrap();
    let eps = read_all(&out);
    assert_eq!(eps.len(), 1);
    assert_eq!(eps[0].action, flat::<f32>(ep.actions().unwrap()));
    assert_eq!(eps[0].state, flat::<f32>(ep.proprio().unwrap()));
    assert_eq!(eps[0].task[0], ep.meta.instruction);
    assert_eq!(eps[0].cameras[0].key, "observation.images.corner4");
    assert_eq!(
        eps[0].cameras[0].rgb.len(),
        flat::<u8>(ep.images("corner4").unwrap()).len()
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
