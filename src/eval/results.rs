//! Success rates from episode records: per (task, shift) with its Wilson 95% interval and n,
//! the ID and OOD means, `results.json` / `results.md` of one evaluation, and the merged tables
//! of `storm report` (rows = visual models, columns = simulator × {ID, OOD}: the layout of the
//! paper's Table II, and of Tables III / IV when only MetaWorld runs are merged; then the same
//! rows per setting, so that one shift's collapse is not averaged away in OOD).
//!
//! Definitions (written into every table):
//! - ID = the mean over tasks of the success rate with shift `none`.
//! - OOD = the mean over the shifts other than `none` of each shift's mean over tasks.
//! - The interval of a mean is the Wilson interval of the pooled episodes (exact for the mean
//!   when every cell has the same n, as a finished evaluation has).
//! - Only episodes that ran to their end count; crashed or raising attempts are retried and, when
//!   every attempt failed, the episode is lost: reported, never counted as a success or a failure.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use serde::{Deserialize, Serialize};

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
    "intervals: Wilson 95%; for a mean, over the pooled episodes of its cells";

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
        })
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
                md.push_str(&format!(" {} |", cell_text(&c.rate)));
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
        pooled: pooled(cells),
    }
}

fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

fn cell_text(r: &Rate) -> String {
    match (r.rate, r.lo, r.hi) {
        (Some(p), Some(lo), Some(hi)) => format!("{} [{}, {}] n={}", pct(p), pct(lo), pct(hi), r.n),
        _ => "– n=0".into(),
    }
}

fn mean_text(m: &Mean) -> String {
    match (m.mean, m.pooled.lo, m.pooled.hi) {
        (Some(p), Some(lo), Some(hi)) => {
            format!("{} [{}, {}] n={}", pct(p), pct(lo), pct(hi), m.pooled.n)
        }
        _ => "– n=0".into(),
    }
}

/// Display names of the simulators, in table order.
const ENV_ORDER: [(&str, &str); 2] = [("metaworld", "MetaWorld"), ("libero", "LIBERO")];

/// The table of `storm report`: one row per visual model (result name), for each simulator in
/// the results an ID and an OOD column, each with its delta to `baseline` in points. A delta
/// marked `~` is one the Wilson intervals cannot resolve (the two intervals overlap).
pub fn comparison_table(results: &[Results], baseline: Option<&str>) -> Result<String, EvalError> {
    let mut names: Vec<&str> = Vec::new();
    for r in results {
        if !names.contains(&r.name.as_str()) {
            names.push(&r.name);
        }
    }
    let envs: Vec<(&str, &str)> = ENV_ORDER
        .iter()
        .copied()
        .filter(|(e, _)| results.iter().any(|r| r.env == *e))
        .collect();
    let mut by: BTreeMap<(&str, &str), &Results> = BTreeMap::new();
    for r in results {
        if by.insert((r.name.as_str(), r.env.as_str()), r).is_some() {
            return Err(EvalError::Usage(format!(
                "two evaluations of `{}` on {}: give them different names (`storm eval --name`)",
                r.name, r.env
            )));
        }
    }
    if let Some(b) = baseline {
        if !names.contains(&b) {
            return Err(EvalError::Usage(format!(
                "--baseline `{b}` is none of the merged runs ({})",
                names.join(", ")
            )));
        }
    }
    let mut md = String::from("| Visual model |");
    let mut rule = String::from("|---|");
    for (_, label) in &envs {
        md.push_str(&format!(" {label} ID ↑ | {label} OOD ↑ |"));
        rule.push_str("---|---|");
    }
    md.push('\n');
    md.push_str(&rule);
    md.push('\n');
    let pick = |r: &Results, ood: bool| if ood { r.ood.clone() } else { r.id.clone() };
    let mut unresolved = false;
    for name in &names {
        md.push_str(&format!("| {name} |"));
        for (env, _) in &envs {
            for ood in [false, true] {
                let this = by.get(&(*name, *env)).and_then(|r| pick(r, ood));
                let base = baseline
                    .filter(|b| b != name)
                    .and_then(|b| by.get(&(b, *env)))
                    .and_then(|r| pick(r, ood));
                let text = versus(this.as_ref(), base.as_ref(), false, &mut unresolved);
                md.push_str(&format!(" {text} |"));
            }
        }
        md.push('\n');
    }
    md.push_str(&format!(
        "\nSuccess rate (%). {ID_DEFINITION}; {OOD_DEFINITION}.{}{}\n",
        match baseline {
            Some(b) => format!(" In parentheses: the difference to {b} in points."),
            None => String::new(),
        },
        if unresolved {
            " `~`: the Wilson 95% intervals of the two rates overlap, so these episodes cannot \
             resolve the difference."
        } else {
            ""
        }
    ));
    Ok(md)
}

/// One cell of a comparison: `this` mean (with its pooled Wilson interval when `interval`), and
/// its difference to `base` in points, `~`-flagged (and `unresolved` set) when the two pooled
/// intervals overlap.
fn versus(
    this: Option<&Mean>,
    base: Option<&Mean>,
    interval: bool,
    unresolved: &mut bool,
) -> String {
    let Some(t) = this else { return "–".into() };
    let Some(x) = t.mean else { return "–".into() };
    let own = if interval { mean_text(t) } else { pct(x) };
    match base.and_then(|b| b.mean.map(|y| (b, y))) {
        Some((b, y)) => {
            let flag = if t.pooled.overlaps(&b.pooled) {
                *unresolved = true;
                "~"
            } else {
                ""
            };
            format!("{own} ({flag}{:+.1})", 100.0 * (x - y))
        }
        None => own,
    }
}

/// The per-setting companion of [`comparison_table`]: for each simulator, one row per visual
/// model and one column per setting (`none` and each shift, in the order the evaluations list
/// them), each cell the mean over tasks with its pooled Wilson interval and n, and its delta to
/// `baseline`. The OOD column of the main table averages these shift columns, which can hide a
/// collapse under one shift behind robustness to another: this table shows which.
pub fn per_setting_table(results: &[Results], baseline: Option<&str>) -> String {
    let mut md = String::new();
    let mut unresolved = false;
    for (env, label) in ENV_ORDER {
        let rows: Vec<&Results> = results.iter().filter(|r| r.env == env).collect();
        if rows.is_empty() {
            continue;
        }
        let mut shifts: Vec<Shift> = Vec::new();
        for r in &rows {
            for (s, _) in &r.per_shift {
                if !shifts.contains(s) {
                    shifts.push(*s);
                }
            }
        }
        md.push_str(&format!("| {label} |"));
        for s in &shifts {
            md.push_str(&format!(" {s} |"));
        }
        md.push_str("\n|---|");
        md.push_str(&"---|".repeat(shifts.len()));
        md.push('\n');
        fn mean(r: &Results, s: Shift) -> Option<&Mean> {
            r.per_shift.iter().find(|(t, _)| *t == s).map(|(_, m)| m)
        }
        let base = baseline.and_then(|b| rows.iter().find(|r| r.name == b));
        for r in &rows {
            md.push_str(&format!("| {} |", r.name));
            for &s in &shifts {
                let b = base.filter(|b| b.name != r.name).and_then(|b| mean(b, s));
                let text = versus(mean(r, s), b, true, &mut unresolved);
                md.push_str(&format!(" {text} |"));
            }
            md.push('\n');
        }
        md.push('\n');
    }
    md.push_str(&format!(
        "Success rate (%) per setting: the mean over tasks [Wilson 95% interval of the pooled \
         episodes] and n.{}{}\n",
        match baseline {
            Some(b) => format!(" In parentheses: the difference to {b} in points."),
            None => String::new(),
        },
        if unresolved {
            " `~`: the two intervals overlap (a difference these episodes cannot resolve)."
        } else {
            ""
        }
    ));
    md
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
            md.contains("| a | 100.0 [51.0, 100.0] n=4 | 66.7 [20.8, 93.9] n=3 |"),
            "{md}"
        );
        assert!(
            md.contains("**mean** | **87.5 [52.9, 97.8] n=8** |"),
            "{md}"
        );
        assert!(md.contains("15 of 16 finished, 2 retried, 1 lost"), "{md}");
        assert!(md.contains("OOD = mean over the visual shifts"), "{md}");
    }

    #[test]
    fn shards_merge_to_the_whole_and_tables_flag_unresolved_deltas() {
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
        assert_eq!(
            (merged.id.clone(), merged.ood.clone()),
            (whole.id.clone(), whole.ood.clone())
        );
        // Another model: everything solved. ID 100 vs 87.5 at n = 8: intervals overlap.
        let all: Vec<EpisodeRecord> = g
            .iter()
            .map(|i| ok(&i.task, i.shift, i.episode, true))
            .collect();
        let best = Results::from_runs(&[(manifest("best", Shard::WHOLE), all)]).unwrap();
        let t = comparison_table(&[whole.clone(), best.clone()], Some("m")).unwrap();
        assert!(
            t.contains("| Visual model | MetaWorld ID ↑ | MetaWorld OOD ↑ |"),
            "{t}"
        );
        assert!(t.contains("| m | 87.5 | 45.8 |"), "{t}");
        // OOD 100 vs 45.8: 8/8 [67.6, 100] and 3/7 [15.8, 75.0] overlap too.
        assert!(
            t.contains("| best | 100.0 (~+12.5) | 100.0 (~+54.2) |"),
            "{t}"
        );
        assert!(t.contains("cannot resolve"), "{t}");
        // Per setting: `none` and texture as columns, means with intervals and deltas.
        let p = per_setting_table(&[whole.clone(), best.clone()], Some("m"));
        assert!(p.contains("| MetaWorld | none | texture |"), "{p}");
        let (m_none, m_tex) = (&whole.per_shift[0].1, &whole.per_shift[1].1);
        assert!(
            p.contains(&format!(
                "| m | {} | {} |",
                mean_text(m_none),
                mean_text(m_tex)
            )),
            "{p}"
        );
        assert!(
            p.contains("| best | 100.0 [67.6, 100.0] n=8 (~+12.5) |"),
            "{p}"
        );
        assert!(p.contains("difference to m"), "{p}");
        assert!(comparison_table(&[whole], Some("x")).is_err());
    }
}
