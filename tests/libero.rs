//! LIBERO through the bridge, against the real LIBERO 0.1.1 / robosuite 1.4 (no mocks): suites,
//! official init states, both cameras, `check_success`, errors, and `storm rollout` /
//! `storm tasks` through the binary.
//!
//! Needs the venv from `scripts/setup-libero.sh` (./.venv-libero or $STORM_LIBERO_VENV).
//! scripts/test.sh makes it and sets STORM_REQUIRE_LIBERO=1, so in CI a missing venv fails;
//! elsewhere these tests say they are skipped and pass.

mod common;

use std::path::PathBuf;
use std::process::Command;
use std::sync::Mutex;

use storm::data::episodes::EpisodeStore;
use storm::envs::libero::{self, Libero, LiberoConfig};
use storm::envs::{python, Env, EnvError, EpisodeSpec, Shift};

static SERIAL: Mutex<()> = Mutex::new(());

fn venv() -> Option<PathBuf> {
    let v = std::env::var_os("STORM_LIBERO_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv-libero"));
    if v.join("pyvenv.cfg").is_file() {
        return Some(v);
    }
    common::skip(
        "STORM_REQUIRE_LIBERO",
        &format!(
            "no LIBERO venv at {} (scripts/setup-libero.sh)",
            v.display()
        ),
    );
    None
}

fn spec(seed: u64) -> EpisodeSpec {
    EpisodeSpec {
        seed,
        shift: Shift::None,
    }
}

#[test]
fn suites_init_states_cameras_and_success_are_libero_s_own() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(venv) = venv() else { return };
    python::start(Some(&venv)).expect("LIBERO venv starts");

    // Suites: LIBERO's own task lists and instructions.
    let counts: Vec<usize> = libero::SUITES
        .iter()
        .map(|s| libero::tasks(s).unwrap().len())
        .collect();
    assert_eq!(counts, [10, 10, 10, 10, 90]);
    let l90 = libero::tasks("libero_90").unwrap();
    assert_eq!(
        l90[0].name,
        "KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet"
    );
    assert_eq!(l90[0].instruction, "close the top drawer of the cabinet");
    assert_eq!(
        libero::tasks("libero_10").unwrap()[0].name,
        "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"
    );
    let err = libero::tasks("libero_100").unwrap_err().to_string();
    assert!(err.contains("unknown LIBERO suite"), "{err}");

    // Official init states: 50 per task, each a flattened MuJoCo state.
    let states = libero::init_states("libero_90", "0").unwrap();
    assert_eq!(states.len(), 50);
    assert!(states.iter().all(|s| s.len() == 77));
    assert_ne!(states[0], states[1]);

    // An env with both cameras and no settle steps, so the first observation *is* the init state.
    let mut cfg = LiberoConfig::new("libero_90", "0", 64);
    cfg.settle_steps = 0;
    cfg.horizon = 4;
    let mut env = Libero::new(&cfg).unwrap();
    assert_eq!(env.instruction(), "close the top drawer of the cabinet");
    assert_eq!(env.action_dim(), 7);
    assert_eq!(env.init_state_count(), 50);
    let obs = env.reset(&spec(53)).unwrap();
    assert_eq!(env.init_index(), Some(3), "seed 53 -> init state 53 mod 50");
    assert_eq!(obs.frame.sim_state, states[3]);
    assert_eq!(obs.frame.images.len(), 2);
    for (img, cam) in obs
        .frame
        .images
        .iter()
        .zip(["agentview", "robot0_eye_in_hand"])
    {
        assert_eq!((img.camera.as_str(), img.height, img.width), (cam, 64, 64));
        assert_eq!(img.rgb.len(), 64 * 64 * 3);
        let (lo, hi) = (img.rgb.iter().min(), img.rgb.iter().max());
        assert!(hi > lo, "{cam}: blank frame");
    }
    assert_eq!(obs.frame.proprio.len(), libero::PROPRIO_DIM);
    // Same seed, same episode: frames and state repeat exactly (also after another episode:
    // the fixtures' placement follows the seed, see libero_env.reset).
    env.reset(&spec(9)).unwrap();
    let again = env.reset(&spec(53)).unwrap();
    assert_eq!(again.frame.sim_state, obs.frame.sim_state);
    for (a, b) in again.frame.images.iter().zip(&obs.frame.images) {
        assert!(a.rgb == b.rgb, "{}: same seed, different frame", a.camera);
    }
    let other = env.reset(&spec(4)).unwrap();
    assert_eq!(other.frame.sim_state, states[4]);

    // OOD shifts: lighting darkens, texture repaints floor / walls / table; the physics state is
    // untouched, the same (seed, shift) repeats, and `none` afterwards is the ID scene again.
    let shifted = |env: &mut Libero, shift: &str| {
        let spec = EpisodeSpec {
            seed: 4,
            shift: shift.parse().unwrap(),
        };
        env.reset(&spec).unwrap()
    };
    let mean = |o: &storm::envs::Observation, i: usize| {
        let px = &o.frame.images[i].rgb;
        px.iter().map(|&v| v as f64).sum::<f64>() / px.len() as f64
    };
    let dark = shifted(&mut env, "lighting:dark");
    assert_eq!(dark.frame.sim_state, other.frame.sim_state);
    assert!(env.episode_params()["diffuse_scale"].is_number());
    for i in 0..2 {
        assert!(mean(&dark, i) < 0.8 * mean(&other, i), "camera {i}: darker");
    }
    let tex = shifted(&mut env, "texture");
    assert_eq!(tex.frame.sim_state, other.frame.sim_state);
    let params = env.episode_params().clone();
    assert!(
        params["floor"].is_string() && params["table"].is_string(),
        "{params}"
    );
    let changed = |a: &[u8], b: &[u8]| {
        let n = a
            .chunks_exact(3)
            .zip(b.chunks_exact(3))
            .filter(|(p, q)| p.iter().zip(*q).any(|(x, y)| x.abs_diff(*y) > 10))
            .count();
        n as f64 / (a.len() / 3) as f64
    };
    let frac = changed(&tex.frame.images[0].rgb, &other.frame.images[0].rgb);
    assert!(
        frac > 0.1,
        "texture changed {frac:.3} of the agentview pixels"
    );
    let tex_again = shifted(&mut env, "texture");
    assert!(tex_again.frame.images[0].rgb == tex.frame.images[0].rgb);
    // Distractors: ten render-only objects in the agentview camera's view; physics unchanged.
    let many = shifted(&mut env, "distractors:hard");
    let objects = env.episode_params()["objects"].as_array().unwrap().clone();
    assert_eq!(objects.len(), 10);
    let drift = many
        .frame
        .sim_state
        .iter()
        .zip(&other.frame.sim_state)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        drift < 1e-9,
        "distractors changed the physics state by {drift}"
    );
    let frac = changed(&many.frame.images[0].rgb, &other.frame.images[0].rgb);
    assert!(
        frac > 0.01,
        "distractors changed {frac:.4} of the agentview pixels"
    );
    // After shifted episodes, `none` is the in-distribution scene again, pixel for pixel.
    let back = shifted(&mut env, "none");
    assert!(
        back.frame.images[0].rgb == other.frame.images[0].rgb,
        "ID scene restored"
    );
    env.reset(&spec(4)).unwrap();

    // Steps: zero actions leave the drawer open (no success); the horizon ends the episode.
    for t in 0..4 {
        let s = env.step(&[0.0; 7]).unwrap();
        assert!(!s.success, "step {t}");
        assert_eq!(s.done, t == 3);
    }
    let err = env.step(&[0.0; 7]).unwrap_err();
    assert!(matches!(err, EnvError::Usage { .. }), "{err}");

    // check_success through the bridge: close the drawer in the simulator state. Its joint
    // (`wooden_cabinet_1_top_level`) is qpos 37, i.e. index 38 of the flattened state (time
    // first); LIBERO counts it closed above 0.0 and the init states have it open (-0.16..-0.14).
    let obs = env.reset(&spec(0)).unwrap();
    let mut closed = obs.frame.sim_state.clone();
    assert!(
        (-0.16..=-0.14).contains(&closed[38]),
        "drawer open at start: {}",
        closed[38]
    );
    let (_, success) = env.set_sim_state(&obs.frame.sim_state).unwrap();
    assert!(!success);
    closed[38] = 0.004;
    let (seen, success) = env.set_sim_state(&closed).unwrap();
    assert!(success, "closed drawer satisfies the BDDL goal");
    assert!((seen.frame.sim_state[38] - 0.004).abs() < 1e-12);
    let s = env.step(&[0.0; 7]).unwrap();
    assert!(
        s.success_now && s.success,
        "success is reported by step and latched"
    );

    // Errors: wrong action size; a Python exception (a state of the wrong size) with its message.
    let err = env.step(&[0.0; 4]).unwrap_err();
    assert!(
        matches!(
            err,
            EnvError::ActionSize {
                expected: 7,
                got: 4,
                ..
            }
        ),
        "{err}"
    );
    let err = env.set_sim_state(&[0.0; 5]).unwrap_err();
    match &err {
        EnvError::Python { message, task, .. } => {
            assert!(message.contains("77 values, got 5"), "{message}");
            assert_eq!(task.as_deref(), Some(env.task_name()));
        }
        other => panic!("expected a Python error, got {other}"),
    }
    env.close();

    // Unknown tasks, by index and by name; a shift LIBERO does not have.
    let err = Libero::new(&LiberoConfig::new("libero_90", "90", 64))
        .err()
        .expect("index out of range")
        .to_string();
    assert!(err.contains("libero_90 has 90 tasks"), "{err}");
    let err = Libero::new(&LiberoConfig::new("libero_10", "open_the_fridge", 64))
        .err()
        .expect("unknown name")
        .to_string();
    assert!(
        err.contains("unknown libero_10 task 'open_the_fridge'"),
        "{err}"
    );
}

#[test]
fn rollout_and_tasks_run_from_the_cli() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(venv) = venv() else { return };
    let dir = std::env::temp_dir().join(format!("storm-libero-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let storm = || {
        let mut c = Command::new(env!("CARGO_BIN_EXE_storm"));
        c.arg("--python-venv").arg(&venv);
        c
    };
    let o = storm()
        .args(["tasks", "--env", "libero", "--suite", "libero_goal"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert_eq!(text.lines().count(), 10, "{text}");
    assert!(text.lines().all(|l| l.split('\t').count() == 3), "{text}");

    let (out, log) = (dir.join("episodes"), dir.join("rollouts.jsonl"));
    let o = storm()
        .args([
            "rollout",
            "--env",
            "libero",
            "--suite",
            "libero_90",
            "--task",
            "0",
            "--episodes",
            "2",
            "--policy",
            "random",
            "--horizon",
            "3",
            "--size",
            "32",
            "--shift",
            "lighting:bright",
            "--out",
        ])
        .arg(&out)
        .arg("--log")
        .arg(&log)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("0/2 episodes succeeded"), "{stdout}");
    let lines = common::read_jsonl(&log);
    assert_eq!(lines.len(), 3);
    assert_eq!(lines[1]["params"]["init_state"], 1);
    assert_eq!(lines[1]["shift"], "lighting:bright");
    assert!(lines[1]["params"]["diffuse_scale"].is_number());
    assert_eq!(lines[2]["success_rate"], 0.0);
    let store = EpisodeStore::open(&out).unwrap();
    assert_eq!(store.len(), 2);
    assert_eq!(store.info.env, "libero");
    let ep = store.load(0).unwrap();
    assert_eq!(ep.images("agentview").unwrap().dims(), &[3, 32, 32, 3]);
    assert_eq!(ep.actions().unwrap().dims(), &[3, 7]);
    assert_eq!(ep.proprio().unwrap().dims(), &[3, 8]);

    // LIBERO has no scripted expert: refused before any env is built.
    let o = storm()
        .args([
            "rollout",
            "--env",
            "libero",
            "--suite",
            "libero_90",
            "--task",
            "0",
            "--policy",
            "expert",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("MetaWorld only"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `rollout --out --masks` on LIBERO: the masks come from storm's segmentation renderer on
/// robosuite's model (rebuilt at every reset, as LIBERO reloads its model), grouped into the Panda,
/// the table and each object, and `discover --dataset episodes` scores them.
#[test]
fn instance_masks_on_libero_frames_are_recorded_and_scored() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(venv) = venv() else { return };
    let dir = std::env::temp_dir().join(format!("storm-libero-masks-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let s = |p: &std::path::Path| p.display().to_string();
    let out = dir.join("episodes");
    let o = Command::new(env!("CARGO_BIN_EXE_storm"))
        .arg("--python-venv")
        .arg(&venv)
        .args([
            "rollout",
            "--env",
            "libero",
            "--suite",
            "libero_90",
            "--task",
            "0",
        ])
        .args([
            "--episodes",
            "1",
            "--policy",
            "zero",
            "--horizon",
            "3",
            "--size",
            "64",
        ])
        .args(["--masks", "--out", &s(&out)])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let store = EpisodeStore::open(&out).unwrap();
    let ents = storm::data::episodes::read_mask_entities(&store.path(0).unwrap())
        .unwrap()
        .unwrap();
    let names: Vec<&str> = ents.iter().map(|e| e.name.as_str()).collect();
    for want in ["robot arm", "table", "wooden cabinet", "akita black bowl"] {
        assert!(names.contains(&want), "{names:?}");
    }
    assert!(ents[0].bodies.iter().all(|b| b.starts_with("robot0_")
        || b.starts_with("mount0_")
        || b.starts_with("gripper0_")));
    let ep = store.load(0).unwrap();
    let m = ep.masks("agentview").unwrap();
    assert_eq!(m.dims(), &[3, 64, 64]);
    let first: Vec<u8> = m.get(0).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let id = |n: &str| ents.iter().find(|e| e.name == n).unwrap().id;
    for n in ["robot arm", "table", "wooden cabinet"] {
        assert!(
            first.contains(&id(n)),
            "{n} not visible in the first agentview frame"
        );
    }

    // Scored by discover with an untrained module (the path, not a number).
    let synth = dir.join("synth");
    let run = dir.join("run");
    let (ok, _, err) = common::storm(&[
        "synth",
        "--out",
        &s(&synth),
        "--images",
        "60",
        "--size",
        "128",
    ]);
    assert!(ok, "{err}");
    let o = Command::new(env!("CARGO_BIN_EXE_storm"))
        .args([
            "pretrain",
            "--config",
            "configs/pretrain-cpu.toml",
            "--quiet",
            "--steps",
            "0",
        ])
        .args(["--data", &s(&synth), "--out", &s(&run)])
        .env("STORM_CACHE", dir.join("cache"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = dir.join("disc.json");
    let o = Command::new(env!("CARGO_BIN_EXE_storm"))
        .arg("--python-venv")
        .arg(&venv)
        .args([
            "discover",
            "--checkpoint",
            &s(&run),
            "--dataset",
            "episodes",
        ])
        .args([
            "--root",
            &s(&out),
            "--out",
            &s(&report),
            "--frame-stride",
            "1",
            "--overlays",
            "0",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(j["counts"]["images"], 3);
    assert_eq!(j["robot_arm_conditioned"], 3);
    let nouns = j["episodes"]["nouns"]
        .as_object()
        .unwrap()
        .values()
        .next()
        .unwrap()
        .clone();
    assert!(
        nouns.as_array().unwrap().iter().any(|n| n == "cabinet"),
        "{nouns}"
    );
    // "cabinet" is bound to "wooden cabinet": two bound slots per frame.
    assert_eq!(j["counts"]["conditioned_slots"], 6, "{j}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The shift grammar on LIBERO (tests/shifts.rs has MetaWorld's side, with every kind): the
/// original names draw the parameters recorded before the grammar, visual kinds leave the state
/// trajectory of a fixed action sequence unchanged while the robot's joint perturbation does
/// not, meshes repeat by seed and stand in view, and layout is refused.
#[test]
fn shift_kinds_are_seeded_and_visual_ones_leave_the_physics_alone() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(venv) = venv() else { return };
    python::start(Some(&venv)).expect("LIBERO venv starts");
    let mut cfg = LiberoConfig::new("libero_90", "0", 64);
    cfg.render.cameras = vec!["agentview".into()];
    cfg.settle_steps = 0;
    cfg.horizon = 6;
    let mut env = Libero::new(&cfg).unwrap();
    let at = |seed: u64, shift: &str| EpisodeSpec {
        seed,
        shift: shift.parse().unwrap(),
    };
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/shifts/libero-legacy-params.json");
    let recorded: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    for (key, want) in &recorded {
        let shift = key.rsplit('/').next().unwrap();
        env.reset(&at(4, shift)).unwrap();
        assert_eq!(env.episode_params(), want, "{key}");
    }
    let actions: Vec<[f32; 7]> = (0..5)
        .map(|t| {
            let t = t as f32;
            [
                (t * 0.7).sin(),
                (t * 0.3).cos(),
                -0.4,
                0.0,
                0.1,
                0.0,
                (t * 0.9).sin(),
            ]
        })
        .collect();
    let run = |env: &mut Libero, shift: &str| {
        let first = env.reset(&at(4, shift)).unwrap();
        let params = env.episode_params().clone();
        let mut states = vec![first.frame.sim_state.clone()];
        for a in &actions {
            states.push(env.step(a).unwrap().observation.frame.sim_state);
        }
        (states, first.frame.images[0].rgb.clone(), params)
    };
    let (id, id_rgb, _) = run(&mut env, "none");
    // Few settings: a LIBERO reset reloads the model (seconds; the meshes add ~10 s).
    for s in ["camera:pose=5", "noise:jpeg=3", "objects:medium"] {
        let (states, rgb, params) = run(&mut env, s);
        for (t, (a, b)) in states.iter().zip(&id).enumerate() {
            assert_eq!(a, b, "{s}: the state differs from ID at step {t}");
        }
        assert!(rgb != id_rgb, "{s}: the frame is the ID one");
        if s.starts_with("objects") {
            // Same seed, same scene; each mesh is drawn in the agentview frame (segmentation).
            let again = env.reset(&at(4, s)).unwrap();
            assert!(
                again.frame.images[0].rgb == rgb,
                "{s}: same seed, other frame"
            );
            assert_eq!(env.episode_params(), &params, "{s}");
            let placed = params["objects"].as_array().unwrap().len();
            let ids: Vec<u8> = env
                .mask_entities()
                .unwrap()
                .into_iter()
                .filter(|m| m.name == "distractor")
                .map(|m| m.id)
                .collect();
            let mask = &env.masks().unwrap()[0];
            let shown = ids
                .iter()
                .filter(|&&i| mask.iter().filter(|&&p| p == i).count() >= 2)
                .count();
            assert_eq!(shown, placed, "{s}: {shown} of {placed} meshes in view");
        }
    }
    let (states, _, _) = run(&mut env, "robot:joints=2");
    assert_ne!(states[0], id[0], "the joint perturbation moved nothing");
    let err = env.reset(&at(4, "layout:range=2")).unwrap_err().to_string();
    assert!(err.contains("layout"), "{err}");
    env.close();
}
