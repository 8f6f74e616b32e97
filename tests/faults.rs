//! Issue 21, faults a user meets: every bad input gets one line naming the file and the field,
//! exit code 1, no panic, no backtrace (unless --verbose), nothing half-written left behind;
//! damaged files storm wrote are named (or passed over, where there is an earlier good copy);
//! a full disk leaves the previous state intact. One test per row of docs/reliability.md.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use common::{fixture, tmp_dir};

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// Run the real binary with RUST_BACKTRACE=1 (a user's shell often has it; candle then attaches
/// a backtrace to its errors); returns (exit code, stdout, stderr).
fn run(args: &[&str]) -> (i32, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_storm"))
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .output()
        .expect("storm runs");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `args` fails as every error must: exit code 1, exactly one `error: ` line on stderr holding
/// each of `names` (progress lines may come before it), no panic, no backtrace. Returns that line.
#[track_caller]
fn fails(args: &[&str], names: &[&str]) -> String {
    let (code, _, err) = run(args);
    assert_eq!(code, 1, "exit code {code}: {err}");
    for bad in ["panicked", "backtrace", "RUST_BACKTRACE", "caused by"] {
        assert!(!err.contains(bad), "`{bad}` in:\n{err}");
    }
    let errors: Vec<&str> = err.lines().filter(|l| l.starts_with("error")).collect();
    assert_eq!(errors.len(), 1, "not one error line:\n{err}");
    // Nothing after the error line: it is the last thing printed.
    assert_eq!(err.trim_end().lines().last(), Some(errors[0]), "{err}");
    let line = errors[0];
    assert!(line.starts_with("error: "), "{line}");
    // `--nocapture` lists every answer (docs/reliability.md quotes them).
    println!("answer: {line}");
    for n in names {
        assert!(line.contains(n), "`{n}` not named in: {line}");
    }
    line.to_string()
}

#[track_caller]
fn nothing_at(p: &Path) {
    assert!(!p.exists(), "{} was left behind", p.display());
}

/// A copy of the DINOv2 fixture whose weights `edit` changes (and whose config.json `config`
/// changes), in a fresh folder.
fn dinov2_copy(
    name: &str,
    edit: impl FnOnce(&mut HashMap<String, Tensor>),
    config: impl FnOnce(&mut serde_json::Value),
) -> PathBuf {
    let dir = tmp_dir(name).join("dinov2");
    std::fs::create_dir_all(&dir).unwrap();
    let mut w =
        candle_core::safetensors::load(fixture("dinov2-tiny/model.safetensors"), &Device::Cpu)
            .unwrap();
    edit(&mut w);
    candle_core::safetensors::save(&w, dir.join("model.safetensors")).unwrap();
    let mut cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture("dinov2-tiny/config.json")).unwrap())
            .unwrap();
    config(&mut cfg);
    std::fs::write(dir.join("config.json"), cfg.to_string()).unwrap();
    dir
}

/// `storm features` of the golden pixels with the model in `model`, to `out`.
fn features(model: &Path, kind: &str, out: &Path) -> Vec<String> {
    [
        "features",
        "--model",
        &s(model),
        "--kind",
        kind,
        "--input",
        &s(&fixture("dinov2-tiny/golden.safetensors")),
        "--key",
        "pixel_values_224x224",
        "--out",
        &s(out),
    ]
    .map(String::from)
    .to_vec()
}

fn args(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

// ---------------------------------------------------------------- checkpoints (backbones)

#[test]
fn checkpoint_config_disagreeing_with_weights_is_one_line_without_backtrace() {
    let model = dinov2_copy("f-hidden", |_| {}, |c| c["hidden_size"] = 48.into());
    let out = model.parent().unwrap().join("f.safetensors");
    let a = features(&model, "dinov2", &out);
    let line = fails(&args(&a), &["model.safetensors"]);
    assert!(line.contains("shape"), "{line}");
    nothing_at(&out);
    // --verbose is where the detail goes.
    let mut v = a.clone();
    v.push("--verbose".into());
    let (code, _, err) = run(&args(&v));
    assert_eq!(code, 1);
    assert!(err.lines().count() > 1, "{err}");
}

#[test]
fn checkpoint_missing_or_renamed_tensor_is_named() {
    let key = "embeddings.cls_token";
    let model = dinov2_copy(
        "f-missing",
        |w| {
            w.remove(key).unwrap();
        },
        |_| {},
    );
    let out = model.parent().unwrap().join("f.safetensors");
    fails(&args(&features(&model, "dinov2", &out)), &["cls_token"]);
    nothing_at(&out);
    let model = dinov2_copy(
        "f-renamed",
        |w| {
            let t = w.remove(key).unwrap();
            w.insert("embeddings.cls_tokens".into(), t);
        },
        |_| {},
    );
    fails(&args(&features(&model, "dinov2", &out)), &["cls_token"]);
}

#[test]
fn checkpoint_tensor_of_the_wrong_shape_is_named_with_both_shapes() {
    let key = "embeddings.position_embeddings";
    let model = dinov2_copy(
        "f-shape",
        |w| {
            let t = w[key].narrow(1, 0, 5).unwrap();
            w.insert(key.into(), t);
        },
        |_| {},
    );
    let out = model.parent().unwrap().join("f.safetensors");
    fails(
        &args(&features(&model, "dinov2", &out)),
        &["position_embeddings", "shape"],
    );
    nothing_at(&out);
}

#[test]
fn checkpoint_tensor_of_another_dtype_is_cast_as_torch_would() {
    // An f64 and an integer tensor where the model has f32: read and cast to the compute dtype,
    // as PyTorch's load_state_dict copies into each parameter's own dtype.
    let model = dinov2_copy(
        "f-dtype",
        |w| {
            let t = w["embeddings.cls_token"].to_dtype(DType::F64).unwrap();
            w.insert("embeddings.cls_token".into(), t);
            let t = w["embeddings.mask_token"].to_dtype(DType::I64).unwrap();
            w.insert("embeddings.mask_token".into(), t);
        },
        |_| {},
    );
    let out = model.parent().unwrap().join("f.safetensors");
    let (code, _, err) = run(&args(&features(&model, "dinov2", &out)));
    assert_eq!(code, 0, "{err}");
    let got = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
    let want = common::load("dinov2-tiny/golden.safetensors");
    common::assert_close(
        &got["last_hidden_state"],
        &want["last_hidden_state_224x224"],
        1e-4,
        "features with an f64 cls_token",
    );
}

#[test]
fn checkpoint_truncated_file_is_named() {
    let model = dinov2_copy("f-trunc", |_| {}, |_| {});
    let w = model.join("model.safetensors");
    let b = std::fs::read(&w).unwrap();
    std::fs::write(&w, &b[..b.len() / 2]).unwrap();
    let out = model.parent().unwrap().join("f.safetensors");
    fails(
        &args(&features(&model, "dinov2", &out)),
        &["model.safetensors"],
    );
    nothing_at(&out);
}

#[test]
fn checkpoint_of_another_model_type_is_named() {
    let dir = tmp_dir("f-type");
    let out = dir.join("f.safetensors");
    fails(
        &args(&features(&fixture("clip-tiny"), "dinov2", &out)),
        &["clip-tiny"],
    );
    nothing_at(&out);
}

// ---------------------------------------------------------------- configs

/// `configs/pretrain-cpu.toml` with `from` replaced by `to`, written to a fresh folder; returns
/// the folder and the config's path.
fn pretrain_config(name: &str, from: &str, to: &str) -> (PathBuf, PathBuf) {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/pretrain-cpu.toml"),
    )
    .unwrap();
    assert!(text.contains(from), "{from}");
    let dir = tmp_dir(name);
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, text.replacen(from, to, 1)).unwrap();
    (dir, cfg)
}

fn pretrain(dir: &Path, cfg: &Path) -> Vec<String> {
    [
        "pretrain",
        "--config",
        &s(cfg),
        "--data",
        &s(&fixture("coco-mini")),
        "--out",
        &s(&dir.join("run")),
    ]
    .map(String::from)
    .to_vec()
}

#[test]
fn config_unknown_key_is_named_with_its_line() {
    let (dir, cfg) = pretrain_config("c-unknown", "num_slots = 5", "num_slot = 5");
    let line = fails(
        &args(&pretrain(&dir, &cfg)),
        &["bad.toml", "num_slot", "line"],
    );
    assert!(
        line.contains("num_slots"),
        "the valid keys are listed: {line}"
    );
    nothing_at(&dir.join("run"));
}

#[test]
fn config_value_of_the_wrong_type_is_named() {
    let (dir, cfg) = pretrain_config("c-type", "num_slots = 5", "num_slots = \"five\"");
    fails(&args(&pretrain(&dir, &cfg)), &["bad.toml", "line"]);
    nothing_at(&dir.join("run"));
}

#[test]
fn config_out_of_range_values_are_named() {
    let (dir, cfg) = pretrain_config("c-zero", "num_slots = 5", "num_slots = 0");
    fails(&args(&pretrain(&dir, &cfg)), &["num_slots"]);
    nothing_at(&dir.join("run"));
    let (dir, cfg) = pretrain_config("c-lr", "lr = 1e-3", "lr = -1e-3");
    fails(&args(&pretrain(&dir, &cfg)), &["lr"]);
    nothing_at(&dir.join("run"));
}

// ---------------------------------------------------------------- datasets

/// A copy of the COCO fixture whose instances.json `edit` changes.
fn coco_copy(name: &str, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let dir = tmp_dir(name).join("coco");
    std::fs::create_dir_all(dir.join("images")).unwrap();
    for e in std::fs::read_dir(fixture("coco-mini/images")).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, dir.join("images").join(p.file_name().unwrap())).unwrap();
    }
    let mut ann: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture("coco-mini/instances.json")).unwrap())
            .unwrap();
    edit(&mut ann);
    std::fs::write(dir.join("instances.json"), ann.to_string()).unwrap();
    dir
}

fn inspect(format: &str, root: &Path, dump: &Path) -> Vec<String> {
    [
        "data",
        "inspect",
        "--format",
        format,
        "--root",
        &s(root),
        "--dump",
        &s(dump),
    ]
    .map(String::from)
    .to_vec()
}

#[test]
fn dataset_malformed_coco_json_is_named() {
    let root = coco_copy("d-json", |_| {});
    let text = std::fs::read_to_string(root.join("instances.json")).unwrap();
    std::fs::write(root.join("instances.json"), &text[..text.len() / 2]).unwrap();
    let dump = root.join("masks.safetensors");
    fails(&args(&inspect("coco", &root, &dump)), &["instances.json"]);
    nothing_at(&dump);
}

#[test]
fn dataset_image_that_does_not_decode_is_named() {
    let root = coco_copy("d-image", |_| {});
    let img = root.join("images/000000000000.png");
    std::fs::write(&img, b"\x89PNG\r\n\x1a\n not really").unwrap();
    let dump = root.join("masks.safetensors");
    fails(&args(&inspect("coco", &root, &dump)), &["000000000000.png"]);
    nothing_at(&dump);
}

#[test]
fn dataset_mask_of_the_wrong_size_is_named() {
    // An RLE mask whose size is not its image's.
    let root = coco_copy("d-mask", |ann| {
        let a = ann["annotations"]
            .as_array_mut()
            .unwrap()
            .iter_mut()
            .find(|a| a["segmentation"].is_object())
            .unwrap();
        a["segmentation"]["size"] = serde_json::json!([100, 100]);
    });
    let dump = root.join("masks.safetensors");
    fails(
        &args(&inspect("coco", &root, &dump)),
        &["instances.json", "annotation"],
    );
    nothing_at(&dump);
}

#[test]
fn dataset_truncated_tar_shard_is_named() {
    let dir = tmp_dir("d-tar");
    let tar = dir.join("shard-000000.tar");
    let b = std::fs::read(fixture("vgcoco-mini/shard-000000.tar")).unwrap();
    std::fs::write(&tar, &b[..b.len() / 2 + 100]).unwrap();
    let dump = dir.join("masks.safetensors");
    fails(
        &args(&inspect("vgcoco", &tar, &dump)),
        &["shard-000000.tar"],
    );
    nothing_at(&dump);
}

/// A one-episode dataset written by storm's own writer.
fn episode_dataset(root: &Path) -> PathBuf {
    use storm::data::episodes::*;
    let info = DatasetInfo::new(
        "test",
        80.0,
        serde_json::json!({}),
        "none",
        &["cam".into()],
        (4, 4),
        2,
        3,
        1,
        2,
    );
    let w = EpisodeWriter::create_or_open(root, info).unwrap();
    let mut b = EpisodeBuffer::new();
    for t in 0..5 {
        let frame = Frame {
            images: vec![Image {
                camera: "cam".into(),
                height: 4,
                width: 4,
                rgb: vec![t as u8 * 10; 48],
            }],
            proprio: vec![t as f32; 2],
            state: vec![0.0; 3],
            sim_state: vec![0.0; 1],
        };
        b.push(&frame, &[0.1, 0.2], 0.0, t == 4).unwrap();
    }
    let meta = EpisodeMeta {
        task: "t".into(),
        instruction: "do it".into(),
        slot: 0,
        seed: 0,
        failed_seeds: vec![],
        shift: "none".into(),
        shift_params: serde_json::json!({}),
        length: 0,
        success_step: None,
        policy: "test".into(),
    };
    let path = w.write(&b, meta).unwrap();
    w.write_index().unwrap();
    path
}

#[test]
fn dataset_truncated_or_corrupted_episode_is_named() {
    let root = tmp_dir("d-episode");
    let ep = episode_dataset(&root);
    let (code, out, err) = run(&[
        "data",
        "inspect",
        "--format",
        "episodes",
        "--root",
        &s(&root),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("episodes  1"), "{out}");
    let good = std::fs::read(&ep).unwrap();
    std::fs::write(&ep, &good[..good.len() - 7]).unwrap();
    let a = [
        "data",
        "inspect",
        "--format",
        "episodes",
        "--root",
        &s(&root),
    ];
    fails(&a, &["episode_000000.safetensors", "truncated"]);
    let mut flipped = good.clone();
    let n = flipped.len();
    flipped[n - 3] ^= 0x08;
    std::fs::write(&ep, &flipped).unwrap();
    fails(&a, &["episode_000000.safetensors", "corrupted", "tensor `"]);
}

// ---------------------------------------------------------------- CLI values

#[test]
fn cli_bad_values_are_one_line() {
    let dir = tmp_dir("cli-values");
    let out = dir.join("f.safetensors");
    let mut a = features(&fixture("dinov2-tiny"), "dinov2", &out);
    a.extend(["--layer".into(), "99".into()]);
    fails(&args(&a), &["99"]);
    let mut a = features(&fixture("dinov2-tiny"), "dinov2", &out);
    a.extend(["--device".into(), "tpu".into()]);
    fails(&args(&a), &["tpu"]);
    nothing_at(&out);
    // clap's own refusals: an unknown choice and an unknown flag (usage lines follow, as clap
    // prints them; the exit code is clap's 2).
    let (code, _, err) = run(&["features", "--kind", "resnet"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("resnet") && !err.contains("panicked"), "{err}");
}

// ---------------------------------------------------------------- resource faults

/// A small tmpfs mounted on a fresh folder for one test, unmounted on drop. Mounting needs root
/// (CAP_SYS_ADMIN); where it is refused, the test says so and skips.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(name: &str, size: &str) -> Option<Self> {
        let dir = tmp_dir(name);
        let st = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(&dir)
            .output();
        match st {
            Ok(o) if o.status.success() => Some(Self(dir)),
            Ok(o) => {
                eprintln!(
                    "SKIPPED {name}: cannot mount a tmpfs here ({})",
                    String::from_utf8_lossy(&o.stderr).trim()
                );
                None
            }
            Err(e) => {
                eprintln!("SKIPPED {name}: cannot run mount ({e})");
                None
            }
        }
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
    }
}

/// Names of the leftovers of interrupted atomic writes under `dir`.
fn temporaries(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.contains(".tmp-") {
            out.push(name);
        }
        if e.path().is_dir() {
            out.extend(temporaries(&e.path()));
        }
    }
    out
}

fn big(n: usize, v: f32) -> HashMap<String, Tensor> {
    HashMap::from([("w".to_string(), Tensor::full(v, n, &Device::Cpu).unwrap())])
}

#[test]
fn disk_full_during_a_checkpoint_keeps_the_previous_one() {
    let Some(fs) = Tmpfs::mount("full-ckpt", "1m") else {
        return;
    };
    let run = storm::checkpoint::RunDir::new(&fs.0.join("run"));
    run.save(1, &big(1000, 1.0), &big(10, 0.0), &1u64).unwrap();
    // 2 MB of weights on a 1 MiB disk.
    let err = run
        .save(2, &big(500_000, 2.0), &big(10, 0.0), &2u64)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&s(&fs.0)) && err.contains("No space left"),
        "{err}"
    );
    let dir = storm::checkpoint::RunDir::new(&fs.0.join("run"))
        .latest()
        .unwrap();
    assert!(dir.ends_with("step-000000001"), "{}", dir.display());
    let ck = storm::checkpoint::RunDir::load::<u64>(&dir, &Device::Cpu).unwrap();
    assert_eq!(ck.state, 1);
    assert_eq!(temporaries(&fs.0), Vec::<String>::new());
}

#[test]
fn disk_full_during_a_cache_write_keeps_the_cached_entries() {
    let Some(fs) = Tmpfs::mount("full-cache", "1m") else {
        return;
    };
    let key = serde_json::json!({"model": "m"});
    let mut c = storm::data::feature_cache::FeatureCache::open(&fs.0, &key).unwrap();
    c.insert(vec![("a".into(), big(1000, 1.0))]).unwrap();
    // f16: 2 bytes each, 2 MB.
    let err = c
        .insert(vec![("b".into(), big(1_000_000, 2.0))])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&s(&fs.0)) && err.contains("No space left"),
        "{err}"
    );
    drop(c);
    let c = storm::data::feature_cache::FeatureCache::open(&fs.0, &key).unwrap();
    assert_eq!(c.missing(&["a".into(), "b".into()]), vec!["b".to_string()]);
    let a = c
        .get("a", "w", &Device::Cpu)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(a, vec![1.0; 1000]);
    assert_eq!(temporaries(&fs.0), Vec::<String>::new());
}

#[test]
fn disk_full_during_an_episode_write_keeps_the_dataset() {
    use storm::data::episodes::*;
    let Some(fs) = Tmpfs::mount("full-episode", "1m") else {
        return;
    };
    let root = fs.0.join("demos");
    let first = episode_dataset(&root);
    let before = std::fs::read(&first).unwrap();
    let info = EpisodeStore::open(&root).unwrap().info;
    let w = EpisodeWriter::create_or_open(&root, info).unwrap();
    // 20,000 steps of ~150 bytes (a 4×4 PNG, the vectors): 3 MB on a 1 MiB disk.
    let mut b = EpisodeBuffer::new();
    for t in 0..20_000u32 {
        let frame = Frame {
            images: vec![Image {
                camera: "cam".into(),
                height: 4,
                width: 4,
                rgb: (0..48).map(|i| (t * 31 + i * 7) as u8).collect(),
            }],
            proprio: vec![t as f32; 2],
            state: vec![t as f64; 3],
            sim_state: vec![0.0; 1],
        };
        b.push(&frame, &[0.1, 0.2], 0.0, false).unwrap();
    }
    let meta = EpisodeStore::open(&root).unwrap().entries[0].meta.clone();
    let meta = EpisodeMeta { slot: 1, ..meta };
    let err = w.write(&b, meta).unwrap_err().to_string();
    assert!(
        err.contains("episode_000001.safetensors") && err.contains("No space left"),
        "{err}"
    );
    let store = EpisodeStore::open(&root).unwrap();
    assert_eq!(store.len(), 1);
    assert_eq!(std::fs::read(&first).unwrap(), before);
    store.verify(0).unwrap();
    assert_eq!(temporaries(&fs.0), Vec::<String>::new());
}

#[test]
fn disk_full_for_the_output_is_one_line_naming_it_and_leaves_nothing() {
    let Some(fs) = Tmpfs::mount("full-out", "1m") else {
        return;
    };
    // Leave a few kB free: less than the features file needs.
    let fill = vec![0u8; 1024 * 1024 - 16 * 1024];
    let _ = std::fs::write(fs.0.join("filler"), &fill);
    let out = fs.0.join("f.safetensors");
    fails(
        &args(&features(&fixture("dinov2-tiny"), "dinov2", &out)),
        &[&s(&out), "No space left"],
    );
    nothing_at(&out);
    assert_eq!(temporaries(&fs.0), Vec::<String>::new());
}

// ---------------------------------------------------------------- the corruption sweep

/// What a reader made of a file.
#[derive(Debug, PartialEq)]
enum Verdict {
    /// Read as the file that was written.
    Good,
    /// Read as an earlier, shorter state (the eval log cut at a line: those episodes are played
    /// again on resume).
    Prefix,
    /// Read as something that was never written: the failure the checksums exist to prevent.
    Misread,
}

/// Damage `file` with `flips` single-bit flips spread over it and `cuts` truncations, one at a
/// time (the original restored between tries), and tally what `read` makes of each: refused with
/// an error, read as an earlier state, read as what was written (the flip hit a byte that holds
/// no data, e.g. a key name a reader ignores), misread.
fn sweep(
    file: &Path,
    flips: usize,
    cuts: usize,
    read: impl Fn() -> Result<Verdict, String>,
) -> [usize; 4] {
    let good = std::fs::read(file).unwrap();
    assert_eq!(
        read(),
        Ok(Verdict::Good),
        "{} reads before damage",
        file.display()
    );
    let mut damaged: Vec<Vec<u8>> = Vec::new();
    for k in 0..flips {
        let mut b = good.clone();
        let at = k * b.len() / flips;
        b[at] ^= 1 << (k % 8);
        damaged.push(b);
    }
    for k in 0..cuts {
        damaged.push(good[..k * good.len() / cuts].to_vec());
    }
    let mut tally = [0; 4];
    for b in damaged {
        std::fs::write(file, &b).unwrap();
        match read() {
            Err(_) => tally[0] += 1,
            Ok(Verdict::Prefix) => tally[1] += 1,
            Ok(Verdict::Good) => tally[2] += 1,
            Ok(Verdict::Misread) => tally[3] += 1,
        }
    }
    std::fs::write(file, &good).unwrap();
    tally
}

#[test]
fn corruption_sweep_every_damaged_file_is_noticed() {
    use storm::checkpoint::RunDir;
    let dir = tmp_dir("sweep");
    let mut report = Vec::new();

    // A checkpoint: each of its three files.
    let run = RunDir::new(&dir.join("run"));
    let ck = run
        .save(3, &big(2000, 0.5), &big(500, 0.25), &3u64)
        .unwrap();
    for f in ["model.safetensors", "optim.safetensors", "state.json"] {
        let r = sweep(&ck.join(f), 200, 20, || {
            let c = RunDir::load::<u64>(&ck, &Device::Cpu).map_err(|e| e.to_string())?;
            let same = c.state == 3
                && c.model["w"].to_vec1::<f32>().unwrap() == vec![0.5; 2000]
                && c.optim["w"].to_vec1::<f32>().unwrap() == vec![0.25; 500];
            Ok(if same {
                Verdict::Good
            } else {
                Verdict::Misread
            })
        });
        report.push((format!("checkpoint {f}"), r));
    }

    // A feature-cache shard.
    let key = serde_json::json!({"sweep": 1});
    let root = dir.join("cache");
    let shard = {
        let mut c = storm::data::feature_cache::FeatureCache::open(&root, &key).unwrap();
        c.insert(vec![("a".into(), big(3000, 1.5))]).unwrap();
        let d = c.dir().to_path_buf();
        std::fs::read_dir(&d)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .find(|p| p.extension().is_some_and(|x| x == "safetensors"))
            .unwrap()
    };
    let r = sweep(&shard, 200, 20, || {
        // A damaged shard is deleted on open: put it back as it was for the next try.
        let bytes = std::fs::read(&shard).unwrap();
        let index = std::fs::read(shard.with_file_name("index.json")).unwrap();
        let c = storm::data::feature_cache::FeatureCache::open(&root, &key)
            .map_err(|e| e.to_string())?;
        let verdict = match c.get("a", "w", &Device::Cpu) {
            Ok(t) if t.to_vec1::<f32>().unwrap() == vec![1.5; 3000] => Verdict::Good,
            Ok(_) => Verdict::Misread,
            // Dropped from the index: recomputed by the next fill.
            Err(_) => Verdict::Prefix,
        };
        drop(c);
        std::fs::write(&shard, bytes).unwrap();
        std::fs::write(shard.with_file_name("index.json"), index).unwrap();
        Ok(verdict)
    });
    report.push(("feature-cache shard".into(), r));

    // An episode.
    let demos = dir.join("demos");
    let ep = episode_dataset(&demos);
    // Everything an episode holds, as numbers: what a damaged file must not silently change.
    type Contents = (String, Vec<(String, Vec<f64>)>);
    let contents = || -> Result<Contents, String> {
        let store = storm::data::episodes::EpisodeStore::open(&demos).map_err(|e| e.to_string())?;
        store.verify(0).map_err(|e| e.to_string())?;
        let e = store.load(0).map_err(|e| e.to_string())?;
        let mut t: Vec<(String, Vec<f64>)> = e
            .tensors
            .iter()
            .map(|(k, v)| {
                let v = v.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
                (k.clone(), v.to_vec1::<f64>().unwrap())
            })
            .collect();
        t.sort_by(|a, b| a.0.cmp(&b.0));
        Ok((serde_json::to_string(&e.meta).unwrap(), t))
    };
    let want = contents().unwrap();
    let r = sweep(&ep, 200, 20, || {
        Ok(if contents()? == want {
            Verdict::Good
        } else {
            Verdict::Misread
        })
    });
    report.push(("episode".into(), r));

    // Evaluation records.
    use storm::eval::records::{read_records, EpisodeRecord, RecordLog, Status};
    let eval = dir.join("eval");
    std::fs::create_dir_all(&eval).unwrap();
    {
        let (mut log, _) = RecordLog::open(&eval).unwrap();
        for e in 0..4 {
            log.append(&EpisodeRecord {
                task: "reach-v3".into(),
                shift: storm::envs::Shift::None,
                episode: e,
                seed: 100 + e as u64,
                attempt: 0,
                status: Status::Ok,
                success: e % 2 == 0,
                success_step: (e % 2 == 0).then_some(40 + e),
                steps: 150,
                params: serde_json::json!({}),
                wall_s: 1.25,
                failure: None,
                video: None,
                recording: None,
                worker: 0,
            })
            .unwrap();
        }
    }
    let want = read_records(&eval).unwrap().0;
    let r = sweep(&eval.join("episodes.jsonl"), 200, 20, || {
        let (got, torn) = read_records(&eval).map_err(|e| e.to_string())?;
        // A torn last line is dropped and its episode played again: an earlier state.
        Ok(if got == want && !torn {
            Verdict::Good
        } else if got.len() < want.len() && got[..] == want[..got.len()] {
            Verdict::Prefix
        } else {
            Verdict::Misread
        })
    });
    report.push(("eval records episodes.jsonl".into(), r));

    for (what, [refused, earlier, same, misread]) in &report {
        println!(
            "damaged {what}: {} tries: {refused} refused with an error, {earlier} read as an \
             earlier state (recomputed or replayed), {same} read as written, {misread} misread",
            refused + earlier + same + misread
        );
    }
    for (what, [_, _, _, misread]) in &report {
        assert_eq!(*misread, 0, "{what}: a damaged file was misread");
    }
}
