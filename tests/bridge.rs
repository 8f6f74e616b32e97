//! The simulator bridge against the real MetaWorld (no mocks): episodes, seeding, shifts,
//! rendering, errors. Needs the venv from `scripts/setup-python.sh` (./.venv or $STORM_VENV).

use std::sync::Mutex;

use storm::envs::metaworld::{self, MetaWorld, MetaWorldConfig};
use storm::envs::render::RenderPreset;
use storm::envs::{nouns, python, Env, EnvError, EpisodeSpec, Observation, RenderConfig, Shift};

/// One env-heavy test at a time: the 2-core CI box gains nothing from running them together.
static SERIAL: Mutex<()> = Mutex::new(());

fn start() -> std::sync::MutexGuard<'static, ()> {
    let guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    python::start(None).expect("venv from scripts/setup-python.sh");
    guard
}

fn env(task: &str, size: usize) -> MetaWorld {
    let render = RenderConfig::new(vec!["corner4".into()], size, size, RenderPreset::Fast);
    MetaWorld::new(&MetaWorldConfig::new(task, render)).expect("env")
}

fn spec(seed: u64, shift: Shift) -> EpisodeSpec {
    EpisodeSpec { seed, shift }
}

/// Run the scripted expert to success; returns (steps, every state, first observation).
fn expert_run(
    env: &mut MetaWorld,
    spec: &EpisodeSpec,
) -> (Option<usize>, Vec<Vec<f64>>, Observation) {
    let first = env.reset(spec).unwrap();
    let mut states = vec![first.frame.state.clone()];
    for t in 0..500 {
        let a = env.expert_action().unwrap();
        let s = env.step(&a).unwrap();
        states.push(s.observation.frame.state.clone());
        if s.success {
            return (Some(t + 1), states, first);
        }
        assert!(!s.done);
    }
    (None, states, first)
}

/// Pixels (of 3 channels) that differ by more than 10 in some channel.
fn changed_pixels(a: &[u8], b: &[u8]) -> usize {
    a.chunks_exact(3)
        .zip(b.chunks_exact(3))
        .filter(|(p, q)| p.iter().zip(*q).any(|(x, y)| x.abs_diff(*y) > 10))
        .count()
}

#[test]
fn a_real_episode_renders_steps_and_succeeds() {
    let _g = start();
    let mut e = env("pick-place-v3", 96);
    let obs = e.reset(&spec(1, Shift::None)).unwrap();
    assert_eq!(
        obs.instruction.as_ref(),
        "pick up the puck and place it at the goal"
    );
    let img = &obs.frame.images[0];
    assert_eq!(
        (img.camera.as_str(), img.height, img.width, img.rgb.len()),
        ("corner4", 96, 96, 96 * 96 * 3)
    );
    assert!(img.rgb.iter().any(|&v| v != img.rgb[0]), "blank frame");
    assert_eq!(obs.frame.proprio.len(), 4);
    assert_eq!(obs.frame.state.len(), 39);
    // Goal-observable: the goal slot is filled (the experts need it).
    assert!(obs.frame.state[36..39].iter().any(|&g| g != 0.0));
    let mut last = obs.clone();
    let mut solved_at = None;
    for t in 0..500 {
        let a = e.expert_action().unwrap();
        assert_eq!(a.len(), 4);
        let s = e.step(&a).unwrap();
        assert!(s.reward.is_finite());
        if s.success && solved_at.is_none() {
            solved_at = Some(t + 1);
        }
        if solved_at.is_some() {
            // Latched: stays true after the first success.
            assert!(s.success);
        }
        last = s.observation;
        if solved_at.map(|n| t + 1 >= n + 5).unwrap_or(false) {
            break;
        }
    }
    let n = solved_at.expect("the expert solves pick-place");
    assert!(n < 200, "{n} steps");
    // The robot moved the puck: the image changed.
    assert!(changed_pixels(&obs.frame.images[0].rgb, &last.frame.images[0].rgb) > 50);
    e.close();
}

#[test]
fn seeds_fix_the_initial_state_and_different_seeds_differ() {
    let _g = start();
    let mut a = env("push-v3", 64);
    let first = a.reset(&spec(5, Shift::None)).unwrap();
    a.step(&[0.5, 0.0, 0.0, 0.0]).unwrap();
    let again = a.reset(&spec(5, Shift::None)).unwrap();
    assert_eq!(first.frame.state, again.frame.state);
    assert_eq!(first.frame.images, again.frame.images);
    let other = a.reset(&spec(6, Shift::None)).unwrap();
    // Object (4:7) and goal (36:39) positions come from the seed.
    assert_ne!(first.frame.state[4..7], other.frame.state[4..7]);
    assert_ne!(first.frame.state[36..39], other.frame.state[36..39]);
    a.close();
}

#[test]
fn the_expert_succeeds_under_every_shift_and_every_shift_changes_the_pixels() {
    let _g = start();
    let mut e = env("pick-place-v3", 96);
    let id_spec = spec(11, Shift::None);
    let (id_steps, id_states, id_first) = expert_run(&mut e, &id_spec);
    let id_steps = id_steps.expect("ID success");
    let id_rgb = id_first.frame.images[0].rgb.clone();
    for shift in Shift::OOD {
        let (steps, states, first) = expert_run(&mut e, &spec(11, shift));
        assert_eq!(
            steps,
            Some(id_steps),
            "{shift}: expert result differs from ID"
        );
        // The shift is visual only: the physics follows the same trajectory (render-only
        // distractors may reorder contacts, hence a tolerance rather than equality).
        let dev = states
            .iter()
            .zip(&id_states)
            .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
            .fold(0.0, f64::max);
        assert!(dev < 1e-6, "{shift}: state deviates by {dev}");
        let changed = changed_pixels(&first.frame.images[0].rgb, &id_rgb);
        assert!(changed > 15, "{shift}: only {changed} pixels changed");
        // Seeded: the same seed draws the same scene, another seed another one.
        let same = e.reset(&spec(11, shift)).unwrap();
        assert_eq!(
            same.frame.images[0].rgb, first.frame.images[0].rgb,
            "{shift}"
        );
        assert!(!e.shift_params().is_null());
    }
    let other = e
        .reset(&spec(
            12,
            Shift::Distractors(storm::envs::shifts::DistractorLevel::Hard),
        ))
        .unwrap();
    let mine = e
        .reset(&spec(
            11,
            Shift::Distractors(storm::envs::shifts::DistractorLevel::Hard),
        ))
        .unwrap();
    assert_ne!(other.frame.images[0].rgb, mine.frame.images[0].rgb);
    let objects = e.shift_params()["objects"]
        .as_array()
        .expect("objects")
        .len();
    assert_eq!(objects, 10);
    // The in-distribution scene comes back exactly, in the same process.
    let back = e.reset(&id_spec).unwrap();
    assert_eq!(back.frame.images[0].rgb, id_rgb);
    e.close();
}

#[test]
fn two_envs_in_one_thread_keep_their_own_frames() {
    let _g = start();
    let mut a = env("pick-place-v3", 64);
    let before = a.reset(&spec(3, Shift::None)).unwrap().frame.images[0]
        .rgb
        .clone();
    let mut b = env("drawer-open-v3", 64);
    b.reset(&spec(3, Shift::None)).unwrap();
    b.step(&[0.0, 0.0, 0.0, 0.0]).unwrap();
    let after = a.reset(&spec(3, Shift::None)).unwrap().frame.images[0]
        .rgb
        .clone();
    assert_eq!(
        before, after,
        "rendering env b corrupted env a's frame (Metaworld#448)"
    );
    a.close();
    b.close();
}

#[test]
fn default_render_recipe_differs_from_fast() {
    let _g = start();
    let mut fast = env("reach-v3", 64);
    let r = RenderConfig::new(vec!["corner4".into()], 64, 64, RenderPreset::Default);
    let mut slow = MetaWorld::new(&MetaWorldConfig::new("reach-v3", r)).unwrap();
    let f = fast.reset(&spec(0, Shift::None)).unwrap();
    let s = slow.reset(&spec(0, Shift::None)).unwrap();
    assert_eq!(f.frame.state, s.frame.state);
    assert!(
        changed_pixels(&f.frame.images[0].rgb, &s.frame.images[0].rgb) > 20,
        "shadows/MSAA had no effect"
    );
    fast.close();
    slow.close();
}

#[test]
fn errors_name_the_task_and_the_cause() {
    let _g = start();
    let render = RenderConfig::new(vec!["corner2".into()], 64, 64, RenderPreset::Fast);

    let unknown = MetaWorld::new(&MetaWorldConfig::new("pick-place-v9", render.clone()))
        .err()
        .unwrap();
    assert!(matches!(unknown, EnvError::UnknownTask { .. }));
    let msg = unknown.to_string();
    assert!(
        msg.contains("pick-place-v9")
            && msg.contains("pick-place-v3")
            && msg.contains("window-close-v3"),
        "{msg}"
    );

    // An exception raised inside the Python env arrives as one line, its traceback kept aside
    // (for --verbose).
    let bad_cam = RenderConfig::new(vec!["nosuchcam".into()], 64, 64, RenderPreset::Fast);
    let py = MetaWorld::new(&MetaWorldConfig::new("reach-v3", bad_cam))
        .err()
        .unwrap();
    let msg = py.to_string();
    assert!(matches!(py, EnvError::Python { .. }), "{msg}");
    assert!(
        msg.contains("ValueError") && msg.contains("nosuchcam") && msg.contains("corner2"),
        "{msg}"
    );
    assert!(!msg.contains('\n'), "{msg}");
    let tb = py.traceback().unwrap_or_default();
    assert!(
        tb.contains("metaworld_env.py") && tb.contains("Traceback"),
        "{tb}"
    );
    assert!(msg.contains("(task reach-v3)"), "{msg}");

    let mut cfg = MetaWorldConfig::new("reach-v3", render);
    cfg.horizon = 3;
    let mut e = MetaWorld::new(&cfg).unwrap();
    let early = e.step(&[0.0; 4]).err().unwrap().to_string();
    assert!(early.contains("before reset"), "{early}");
    e.reset(&spec(0, Shift::None)).unwrap();
    let size = e.step(&[0.0, 0.0, 0.0]).err().unwrap();
    assert!(
        matches!(
            size,
            EnvError::ActionSize {
                expected: 4,
                got: 3,
                ..
            }
        ),
        "{size}"
    );
    assert!(size.to_string().contains("reach-v3"));
    for _ in 0..2 {
        assert!(!e.step(&[0.0; 4]).unwrap().done);
    }
    assert!(e.step(&[0.0; 4]).unwrap().done);
    assert!(e.step(&[0.0; 4]).is_err(), "stepping past the horizon");
    e.close();

    // A venv of another Python version is refused before it can half-load.
    let other = std::env::temp_dir().join(format!("storm-venv39-{}", std::process::id()));
    std::fs::create_dir_all(other.join("lib/python3.9/site-packages")).unwrap();
    std::fs::write(
        other.join("pyvenv.cfg"),
        "home = /usr/bin\nversion = 3.9.18\n",
    )
    .unwrap();
    let wrong = python::start(Some(&other)).err().unwrap();
    let msg = wrong.to_string();
    assert!(matches!(wrong, EnvError::BadVenv { .. }), "{msg}");
    assert!(
        msg.contains("3.9.18") && msg.contains(python::PYTHON_VERSION),
        "{msg}"
    );
    std::fs::remove_dir_all(&other).unwrap();

    let missing = python::start(Some(std::path::Path::new("/nonexistent/venv")))
        .err()
        .unwrap();
    let msg = missing.to_string();
    assert!(matches!(missing, EnvError::NoVenv { .. }), "{msg}");
    assert!(
        msg.contains("/nonexistent/venv") && msg.contains("setup-python.sh"),
        "{msg}"
    );
}

#[test]
fn nouns_of_five_instructions() {
    let _g = start();
    let cases: [(&str, &[&str]); 5] = [
        (
            "pick up the puck and place it at the goal",
            &["puck", "goal", "robot arm"],
        ),
        (
            "push the mug under the coffee machine",
            &["mug", "coffee machine", "robot arm"],
        ),
        (
            "pick up the hammer and hit the nail into the wall",
            &["hammer", "nail", "wall", "robot arm"],
        ),
        (
            "grasp the stick and pull the box with it",
            &["stick", "box", "robot arm"],
        ),
        ("pull the drawer open", &["drawer", "robot arm"]),
    ];
    for (text, want) in cases {
        assert_eq!(nouns::nouns(text).unwrap(), want, "{text}");
    }
    // Every task's instruction yields at least one noun besides the robot.
    for (task, text) in metaworld::instructions() {
        let n = nouns::nouns(text).unwrap();
        assert!(
            n.len() >= 2 && n.last().map(String::as_str) == Some(nouns::ROBOT),
            "{task}: {n:?}"
        );
    }
}

#[test]
fn the_instruction_table_matches_metaworld() {
    let _g = start();
    // Every MetaWorld v3 task builds; the table has exactly those names.
    let names = metaworld::task_names().unwrap();
    let mut names = names;
    names.sort();
    let table: Vec<String> = metaworld::instructions().keys().cloned().collect();
    assert_eq!(names, table);
}

/// Write a LIBERO-style robomimic file with h5py (the real library, the exact layout of
/// LIBERO's scripts/create_dataset.py), with frames whose pixel values encode (demo, t, row, col).
fn write_robomimic(path: &std::path::Path) {
    let venv = python::resolve_venv(None).unwrap();
    let script = r#"
import json, sys, h5py, numpy as np
T, H, W = 5, 4, 6
with h5py.File(sys.argv[1], "w") as f:
    d = f.create_group("data")
    d.attrs["env_name"] = "Libero_Kitchen_Tabletop_Manipulation"
    d.attrs["problem_info"] = json.dumps({"problem_name": "libero_kitchen_tabletop_manipulation",
        "domain_name": "robosuite", "language_instruction": "open the top drawer of the cabinet"})
    d.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Kitchen_Tabletop_Manipulation"})
    d.attrs["bddl_file_name"] = "KITCHEN_SCENE10_open_the_top_drawer_of_the_cabinet.bddl"
    d.attrs["num_demos"] = 2
    d.attrs["total"] = 2 * T
    d.attrs["macros_image_convention"] = "opengl"
    for i in range(2):
        g = d.create_group(f"demo_{i}")
        g.attrs["num_samples"] = T
        g.attrs["model_file"] = "<mujoco/>"
        g.attrs["init_state"] = np.zeros(10)
        o = g.create_group("obs")
        img = np.zeros((T, H, W, 3), np.uint8)
        for t in range(T):
            for r in range(H):
                for c in range(W):
                    img[t, r, c] = (100 * i + 10 * t, r, c)
        o["agentview_rgb"] = img
        o["eye_in_hand_rgb"] = img + 1
        o["ee_pos"] = np.full((T, 3), i + 0.5)
        o["ee_ori"] = np.zeros((T, 3))
        o["gripper_states"] = np.ones((T, 2))
        o["joint_states"] = np.arange(T * 7, dtype=np.float64).reshape(T, 7)
        g["actions"] = np.tile(np.arange(7, dtype=np.float64), (T, 1)) * (i + 1)
        g["states"] = np.zeros((T, 12))
        g["robot_states"] = np.zeros((T, 9))
        g["rewards"] = np.array([0, 0, 0, 0, 1.0])
        g["dones"] = np.array([0, 0, 0, 0, 1])
"#;
    let st = std::process::Command::new(venv.join("bin/python"))
        .arg("-c")
        .arg(script)
        .arg(path)
        .status()
        .unwrap();
    assert!(st.success());
}

#[test]
fn robomimic_hdf5_demos_import_into_episodes() {
    let _g = start();
    let dir = std::env::temp_dir().join(format!("storm-hdf5-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("KITCHEN_SCENE10_open_the_top_drawer_of_the_cabinet_demo.hdf5");
    write_robomimic(&file);
    let out = dir.join("episodes");
    let r = storm::envs::hdf5::import_robomimic(&file, &out, &Default::default()).unwrap();
    assert_eq!((r.episodes, r.frames), (2, 10));
    // The same import from the command line, and the result through `data inspect`.
    let cli_out = dir.join("episodes-cli");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_storm"))
        .args(["data", "import", "--hdf5"])
        .arg(&file)
        .arg("--out")
        .arg(&cli_out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("imported 2 episodes (10 frames)"));
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_storm"))
        .args(["data", "inspect", "--format", "episodes", "--root"])
        .arg(&cli_out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout)
        .contains("KITCHEN_SCENE10_open_the_top_drawer_of_the_cabinet"));
    assert_eq!(r.task, "KITCHEN_SCENE10_open_the_top_drawer_of_the_cabinet");
    let store = storm::data::episodes::EpisodeStore::open(&out).unwrap();
    assert_eq!(store.len(), 2);
    assert_eq!(store.info.env, "libero");
    assert_eq!(store.info.cameras, ["agentview", "robot0_eye_in_hand"]);
    let ep = store.load(1).unwrap();
    assert_eq!(ep.meta.instruction, "open the top drawer of the cabinet");
    assert_eq!(ep.meta.success_step, Some(4));
    let img = ep.images("agentview").unwrap();
    assert_eq!(img.dims(), &[5, 4, 6, 3]);
    // "opengl" files hold the bottom row first: output pixel (r, c) is stored pixel (H-1-r, c),
    // the orientation of the live LIBERO env (a 180° turn would mirror the scene).
    let px: Vec<u8> = img
        .get(2)
        .unwrap()
        .get(0)
        .unwrap()
        .get(0)
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(px, [120, 3, 0]);
    let wrist: Vec<u8> = ep
        .images("robot0_eye_in_hand")
        .unwrap()
        .get(2)
        .unwrap()
        .get(3)
        .unwrap()
        .get(5)
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(wrist, [121, 1, 6]);
    let state: Vec<Vec<f32>> = ep.proprio().unwrap().to_vec2().unwrap();
    assert_eq!(state[0], [1.5, 1.5, 1.5, 0.0, 0.0, 0.0, 1.0, 1.0]);
    let actions: Vec<Vec<f32>> = ep.actions().unwrap().to_vec2().unwrap();
    assert_eq!(actions[3], [0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0]);
    // The other low-dim keys (here joint_states) form the environment state.
    let env_state: Vec<Vec<f64>> = ep
        .tensor("observation.environment_state")
        .unwrap()
        .to_vec2()
        .unwrap();
    assert_eq!(env_state[1], [7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0]);
    std::fs::remove_dir_all(&dir).unwrap();
}
