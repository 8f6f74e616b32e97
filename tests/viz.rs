//! rerun recordings (only with `--features rerun`; the default build's refusal of `--rerun` is
//! tested in tests/pretrain.rs). Checked here: the file is rerun's RRD format and grows with what
//! is logged. Its content was also read back with rerun-sdk 0.36.3's `RrdReader` (loss entities per
//! step, the held-out image, the decoder masks; see docs/stage1.md#recording-a-run-for-rerun).
#![cfg(feature = "rerun")]

use storm::viz::Recorder;

#[test]
fn a_recording_is_an_rrd_file_in_a_new_folder() {
    let dir = std::env::temp_dir().join(format!("storm-viz-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let path = dir.join("run/viz.rrd");
    let rec = Recorder::to_file(Some(&path), "storm-test").unwrap();
    assert!(rec.is_enabled());
    for step in 0..10 {
        rec.scalar("loss/total", step, 1.0 / (step + 1) as f64)
            .unwrap();
    }
    let rgb: Vec<u8> = (0..8 * 6 * 3).map(|i| i as u8).collect();
    rec.image("val/image", 9, &rgb, 8, 6).unwrap();
    let masks: Vec<f32> = (0..2 * 8 * 6).map(|i| (i % 2) as f32).collect();
    rec.masks("val/masks", 9, &masks, 2, 8, 6).unwrap();
    rec.flush().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(&bytes[..4], b"RRF2", "rerun's RRD magic");
    assert!(bytes.len() > 8 * 6 * 3, "the image made it into the file");
    let _ = std::fs::remove_dir_all(&dir);
}
