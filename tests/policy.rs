//! Stage 2: the GMM head against torch's goldens, gradient isolation between the imitation loss
//! and the slot refinement, exact resume, and trained policies acting in the real MetaWorld
//! through `storm rollout` (the `state` plumbing check must reach ≥ 90%).

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use candle_core::{DType, Device, Tensor};
use storm::policy::gmm::Mixture;

use common::{read_jsonl, storm, tmp_dir};

fn tensor(v: &serde_json::Value, shape: &[usize]) -> Tensor {
    fn flat(v: &serde_json::Value, out: &mut Vec<f64>) {
        match v {
            serde_json::Value::Array(a) => a.iter().for_each(|x| flat(x, out)),
            x => out.push(x.as_f64().unwrap()),
        }
    }
    let mut out = Vec::new();
    flat(v, &mut out);
    Tensor::from_vec(out, shape, &Device::Cpu).unwrap()
}

#[test]
fn gmm_nll_and_low_noise_action_match_torch() {
    let g: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(common::fixture("gmm/golden.json")).unwrap())
            .unwrap();
    for c in g["cases"].as_array().unwrap() {
        let (b, m, a) = (
            c["B"].as_u64().unwrap() as usize,
            c["M"].as_u64().unwrap() as usize,
            c["A"].as_u64().unwrap() as usize,
        );
        let mix = Mixture::new(
            &tensor(&c["raw_means"], &[b, m, a]),
            &tensor(&c["raw_scales"], &[b, m, a]),
            &tensor(&c["logits"], &[b, m]),
            c["min_std"].as_f64().unwrap(),
        )
        .unwrap();
        let nll = mix
            .log_prob(&tensor(&c["action"], &[b, a]))
            .unwrap()
            .neg()
            .unwrap();
        let want = tensor(&c["nll"], &[b]);
        let d: f64 = (nll - &want)
            .unwrap()
            .abs()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(d < 1e-9, "case B{b} M{m} A{a}: |Δ nll| = {d}");
        let mode = mix.mode_mean().unwrap();
        let want = tensor(&c["argmax_component_mean"], &[b, a]);
        let d: f64 = (mode - want)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(d < 1e-12, "low-noise action: |Δ| = {d}");
    }
}

#[test]
fn gmm_nll_of_one_gaussian_by_hand() {
    // One mode, one dimension: raw mean atanh(0.5) → μ = 0.5; raw scale s with softplus(s) = 1
    // → σ = 1 + min_std. NLL(a = 1.5) = ½((a − μ)/σ)² + log σ + ½ log 2π.
    let min_std = 1e-4;
    let raw_scale = (1f64.exp() - 1.0).ln();
    let mix = Mixture::new(
        &Tensor::new(&[[[0.5f64.atanh()]]], &Device::Cpu).unwrap(),
        &Tensor::new(&[[[raw_scale]]], &Device::Cpu).unwrap(),
        &Tensor::new(&[[0.3f64]], &Device::Cpu).unwrap(),
        min_std,
    )
    .unwrap();
    let got: f64 = mix
        .log_prob(&Tensor::new(&[[1.5f64]], &Device::Cpu).unwrap())
        .unwrap()
        .neg()
        .unwrap()
        .get(0)
        .unwrap()
        .to_scalar()
        .unwrap();
    let s = 1.0 + min_std;
    let want = 0.5 * (1.0 / s).powi(2) + s.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln();
    assert!((got - want).abs() < 1e-12, "{got} vs {want}");
}

// ---------------------------------------------------------------------------------------------
// Shared real data: MetaWorld demonstrations collected once per test binary, and a stage-1
// module on the fixture backbones.

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn cpu_config() -> PathBuf {
    repo().join("configs/policy-cpu.toml")
}

fn run(args: &[&str]) -> String {
    let (ok, out, err) = storm(args);
    assert!(ok, "storm {}: {err}", args.join(" "));
    out
}

/// 50 demonstrations of one task (the state policy's data), 96-pixel frames.
fn demos_50() -> &'static Path {
    static D: OnceLock<PathBuf> = OnceLock::new();
    D.get_or_init(|| {
        let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("policy-demos-50");
        let _ = std::fs::remove_dir_all(&d);
        run(&[
            "collect",
            "--tasks",
            "drawer-open-v3",
            "--episodes",
            "50",
            "--size",
            "96",
            "--out",
            d.to_str().unwrap(),
        ]);
        d
    })
}

/// A few demonstrations at the module's input size, for the slot-based models.
fn demos_few() -> &'static Path {
    static D: OnceLock<PathBuf> = OnceLock::new();
    D.get_or_init(|| {
        let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("policy-demos-few");
        let _ = std::fs::remove_dir_all(&d);
        run(&[
            "collect",
            "--tasks",
            "drawer-open-v3",
            "--episodes",
            "3",
            "--size",
            "112",
            "--out",
            d.to_str().unwrap(),
        ]);
        d
    })
}

/// A stage-1 module on the fixture backbones (a few steps on synthetic scenes).
fn module() -> &'static Path {
    static D: OnceLock<PathBuf> = OnceLock::new();
    D.get_or_init(|| pretrained("module", "configs/pretrain-cpu.toml", "20"))
}

#[test]
fn the_imitation_loss_never_reaches_the_slot_module_and_refinement_never_reaches_the_policy() {
    use storm::policy::visual::VisualKind;
    use storm::train::policy::{
        load_demos, resolve_models, PolicyTrainConfig, PolicyTrainOptions, Trainer,
    };
    std::env::set_current_dir(repo()).unwrap();
    let mut cfg: PolicyTrainConfig = storm::util::config::load_toml(&cpu_config()).unwrap();
    cfg.policy.visual = VisualKind::Storm;
    cfg.module = Some(module().to_path_buf());
    cfg.policy.mask_encoding = storm::policy::mask_encoding::MaskEncoding::Mask;
    let dev = Device::Cpu;
    let opts = PolicyTrainOptions::default();
    let (models, mc, m) = resolve_models(&cfg, &opts, &dev).unwrap();
    let cache = tmp_dir("policy-grad-cache");
    let demos = load_demos(demos_few(), &cfg, &models, &mc, &cache, &dev, true).unwrap();
    let nouns: BTreeMap<String, Vec<String>> = demos
        .episodes
        .iter()
        .map(|e| {
            (
                e.1.clone(),
                vec!["drawer".to_string(), "robot arm".to_string()],
            )
        })
        .collect();
    let t = Trainer::new(&cfg, &demos, &models, &mc, m, &nouns, &dev).unwrap();
    let batch = t.batch(&demos, &[0, 5, 40, 80]).unwrap();
    let mut noise = storm::util::rng::Rng::new(1);
    let mut drop = storm::util::rng::Rng::new(2);
    let (loss, refine) = t.losses(&demos, &batch, 0, &mut noise, &mut drop).unwrap();
    let refine = refine.expect("storm refines its module");
    let (g_policy, g_refine) = t.gradients(&loss, Some(&refine)).unwrap();
    let g_refine = g_refine.expect("separate stores for a detached model");
    let vars = |map: &candle_nn::VarMap| -> Vec<(String, candle_core::Var)> {
        map.data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    };
    let norm = |g: &Tensor| -> f64 {
        g.to_dtype(DType::F64)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar()
            .unwrap()
    };
    let module_vars = vars(&t.module_map);
    let policy_vars = vars(&t.policy_map);
    assert!(module_vars.len() > 10 && policy_vars.len() > 10);
    for (name, v) in &module_vars {
        if let Some(g) = g_policy.get(v.as_tensor()) {
            assert_eq!(
                norm(g),
                0.0,
                "the policy loss reached module variable {name}"
            );
        }
        assert!(
            g_refine.get(v.as_tensor()).is_some(),
            "module variable {name} gets no gradient from the refinement loss"
        );
    }
    for (name, v) in &policy_vars {
        assert!(
            g_refine.get(v.as_tensor()).is_none_or(|g| norm(g) == 0.0),
            "the refinement loss reached policy variable {name}"
        );
        let g = g_policy
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("policy variable {name} gets no gradient"));
        assert!(norm(g) > 0.0, "policy variable {name} has a zero gradient");
    }
}

fn train_policy(out: &Path, demos: &Path, extra: &[&str]) -> String {
    train_policy_with(&cpu_config(), out, demos, extra)
}

fn train_policy_with(cfg: &Path, out: &Path, demos: &Path, extra: &[&str]) -> String {
    std::env::set_current_dir(repo()).unwrap();
    // One kernel thread: this model's matrices are small, and a second thread mostly waits on
    // the first (measured: twice as fast on the 2-core CI machine).
    let mut a = vec![
        "--threads",
        "1",
        "train-policy",
        "--config",
        cfg.to_str().unwrap(),
        "--demos",
        demos.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ];
    a.extend_from_slice(extra);
    run(&a)
}

/// `train-policy` with `args` on the few demos into ROOT/a, and into ROOT/b stopped after step 3
/// then resumed from that checkpoint (`run.checkpoint_every` is 500: the stop writes one) as a
/// scheduler requeues a job: the same command line plus `--resume`.
fn straight_and_resumed(root: &Path, args: &[&str]) -> (PathBuf, PathBuf) {
    let (a, b) = (root.join("a"), root.join("b"));
    train_policy(&a, demos_few(), args);
    let mut first = args.to_vec();
    first.extend(["--stop-at", "3"]);
    train_policy(&b, demos_few(), &first);
    let mut again = args.to_vec();
    again.push("--resume");
    train_policy(&b, demos_few(), &again);
    (a, b)
}

#[test]
fn a_requeued_command_line_resumes_and_a_disagreeing_flag_or_a_missing_checkpoint_is_said() {
    let root = tmp_dir("policy-requeue");
    let run_dir = root.join("run");
    train_policy(&run_dir, demos_few(), &["--visual", "none", "--steps", "2"]);
    // A flag that disagrees with the run's config is refused, naming the field and both values.
    let cfg = cpu_config();
    let (ok, _, err) = storm(&[
        "train-policy",
        "--config",
        cfg.to_str().unwrap(),
        "--demos",
        demos_few().to_str().unwrap(),
        "--visual",
        "state",
        "--out",
        run_dir.to_str().unwrap(),
        "--resume",
        "--quiet",
    ]);
    assert!(!ok, "a disagreeing --visual resumed");
    assert!(
        err.contains("policy.visual") && err.contains("\"none\"") && err.contains("\"state\""),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    // Killed before its first checkpoint: --resume starts at step 0, says so, and trains as a
    // fresh run does.
    let fresh = root.join("fresh");
    train_policy(&fresh, demos_few(), &["--visual", "none", "--steps", "2"]);
    std::fs::remove_dir_all(fresh.join("ckpt")).unwrap();
    std::fs::remove_file(fresh.join("policy.safetensors")).unwrap();
    let (ok, _, err) = storm(&[
        "--threads",
        "1",
        "train-policy",
        "--config",
        cfg.to_str().unwrap(),
        "--demos",
        demos_few().to_str().unwrap(),
        "--visual",
        "none",
        "--steps",
        "2",
        "--out",
        fresh.to_str().unwrap(),
        "--resume",
        "--quiet",
    ]);
    assert!(ok, "{err}");
    assert!(err.contains("starting from step 0"), "{err}");
    let wa =
        candle_core::safetensors::load(run_dir.join("policy.safetensors"), &Device::Cpu).unwrap();
    let wb =
        candle_core::safetensors::load(fresh.join("policy.safetensors"), &Device::Cpu).unwrap();
    for (k, t) in &wa {
        common::assert_close(t, &wb[k], 0.0, k);
    }
}

#[test]
fn resumed_training_continues_exactly() {
    let root = tmp_dir("policy-resume");
    let m = module().to_str().unwrap().to_string();
    let (a, b) = straight_and_resumed(&root, &["--module", &m, "--steps", "6"]);
    let la = read_jsonl(&a.join("metrics.jsonl"));
    let lb = read_jsonl(&b.join("metrics.jsonl"));
    assert_eq!(la.len(), 6);
    assert_eq!(lb.len(), 6);
    for (x, y) in la.iter().zip(&lb) {
        for k in [
            "policy_loss",
            "refine_loss",
            "grad_norm",
            "refine_grad_norm",
            "lr",
        ] {
            assert_eq!(x[k], y[k], "step {}: {k}", x["step"]);
        }
    }
    let wa = candle_core::safetensors::load(a.join("policy.safetensors"), &Device::Cpu).unwrap();
    let wb = candle_core::safetensors::load(b.join("policy.safetensors"), &Device::Cpu).unwrap();
    for (k, t) in &wa {
        common::assert_close(t, &wb[k], 0.0, k);
    }
    let ma = candle_core::safetensors::load(a.join("module.safetensors"), &Device::Cpu).unwrap();
    let mb = candle_core::safetensors::load(b.join("module.safetensors"), &Device::Cpu).unwrap();
    for (k, t) in &ma {
        common::assert_close(t, &mb[k], 0.0, k);
    }
}

#[test]
fn held_out_demonstrations_are_validated_and_never_trained_on() {
    let root = tmp_dir("policy-val");
    let m = module().to_str().unwrap().to_string();
    let demos = root.join("demos");
    let collect = |n: &str| {
        run(&[
            "collect",
            "--tasks",
            "drawer-open-v3",
            "--episodes",
            n,
            "--size",
            "112",
            "--out",
            demos.to_str().unwrap(),
        ])
    };
    // The run on two episodes, then the same folder grown by a third (collect resumes: the
    // first two stay as they were) and trained holding that one out.
    collect("2");
    let common = ["--module", &m, "--steps", "6"];
    let two = root.join("two");
    train_policy(&two, &demos, &common);
    collect("3");
    let cfg = root.join("policy-val.toml");
    let text = std::fs::read_to_string(cpu_config()).unwrap();
    std::fs::write(&cfg, text.replace("[run]\n", "[run]\nvalidate_every = 4\n")).unwrap();
    let held = |out: &Path, extra: &[&str]| {
        let mut a = vec!["--val-episodes", "1"];
        a.extend_from_slice(&common);
        a.extend_from_slice(extra);
        train_policy_with(&cfg, out, &demos, &a)
    };
    let three = root.join("three");
    let out = held(&three, &[]);
    assert!(
        out.contains("on 2 episodes") && out.contains("held out 1 episodes"),
        "{out}"
    );
    let (lt, l3) = (
        read_jsonl(&two.join("metrics.jsonl")),
        read_jsonl(&three.join("metrics.jsonl")),
    );
    // Training lines are those of the run that never saw the third episode, bit for bit: the
    // held-out windows reach neither a batch nor the normalisers.
    let train3: Vec<_> = l3
        .iter()
        .filter(|l| l.get("policy_loss").is_some())
        .collect();
    assert_eq!((lt.len(), train3.len()), (6, 6));
    for (x, y) in lt.iter().zip(&train3) {
        for k in ["policy_loss", "refine_loss", "grad_norm", "l_rec"] {
            assert_eq!(x[k], y[k], "step {}: {k}", x["step"]);
        }
    }
    // Validation at validate_every and at the end, on the third episode's windows only.
    let val: Vec<_> = l3
        .iter()
        .filter(|l| l.get("val_policy_loss").is_some())
        .collect();
    let steps: Vec<u64> = val.iter().map(|l| l["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, vec![4, 6]);
    let eps: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(demos.join("meta/episodes.json")).unwrap())
            .unwrap();
    assert_eq!(val[0]["val_windows"], eps[2]["length"]);
    for v in &val {
        for k in [
            "val_policy_loss",
            "val_action_mse",
            "val_refine_loss",
            "val_l_rec",
        ] {
            let x = v[k].as_f64().unwrap_or(f64::NAN);
            assert!(x.is_finite(), "{k} = {}", v[k]);
        }
        assert!(v["val_action_mse"].as_f64().unwrap() > 0.0);
    }
    assert_ne!(val[0]["val_policy_loss"], val[1]["val_policy_loss"]);
    // A run stopped at step 3 and resumed validates as the uninterrupted one.
    let resumed = root.join("resumed");
    held(&resumed, &["--stop-at", "3"]);
    let (ok, _, err) = storm(&[
        "train-policy",
        "--out",
        resumed.to_str().unwrap(),
        "--resume",
        "--quiet",
    ]);
    assert!(ok, "{err}");
    let lr = read_jsonl(&resumed.join("metrics.jsonl"));
    let val_r: Vec<_> = lr
        .iter()
        .filter(|l| l.get("val_policy_loss").is_some())
        .collect();
    assert_eq!(val_r, val);
    // Holding out every episode of a task is refused, naming the folder and the task.
    let (ok, _, err) = storm(&[
        "train-policy",
        "--config",
        cpu_config().to_str().unwrap(),
        "--demos",
        demos.to_str().unwrap(),
        "--module",
        &m,
        "--val-episodes",
        "3",
        "--out",
        root.join("none-left").to_str().unwrap(),
        "--quiet",
    ]);
    assert!(
        !ok && err.contains(demos.to_str().unwrap())
            && err.contains("val_episodes = 3")
            && err.contains("task drawer-open-v3 (3 episode(s))"),
        "{err}"
    );
}

#[test]
fn dinov2_ft_fine_tunes_dinov2_with_the_policy_resumes_exactly_and_plays_with_its_weights() {
    let root = tmp_dir("policy-dinov2-ft");
    let (a, b) = straight_and_resumed(&root, &["--visual", "dinov2-ft", "--steps", "6"]);
    let (la, lb) = (
        read_jsonl(&a.join("metrics.jsonl")),
        read_jsonl(&b.join("metrics.jsonl")),
    );
    assert_eq!((la.len(), lb.len()), (6, 6));
    for (x, y) in la.iter().zip(&lb) {
        for k in [
            "policy_loss",
            "grad_norm",
            "backbone_grad_norm",
            "backbone_lr",
        ] {
            assert_eq!(x[k], y[k], "step {}: {k}", x["step"]);
        }
        // The policy's gradient reaches DINOv2, at the visual model's rate.
        let g = x["backbone_grad_norm"].as_f64().unwrap();
        assert!(g.is_finite() && g > 0.0, "{x}");
    }
    // The exported DINOv2: every tensor of the source checkpoint, moved by training, and
    // bit for bit the same after a resume.
    let load = |p: &Path| candle_core::safetensors::load(p, &Device::Cpu).unwrap();
    let ft = load(&a.join("dinov2-ft/model.safetensors"));
    let ft_b = load(&b.join("dinov2-ft/model.safetensors"));
    let src = load(&repo().join("tests/fixtures/dinov2-tiny/model.safetensors"));
    let mut moved = 0;
    for (k, t) in &src {
        if k == "embeddings.mask_token" {
            continue;
        }
        let f = ft
            .get(k)
            .unwrap_or_else(|| panic!("{k} missing from the fine-tuned DINOv2"));
        common::assert_close(f, &ft_b[k], 0.0, k);
        if common::max_abs_diff(f, &t.to_dtype(DType::F32).unwrap()) > 0.0 {
            moved += 1;
        }
    }
    assert!(
        moved > src.len() / 2,
        "{moved} of {} tensors moved",
        src.len()
    );
    assert!(a.join("dinov2-ft/config.json").is_file());
    // The policy names the fine-tuned DINOv2 as its own, and plays with it.
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("policy.json")).unwrap()).unwrap();
    let dinov2 = info["models"]["dinov2"].as_str().unwrap();
    assert!(dinov2.ends_with("dinov2-ft"), "{dinov2}");
    let s = rollout(&a, 2, 100_000, "112");
    assert_eq!(
        (s["episodes"].as_u64(), s["policy"].as_str()),
        (Some(2), Some("dinov2-ft"))
    );
}

#[test]
fn bad_inputs_are_refused_with_the_file_and_field() {
    let root = tmp_dir("policy-bad");
    std::env::set_current_dir(repo()).unwrap();
    let cfg = cpu_config();
    let demos = demos_few();
    // storm needs a module; none must not get one.
    let (ok, _, err) = storm(&[
        "train-policy",
        "--config",
        cfg.to_str().unwrap(),
        "--demos",
        demos.to_str().unwrap(),
        "--out",
        root.join("x").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("--module"), "{err}");
    let m = module().to_str().unwrap();
    let (ok, _, err) = storm(&[
        "train-policy",
        "--config",
        cfg.to_str().unwrap(),
        "--demos",
        demos.to_str().unwrap(),
        "--visual",
        "none",
        "--module",
        m,
        "--out",
        root.join("y").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("drop --module"), "{err}");
    // A missing camera names it and the dataset's cameras.
    let c2 = root.join("cam.toml");
    std::fs::write(
        &c2,
        std::fs::read_to_string(&cfg).unwrap().replace(
            "n_action_steps = 10",
            "n_action_steps = 10\ncamera = \"gripperPOV\"",
        ),
    )
    .unwrap();
    let (ok, _, err) = storm(&[
        "train-policy",
        "--config",
        c2.to_str().unwrap(),
        "--demos",
        demos.to_str().unwrap(),
        "--visual",
        "dinov2",
        "--out",
        root.join("z").to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("gripperPOV")
            && err.contains("corner4")
            && err.contains(".safetensors"),
        "{err}"
    );
    // A module trained on other backbones (here: another input size) than the config names.
    let c4 = root.join("models.toml");
    std::fs::write(
        &c4,
        std::fs::read_to_string(&cfg)
            .unwrap()
            .replace("image_size = 112", "image_size = 224"),
    )
    .unwrap();
    let (ok, _, err) = storm(&[
        "train-policy",
        "--config",
        c4.to_str().unwrap(),
        "--demos",
        demos.to_str().unwrap(),
        "--module",
        m,
        "--out",
        root.join("v").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("not the backbones the module"), "{err}");
    // Episodes shorter than the history.
    let c3 = root.join("hist.toml");
    std::fs::write(
        &c3,
        std::fs::read_to_string(&cfg)
            .unwrap()
            .replace("history = 4", "history = 4000"),
    )
    .unwrap();
    let (ok, _, err) = storm(&[
        "train-policy",
        "--config",
        c3.to_str().unwrap(),
        "--demos",
        demos.to_str().unwrap(),
        "--visual",
        "none",
        "--out",
        root.join("w").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("shorter than policy.history"), "{err}");
    // Nothing was written for refused runs.
    for d in ["x", "y", "z", "w", "v"] {
        assert!(!root.join(d).join("ckpt").exists(), "{d}");
    }
    // --resume where there is no run.
    let (ok, _, err) = storm(&[
        "train-policy",
        "--out",
        root.join("empty").to_str().unwrap(),
        "--resume",
    ]);
    assert!(!ok && err.contains("no run to resume"), "{err}");
}

fn rollout(policy: &Path, episodes: usize, seed_base: u64, size: &str) -> serde_json::Value {
    let log = policy.join("rollout.jsonl");
    let _ = std::fs::remove_file(&log);
    run(&[
        "rollout",
        "--task",
        "drawer-open-v3",
        "--policy",
        policy.to_str().unwrap(),
        "--episodes",
        &episodes.to_string(),
        "--seed-base",
        &seed_base.to_string(),
        "--size",
        size,
        "--log",
        log.to_str().unwrap(),
    ]);
    read_jsonl(&log).pop().unwrap()
}

#[test]
fn a_state_policy_solves_drawer_open_on_unseen_seeds() {
    let out = tmp_dir("policy-state");
    train_policy(&out, demos_50(), &["--visual", "state", "--steps", "1500"]);
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("policy.json")).unwrap()).unwrap();
    let seeds: Vec<u64> = info["demo_seeds"]["drawer-open-v3"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_u64().unwrap())
        .collect();
    assert_eq!(seeds.len(), 50);
    // Demos use seeds 1000·k + attempt (< 50 000): 100 000 onwards are unseen.
    assert!(seeds.iter().all(|&s| s < 100_000));
    let s = rollout(&out, 30, 100_000, "96");
    let n = s["successes"].as_u64().unwrap();
    eprintln!("state policy: {n}/30 on drawer-open-v3");
    assert!(
        n >= 27,
        "state policy: {n}/30 (< 90%) — the action pipeline is broken"
    );
}

/// A stage-1 module from `config` (a few steps on synthetic scenes).
fn pretrained(name: &str, config: &str, steps: &str) -> PathBuf {
    let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("policy-{name}"));
    let _ = std::fs::remove_dir_all(&root);
    let synth = root.join("synth");
    run(&[
        "synth",
        "--out",
        synth.to_str().unwrap(),
        "--images",
        "48",
        "--size",
        "128",
    ]);
    let out = root.join("run");
    std::env::set_current_dir(repo()).unwrap();
    run(&[
        "pretrain",
        "--config",
        repo().join(config).to_str().unwrap(),
        "--data",
        synth.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        steps,
        "--quiet",
    ]);
    out
}

#[test]
fn every_visual_model_trains_and_storm_and_blind_policies_play_through_rollout() {
    let root = tmp_dir("policy-e2e");
    let m = module().to_str().unwrap().to_string();
    let dino = pretrained("dinosaur", "configs/pretrain-dinosaur-cpu.toml", "10");
    let d = dino.to_str().unwrap().to_string();
    let runs: [(&str, Vec<&str>); 7] = [
        ("storm", vec!["--module", &m]),
        ("none", vec![]),
        ("storm-frozen", vec!["--module", &m]),
        ("dinosaur", vec!["--module", &d]),
        ("slots-scratch", vec![]),
        ("dinov2", vec![]),
        ("state", vec![]),
    ];
    for (visual, extra) in &runs {
        let out = root.join(visual);
        let mut a = vec!["--visual", visual, "--steps", "10"];
        a.extend(extra.iter().copied());
        train_policy(&out, demos_few(), &a);
        for f in ["policy.json", "policy.safetensors", "metrics.jsonl"] {
            assert!(out.join(f).is_file(), "{visual}: {f}");
        }
        let slots = ["storm", "storm-frozen", "dinosaur", "slots-scratch"].contains(visual);
        assert_eq!(out.join("module.safetensors").is_file(), slots, "{visual}");
        let log = read_jsonl(&out.join("metrics.jsonl"));
        assert_eq!(log.len(), 10, "{visual}");
        let refines = ["storm", "dinosaur", "slots-scratch"].contains(visual);
        assert_eq!(
            log[0].get("refine_loss").is_some(),
            refines,
            "{visual}: {:?}",
            log[0]
        );
        // storm-frozen's module is the stage-1 one, unchanged.
        if *visual == "storm-frozen" {
            let a = candle_core::safetensors::load(out.join("module.safetensors"), &Device::Cpu)
                .unwrap();
            let b =
                candle_core::safetensors::load(module().join("module.safetensors"), &Device::Cpu)
                    .unwrap();
            for (k, t) in &a {
                common::assert_close(t, &b[k], 0.0, k);
            }
        }
    }
    // dinosaur refuses a STORM (noun-conditioned) module, and the reverse.
    let (ok, _, err) = storm(&[
        "train-policy",
        "--config",
        cpu_config().to_str().unwrap(),
        "--demos",
        demos_few().to_str().unwrap(),
        "--visual",
        "dinosaur",
        "--module",
        &m,
        "--out",
        root.join("bad").to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("shared-gaussian") || err.contains("SharedGaussian"),
        "{err}"
    );
    for visual in ["storm", "none"] {
        let s = rollout(&root.join(visual), 2, 100_000, "112");
        assert_eq!(s["episodes"], 2);
        assert_eq!(s["policy"], visual);
    }
    // storm eval on the trained storm policy: in distribution and under a shift, its camera
    // and frame size taken from the policy, then merged by storm report with the blind one.
    let policy = root.join("storm");
    let ev = root.join("eval-storm");
    let eval = |policy: &Path, out: &Path, extra: &[&str]| {
        let mut a = vec![
            "eval",
            "--policy",
            policy.to_str().unwrap(),
            "--tasks",
            "drawer-open-v3",
            "--shifts",
            "none,lighting:dark",
            "--episodes",
            "2",
            "--horizon",
            "40",
            "--out",
            out.to_str().unwrap(),
        ];
        a.extend_from_slice(extra);
        storm(&a)
    };
    let (ok, _, err) = eval(&policy, &ev, &["--record", "1"]);
    assert!(ok, "{err}");
    // --record keeps episode 0 of each setting; a rerun build adds its recording, the slot masks
    // drawn over the frames (read back with scripts/inspect-rrd.py:
    // docs/evaluation.md#the-evaluation-folder).
    let recs = read_jsonl(&ev.join("episodes.jsonl"));
    let kept: Vec<_> = recs.iter().filter(|r| !r["video"].is_null()).collect();
    assert_eq!(kept.len(), 2, "{recs:?}");
    for r in kept {
        assert!(ev.join(r["video"].as_str().unwrap()).is_file());
        assert_eq!(r["recording"].is_string(), cfg!(feature = "rerun"), "{r}");
    }
    // storm rollout --rerun is refused by a build without rerun before any episode runs.
    if !cfg!(feature = "rerun") {
        let (ok, _, err) = storm(&[
            "rollout",
            "--task",
            "drawer-open-v3",
            "--policy",
            policy.to_str().unwrap(),
            "--episodes",
            "1",
            "--rerun",
            root.join("rrd").to_str().unwrap(),
            "--log",
            root.join("rrd.jsonl").to_str().unwrap(),
        ]);
        assert!(!ok && err.contains("--features rerun"), "{err}");
        assert!(!root.join("rrd.jsonl").exists(), "nothing ran");
    }
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ev.join("results.json")).unwrap()).unwrap();
    assert_eq!(r["name"], "storm");
    let cells = r["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 2);
    for c in cells {
        assert_eq!(c["rate"]["n"], 2, "{c}");
    }
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ev.join("eval.json")).unwrap()).unwrap();
    assert_eq!(
        m["sim"]["render"]["height"], 112,
        "the policy's frame size is the default"
    );
    assert!(m["policy_fingerprint"].is_string());
    // The demonstrations' seeds (collect: 1000·slot + attempt from 0) are refused as evaluation seeds.
    let (ok, _, err) = eval(&policy, &root.join("eval-overlap"), &["--seed-base", "0"]);
    assert!(!ok && err.contains("seed"), "{err}");
    assert!(!root.join("eval-overlap").join("episodes.jsonl").exists());
    let en = root.join("eval-none");
    let (ok, _, err) = eval(&root.join("none"), &en, &[]);
    assert!(ok, "{err}");
    let table = root.join("table.md");
    run(&[
        "report",
        ev.to_str().unwrap(),
        en.to_str().unwrap(),
        "--baseline",
        "none",
        "--out",
        table.to_str().unwrap(),
    ]);
    let t = std::fs::read_to_string(&table).unwrap();
    assert!(t.contains("storm") && t.contains("none"), "{t}");
}

#[test]
fn every_config_in_configs_loads_and_validates() {
    use storm::train::policy::PolicyTrainConfig;
    use storm::train::pretrain::PretrainConfig;
    let mut n = 0;
    for e in std::fs::read_dir(repo().join("configs")).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        if name.starts_with("pretrain-") {
            let c: PretrainConfig =
                storm::util::config::load_toml(&p).unwrap_or_else(|e| panic!("{name}: {e}"));
            c.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
            n += 1;
        } else if name.starts_with("policy-") {
            let c: PolicyTrainConfig =
                storm::util::config::load_toml(&p).unwrap_or_else(|e| panic!("{name}: {e}"));
            c.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
            n += 1;
        }
    }
    assert!(n >= 6, "{n} configs");
    let c: PretrainConfig =
        storm::util::config::load_toml(&repo().join("configs/pretrain-vgcoco.toml")).unwrap();
    assert_eq!(
        c.optim.adamw.weight_decay, 0.0,
        "CTRL-O trains stage 1 without weight decay"
    );
}

#[test]
fn a_slot_policy_shows_recordings_the_slot_masks_of_the_frame_it_encoded() {
    use storm::envs::{python, EpisodeSpec, Shift};
    use storm::eval::rollout::{play_episode, EpisodeOptions};
    use storm::eval::sim::SimSettings;
    use storm::policy::rollout::LearnedPolicy;
    use storm::policy::Policy;

    let out = tmp_dir("policy-slot-view").join("storm");
    let m = module().to_str().unwrap().to_string();
    train_policy(
        &out,
        demos_few(),
        &["--visual", "storm", "--module", &m, "--steps", "4"],
    );
    let mut policy = LearnedPolicy::load(&out, &Device::Cpu).unwrap();
    let camera = policy.info().camera.clone();
    let k = policy.info().slots.as_ref().unwrap().num_slots;
    python::start(None).expect("venv from scripts/setup-python.sh");
    let settings = SimSettings::resolve(
        "metaworld",
        None,
        Some(std::slice::from_ref(&camera)),
        Some(112),
        None,
        Some(12),
    )
    .unwrap();
    let mut sim = settings.build("drawer-open-v3").unwrap();
    assert!(policy.slot_view().is_none(), "nothing encoded yet");
    let spec = EpisodeSpec {
        seed: 100_000,
        shift: Shift::None,
    };
    let opts = EpisodeOptions::default();
    let o = play_episode(sim.env(), &mut policy, &spec, &opts, |_| {}).unwrap();
    assert_eq!(o.steps, 12);
    // Open-loop chunks of 10: the network was queried at steps 0 and 10; the view is step 10's.
    let v = policy
        .slot_view()
        .expect("a slot policy has a view")
        .clone();
    assert_eq!(v.step, 10);
    assert_eq!(v.num_slots(), k);
    assert_eq!((v.grid_h, v.grid_w), (8, 8), "112 px / 14 px patches");
    assert_eq!(v.masks.len(), k * 64);
    // Slot attention normalises over the slots: every patch's masks sum to one.
    for p in 0..64 {
        let s: f32 = (0..k).map(|s| v.masks[s * 64 + p]).sum();
        assert!((s - 1.0).abs() < 1e-4, "patch {p}: {s}");
    }
    // The slots are named by the instruction's nouns, "robot arm" among them.
    assert!(v.labels.iter().any(|l| l == "robot arm"), "{:?}", v.labels);
    // Resized onto the frame, as a recording draws them, they still sum to one per pixel.
    let big = v.resized(112, 112).unwrap();
    assert_eq!(big.len(), k * 112 * 112);
    let s: f32 = (0..k).map(|s| big[s * 112 * 112 + 5000]).sum();
    assert!((s - 1.0).abs() < 1e-4, "{s}");
    // A new episode starts without a view.
    policy.reset("open the drawer", 1).unwrap();
    assert!(policy.slot_view().is_none());
}

#[test]
fn a_dense_model_and_a_slot_model_share_the_frame_cache_in_either_order() {
    // `dinov2` caches DINOv2 tokens only; a slot model trained next on the same demos and cache
    // must still get its dense CLIP features (the table script trains them in this order).
    use storm::policy::visual::VisualKind;
    use storm::train::policy::{load_demos, resolve_models, PolicyTrainConfig, PolicyTrainOptions};
    std::env::set_current_dir(repo()).unwrap();
    let dev = Device::Cpu;
    let cache = tmp_dir("policy-shared-cache");
    let load = |visual: VisualKind| {
        let mut cfg: PolicyTrainConfig = storm::util::config::load_toml(&cpu_config()).unwrap();
        cfg.policy.visual = visual;
        if visual.uses_slots() {
            cfg.module = Some(module().to_path_buf());
        }
        let (models, mc, _) = resolve_models(&cfg, &PolicyTrainOptions::default(), &dev).unwrap();
        load_demos(demos_few(), &cfg, &models, &mc, &cache, &dev, true).unwrap()
    };
    let dense = load(VisualKind::Dinov2);
    assert!(dense.dense_clip.is_none());
    let slots = load(VisualKind::Storm);
    let clip = slots
        .dense_clip
        .as_ref()
        .expect("a slot model's dense CLIP");
    assert_eq!(
        clip.dim(0).unwrap(),
        slots.features.as_ref().unwrap().dim(0).unwrap()
    );
    let diff = common::max_abs_diff(
        dense.features.as_ref().unwrap(),
        slots.features.as_ref().unwrap(),
    );
    assert_eq!(diff, 0.0, "both read the same cached DINOv2 tokens");
}

/// The one token path: for every visual model, the policy inputs that training computes for a
/// window of demo frames and the ones the exported policy computes acting on the same frames are
/// bit for bit the same (tokens, proprioception, task).
#[test]
fn training_and_acting_give_the_policy_bit_identical_inputs_for_every_visual_model() {
    use storm::checkpoint::RunDir;
    use storm::data::episodes::{EpisodeStore, Frame, Image};
    use storm::policy::rollout::LearnedPolicy;
    use storm::policy::visual::VisualKind;
    use storm::policy::{Observation, Policy};
    use storm::train::policy::{
        load_demos, resolve_models, train, PolicyTrainConfig, PolicyTrainOptions, Trainer,
    };
    use storm::util::rng::Rng;

    std::env::set_current_dir(repo()).unwrap();
    let root = tmp_dir("policy-one-token-path");
    let dino = pretrained("dinosaur-tokens", "configs/pretrain-dinosaur-cpu.toml", "4");
    let dev = Device::Cpu;
    let store = EpisodeStore::open(demos_few()).unwrap();
    let ep = store.load(0).unwrap();
    let seed = 7;
    let kinds = [
        VisualKind::None,
        VisualKind::State,
        VisualKind::Dinov2,
        VisualKind::Dinov2Ft,
        VisualKind::Storm,
        VisualKind::StormFrozen,
        VisualKind::Dinosaur,
        VisualKind::SlotsScratch,
    ];
    for vk in kinds {
        let mut cfg: PolicyTrainConfig = storm::util::config::load_toml(&cpu_config()).unwrap();
        cfg.policy.visual = vk;
        cfg.optim.steps = 2;
        cfg.module = match vk {
            VisualKind::Storm | VisualKind::StormFrozen => Some(module().to_path_buf()),
            VisualKind::Dinosaur => Some(dino.clone()),
            _ => None,
        };
        let opts = PolicyTrainOptions {
            quiet: true,
            ..Default::default()
        };
        let (models, mc, m) = resolve_models(&cfg, &opts, &dev).unwrap();
        let cache = root.join("cache");
        let demos = load_demos(demos_few(), &cfg, &models, &mc, &cache, &dev, true).unwrap();
        let nouns: BTreeMap<String, Vec<String>> = demos
            .episodes
            .iter()
            .map(|e| (e.1.clone(), vec!["drawer".into(), "robot arm".into()]))
            .collect();
        let mut t = Trainer::new(&cfg, &demos, &models, &mc, m, &nouns, &dev).unwrap();
        let out = root.join(vk.to_string());
        train(&mut t, &demos, &models, &RunDir::new(&out), &opts).unwrap();

        let mut policy = LearnedPolicy::load(&out, &dev).unwrap();
        let camera = policy.info().camera.clone();
        let instruction = demos.episodes[0].1.clone();
        policy.reset(&instruction, seed).unwrap();
        let images = ep.images(&camera).unwrap();
        let (_, h, w, _) = images.dims4().unwrap();
        let proprio: Vec<Vec<f32>> = ep.proprio().unwrap().to_vec2().unwrap();
        let state: Vec<Vec<f64>> = ep
            .tensor("observation.environment_state")
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_vec2()
            .unwrap();
        // Queries at steps 0 and n_action_steps: the first window (frame 0 standing in for the
        // history) and a full one. A model that samples its initial slots (DINOSAUR's shared
        // Gaussian) draws a stream per call, so only its first query is compared with one draw.
        let n = policy.info().policy.n_action_steps;
        let queries: &[usize] = if vk == VisualKind::Dinosaur {
            &[0]
        } else {
            &[0, n]
        };
        for k in 0..=*queries.last().unwrap() {
            let obs = Observation {
                frame: Frame {
                    images: vec![Image {
                        camera: camera.clone(),
                        height: h,
                        width: w,
                        rgb: images
                            .get(k)
                            .unwrap()
                            .flatten_all()
                            .unwrap()
                            .to_vec1()
                            .unwrap(),
                    }],
                    proprio: proprio[k].clone(),
                    state: state[k].clone(),
                    sim_state: vec![],
                },
                instruction: instruction.as_str().into(),
            };
            policy.act(&obs).unwrap();
            if !queries.contains(&k) {
                continue;
            }
            let acting = policy.last_input.clone().expect("a query at this step");
            let batch = t.batch(&demos, &[demos.index.start(0) + k]).unwrap();
            let mut noise = Rng::stream(seed, "policy-slot-noise");
            let (training, _) = t.inputs(&demos, &batch, 2, &mut noise).unwrap();
            // dinov2-ft trains DINOv2 on the batch's frames together, and candle's gemm rounds
            // some products differently in a batch than for one frame (measured: 64 patches,
            // k = 588); every other model reads per-frame features and is compared exactly.
            let tol = if vk == VisualKind::Dinov2Ft {
                1e-4
            } else {
                0.0
            };
            let same = |a: &Tensor, b: &Tensor, what: &str| {
                assert_eq!(a.dims(), b.dims(), "{vk} step {k}: {what} shape");
                let d = common::max_abs_diff(a, b);
                assert!(d <= tol, "{vk} step {k}: {what} differ by {d}");
            };
            same(&acting.proprio, &training.proprio, "proprioception");
            same(&acting.task, &training.task, "task embedding");
            match (&acting.visual, &training.visual) {
                (None, None) => assert_eq!(vk, VisualKind::None),
                (Some(a), Some(b)) => same(a, b, "visual tokens"),
                _ => panic!("{vk} step {k}: one path has visual tokens, the other not"),
            }
        }
    }
}
