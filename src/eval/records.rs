//! An evaluation folder on disk:
//!
//! - `eval.json`: the [`Manifest`], what this evaluation is (policy, simulator settings, tasks,
//!   shifts, episodes, seeds, shard). A folder holds one evaluation: a run whose manifest differs
//!   is refused before any rollout, so records of two evaluations never mix.
//! - `episodes.jsonl`: one [`EpisodeRecord`] per finished attempt, appended as it finishes
//!   (`MetricsLog`), so an interrupted evaluation loses at most the episodes in flight. A resumed
//!   run skips every episode that succeeded or failed normally, and every episode whose attempts
//!   are used up; a line torn by a kill is dropped on open. Each line ends with a `crc32` field,
//!   the CRC-32 of the line as it reads without it: parsing alone catches a torn line, but not a
//!   digit changed on disk, which would silently change a success rate. Lines written before the
//!   field existed read unchecked. The process appending holds `.lock`, so a second evaluation
//!   started on the same folder is refused with the first one's pid instead of playing the same
//!   episodes twice.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::plan::{GridItem, Shard};
use super::sim::SimSettings;
use super::EvalError;
use crate::envs::Shift;
use crate::util::log::MetricsLog;

pub const MANIFEST: &str = "eval.json";
pub const RECORDS: &str = "episodes.jsonl";
/// The summaries written when an evaluation finishes (`Results::write`): derived from the
/// records, so a grown evaluation removes them until its larger grid is played.
pub const RESULTS_JSON: &str = "results.json";
pub const RESULTS_MD: &str = "results.md";
/// Bumped when the manifest or record layout changes.
pub const FORMAT: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: u32,
    /// The row name in result tables (the policy's name unless `--name` gave one).
    pub name: String,
    /// A fixed policy's name, or a policy folder's canonical path.
    pub policy: String,
    /// A policy folder's content hash (policy.json and weights): a retrained policy in the same
    /// folder is another evaluation. `None` for the fixed policies.
    #[serde(default)]
    pub policy_fingerprint: Option<String>,
    pub sim: SimSettings,
    /// The suite's name, or `tasks` when the tasks were listed on the command line.
    pub suite: String,
    pub tasks: Vec<String>,
    pub shifts: Vec<Shift>,
    pub episodes: usize,
    /// Episode k uses seed `seed_base + k`.
    pub seed_base: u64,
    pub stop_at_success: bool,
    /// Attempts per episode before it is counted as lost (crashes and exceptions retry).
    pub max_attempts: u32,
    pub shard: Shard,
    /// The matmul precision the learned policy ran at (`f32` in evaluations written before it
    /// was recorded); part of the identity: a bf16 evaluation is another evaluation.
    #[serde(default)]
    pub precision: crate::nn::Precision,
    /// Videos for the first `record` episodes per (task, shift); not part of the identity.
    pub record: usize,
    /// The learned policy's training seed (`train-policy --seed`), when its policy.json records
    /// one; `storm report` merges evaluations of one model's training seeds into one row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train_seed: Option<u64>,
}

impl Manifest {
    /// The fields that make two runs the same evaluation (all but `record`).
    fn identity(&self) -> serde_json::Map<String, Value> {
        let Value::Object(mut m) = serde_json::to_value(self).expect("manifest serialises") else {
            unreachable!("a struct serialises to an object")
        };
        m.remove("record");
        m
    }

    /// Top-level fields in which `self` and `other` differ, `record` aside.
    pub fn differences(&self, other: &Manifest) -> Vec<String> {
        let (a, b) = (self.identity(), other.identity());
        let mut keys: Vec<String> = a
            .keys()
            .chain(b.keys())
            .filter(|k| a.get(*k) != b.get(*k))
            .cloned()
            .collect();
        keys.sort();
        keys.dedup();
        keys
    }

    /// The same evaluation up to the shard: what `storm report` merges.
    pub fn same_evaluation(&self, other: &Manifest) -> bool {
        self.differences(other).iter().all(|k| k == "shard")
    }

    pub fn read(dir: &Path) -> Result<Self, EvalError> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(EvalError::io(&path))?;
        serde_json::from_str(&text).map_err(|e| EvalError::File {
            path,
            message: format!("not an evaluation manifest: {e}"),
        })
    }

    /// What `self` adds to `old` when it is `old` grown by tasks, shifts or episodes and nothing
    /// else (the policy, simulator, seeds and attempts the same, neither sharded): `None` when it
    /// is not such a growth. Episode k keeps seed `seed_base + k` whatever the grid, so every
    /// record of `old` is an episode of `self`, played as `self` would play it.
    pub fn growth_of(&self, old: &Manifest) -> Option<Vec<String>> {
        const GROWS: [&str; 3] = ["episodes", "shifts", "tasks"];
        // What `new` lists that `old` does not.
        fn beyond<T: PartialEq + std::fmt::Display>(new: &[T], old: &[T]) -> Vec<String> {
            new.iter()
                .filter(|x| !old.contains(x))
                .map(|x| x.to_string())
                .collect()
        }
        let diff = self.differences(old);
        // `shard` is not in GROWS, so past this check both manifests have the same shard.
        if diff.is_empty()
            || !diff.iter().all(|k| GROWS.contains(&k.as_str()))
            || self.shard != Shard::WHOLE
            || self.episodes < old.episodes
            || !beyond(&old.tasks, &self.tasks).is_empty()
            || !beyond(&old.shifts, &self.shifts).is_empty()
        {
            return None;
        }
        let mut added = Vec::new();
        for (what, more) in [
            ("tasks", beyond(&self.tasks, &old.tasks)),
            ("shifts", beyond(&self.shifts, &old.shifts)),
        ] {
            if !more.is_empty() {
                added.push(format!("{what} {}", more.join(", ")));
            }
        }
        if self.episodes > old.episodes {
            added.push(format!("episodes {}..{}", old.episodes, self.episodes));
        }
        Some(added)
    }

    /// Claim `dir` for this evaluation: create it with `eval.json`, accept it when it holds the
    /// same evaluation (a resume), or grow it when it holds this evaluation on fewer tasks,
    /// shifts or episodes (a column added to a finished table keeps the episodes already played).
    /// A folder holding anything else is refused.
    pub fn claim(&self, dir: &Path) -> Result<Claim, EvalError> {
        let path = dir.join(MANIFEST);
        if path.is_file() {
            let old = Self::read(dir)?;
            if let Some(added) = self.growth_of(&old) {
                // The old grid's summaries would outlive it if this run stops early.
                for name in [RESULTS_JSON, RESULTS_MD] {
                    let p = dir.join(name);
                    if p.exists() {
                        std::fs::remove_file(&p).map_err(EvalError::io(&p))?;
                    }
                }
                self.write(dir)?;
                return Ok(Claim::Grown(added));
            }
            let diff = self.differences(&old);
            if !diff.is_empty() {
                let show: Vec<String> = diff
                    .iter()
                    .map(|k| {
                        let (a, b) = (old.identity(), self.identity());
                        format!("{k}: {} there, {} now", short(&a[k]), short(&b[k]))
                    })
                    .collect();
                return Err(EvalError::File {
                    path,
                    message: format!(
                        "this folder holds the records of another evaluation ({}); use another \
                         --out (finished results are never overwritten)",
                        show.join("; ")
                    ),
                });
            }
            if old.record != self.record {
                // Only the video count changed: keep the new one for the rest of the run.
                self.write(dir)?;
            }
            return Ok(Claim::Resumed);
        }
        if dir.exists() {
            let mut entries = std::fs::read_dir(dir).map_err(EvalError::io(dir))?;
            if entries.next().is_some() {
                return Err(EvalError::File {
                    path: dir.to_path_buf(),
                    message: format!(
                        "not empty and has no {MANIFEST}: not an evaluation folder; use another --out"
                    ),
                });
            }
        }
        self.write(dir)?;
        Ok(Claim::New)
    }

    fn write(&self, dir: &Path) -> Result<(), EvalError> {
        let path = dir.join(MANIFEST);
        let text = serde_json::to_string_pretty(self).expect("manifest serialises");
        crate::util::fs::atomic_write(&path, text.as_bytes()).map_err(EvalError::io(&path))
    }
}

/// How [`Manifest::claim`] took its folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Claim {
    New,
    Resumed,
    /// The folder's evaluation grown by these (`tasks …`, `shifts …`, `episodes a..b`).
    Grown(Vec<String>),
}

fn short(v: &Value) -> String {
    let s = v.to_string();
    if s.len() > 80 {
        format!(
            "{}…",
            &s[..s.char_indices().nth(80).map_or(s.len(), |(i, _)| i)]
        )
    } else {
        s
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// The episode ran to its end (success or not): it counts.
    Ok,
    /// The simulator or the policy raised (a Python exception, a MuJoCo error): retried.
    Error,
    /// The worker process died during the episode: retried.
    Crashed,
}

/// One attempt at one episode, as `episodes.jsonl` holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub task: String,
    pub shift: Shift,
    pub episode: usize,
    pub seed: u64,
    /// 0 for the first attempt.
    pub attempt: u32,
    pub status: Status,
    /// Latched success within the horizon; always false unless `status` is `ok`.
    pub success: bool,
    pub success_step: Option<usize>,
    pub steps: usize,
    /// What the reset drew (shift parameters, LIBERO's init state).
    pub params: Value,
    pub wall_s: f64,
    /// Why the episode did not succeed: the horizon, the exception, the worker's exit.
    pub failure: Option<String>,
    /// The MP4 of this episode, relative to the evaluation folder.
    pub video: Option<String>,
    /// Its rerun recording (frames with the slot masks over them), relative to the folder; only
    /// a `rerun` build writes one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recording: Option<String>,
    pub worker: usize,
}

impl EpisodeRecord {
    pub fn key(&self) -> (String, Shift, usize) {
        (self.task.clone(), self.shift, self.episode)
    }

    /// A record for an attempt that did not run to its end.
    pub fn failed(
        item: &GridItem,
        attempt: u32,
        status: Status,
        why: String,
        worker: usize,
    ) -> Self {
        Self {
            task: item.task.clone(),
            shift: item.shift,
            episode: item.episode,
            seed: item.seed,
            attempt,
            status,
            success: false,
            success_step: None,
            steps: 0,
            params: Value::Object(Default::default()),
            wall_s: 0.0,
            failure: Some(why),
            video: None,
            recording: None,
            worker,
        }
    }
}

/// Where an item of the grid stands, given the records so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ItemState {
    /// It has an `ok` record.
    Done,
    /// Every attempt crashed or raised.
    Lost,
    /// To play, as attempt `next_attempt`.
    Todo { next_attempt: u32 },
}

/// The state of each of `items` (same order).
pub fn item_states(
    items: &[GridItem],
    records: &[EpisodeRecord],
    max_attempts: u32,
) -> Vec<ItemState> {
    let mut by_key: HashMap<(String, Shift, usize), (bool, u32)> = HashMap::new();
    for r in records {
        let e = by_key.entry(r.key()).or_insert((false, 0));
        e.0 |= r.status == Status::Ok;
        e.1 += (r.status != Status::Ok) as u32;
    }
    items
        .iter()
        .map(|it| match by_key.get(&it.key()) {
            Some((true, _)) => ItemState::Done,
            Some((false, failed)) if *failed >= max_attempts => ItemState::Lost,
            Some((false, failed)) => ItemState::Todo {
                next_attempt: *failed,
            },
            None => ItemState::Todo { next_attempt: 0 },
        })
        .collect()
}

/// Read `dir/episodes.jsonl` (empty when absent). A last line without its newline, torn by a
/// killed writer, is not a record and is left out; any other unreadable line is an error.
pub fn read_records(dir: &Path) -> Result<(Vec<EpisodeRecord>, bool), EvalError> {
    let path = dir.join(RECORDS);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok((Vec::new(), false)),
        Err(e) => return Err(EvalError::io(&path)(e)),
    };
    let torn = !text.is_empty() && !text.ends_with('\n');
    let complete = match text.rfind('\n') {
        Some(i) => &text[..=i],
        None => "",
    };
    let mut out = Vec::new();
    for (i, line) in complete.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let bad = |message: String| EvalError::File {
            path: path.clone(),
            message: format!("line {}: {message}", i + 1),
        };
        let body = match split_crc(line) {
            Some((body, want)) => {
                let got = crate::util::checksum::crc32(body.as_bytes());
                if got != want {
                    return Err(bad(format!(
                        "checksum {got:08x}, expected {want:08x}: the record was changed or damaged"
                    )));
                }
                format!("{body}}}")
            }
            None => line.to_string(),
        };
        out.push(
            serde_json::from_str(&body).map_err(|e| bad(format!("not an episode record: {e}")))?,
        );
    }
    Ok((out, torn))
}

/// The field a record line ends with: `{...,"crc32":N}`, N the CRC-32 of `{...` (the line up to
/// the comma), so that the check needs no JSON canonicalisation.
const CRC_FIELD: &str = ",\"crc32\":";

/// A record line's JSON without its checksum field (and without its closing brace) and the
/// checksum; None for a line written before checksums.
fn split_crc(line: &str) -> Option<(&str, u32)> {
    let line = line.trim_end();
    let at = line.rfind(CRC_FIELD)?;
    let digits = line[at + CRC_FIELD.len()..].strip_suffix('}')?;
    Some((&line[..at], digits.parse().ok()?))
}

/// `r` as one line of `episodes.jsonl`, checksum included (no newline).
fn record_line(r: &EpisodeRecord) -> String {
    let json = serde_json::to_string(r).expect("record serialises");
    let body = json.strip_suffix('}').expect("a record is a JSON object");
    format!(
        "{body}{CRC_FIELD}{}}}",
        crate::util::checksum::crc32(body.as_bytes())
    )
}

/// The append side of `episodes.jsonl`.
pub struct RecordLog {
    log: MetricsLog,
    _lock: crate::util::fs::DirLock,
}

impl RecordLog {
    /// Open `dir/episodes.jsonl` for appending, after dropping a torn last line; returns the
    /// records already there.
    pub fn open(dir: &Path) -> Result<(Self, Vec<EpisodeRecord>), EvalError> {
        let path: PathBuf = dir.join(RECORDS);
        let lock =
            crate::util::fs::DirLock::try_exclusive(dir, ".lock").map_err(|e| EvalError::File {
                path: dir.to_path_buf(),
                message: e.to_string(),
            })?;
        let (records, torn) = read_records(dir)?;
        if torn {
            let text = std::fs::read_to_string(&path).map_err(EvalError::io(&path))?;
            let keep = text.rfind('\n').map_or("", |i| &text[..=i]);
            crate::util::fs::atomic_write(&path, keep.as_bytes()).map_err(EvalError::io(&path))?;
        }
        let log = MetricsLog::append(&path).map_err(EvalError::io(&path))?;
        Ok((Self { log, _lock: lock }, records))
    }

    pub fn append(&mut self, r: &EpisodeRecord) -> Result<(), EvalError> {
        let path = self.log.path().to_path_buf();
        self.log
            .write_line(&record_line(r))
            .map_err(EvalError::io(&path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::plan::grid;

    fn rec(item: &GridItem, attempt: u32, status: Status) -> EpisodeRecord {
        let mut r = EpisodeRecord::failed(item, attempt, status, "x".into(), 0);
        r.failure = None;
        r
    }

    #[test]
    fn states_count_attempts_and_never_redo_finished_episodes() {
        let g = grid(&["t".into()], &[Shift::None], 3, 0);
        let records = vec![
            rec(&g[0], 0, Status::Ok),
            rec(&g[1], 0, Status::Crashed),
            rec(&g[2], 0, Status::Error),
            rec(&g[2], 1, Status::Crashed),
        ];
        assert_eq!(
            item_states(&g, &records, 2),
            vec![
                ItemState::Done,
                ItemState::Todo { next_attempt: 1 },
                ItemState::Lost
            ]
        );
    }

    #[test]
    fn a_torn_last_line_is_dropped_and_the_log_extends() {
        let dir = std::env::temp_dir().join(format!("storm-records-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let g = grid(&["t".into()], &[Shift::None], 2, 0);
        let line = serde_json::to_string(&rec(&g[0], 0, Status::Ok)).unwrap();
        std::fs::write(dir.join(RECORDS), format!("{line}\n{{\"task\":\"t\",\"sh")).unwrap();
        let (mut log, old) = RecordLog::open(&dir).unwrap();
        assert_eq!(old.len(), 1);
        log.append(&rec(&g[1], 0, Status::Ok)).unwrap();
        let (all, torn) = read_records(&dir).unwrap();
        assert!(!torn);
        assert_eq!(all.len(), 2);
        assert_eq!(all[1].episode, 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_changed_record_is_caught_and_old_lines_still_read() {
        let dir = std::env::temp_dir().join(format!("storm-records-crc-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let g = grid(&["t".into()], &[Shift::None], 2, 0);
        // A line of an evaluation written before checksums: no crc32 field.
        let old = serde_json::to_string(&rec(&g[0], 0, Status::Ok)).unwrap();
        std::fs::write(dir.join(RECORDS), format!("{old}\n")).unwrap();
        {
            let (mut log, before) = RecordLog::open(&dir).unwrap();
            assert_eq!(before.len(), 1);
            // A second evaluation on the folder while this one appends is refused.
            let err = RecordLog::open(&dir).err().expect("refused").to_string();
            assert!(
                err.contains(&format!("pid {}", std::process::id())),
                "{err}"
            );
            let mut r = rec(&g[1], 0, Status::Ok);
            r.steps = 120;
            log.append(&r).unwrap();
        }
        let (all, _) = read_records(&dir).unwrap();
        assert_eq!(all.len(), 2);
        assert_eq!(all[1].steps, 120);
        let text = std::fs::read_to_string(dir.join(RECORDS)).unwrap();
        assert!(text.lines().nth(1).unwrap().contains("\"crc32\":"));
        // One digit changed on disk: still valid JSON, no longer the record that was written.
        std::fs::write(
            dir.join(RECORDS),
            text.replace("\"steps\":120", "\"steps\":720"),
        )
        .unwrap();
        let err = read_records(&dir).unwrap_err().to_string();
        assert!(err.contains("line 2") && err.contains("checksum"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
