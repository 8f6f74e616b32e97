//! The statistics of `storm report`: McNemar's exact test against hand-computed values and
//! scipy's (tests/fixtures/stats-golden.json, made by scripts/stats-golden.py), the seed
//! bootstrap (deterministic, order-free, wider than pooling when shifts share seeds), pairing
//! (refused across different seeds), lost episodes in every table, a row merged from two
//! training seeds, and the PNG. Evaluation folders are written through the library's own
//! manifest and record writers, as `storm eval` writes them.

mod common;

use std::path::{Path, PathBuf};

use storm::envs::Shift;
use storm::eval::comparison::{p_text, panels, report_markdown, rows, summary, Setting};
use storm::eval::paired::{
    compare, mcnemar_exact, Outcome, SeedClusters, BOOTSTRAP_SEED, RESAMPLES,
};
use storm::eval::plan::{grid, Shard};
use storm::eval::records::{EpisodeRecord, Manifest, RecordLog, Status, FORMAT};
use storm::eval::results::Results;
use storm::eval::sim::SimSettings;
use storm::eval::stats::Rate;

const TASKS: [&str; 2] = ["a", "b"];
const SHIFTS: [Shift; 2] = [Shift::None, Shift::Texture];

/// An evaluation folder of `name` (4 episodes of tasks a, b under none and texture, seeds
/// `seed_base..seed_base + 4`): `outcome(task, shift, k)` is the success of episode k, `None`
/// for an episode lost (both of its attempts crashed).
fn write_eval(
    dir: &Path,
    name: &str,
    train_seed: Option<u64>,
    seed_base: u64,
    outcome: impl Fn(&str, Shift, usize) -> Option<bool>,
) -> PathBuf {
    let tasks: Vec<String> = TASKS.iter().map(|t| t.to_string()).collect();
    let m = Manifest {
        format: FORMAT,
        name: name.into(),
        policy: dir.join("policy").display().to_string(),
        policy_fingerprint: Some(format!("{:016x}", train_seed.unwrap_or(99))),
        precision: Default::default(),
        sim: SimSettings::resolve("metaworld", None, None, Some(32), None, Some(10)).unwrap(),
        suite: "test".into(),
        tasks: tasks.clone(),
        shifts: SHIFTS.to_vec(),
        episodes: 4,
        seed_base,
        stop_at_success: true,
        max_attempts: 2,
        shard: Shard::WHOLE,
        record: 0,
        train_seed,
    };
    m.claim(dir).unwrap();
    let (mut log, _) = RecordLog::open(dir).unwrap();
    for item in grid(&tasks, &SHIFTS, 4, seed_base) {
        match outcome(&item.task, item.shift, item.episode) {
            Some(success) => {
                let mut r = EpisodeRecord::failed(&item, 0, Status::Ok, String::new(), 0);
                r.success = success;
                r.failure = (!success).then(|| "horizon".to_string());
                log.append(&r).unwrap();
            }
            None => {
                for a in 0..2 {
                    let r = EpisodeRecord::failed(&item, a, Status::Crashed, "signal 9".into(), 0);
                    log.append(&r).unwrap();
                }
            }
        }
    }
    dir.to_path_buf()
}

/// The baseline: a/none 1100, b/none 1000, a/texture 0000, b/texture 0001.
fn base(t: &str, s: Shift, k: usize) -> Option<bool> {
    Some(match (t, s) {
        ("a", Shift::None) => k < 2,
        ("b", Shift::None) => k < 1,
        ("a", _) => false,
        _ => k == 3,
    })
}

/// Model m, training seed 0: a/none 1111, b/none 1110, a/texture 110 and episode 3 lost,
/// b/texture 1110.
fn m0(t: &str, s: Shift, k: usize) -> Option<bool> {
    match (t, s) {
        ("a", Shift::None) => Some(true),
        ("a", _) if k == 3 => None,
        ("a", _) => Some(k < 2),
        _ => Some(k < 3),
    }
}

/// Model m, training seed 1: a/none 1110, b/none 1100, a/texture 1000, b/texture 1100.
fn m1(t: &str, s: Shift, k: usize) -> Option<bool> {
    Some(match (t, s) {
        ("a", Shift::None) => k < 3,
        ("b", Shift::None) => k < 2,
        ("a", _) => k < 1,
        _ => k < 2,
    })
}

fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() < 1e-12, "{what}: {a} vs {b}");
}

#[test]
fn mcnemar_matches_hand_computed_values() {
    // b = 4, c = 0: 2 · 2⁻⁴ = 0.125; b = 5, c = 1: 2 · (1 + 6) / 64 = 0.21875;
    // b = 6, c = 0: 2 / 64 = 0.03125; b = 10, c = 10: a tie, 1.
    close(mcnemar_exact(4, 0), 0.125, "4/0");
    close(mcnemar_exact(5, 1), 0.21875, "5/1");
    close(mcnemar_exact(1, 5), 0.21875, "1/5");
    close(mcnemar_exact(6, 0), 0.03125, "6/0");
    assert_eq!(mcnemar_exact(10, 10), 1.0);
    assert_eq!(mcnemar_exact(0, 0), 1.0);
}

#[test]
fn mcnemar_matches_scipy() {
    let text = std::fs::read_to_string(common::fixture("stats-golden.json")).unwrap();
    let golden: serde_json::Value = serde_json::from_str(&text).unwrap();
    let cases = golden["mcnemar_exact"].as_array().unwrap();
    assert!(cases.len() >= 15);
    let mut tiny = 0;
    for c in cases {
        let (b, cc) = (c["b"].as_u64().unwrap(), c["c"].as_u64().unwrap());
        let want = c["p_value"].as_f64().unwrap();
        let got = mcnemar_exact(b as usize, cc as usize);
        let tol = 1e-9 * want.max(1e-300);
        assert!(
            (got - want).abs() <= tol,
            "b={b} c={cc}: {got} vs scipy {want}"
        );
        tiny += (want < 1e-10) as usize;
    }
    // The file reaches into the far tail (large n, one-sided counts), where sums underflow
    // unless computed with care.
    assert!(
        tiny >= 2,
        "golden cases should include p-values below 1e-10"
    );
}

#[test]
fn the_seed_bootstrap_is_reproducible_and_resamples_seeds_not_episodes() {
    // 20 seeds under three shifts, each seed succeeding under all of them or none (12 of 20):
    // the shifts repeat one draw, so the seed bootstrap must be about as wide as an interval
    // on 20 episodes, and wider than the Wilson interval of the 60 pooled episodes.
    let shifts = &Shift::OOD[..3];
    let mut obs = Vec::new();
    for seed in 0..20u64 {
        for &s in shifts {
            obs.push(("t", s, seed, (seed < 12) as u8 as f64));
        }
    }
    let c = SeedClusters::new(obs.clone());
    close(c.estimate().unwrap(), 0.6, "estimate");
    let [lo, hi] = c.interval(RESAMPLES, BOOTSTRAP_SEED).unwrap();
    assert!(lo < 0.6 && 0.6 < hi, "[{lo}, {hi}]");
    // Reproducible, and independent of the order of the observations.
    assert_eq!(c.report_interval(), Some([lo, hi]));
    let mut shuffled = obs.clone();
    shuffled.reverse();
    shuffled.rotate_left(7);
    assert_eq!(
        SeedClusters::new(shuffled).report_interval(),
        Some([lo, hi])
    );
    // Another generator seed draws other resamples, to about the same interval.
    let [lo2, hi2] = c.interval(RESAMPLES, BOOTSTRAP_SEED + 1).unwrap();
    assert!(
        (lo2 - lo).abs() < 0.06 && (hi2 - hi).abs() < 0.06,
        "[{lo2}, {hi2}]"
    );
    let pooled = Rate::new(36, 60);
    let per_seed = Rate::new(12, 20);
    let width = hi - lo;
    assert!(
        width > 1.15 * (pooled.hi.unwrap() - pooled.lo.unwrap()),
        "bootstrap {width} vs pooled Wilson"
    );
    assert!(
        (width - (per_seed.hi.unwrap() - per_seed.lo.unwrap())).abs() < 0.1,
        "bootstrap {width} vs Wilson on 20"
    );
}

fn outcomes(seed_base: u64, f: impl Fn(&str, Shift, usize) -> Option<bool>) -> Vec<Outcome> {
    let tasks: Vec<String> = TASKS.iter().map(|t| t.to_string()).collect();
    grid(&tasks, &SHIFTS, 4, seed_base)
        .into_iter()
        .map(|i| Outcome {
            success: f(&i.task, i.shift, i.episode),
            task: i.task,
            shift: i.shift,
            seed: i.seed,
        })
        .collect()
}

#[test]
fn pairing_matches_task_setting_and_seed_and_refuses_other_seeds() {
    let (b, m) = (outcomes(0, base), outcomes(0, m0));
    let id = compare(&[&m], &[&b], |s| s == Shift::None).unwrap();
    assert_eq!(
        (id.pairs, id.seeds, id.only_this, id.only_base),
        (8, 4, 4, 0)
    );
    close(id.p_value, 0.125, "ID p");
    close(id.difference, 0.5, "ID difference");
    // OOD: the lost a/texture episode 3 pairs with nothing.
    let ood = compare(&[&m], &[&b], |s| s != Shift::None).unwrap();
    assert_eq!((ood.pairs, ood.only_this, ood.only_base), (7, 5, 1));
    close(ood.p_value, 0.21875, "OOD p");
    // (2/3 + 1/2) / 2: a's pairs 1, 1, 0 against 0, 0, 0; b's 1, 1, 1, 0 against 0, 0, 0, 1.
    close(ood.difference, 7.0 / 12.0, "OOD difference");
    let [lo, hi] = ood.interval.unwrap();
    assert!(lo <= ood.difference && ood.difference <= hi);
    // Seeds 100..104 are other initial states: nothing pairs.
    let other = outcomes(100, base);
    assert!(compare(&[&m], &[&other], |_| true).is_none());
    // Overlapping seed ranges pair on the shared seeds only.
    let shifted = outcomes(2, base);
    assert_eq!(compare(&[&m], &[&shifted], |_| true).unwrap().seeds, 2);
}

#[test]
fn report_pairs_counts_lost_episodes_and_merges_training_seeds() {
    let root = common::tmp_dir("statistics-report");
    let dirs = vec![
        write_eval(&root.join("base"), "base", None, 0, base),
        write_eval(&root.join("m-0"), "m", Some(0), 0, m0),
        write_eval(&root.join("far"), "far", None, 100, base),
    ];
    let results = Results::from_dirs(&dirs).unwrap();
    let md = report_markdown(&results, Some("base"), "T", None).unwrap();
    // ID: m 87.5 vs base 37.5, b = 4, c = 0; OOD: m (2/3 + 3/4)/2 = 70.8 with the lost episode
    // out of n, paired difference +58.3, b = 5, c = 1. The far row shares no seed: no p.
    let p = |x: f64| p_text(x);
    assert!(
        md.contains(&format!(
            "| m | 87.5 (+50.0, p={}) | 70.8 (+58.3, p={}) | 1 of 16 |",
            p(0.125),
            p(0.21875)
        )),
        "{md}"
    );
    assert!(md.contains("| base | 37.5 | 12.5 | 0 of 16 |"), "{md}");
    assert!(
        md.contains("| far | 37.5 (+0.0, unpaired) | 12.5 (+0.0, unpaired) | 0 of 16 |"),
        "{md}"
    );
    assert!(md.contains("share no episode"), "{md}");
    assert!(!md.contains('~'), "{md}");
    // The paired table in full, and the per-setting cell with its lost episode.
    assert!(
        md.contains("| m (MetaWorld) | OOD | 7 | 4 | 5 | 1 | +58.3 ["),
        "{md}"
    );
    assert!(
        md.contains("| far (MetaWorld) | ID | 0 | 0 | – | – | unpaired: no shared episode | – |"),
        "{md}"
    );
    assert!(md.contains("n=7, 1 lost (+58.3, p="), "{md}");
    assert!(md.contains("McNemar's exact test"), "{md}");
    assert!(
        md.contains("percentile bootstrap over episode seeds"),
        "{md}"
    );

    // A second training seed of m: one row `m (2 seeds)`, mean ± sd over seeds, pooled pairs.
    let mut dirs2 = dirs[..2].to_vec();
    dirs2.push(write_eval(&root.join("m-1"), "m", Some(1), 0, m1));
    let results = Results::from_dirs(&dirs2).unwrap();
    let rows = rows(&results).unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1].label(), "m (2 seeds)");
    let id = summary(&rows[1], Setting::Id).unwrap();
    // Seed 0: 0.875, seed 1: (3/4 + 1/2)/2 = 0.625; sd = |0.875 − 0.625| / √2.
    assert_eq!(id.per_seed, vec![0.875, 0.625]);
    close(id.mean, 0.75, "mean over seeds");
    close(id.spread.unwrap(), 0.25 / 2f64.sqrt(), "sd over seeds");
    let md = report_markdown(&results, Some("base"), "T", None).unwrap();
    // Pooled ID pairs: b = 4 (seed 0) + 2 (seed 1), c = 0 → p = 2/64; difference 0.75 − 0.375.
    assert!(
        md.contains(&format!(
            "| m (2 seeds) | 75.0 ±17.7 (+37.5, p={}) |",
            p(0.03125)
        )),
        "{md}"
    );
    assert!(
        md.contains("| m (2 seeds) (MetaWorld) | ID | 16 | 4 | 6 | 0 | +37.5 ["),
        "{md}"
    );
    assert!(md.contains("(training seed 1) on test"), "{md}");
    assert!(md.contains("K seeds"), "{md}");
    let pan = panels(&results).unwrap();
    assert_eq!(
        pan[0].settings,
        vec!["none".to_string(), "texture".to_string()]
    );
    assert_eq!(pan[0].series[1].1[0].as_ref().unwrap().per_seed.len(), 2);
}

#[test]
fn training_seeds_that_cannot_be_told_apart_or_were_evaluated_differently_are_refused() {
    let root = common::tmp_dir("statistics-refused");
    // Two evaluations of `m` without a recorded training seed.
    let dirs = vec![
        write_eval(&root.join("x"), "m", None, 0, base),
        write_eval(&root.join("y"), "m", None, 0, m1),
    ];
    let results = Results::from_dirs(&dirs).unwrap();
    let e = rows(&results).unwrap_err().to_string();
    assert!(e.contains("without a recorded training seed"), "{e}");
    // The same training seed twice.
    let dirs = vec![
        write_eval(&root.join("s0"), "m", Some(3), 0, base),
        write_eval(&root.join("s1"), "m", Some(3), 0, m1),
    ];
    let e = rows(&Results::from_dirs(&dirs).unwrap())
        .unwrap_err()
        .to_string();
    assert!(e.contains("training seed 3"), "{e}");
    // Seeds evaluated on other episodes are not replicates of one evaluation.
    let dirs = vec![
        write_eval(&root.join("t0"), "m", Some(0), 0, base),
        write_eval(&root.join("t1"), "m", Some(1), 100, m1),
    ];
    let e = rows(&Results::from_dirs(&dirs).unwrap())
        .unwrap_err()
        .to_string();
    assert!(e.contains("differ in seed_base"), "{e}");
}

#[test]
fn storm_report_writes_a_png_beside_the_markdown() {
    let root = common::tmp_dir("statistics-png");
    let b = write_eval(&root.join("base"), "base", None, 0, base);
    let m = write_eval(&root.join("m-0"), "m", Some(0), 0, m0);
    let n = write_eval(&root.join("m-1"), "m", Some(1), 0, m1);
    let out = root.join("report.md");
    let (ok, _, err) = common::storm(&[
        "report",
        b.to_str().unwrap(),
        m.to_str().unwrap(),
        n.to_str().unwrap(),
        "--baseline",
        "base",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let md = std::fs::read_to_string(&out).unwrap();
    assert!(
        md.contains("![Success rate per setting](report.png)"),
        "{md}"
    );
    let img = image::open(root.join("report.png")).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (960, 420));
    // Not blank: white background, black axes and text, and each row's colour (the first two
    // Okabe–Ito colours) drawn.
    let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
    let total = (960 * 420) as usize;
    assert!(count([255, 255, 255]) > total / 2);
    assert!(count([255, 255, 255]) < total - 2000);
    assert!(count([0, 114, 178]) > 50, "first row not drawn");
    assert!(count([213, 94, 0]) > 50, "second row not drawn");
    // A bad baseline leaves neither file behind.
    let out2 = root.join("bad.md");
    let (ok, _, err) = common::storm(&[
        "report",
        b.to_str().unwrap(),
        "--baseline",
        "nope",
        "--out",
        out2.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("--baseline `nope`"), "{err}");
    assert!(!out2.exists() && !root.join("bad.png").exists());
}
