//! Success rates from episode records: per (task, shift) with its Wilson 95% interval and n,
//! the ID and OOD means, `results.json` / `results.md` of one evaluation, and the merged tables
//! of `storm report` (rows = visual models, columns = simulator × {ID, OOD}: the layout of the
//! paper's Table II, and of Tables III / IV when only MetaWorld runs are merged; then the same
//! rows per setting, so that one shift's collapse is not averaged away in OOD).
//!
//! Definitions (written into every table):
//! - ID = the mean over tasks of the success rate with shift `none`.
//! - OOD = the mean over the shifts other than `none` of each shift's mean over tasks.
//! - The interval of the ID mean and of a setting's mean is the Wilson interval of the pooled
//!   episodes (exact for the mean when every cell has the same n, as a finished evaluation has).
//! - The interval of the OOD mean is a percentile bootstrap over episode seeds
//!   ([`super::paired`]): the same seed under every shift is one draw of initial states, not
//!   several independent episodes, so pooling the shifts' episodes would overstate n.
//! - Only episodes that ran to their end count; crashed or raising attempts are retried and, when
//!   every attempt failed, the episode is lost: reported, never counted as a success or a failure.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::paired::{success_interval, Outcome};
use super::plan::{grid, Shard};
use super::records::{
    item_states, EpisodeRecord, ItemState, Manifest, Status, RESULTS_JSON, RESULTS_MD,
};
use super::stats::Rate;
use super::EvalError;
use crate::envs::Shift;

pub const ID_DEFINITION: &str = "ID = mean over tasks of the success rate without a shift";
pub const OOD_DEFINITION: &str =
    "OOD = mean over the visual shifts (every setting but `none`) of each shift's mean over tasks";
pub const INTERVAL_DEFINITION: &str =
    "intervals: Wilson 95% (for the ID and a setting's mean, over \
     the pooled episodes of its cells); for OOD, a percentile bootstrap over episode seeds (each \
     seed with all its shifts; 2000 resamples)";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub task: String,
    pub shift: Shift,
    /// Over the episodes that ran to their end.
    pub rate: Rate,
    /// Episodes of this cell in the evaluated shards.
    pub planned: usize,
    /// Episodes that needed more than one attempt.
    pub retried: usize,
    /// Episodes whose every attempt crashed or raised.
    pub lost: usize,
}

/// A mean over cells (see the module doc).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Mean {
    /// Mean of the per-cell (ID) or per-shift (OOD) means, as a fraction.
    pub mean: Option<f64>,
    /// All episodes of those cells pooled, with its Wilson interval.
    pub pooled: Rate,
    /// Episodes of those cells lost (every attempt crashed or raised): not in `pooled.n`.
    #[serde(default)]
    pub lost: usize,
    /// For OOD: the seed-bootstrap 95% interval of `mean`, shown instead of the pooled Wilson.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bootstrap: Option<[f64; 2]>,
}

impl Mean {
    /// The interval a table shows: the bootstrap's where there is one, else the pooled Wilson.
    pub fn interval(&self) -> Option<(f64, f64)> {
        match self.bootstrap {
            Some([lo, hi]) => Some((lo, hi)),
            None => self.pooled.lo.zip(self.pooled.hi),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Totals {
    pub planned: usize,
    pub finished: usize,
    pub retried: usize,
    pub lost: usize,
}

/// The results of one evaluation (all its shards that were given).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Results {
    pub name: String,
    pub policy: String,
    pub env: String,
    pub suite: String,
    pub seeds: [u64; 2],
    /// The shards these results cover (`0/1` for an unsharded run).
    pub shards: Vec<Shard>,
    pub cells: Vec<Cell>,
    /// Per shift, the mean over tasks.
    pub per_shift: Vec<(Shift, Mean)>,
    pub id: Option<Mean>,
    pub ood: Option<Mean>,
    pub totals: Totals,
    pub definitions: [String; 3],
    /// The training seed of the evaluated policy (`train-policy --seed`), when it recorded one:
    /// evaluations of one visual model trained with different seeds merge into one report row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train_seed: Option<u64>,
    /// Every finished or lost episode of the grid, what paired comparisons match on.
    #[serde(skip)]
    pub outcomes: Vec<Outcome>,
    /// The evaluation's manifest (of its first shard).
    #[serde(skip)]
    pub manifest: Option<Manifest>,
}

impl Results {
    /// Results of the runs `runs` (manifest, records), which must be shards of one evaluation.
    pub fn from_runs(runs: &[(Manifest, Vec<EpisodeRecord>)]) -> Result<Self, EvalError> {
        let (m, _) = runs
            .first()
            .ok_or_else(|| EvalError::Usage("no evaluation to summarise".into()))?;
        for (o, _) in &runs[1..] {
            if !m.same_evaluation(o) {
                return Err(EvalError::Usage(format!(
                    "`{}` and `{}` are different evaluations (they differ in {}), not shards of one",
                    m.name,
                    o.name,
                    m.differences(o).join(", ")
                )));
            }
        }
        let shards: BTreeSet<(usize, usize)> = runs
            .iter()
            .map(|(r, _)| (r.shard.index, r.shard.count))
            .collect();
        let counts: BTreeSet<usize> = shards.iter().map(|s| s.1).collect();
        if counts.len() > 1 {
            return Err(EvalError::Usage(format!(
                "`{}`: shards of different splits ({:?}) cannot be merged",
                m.name, counts
            )));
        }
        let full = grid(&m.tasks, &m.shifts, m.episodes, m.seed_base);
        let mut items = Vec::new();
        for &(index, count) in &shards {
            items.extend(Shard { index, count }.take(full.clone()));
        }
        let records: Vec<EpisodeRecord> = runs.iter().flat_map(|(_, r)| r.clone()).collect();
        let states = item_states(&items, &records, m.max_attempts);
        let mut ok: HashMap<(String, Shift, usize), bool> = HashMap::new();
        let mut tried: HashMap<(String, Shift, usize), usize> = HashMap::new();
        for r in &records {
            if r.status == Status::Ok {
                ok.entry(r.key()).or_insert(r.success);
            } else {
                *tried.entry(r.key()).or_default() += 1;
            }
        }
        let outcomes: Vec<Outcome> = items
            .iter()
            .zip(&states)
            .filter_map(|(it, st)| {
                let success = match st {
                    ItemState::Done => Some(ok[&it.key()]),
                    ItemState::Lost => None,
                    ItemState::Todo { .. } => return None,
                };
                Some(Outcome {
                    task: it.task.clone(),
                    shift: it.shift,
                    seed: it.seed,
                    success,
                })
            })
            .collect();
        let mut cells = Vec::new();
        for t in &m.tasks {
            for &s in &m.shifts {
                let (mut n, mut succ, mut planned, mut retried, mut lost) = (0, 0, 0, 0, 0);
                for (it, st) in items.iter().zip(&states) {
                    if &it.task != t || it.shift != s {
                        continue;
                    }
                    planned += 1;
                    retried += tried.contains_key(&it.key()) as usize;
                    match st {
                        ItemState::Done => {
                            n += 1;
                            succ += ok[&it.key()] as usize;
                        }
                        ItemState::Lost => lost += 1,
                        ItemState::Todo { .. } => {}
                    }
                }
                cells.push(Cell {
                    task: t.clone(),
                    shift: s,
                    rate: Rate::new(succ, n),
                    planned,
                    retried,
                    lost,
                });
            }
        }
        let per_shift: Vec<(Shift, Mean)> = m
            .shifts
            .iter()
            .map(|&s| (s, mean_of(cells.iter().filter(|c| c.shift == s))))
            .collect();
        let id = per_shift
            .iter()
            .find(|(s, _)| *s == Shift::None)
            .map(|(_, m)| m.clone());
        let ood_cells: Vec<&Cell> = cells.iter().filter(|c| c.shift != Shift::None).collect();
        let ood = (!ood_cells.is_empty()).then(|| {
            let means: Vec<f64> = per_shift
                .iter()
                .filter(|(s, _)| *s != Shift::None)
                .filter_map(|(_, m)| m.mean)
                .collect();
            Mean {
                mean: (!means.is_empty()).then(|| means.iter().sum::<f64>() / means.len() as f64),
                pooled: pooled(ood_cells.iter().copied()),
                lost: ood_cells.iter().map(|c| c.lost).sum(),
                bootstrap: success_interval(&[&outcomes], |s| s != Shift::None),
            }
        });
        let totals = Totals {
            planned: cells.iter().map(|c| c.planned).sum(),
            finished: cells.iter().map(|c| c.rate.n).sum(),
            retried: cells.iter().map(|c| c.retried).sum(),
            lost: cells.iter().map(|c| c.lost).sum(),
        };
        Ok(Self {
            name: m.name.clone(),
            policy: m.policy.clone(),
            env: m.sim.env.clone(),
            suite: m.suite.clone(),
            seeds: [m.seed_base, m.seed_base + m.episodes as u64],
            shards: shards
                .into_iter()
                .map(|(index, count)| Shard { index, count })
                .collect(),
            cells,
            per_shift,
            id,
            ood,
            totals,
            definitions: [
                ID_DEFINITION.into(),
                OOD_DEFINITION.into(),
                INTERVAL_DEFINITION.into(),
            ],
            train_seed: m.train_seed,
            outcomes,
            manifest: Some(m.clone()),
        })
    }

    /// The results of evaluation folders (`storm eval --out`): the shards of one evaluation
    /// (manifests equal but for the shard) are merged, in the order the folders are given.
    pub fn from_dirs(dirs: &[std::path::PathBuf]) -> Result<Vec<Self>, EvalError> {
        let mut groups: Vec<Vec<(Manifest, Vec<EpisodeRecord>)>> = Vec::new();
        for d in dirs {
            let m = Manifest::read(d)?;
            let (records, _) = super::records::read_records(d)?;
            match groups.iter_mut().find(|g| g[0].0.same_evaluation(&m)) {
                Some(g) => {
                    if g.iter().any(|(o, _)| o.shard == m.shard) {
                        return Err(EvalError::File {
                            path: d.clone(),
                            message: format!("shard {} of `{}` is given twice", m.shard, m.name),
                        });
                    }
                    g.push((m, records))
                }
                None => groups.push(vec![(m, records)]),
            }
        }
        groups.iter().map(|g| Self::from_runs(g)).collect()
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("results serialise") + "\n"
    }

    /// `results.md`: a task × shift table of rates with intervals and n, the means, the counts.
    pub fn markdown(&self) -> String {
        let shifts: Vec<Shift> = self.per_shift.iter().map(|(s, _)| *s).collect();
        let mut md = format!(
            "# {} on {} ({}, seeds {}..{})\n\nSuccess rate (%) [Wilson 95% interval] and n, per \
             task and setting. {ID_DEFINITION}; {OOD_DEFINITION}; {INTERVAL_DEFINITION}.\n\n",
            self.name, self.suite, self.env, self.seeds[0], self.seeds[1]
        );
        md.push_str("| task |");
        for s in &shifts {
            md.push_str(&format!(" {s} |"));
        }
        md.push_str("\n|---|");
        md.push_str(&"---|".repeat(shifts.len()));
        md.push('\n');
        let tasks: Vec<&String> = {
            let mut seen = Vec::new();
            for c in &self.cells {
                if !seen.contains(&&c.task) {
                    seen.push(&c.task);
                }
            }
            seen
        };
        for t in tasks {
            md.push_str(&format!("| {t} |"));
            for s in &shifts {
                let c = self
                    .cells
                    .iter()
                    .find(|c| &c.task == t && c.shift == *s)
                    .expect("one cell per task and shift");
                md.push_str(&format!(" {} |", cell_text(c)));
            }
            md.push('\n');
        }
        md.push_str("| **mean** |");
        for (_, m) in &self.per_shift {
            md.push_str(&format!(" **{}** |", mean_text(m)));
        }
        md.push_str("\n\n");
        let opt = |m: &Option<Mean>| m.as_ref().map_or("–".to_string(), mean_text);
        md.push_str(&format!(
            "**ID {}** · **OOD {}** · episodes: {} of {} finished, {} retried, {} lost{}\n",
            opt(&self.id),
            opt(&self.ood),
            self.totals.finished,
            self.totals.planned,
            self.totals.retried,
            self.totals.lost,
            if self.shards.len() == 1 && self.shards[0].count == 1 {
                String::new()
            } else {
                format!(
                    " (shards {})",
                    self.shards
                        .iter()
                        .map(Shard::to_string)
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            }
        ));
        md
    }

    /// Write `results.json` and `results.md` into `dir`, atomically.
    pub fn write(&self, dir: &Path) -> Result<(), EvalError> {
        for (name, text) in [
            (RESULTS_JSON, self.to_json()),
            (RESULTS_MD, self.markdown()),
        ] {
            let p = dir.join(name);
            crate::util::fs::atomic_write(&p, text.as_bytes()).map_err(EvalError::io(&p))?;
        }
        Ok(())
    }
}

fn pooled<'a>(cells: impl Iterator<Item = &'a Cell>) -> Rate {
    let (s, n) = cells.fold((0, 0), |(s, n), c| (s + c.rate.successes, n + c.rate.n));
    Rate::new(s, n)
}

fn mean_of<'a>(cells: impl Iterator<Item = &'a Cell> + Clone) -> Mean {
    let rates: Vec<f64> = cells.clone().filter_map(|c| c.rate.rate).collect();
    Mean {
        mean: (!rates.is_empty()).then(|| rates.iter().sum::<f64>() / rates.len() as f64),
        pooled: pooled(cells.clone()),
        lost: cells.map(|c| c.lost).sum(),
        bootstrap: None,
    }
}

/// A fraction in percent, one decimal.
pub fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

/// `n=…`, with the lost episodes beside it when there are any (they are not in n).
fn n_text(n: usize, lost: usize) -> String {
    match lost {
        0 => format!("n={n}"),
        l => format!("n={n}, {l} lost"),
    }
}

fn cell_text(c: &Cell) -> String {
    let r = &c.rate;
    match (r.rate, r.lo, r.hi) {
        (Some(p), Some(lo), Some(hi)) => format!(
            "{} [{}, {}] {}",
            pct(p),
            pct(lo),
            pct(hi),
            n_text(r.n, c.lost)
        ),
        _ => format!("– {}", n_text(0, c.lost)),
    }
}

/// A mean with its interval (bootstrap or pooled Wilson), n and lost episodes.
pub fn mean_text(m: &Mean) -> String {
    match (m.mean, m.interval()) {
        (Some(p), Some((lo, hi))) => format!(
            "{} [{}, {}] {}",
            pct(p),
            pct(lo),
            pct(hi),
            n_text(m.pooled.n, m.lost)
        ),
        _ => format!("– {}", n_text(0, m.lost)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::plan::GridItem;
    use crate::eval::sim::SimSettings;

    fn manifest(name: &str, shard: Shard) -> Manifest {
        Manifest {
            format: 1,
            name: name.into(),
            policy: name.into(),
            policy_fingerprint: None,
            precision: Default::default(),
            sim: SimSettings::resolve("metaworld", None, None, Some(32), None, Some(10)).unwrap(),
            suite: "test".into(),
            tasks: vec!["a".into(), "b".into()],
            shifts: vec![Shift::None, Shift::Texture],
            episodes: 4,
            seed_base: 0,
            stop_at_success: true,
            max_attempts: 2,
            shard,
            record: 0,
            train_seed: None,
        }
    }

    fn ok(task: &str, shift: Shift, episode: usize, success: bool) -> EpisodeRecord {
        let item = GridItem {
            task: task.into(),
            shift,
            episode,
            seed: episode as u64,
        };
        let mut r = EpisodeRecord::failed(&item, 0, Status::Ok, String::new(), 0);
        r.success = success;
        r.failure = None;
        r
    }

    /// a/none 4/4, a/texture 2/4, b/none 3/4, b/texture 1/4 with b/texture/3 crashed once then
    /// fine, and a/texture/0 lost (crashed twice).
    fn records() -> Vec<EpisodeRecord> {
        let mut v = Vec::new();
        for k in 0..4 {
            v.push(ok("a", Shift::None, k, true));
            v.push(ok("b", Shift::None, k, k < 3));
            v.push(ok("b", Shift::Texture, k, k == 0));
        }
        for k in 1..4 {
            v.push(ok("a", Shift::Texture, k, k <= 2));
        }
        let item = |t: &str, s, k| GridItem {
            task: t.into(),
            shift: s,
            episode: k,
            seed: k as u64,
        };
        v.push(EpisodeRecord::failed(
            &item("b", Shift::Texture, 3),
            0,
            Status::Crashed,
            "signal 9".into(),
            0,
        ));
        for a in 0..2 {
            v.push(EpisodeRecord::failed(
                &item("a", Shift::Texture, 0),
                a,
                Status::Error,
                "raised".into(),
                0,
            ));
        }
        v
    }

    #[test]
    fn rates_means_and_counts_by_hand() {
        let r = Results::from_runs(&[(manifest("m", Shard::WHOLE), records())]).unwrap();
        let a_tex = &r.cells[1];
        assert_eq!(
            (
                a_tex.rate.successes,
                a_tex.rate.n,
                a_tex.planned,
                a_tex.lost
            ),
            (2, 3, 4, 1)
        );
        // ID: mean of 4/4 and 3/4 = 0.875; pooled 7/8.
        let id = r.id.as_ref().unwrap();
        assert_eq!(id.mean, Some(0.875));
        assert_eq!((id.pooled.successes, id.pooled.n), (7, 8));
        // OOD: one shift, mean over tasks of 2/3 and 1/4 = 11/24.
        let ood = r.ood.as_ref().unwrap();
        assert!((ood.mean.unwrap() - 11.0 / 24.0).abs() < 1e-12);
        assert_eq!((ood.pooled.successes, ood.pooled.n), (3, 7));
        assert_eq!(
            r.totals,
            Totals {
                planned: 16,
                finished: 15,
                retried: 2,
                lost: 1
            }
        );
        let md = r.markdown();
        // 4/4: Wilson lower bound 1 / (1 + z²/4) = 1 / 1.960365 = 0.5101, upper 1.
        assert!(
            md.contains("| a | 100.0 [51.0, 100.0] n=4 | 66.7 [20.8, 93.9] n=3, 1 lost |"),
            "{md}"
        );
        assert!(
            md.contains("**mean** | **87.5 [52.9, 97.8] n=8** |"),
            "{md}"
        );
        assert!(md.contains("15 of 16 finished, 2 retried, 1 lost"), "{md}");
        // The lost episode is shown where it dropped out of n.
        assert!(md.contains("n=3, 1 lost |"), "{md}");
        assert_eq!(r.ood.as_ref().unwrap().lost, 1);
        assert!(md.contains("OOD = mean over the visual shifts"), "{md}");
    }

    #[test]
    fn shards_merge_to_the_whole() {
        let whole = Results::from_runs(&[(manifest("m", Shard::WHOLE), records())]).unwrap();
        let (s0, s1) = (Shard { index: 0, count: 2 }, Shard { index: 1, count: 2 });
        let g = grid(
            &["a".into(), "b".into()],
            &[Shift::None, Shift::Texture],
            4,
            0,
        );
        let part = |s: Shard| -> Vec<EpisodeRecord> {
            let keys: Vec<_> = s.take(g.clone()).iter().map(GridItem::key).collect();
            records()
                .into_iter()
                .filter(|r| keys.contains(&r.key()))
                .collect()
        };
        let merged =
            Results::from_runs(&[(manifest("m", s1), part(s1)), (manifest("m", s0), part(s0))])
                .unwrap();
        assert_eq!(merged.cells, whole.cells);
        // The OOD bootstrap too: it does not depend on the order the shards list episodes in.
        assert!(whole.ood.as_ref().unwrap().bootstrap.is_some());
        assert_eq!(
            (merged.id.clone(), merged.ood.clone()),
            (whole.id.clone(), whole.ood.clone())
        );
        let mut a = merged.outcomes.clone();
        let mut b = whole.outcomes.clone();
        for v in [&mut a, &mut b] {
            v.sort_by_key(|o| (o.task.clone(), o.shift.to_string(), o.seed));
        }
        assert_eq!(a, b);
        // 15 finished + 1 lost.
        assert_eq!(a.len(), 16);
        assert_eq!(a.iter().filter(|o| o.success.is_none()).count(), 1);
    }
}
