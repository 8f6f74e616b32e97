//! `storm eval` and `storm report` end to end through the binary, against the real MetaWorld
//! with the fixed policies: determinism, resume after a kill, a worker killed mid-episode, shards
//! merged, bad input refused before any rollout, videos. Short episodes (horizon 45, 32² images)
//! keep each evaluation to seconds; at horizon 45 the expert solves some reach-v3 episodes and
//! not others, so the outcomes are not all alike.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

fn storm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_storm"))
}

const BASE: &[&str] = &[
    "eval",
    "--tasks",
    "reach-v3",
    "--horizon",
    "45",
    "--size",
    "32",
];

/// `BASE` for `policy` into `out`; 3 episodes of `none` and `lighting:dark` unless `extra` says.
fn eval_cmd(out: &Path, policy: &str, extra: &[&str]) -> Command {
    let mut c = storm();
    c.args(BASE)
        .args(["--policy", policy, "--out"])
        .arg(out)
        .args(extra);
    if !extra.contains(&"--episodes") {
        c.args(["--episodes", "3"]);
    }
    if !extra.contains(&"--shifts") {
        c.args(["--shifts", "none,lighting:dark"]);
    }
    c
}

fn eval(out: &Path, policy: &str, extra: &[&str]) -> Output {
    eval_cmd(out, policy, extra).output().expect("run storm")
}

fn ok(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "storm failed: {err}");
    err
}

fn failed(o: &Output) -> String {
    assert!(!o.status.success(), "storm should have failed");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn results(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("results.json")).unwrap()
}

fn json(s: &str) -> Value {
    serde_json::from_str(s).unwrap()
}

/// The records that count (`ok`), keyed and without wall time / worker, sorted.
fn outcomes(dir: &Path) -> Vec<Value> {
    let mut v: Vec<Value> = common::read_jsonl(&dir.join("episodes.jsonl"))
        .into_iter()
        .filter(|r| r["status"] == "ok")
        .map(|mut r| {
            let o = r.as_object_mut().unwrap();
            o.remove("wall_s");
            o.remove("worker");
            o.remove("attempt");
            // The line's checksum covers the wall time too.
            o.remove("crc32");
            r
        })
        .collect();
    v.sort_by_key(|r| (r["shift"].to_string(), r["episode"].as_u64()));
    v
}

fn dir(name: &str) -> PathBuf {
    let d = common::tmp_dir(&format!("eval-{name}"));
    std::fs::remove_dir_all(&d).unwrap();
    d
}

#[test]
fn same_seeds_give_same_outcomes_and_a_killed_run_resumes_to_the_same_results() {
    let (a, b, c) = (dir("det-a"), dir("det-b"), dir("det-c"));
    ok(&eval(&a, "expert", &[]));
    ok(&eval(&b, "expert", &["--workers", "2"]));
    let ra = outcomes(&a);
    assert_eq!(ra.len(), 6);
    assert_eq!(ra, outcomes(&b), "same seeds, different outcomes");
    assert_eq!(results(&a), results(&b));
    // The horizon cuts some episodes: outcomes differ between episodes, so equality means something.
    let wins = ra.iter().filter(|r| r["success"] == true).count();
    assert!(wins > 0 && wins < 6, "{wins} of 6 succeeded: {ra:?}");
    // Shift parameters come from the seed and are recorded.
    let dark: Vec<&Value> = ra
        .iter()
        .filter(|r| r["shift"] == "lighting:dark")
        .collect();
    assert!(
        dark[0]["params"]["diffuse_scale"].is_number(),
        "{:?}",
        dark[0]
    );
    assert_ne!(dark[0]["params"], dark[1]["params"]);
    let r = json(&results(&a));
    assert_eq!(r["totals"]["finished"], 6);
    assert!(r["definitions"][1]
        .as_str()
        .unwrap()
        .starts_with("OOD = mean over"));

    // Kill the evaluation after its first finished episode, then resume it.
    let mut child = eval_cmd(&c, "expert", &[])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let log = c.join("episodes.jsonl");
    let t0 = Instant::now();
    while std::fs::read_to_string(&log).map_or(0, |t| t.lines().count()) < 1 {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no episode finished"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let before = std::fs::read_to_string(&log).unwrap().lines().count();
    assert!(before < 6, "killed too late to test anything");
    assert!(!c.join("results.json").exists());
    let err = ok(&eval(&c, "expert", &[]));
    assert!(err.contains(&format!("resuming: {before} of 6")), "{err}");
    assert_eq!(results(&c), results(&a));
    // No episode was played twice.
    assert_eq!(outcomes(&c).len(), 6);
    // A second resume has nothing to do and changes nothing.
    let err = ok(&eval(&c, "expert", &[]));
    assert!(err.contains("resuming: 6 of 6"), "{err}");
    assert_eq!(outcomes(&c).len(), 6);
}

#[test]
fn a_finished_evaluation_grows_by_a_shift_and_episodes_playing_only_the_new_ones() {
    let (whole, grown) = (dir("grow-whole"), dir("grow-grown"));
    ok(&eval(&whole, "expert", &[]));
    ok(&eval(
        &grown,
        "expert",
        &["--episodes", "2", "--shifts", "none"],
    ));
    let first = outcomes(&grown);
    assert_eq!(first.len(), 2);
    assert!(grown.join("results.json").exists());
    // The same command with a shift column and an episode more, killed as soon as it has grown
    // the folder: the smaller grid's results are gone, not left beside the larger manifest.
    let mut child = eval_cmd(&grown, "expert", &[])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !std::fs::read_to_string(grown.join("eval.json"))
        .is_ok_and(|t| t.contains("lighting:dark"))
    {
        assert!(t0.elapsed() < Duration::from_secs(120), "never grew");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("adds shifts lighting:dark; episodes 2..3"),
        "{err}"
    );
    let before = std::fs::read_to_string(grown.join("episodes.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert!(before < 6, "killed too late to test anything");
    assert!(!grown.join("results.json").exists());
    assert!(!grown.join("results.md").exists());
    // Rerun: the finished episodes are kept, the new ones played, and the whole is the run that
    // had them all from the start.
    let err = ok(&eval(&grown, "expert", &[]));
    assert!(err.contains(&format!("resuming: {before} of 6")), "{err}");
    let all = outcomes(&grown);
    assert_eq!(all.len(), 6, "no episode played twice");
    assert!(first.iter().all(|r| all.contains(r)));
    assert_eq!(all, outcomes(&whole));
    assert_eq!(results(&grown), results(&whole));
    let m = json(&std::fs::read_to_string(grown.join("eval.json")).unwrap());
    assert_eq!(m["episodes"], 3);
}

#[test]
fn a_worker_killed_mid_episode_is_recorded_and_retried_never_counted() {
    let (clean, crash, lost) = (dir("clean"), dir("crash"), dir("lost"));
    ok(&eval(&clean, "expert", &[]));
    // Episode 1 aborts the worker process (SIGABRT) at its third step, on the first attempt.
    let o = eval_cmd(&crash, "expert", &[])
        .env("STORM_EVAL_TEST_ABORT", "1")
        .output()
        .unwrap();
    ok(&o);
    let all = common::read_jsonl(&crash.join("episodes.jsonl"));
    let crashed: Vec<&Value> = all.iter().filter(|r| r["status"] == "crashed").collect();
    assert_eq!(crashed.len(), 2, "episode 1 of both shifts: {all:?}");
    assert!(crashed
        .iter()
        .all(|r| r["success"] == false && r["episode"] == 1));
    assert!(
        crashed[0]["failure"].as_str().unwrap().contains("SIGABRT"),
        "{:?}",
        crashed[0]
    );
    assert_eq!(outcomes(&crash), outcomes(&clean));
    let r = json(&results(&crash));
    assert_eq!(r["totals"]["retried"], 2);
    assert_eq!(r["totals"]["lost"], 0);
    assert_eq!(
        r["cells"],
        json(&results(&clean))["cells"].clone().tap_retried(1)
    );
    let md = std::fs::read_to_string(crash.join("results.md")).unwrap();
    assert!(md.contains("6 of 6 finished, 2 retried, 0 lost"), "{md}");

    // Aborting on every attempt: the episode is lost after --max-attempts, not a success.
    let o = eval_cmd(&lost, "expert", &["--max-attempts", "2"])
        .env("STORM_EVAL_TEST_ABORT", "1:always")
        .output()
        .unwrap();
    ok(&o);
    let r = json(&results(&lost));
    assert_eq!(r["totals"]["lost"], 2);
    assert_eq!(r["totals"]["finished"], 4);
    for c in r["cells"].as_array().unwrap() {
        assert_eq!(c["rate"]["n"], 2);
        assert_eq!(c["lost"], 1);
    }
    let crashes = common::read_jsonl(&lost.join("episodes.jsonl"))
        .into_iter()
        .filter(|r| r["status"] == "crashed")
        .count();
    assert_eq!(crashes, 4);
}

/// `retried` set to `n` in every cell that had a crashed episode (episode 1 of each cell).
trait TapRetried {
    fn tap_retried(self, n: u64) -> Value;
}

impl TapRetried for Value {
    fn tap_retried(mut self, n: u64) -> Value {
        for c in self.as_array_mut().unwrap() {
            c["retried"] = n.into();
        }
        self
    }
}

/// A suite file as a user writes one: the grid of [`BASE`] with its default shifts and episodes.
fn tiny_suite(dir: &Path) -> PathBuf {
    let p = dir.join("tiny.toml");
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(
        &p,
        "description = \"reach, 2 settings\"\nenv = \"metaworld\"\ntasks = [\"reach-v3\"]\n\
         shifts = [\"none\", \"lighting:dark\"]\nepisodes = 3\nhorizon = 45\n",
    )
    .unwrap();
    p
}

#[test]
fn shards_from_the_slurm_script_merged_by_report_equal_the_unsharded_run() {
    let root = dir("shards");
    let suite = tiny_suite(&root);
    let suite = suite.to_str().unwrap();
    let whole = root.join("whole");
    let mut c = storm();
    c.args([
        "eval", "--policy", "expert", "--suite", suite, "--size", "32", "--out",
    ])
    .arg(&whole);
    ok(&c.output().unwrap());
    // The job-array script, as Slurm would run its two array tasks (one with 2 workers).
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/eval-slurm.sh");
    for (i, cpus) in [(0, "1"), (1, "2")] {
        let o = Command::new("bash")
            .arg(&script)
            .args(["expert", suite])
            .arg(root.join("array"))
            .args(["--size", "32"])
            .env("STORM", env!("CARGO_BIN_EXE_storm"))
            .env("SLURM_ARRAY_TASK_COUNT", "2")
            .env("SLURM_ARRAY_TASK_ID", i.to_string())
            .env("SLURM_CPUS_PER_TASK", cpus)
            .output()
            .unwrap();
        ok(&o);
    }
    let (s0, s1) = (root.join("array/shard-0"), root.join("array/shard-1"));
    assert_eq!(common::read_jsonl(&s0.join("episodes.jsonl")).len(), 3);
    let zero = root.join("zero");
    let mut c = storm();
    c.args([
        "eval", "--policy", "zero", "--suite", suite, "--size", "32", "--out",
    ])
    .arg(&zero);
    ok(&c.output().unwrap());
    let (md, j) = (root.join("report.md"), root.join("report.json"));
    let o = storm()
        .arg("report")
        .args([&s1, &s0, &zero])
        .args(["--baseline", "zero", "--out"])
        .arg(&md)
        .arg("--json")
        .arg(&j)
        .output()
        .unwrap();
    ok(&o);
    let merged = json(&std::fs::read_to_string(&j).unwrap());
    let w = json(&results(&whole));
    assert_eq!(merged[0]["cells"], w["cells"]);
    assert_eq!(merged[0]["id"], w["id"]);
    assert_eq!(merged[0]["ood"], w["ood"]);
    assert_eq!(merged[0]["shards"].as_array().unwrap().len(), 2);
    let text = std::fs::read_to_string(&md).unwrap();
    assert!(
        text.contains("| Visual model | MetaWorld ID ↑ | MetaWorld OOD ↑ |"),
        "{text}"
    );
    assert!(text.contains("| zero | 0.0 | 0.0 |"), "{text}");
    // The expert's ID rate, with its delta to the zero policy on the same 3 seeds: paired.
    let id = 100.0 * w["id"]["mean"].as_f64().unwrap();
    assert!(
        text.contains(&format!("| expert | {id:.1} (+{id:.1}, p=")),
        "{text}"
    );
    // The same shard twice is refused.
    let o = storm()
        .arg("report")
        .args([&s0, &s0])
        .arg("--out")
        .arg(&md)
        .output()
        .unwrap();
    assert!(failed(&o).contains("given twice"));
}

#[test]
fn bad_input_is_refused_before_any_rollout() {
    let d = dir("bad");
    ok(&eval(&d, "zero", &["--episodes", "1", "--shifts", "none"]));
    let before = std::fs::read_to_string(d.join("episodes.jsonl")).unwrap();
    // Another policy into the same folder: refused, naming the difference, records untouched.
    let err = failed(&eval(
        &d,
        "random",
        &["--episodes", "1", "--shifts", "none"],
    ));
    assert!(err.contains("another evaluation"), "{err}");
    assert!(err.contains("policy"), "{err}");
    // More episodes into a sharded run is not a growth (the shards would deal the grid anew).
    let err = failed(&eval(
        &d,
        "zero",
        &["--episodes", "2", "--shifts", "none", "--shard", "0/2"],
    ));
    assert!(err.contains("episodes: 1 there, 2 now"), "{err}");
    assert!(err.contains("shard"), "{err}");
    // Fewer shifts than the folder holds is another evaluation too.
    let g = dir("bad-grown");
    ok(&eval(&g, "zero", &["--episodes", "1"]));
    let err = failed(&eval(&g, "zero", &["--episodes", "1", "--shifts", "none"]));
    assert!(
        err.contains("another evaluation") && err.contains("shifts"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(d.join("episodes.jsonl")).unwrap(),
        before
    );
    // A folder that is not an evaluation.
    let other = dir("other");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("notes.txt"), "x").unwrap();
    let err = failed(&eval(&other, "zero", &[]));
    assert!(err.contains("not an evaluation folder"), "{err}");
    let fresh = dir("fresh");
    let mut c = storm();
    c.args(["eval", "--policy", "zero", "--tasks", "reach-v9", "--out"])
        .arg(&fresh);
    let err = failed(&c.output().unwrap());
    assert!(err.contains("unknown MetaWorld task `reach-v9`"), "{err}");
    let mut c = storm();
    c.args(["eval", "--policy", "zero", "--tasks", "reach-v3"])
        .args(["--shifts", "none,fog", "--out"])
        .arg(&fresh);
    let err = failed(&c.output().unwrap());
    assert!(err.contains("invalid shift `fog`"), "{err}");
    let mut c = storm();
    c.args(["eval", "--policy", "greedy", "--tasks", "reach-v3", "--out"])
        .arg(&fresh);
    assert!(failed(&c.output().unwrap()).contains("expected one of expert, zero, random"));
    let mut c = storm();
    c.args([
        "eval",
        "--policy",
        "zero",
        "--suite",
        "metaworld11",
        "--out",
    ])
    .arg(&fresh);
    assert!(failed(&c.output().unwrap()).contains("unknown suite `metaworld11`"));
    assert!(!fresh.exists(), "a refused evaluation left a folder");
}

#[test]
fn record_keeps_the_first_episodes_as_mp4() {
    let d = dir("video");
    ok(&eval(
        &d,
        "expert",
        &["--record", "1", "--shifts", "none", "--episodes", "2"],
    ));
    let recs = common::read_jsonl(&d.join("episodes.jsonl"));
    let with: Vec<&Value> = recs.iter().filter(|r| !r["video"].is_null()).collect();
    assert_eq!(with.len(), 1);
    assert_eq!(with[0]["episode"], 0);
    let mp4 = d.join(with[0]["video"].as_str().unwrap());
    let bytes = std::fs::read(&mp4).unwrap();
    // An ISO media file: an `ftyp` box first.
    assert_eq!(&bytes[4..8], b"ftyp", "{}", mp4.display());
    assert!(bytes.len() > 1000);
    // A rerun build also keeps it as a recording next to the MP4; the default build writes none
    // and says nothing of one.
    let rec = &with[0]["recording"];
    if cfg!(feature = "rerun") {
        let rrd = d.join(rec.as_str().expect("a recording"));
        assert_eq!(rrd.extension().unwrap(), "rrd");
        assert_eq!(
            &std::fs::read(&rrd).unwrap()[..4],
            b"RRF2",
            "{}",
            rrd.display()
        );
    } else {
        assert!(rec.is_null(), "{rec}");
        assert!(!mp4.with_extension("rrd").exists());
    }
}
