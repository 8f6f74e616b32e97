//! `storm data import --hdf5` through the binary, on files h5py writes here in LIBERO's layout
//! (scripts/create_dataset.py) and robomimic's own (dataset_states_to_obs.py): frame/state
//! alignment, success, task names, and refusals that leave nothing behind. Needs the venv from
//! `scripts/setup-python.sh` (h5py).

mod common;

use std::path::Path;

use common::{storm, tmp_dir};
use storm::data::episodes::EpisodeStore;

/// Writes `argv[1]` in `argv[2]`'s layout (`libero`, `robomimic`), with `argv[3]` a variant:
/// `ok`, `missing-camera` (demo_1 lacks the wrist camera), `raw` (no obs/, as
/// collect_demonstration.py writes). `states[k]` is filled with k, so alignment is visible; frame
/// pixels are (10 * demo + k, row, col).
const WRITER: &str = r#"
import json, sys, h5py, numpy as np
path, layout, variant = sys.argv[1:4]
T, H, W = 5, 4, 6
with h5py.File(path, "w") as f:
    d = f.create_group("data")
    if layout == "libero":
        d.attrs["env_name"] = "Libero_Kitchen_Tabletop_Manipulation"
        d.attrs["problem_info"] = json.dumps({"problem_name": "libero_kitchen_tabletop_manipulation",
            "domain_name": "robosuite", "language_instruction": "open the bottom drawer of the cabinet"})
        d.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Kitchen_Tabletop_Manipulation"})
        d.attrs["bddl_file_name"] = "chiliocosm/bddl_files/libero_90/KITCHEN_SCENE1_open_the_bottom_drawer_of_the_cabinet.bddl"
        d.attrs["macros_image_convention"] = "opengl"
    else:
        d.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {}})
        d.attrs["macros_image_convention"] = "opencv"
    for i in range(2):
        g = d.create_group(f"demo_{i}")
        g.attrs["num_samples"] = T
        img = np.zeros((T, H, W, 3), np.uint8)
        for t in range(T):
            for r in range(H):
                for c in range(W):
                    img[t, r, c] = (10 * i + t, r, c)
        if variant != "raw":
            o = g.create_group("obs")
            if layout == "libero":
                o["agentview_rgb"] = img
                if not (variant == "missing-camera" and i == 1):
                    o["eye_in_hand_rgb"] = img + 1
                o["ee_pos"] = np.full((T, 3), i + 0.5)
                o["ee_ori"] = np.zeros((T, 3))
                o["gripper_states"] = np.ones((T, 2))
                o["joint_states"] = np.zeros((T, 7))
            else:
                o["agentview_image"] = img
                o["robot0_eye_in_hand_image"] = img + 1
                o["robot0_eef_pos"] = np.full((T, 3), i + 0.5)
                # 90 degrees about z, (x, y, z, w): axis-angle (0, 0, pi/2).
                o["robot0_eef_quat"] = np.tile([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)], (T, 1))
                o["robot0_gripper_qpos"] = np.full((T, 2), 0.04)
                o["object"] = np.full((T, 10), 7.0)
        g["actions"] = np.tile(np.arange(7, dtype=np.float64), (T, 1)) * (i + 1)
        g["states"] = np.tile(np.arange(T, dtype=np.float64)[:, None], (1, 9))
        dones = np.zeros(T); dones[-1] = 1
        g["dones"] = dones
        if layout == "libero":
            # create_dataset.py: the last reward of every demo is 1.
            g["rewards"] = dones.copy()
        else:
            # robomimic: the env's sparse reward; demo_0 is solved from step 2, demo_1 never.
            g["rewards"] = np.array([0, 0, 1, 1, 1.0]) if i == 0 else np.zeros(T)
"#;

fn write(path: &Path, layout: &str, variant: &str) {
    let venv = storm::envs::python::resolve_venv(None).expect("venv from scripts/setup-python.sh");
    let st = std::process::Command::new(venv.join("bin/python"))
        .arg("-c")
        .arg(WRITER)
        .arg(path)
        .arg(layout)
        .arg(variant)
        .status()
        .unwrap();
    assert!(st.success());
}

fn import(file: &Path, out: &Path) -> (bool, String, String) {
    storm(&[
        "data",
        "import",
        "--hdf5",
        &file.display().to_string(),
        "--out",
        &out.display().to_string(),
    ])
}

fn sim_states(store: &EpisodeStore, i: usize) -> Vec<Vec<f64>> {
    store
        .load(i)
        .unwrap()
        .tensor("observation.sim_state")
        .unwrap()
        .to_vec2()
        .unwrap()
}

#[test]
fn libero_files_align_states_with_frames_and_name_the_task_from_the_bddl() {
    let dir = tmp_dir("hdf5-libero");
    // create_dataset.py's own output name: the suite, not the task.
    let file = dir.join("libero_90_demo.hdf5");
    write(&file, "libero", "ok");
    let out = dir.join("episodes");
    let (ok, stdout, err) = import(&file, &out);
    assert!(ok, "{err}");
    let task = "KITCHEN_SCENE1_open_the_bottom_drawer_of_the_cabinet";
    assert!(stdout.contains(task), "{stdout}");
    let store = EpisodeStore::open(&out).unwrap();
    assert_eq!(store.len(), 2);
    let ep = store.load(0).unwrap();
    assert_eq!(ep.meta.task, task);
    // Frame k was recorded after action k, in states[k+1]; the state after the last action is
    // not in the file.
    let sim = sim_states(&store, 0);
    for (k, row) in sim.iter().enumerate().take(4) {
        assert!(
            row.iter().all(|&x| x == (k + 1) as f64),
            "frame {k}: {row:?}"
        );
    }
    assert!(sim[4].iter().all(|x| x.is_nan()), "{:?}", sim[4]);
    assert_eq!(ep.meta.success_step, Some(4));
    assert!(ep.meta.shift_params["success_from"]
        .as_str()
        .unwrap()
        .contains("assumed successful"));
    // Rows reversed for the "opengl" convention: output row 0 is stored row 3.
    let px: Vec<u8> = ep
        .images("agentview")
        .unwrap()
        .get(2)
        .unwrap()
        .get(0)
        .unwrap()
        .get(0)
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(px, [2, 3, 0]);
}

#[test]
fn robomimic_layout_imports_with_success_from_rewards() {
    let dir = tmp_dir("hdf5-robomimic");
    let file = dir.join("image.hdf5");
    write(&file, "robomimic", "ok");
    let out = dir.join("episodes");
    let (ok, _, err) = import(&file, &out);
    assert!(ok, "{err}");
    let store = EpisodeStore::open(&out).unwrap();
    assert_eq!(store.info.cameras, ["agentview", "robot0_eye_in_hand"]);
    let (a, b) = (store.load(0).unwrap(), store.load(1).unwrap());
    assert_eq!(a.meta.task, "Lift");
    // Solved from the first positive reward; demo_1 ends with done = 1 but was never solved.
    assert_eq!(a.meta.success_step, Some(2));
    assert_eq!(b.meta.success_step, None);
    // robomimic renders frame k from states[k].
    let sim = sim_states(&store, 0);
    for (k, row) in sim.iter().enumerate() {
        assert!(row.iter().all(|&x| x == k as f64), "frame {k}: {row:?}");
    }
    // eef pos ‖ axis-angle of the quaternion ‖ gripper qpos: LIBERO's 8-d state.
    let p: Vec<Vec<f32>> = b.proprio().unwrap().to_vec2().unwrap();
    let want = [
        1.5,
        1.5,
        1.5,
        0.0,
        0.0,
        std::f32::consts::FRAC_PI_2,
        0.04,
        0.04,
    ];
    for (g, w) in p[0].iter().zip(want) {
        assert!((g - w).abs() < 1e-5, "{:?}", p[0]);
    }
    // "opencv" frames are copied as stored.
    let px: Vec<u8> = b
        .images("robot0_eye_in_hand")
        .unwrap()
        .get(3)
        .unwrap()
        .get(1)
        .unwrap()
        .get(5)
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(px, [14, 2, 6]);
}

#[test]
fn bad_files_are_one_line_and_leave_nothing_behind() {
    let dir = tmp_dir("hdf5-bad");
    let out = dir.join("episodes");
    let one_line = |err: &str| {
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(!err.contains("Traceback"), "{err}");
    };

    let missing = dir.join("missing.hdf5");
    let (ok, _, err) = import(&missing, &out);
    assert!(
        !ok && err.contains("missing.hdf5") && err.contains("no such file"),
        "{err}"
    );
    one_line(&err);

    let not_hdf5 = dir.join("notes.hdf5");
    std::fs::write(&not_hdf5, "not an hdf5 file").unwrap();
    let (ok, _, err) = import(&not_hdf5, &out);
    assert!(
        !ok && err.contains("notes.hdf5") && err.contains("HDF5"),
        "{err}"
    );
    one_line(&err);

    let camera = dir.join("camera_demo.hdf5");
    write(&camera, "libero", "missing-camera");
    let (ok, _, err) = import(&camera, &out);
    assert!(
        !ok && err.contains("data/demo_1/obs lacks eye_in_hand_rgb"),
        "{err}"
    );
    one_line(&err);

    let raw = dir.join("demo.hdf5");
    write(&raw, "libero", "raw");
    let (ok, _, err) = import(&raw, &out);
    assert!(
        !ok && err.contains("raw collection file") && err.contains("create_dataset.py"),
        "{err}"
    );
    one_line(&err);

    // No refusal wrote anything, not even the dataset folder.
    assert!(!out.exists());
}
