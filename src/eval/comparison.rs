//! The tables of `storm report`: one row per visual model, compared with a baseline row by
//! paired tests ([`super::paired`]).
//!
//! - [`rows`]: evaluations grouped into rows. Evaluations with the same name on the same
//!   simulator whose manifests differ only in the policy (its folder, fingerprint and training
//!   seed) are runs of one visual model trained with different seeds (`train-policy --seed`):
//!   one row, named `NAME (K seeds)`, whose value is the mean over training seeds, with the
//!   standard deviation between them, and whose tests pool the pairs of every seed.
//! - [`comparison_table`]: the paper's Table II layout (simulator × {ID, OOD}), each value with
//!   its difference to the baseline and McNemar's exact p-value, and the lost episodes.
//! - [`paired_table`]: the tests in full: pairs, discordant counts, the difference with its
//!   seed-bootstrap interval, the p-value, for ID, OOD and every setting.
//! - [`per_setting_table`]: the rows per setting (`none` and each shift), so that one shift's
//!   collapse is not averaged away in OOD.

use super::paired::{compare, mean_and_spread, success_interval, Outcome, Paired, RESAMPLES};
use super::results::{pct, Mean, Results, ID_DEFINITION, OOD_DEFINITION};
use super::stats::Rate;
use super::EvalError;
use crate::envs::Shift;

/// Display names of the simulators, in table order.
pub const ENV_ORDER: [(&str, &str); 2] = [("metaworld", "MetaWorld"), ("libero", "LIBERO")];

/// Manifest fields in which the training seeds of one model's evaluations may differ.
const REPLICATE_FIELDS: [&str; 4] = ["policy", "policy_fingerprint", "shard", "train_seed"];

/// One visual model on one simulator: one evaluation, or one per training seed.
#[derive(Debug, Clone)]
pub struct Row<'a> {
    /// The evaluations' name (`storm eval --name`), what `--baseline` names.
    pub model: &'a str,
    pub env: &'a str,
    /// Ordered by training seed.
    pub runs: Vec<&'a Results>,
}

impl Row<'_> {
    /// The row's name in tables: the model, with the number of training seeds when merged.
    pub fn label(&self) -> String {
        match self.runs.len() {
            1 => self.model.to_string(),
            k => format!("{} ({k} seeds)", self.model),
        }
    }

    fn outcomes(&self) -> Vec<&[Outcome]> {
        self.runs.iter().map(|r| r.outcomes.as_slice()).collect()
    }
}

/// Group evaluations into rows (see the module doc), in the order their names first appear.
pub fn rows(results: &[Results]) -> Result<Vec<Row<'_>>, EvalError> {
    let mut rows: Vec<Row> = Vec::new();
    for r in results {
        match rows
            .iter_mut()
            .find(|x| x.model == r.name && x.env == r.env)
        {
            Some(row) => row.runs.push(r),
            None => rows.push(Row {
                model: &r.name,
                env: &r.env,
                runs: vec![r],
            }),
        }
    }
    for row in &mut rows {
        if row.runs.len() == 1 {
            continue;
        }
        let usage = |why: String| {
            EvalError::Usage(format!(
                "{} evaluations of `{}` on {}: {why}",
                row.runs.len(),
                row.model,
                row.env
            ))
        };
        let mut seeds: Vec<Option<u64>> = row.runs.iter().map(|r| r.train_seed).collect();
        if seeds.contains(&None) {
            return Err(usage(
                "a policy without a recorded training seed cannot be told from the others; \
                 give the evaluations different names (`storm eval --name`), or retrain with \
                 `train-policy --seed N` to merge training seeds into one row"
                    .into(),
            ));
        }
        seeds.sort();
        if let Some(w) = seeds.windows(2).find(|w| w[0] == w[1]) {
            return Err(usage(format!(
                "two of them have training seed {}; give them different names \
                 (`storm eval --name`)",
                w[0].expect("checked above")
            )));
        }
        let first = row.runs[0].manifest.as_ref();
        for other in &row.runs[1..] {
            if let (Some(a), Some(b)) = (first, other.manifest.as_ref()) {
                let odd: Vec<String> = a
                    .differences(b)
                    .into_iter()
                    .filter(|k| !REPLICATE_FIELDS.contains(&k.as_str()))
                    .collect();
                if !odd.is_empty() {
                    return Err(usage(format!(
                        "training seeds of one model must be evaluated alike, but these differ \
                         in {}",
                        odd.join(", ")
                    )));
                }
            }
        }
        row.runs.sort_by_key(|r| r.train_seed);
    }
    Ok(rows)
}

/// What a table column summarises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Setting {
    Id,
    Ood,
    One(Shift),
}

impl Setting {
    fn keep(self, s: Shift) -> bool {
        match self {
            Setting::Id => s == Shift::None,
            Setting::Ood => s != Shift::None,
            Setting::One(x) => s == x,
        }
    }

    fn label(self) -> String {
        match self {
            Setting::Id => "ID".into(),
            Setting::Ood => "OOD".into(),
            Setting::One(s) => s.to_string(),
        }
    }

    fn mean(self, r: &Results) -> Option<&Mean> {
        match self {
            Setting::Id => r.id.as_ref(),
            Setting::Ood => r.ood.as_ref(),
            Setting::One(s) => r.per_shift.iter().find(|(t, _)| *t == s).map(|(_, m)| m),
        }
    }
}

/// A row's value in one setting.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// Mean over training seeds of each seed's mean.
    pub mean: f64,
    /// Standard deviation between training seeds (two or more).
    pub spread: Option<f64>,
    /// 95% interval over the episodes of every seed pooled: Wilson for ID and a setting,
    /// the seed bootstrap for OOD.
    pub interval: Option<(f64, f64)>,
    /// Each training seed's mean.
    pub per_seed: Vec<f64>,
    pub n: usize,
    pub lost: usize,
}

/// `row` in `setting`; `None` when it has no finished episode there.
pub fn summary(row: &Row, setting: Setting) -> Option<Summary> {
    let means: Vec<&Mean> = row.runs.iter().filter_map(|r| setting.mean(r)).collect();
    let per_seed: Vec<f64> = means.iter().filter_map(|m| m.mean).collect();
    let (mean, spread) = mean_and_spread(&per_seed)?;
    let interval = if means.len() == 1 {
        means[0].interval()
    } else if setting == Setting::Ood {
        success_interval(&row.outcomes(), |s| setting.keep(s)).map(|[a, b]| (a, b))
    } else {
        let (s, n) = means
            .iter()
            .fold((0, 0), |(s, n), m| (s + m.pooled.successes, n + m.pooled.n));
        let r = Rate::new(s, n);
        r.lo.zip(r.hi)
    };
    Some(Summary {
        mean,
        spread,
        interval,
        per_seed,
        n: means.iter().map(|m| m.pooled.n).sum(),
        lost: means.iter().map(|m| m.lost).sum(),
    })
}

fn value_text(s: &Summary, full: bool) -> String {
    let mut t = pct(s.mean);
    if let Some(sd) = s.spread {
        t.push_str(&format!(" ±{}", pct(sd)));
    }
    if full {
        if let Some((lo, hi)) = s.interval {
            t.push_str(&format!(" [{}, {}]", pct(lo), pct(hi)));
        }
        t.push_str(&format!(" n={}", s.n));
        if s.lost > 0 {
            t.push_str(&format!(", {} lost", s.lost));
        }
    }
    t
}

/// A p-value in tables: two decimals down to 0.01, three down to 0.001, then a power of ten.
pub fn p_text(p: f64) -> String {
    if p >= 0.01 {
        format!("{p:.2}")
    } else if p >= 0.001 {
        format!("{p:.3}")
    } else {
        format!("{p:.0e}")
    }
}

/// The comparison of `row` with `base` in `setting`: the paired test when they share episodes.
fn versus(row: &Row, base: &Row, setting: Setting) -> Option<Paired> {
    compare(&row.outcomes(), &base.outcomes(), |s| setting.keep(s))
}

/// `(+12.5, p=0.031)`; `(+12.5, unpaired)` for evaluations that share no episode.
fn delta_text(this: &Summary, base: &Summary, paired: Option<&Paired>) -> String {
    match paired {
        Some(p) => format!("({:+.1}, p={})", 100.0 * p.difference, p_text(p.p_value)),
        None => format!("({:+.1}, unpaired)", 100.0 * (this.mean - base.mean)),
    }
}

/// The baseline row of `env`, if `baseline` names one.
fn base_row<'a, 'r>(rows: &'a [Row<'r>], baseline: Option<&str>, env: &str) -> Option<&'a Row<'r>> {
    baseline.and_then(|b| rows.iter().find(|r| r.model == b && r.env == env))
}

fn check_baseline(rows: &[Row], baseline: Option<&str>) -> Result<(), EvalError> {
    if let Some(b) = baseline {
        if !rows.iter().any(|r| r.model == b) {
            return Err(EvalError::Usage(format!(
                "--baseline `{b}` is none of the merged runs ({})",
                models(rows).join(", ")
            )));
        }
    }
    Ok(())
}

fn envs(rows: &[Row]) -> Vec<(&'static str, &'static str)> {
    ENV_ORDER
        .iter()
        .copied()
        .filter(|(e, _)| rows.iter().any(|r| r.env == *e))
        .collect()
}

fn models<'r>(rows: &[Row<'r>]) -> Vec<&'r str> {
    let mut names: Vec<&str> = Vec::new();
    for r in rows {
        if !names.contains(&r.model) {
            names.push(r.model);
        }
    }
    names
}

/// The footnote shared by the tables that compare.
fn comparison_note(baseline: Option<&str>, spread: bool, unpaired: bool) -> String {
    let mut t = String::new();
    if spread {
        t.push_str(
            " `NAME (K seeds)`: K evaluations of one visual model trained with different seeds; \
             its value is the mean over training seeds, ± the standard deviation between them.",
        );
    }
    if let Some(b) = baseline {
        t.push_str(&format!(
            " In parentheses: the difference to {b} in points and the two-sided p-value of \
             McNemar's exact test on the episodes both played (paired by task, setting and \
             episode seed; the pairs of every training seed pooled)."
        ));
    }
    if unpaired {
        t.push_str(
            " `unpaired`: the two evaluations share no episode (different seeds, tasks or \
             settings), so no paired test is possible; evaluate both with the same \
             `--seed-base`.",
        );
    }
    t
}

/// The main table (see the module doc); the last column counts lost episodes, which drop out
/// of n.
pub fn comparison_table(results: &[Results], baseline: Option<&str>) -> Result<String, EvalError> {
    let rows = rows(results)?;
    check_baseline(&rows, baseline)?;
    let envs = envs(&rows);
    let mut md = String::from("| Visual model |");
    let mut rule = String::from("|---|");
    for (_, label) in &envs {
        md.push_str(&format!(" {label} ID ↑ | {label} OOD ↑ |"));
        rule.push_str("---|---|");
    }
    md.push_str(" Episodes lost |\n");
    md.push_str(&rule);
    md.push_str("---|\n");
    let (mut unpaired, mut spread) = (false, false);
    for name in models(&rows) {
        let mine: Vec<&Row> = rows.iter().filter(|r| r.model == name).collect();
        let label = mine.iter().map(|r| r.label()).max().unwrap_or_default();
        md.push_str(&format!("| {label} |"));
        for (env, _) in &envs {
            for setting in [Setting::Id, Setting::Ood] {
                let row = mine.iter().find(|r| r.env == *env);
                let this = row.and_then(|r| summary(r, setting));
                let Some((row, this)) = row.zip(this) else {
                    md.push_str(" – |");
                    continue;
                };
                spread |= this.spread.is_some();
                let mut text = value_text(&this, false);
                if let Some(b) = base_row(&rows, baseline, env).filter(|b| b.model != name) {
                    if let Some(bs) = summary(b, setting) {
                        let p = versus(row, b, setting);
                        unpaired |= p.is_none();
                        text.push_str(&format!(" {}", delta_text(&this, &bs, p.as_ref())));
                    }
                }
                md.push_str(&format!(" {text} |"));
            }
        }
        let (lost, planned) = mine.iter().flat_map(|r| &r.runs).fold((0, 0), |(l, p), r| {
            (l + r.totals.lost, p + r.totals.planned)
        });
        md.push_str(&format!(" {lost} of {planned} |\n"));
    }
    md.push_str(&format!(
        "\nSuccess rate (%). {ID_DEFINITION}; {OOD_DEFINITION}.{} Episodes lost: every attempt \
         crashed or raised; they count neither as a success nor as a failure.\n",
        comparison_note(baseline, spread, unpaired)
    ));
    Ok(md)
}

/// The settings of a simulator's rows: ID, OOD, then `none` and each shift in the order the
/// evaluations list them.
fn shifts_of(rows: &[&Row]) -> Vec<Shift> {
    let mut shifts: Vec<Shift> = Vec::new();
    for r in rows {
        for run in &r.runs {
            for (s, _) in &run.per_shift {
                if !shifts.contains(s) {
                    shifts.push(*s);
                }
            }
        }
    }
    shifts
}

/// Every paired test against `baseline` in full; `None` without a baseline.
pub fn paired_table(
    results: &[Results],
    baseline: Option<&str>,
) -> Result<Option<String>, EvalError> {
    let Some(b) = baseline else { return Ok(None) };
    let rows = rows(results)?;
    check_baseline(&rows, baseline)?;
    let mut md = format!(
        "| Visual model | setting | pairs | seeds | b | c | difference to {b} [95% CI] | p |\n\
         |---|---|---|---|---|---|---|---|\n"
    );
    for (env, label) in envs(&rows) {
        let Some(base) = base_row(&rows, baseline, env) else {
            continue;
        };
        let env_rows: Vec<&Row> = rows.iter().filter(|r| r.env == env).collect();
        let mut settings = vec![Setting::Id, Setting::Ood];
        settings.extend(shifts_of(&env_rows).into_iter().map(Setting::One));
        for row in env_rows.iter().filter(|r| r.model != base.model) {
            for &setting in &settings {
                let name = format!("{} ({label})", row.label());
                match versus(row, base, setting) {
                    Some(p) => {
                        let ci = p.interval.map_or(String::new(), |[lo, hi]| {
                            format!(" [{:+.1}, {:+.1}]", 100.0 * lo, 100.0 * hi)
                        });
                        md.push_str(&format!(
                            "| {name} | {} | {} | {} | {} | {} | {:+.1}{ci} | {} |\n",
                            setting.label(),
                            p.pairs,
                            p.seeds,
                            p.only_this,
                            p.only_base,
                            100.0 * p.difference,
                            p_text(p.p_value)
                        ));
                    }
                    None if summary(row, setting).is_some() => md.push_str(&format!(
                        "| {name} | {} | 0 | 0 | – | – | unpaired: no shared episode | – |\n",
                        setting.label()
                    )),
                    None => {}
                }
            }
        }
    }
    md.push_str(&format!(
        "\nPaired by (task, setting, episode seed) on the episodes both finished; b: pairs the \
         model solved and {b} did not, c: the reverse. p: McNemar's exact test, two-sided (the \
         binomial test of b against b + c at 1/2). The difference is model minus {b} in points, \
         averaged over tasks (and shifts) as the tables average; its interval is a percentile \
         bootstrap over episode seeds (each seed with all its tasks and shifts; {RESAMPLES} \
         resamples, fixed seed). `seeds`: distinct episode seeds, the bootstrap's units.\n"
    ));
    Ok(Some(md))
}

/// The per-setting companion of [`comparison_table`]: for each simulator, one row per visual
/// model and one column per setting, each cell the mean over tasks with its interval and n,
/// and its comparison with `baseline`; the last column counts lost episodes.
pub fn per_setting_table(results: &[Results], baseline: Option<&str>) -> Result<String, EvalError> {
    let rows = rows(results)?;
    check_baseline(&rows, baseline)?;
    let mut md = String::new();
    let (mut unpaired, mut spread) = (false, false);
    for (env, label) in envs(&rows) {
        let env_rows: Vec<&Row> = rows.iter().filter(|r| r.env == env).collect();
        let shifts = shifts_of(&env_rows);
        md.push_str(&format!("| {label} |"));
        for s in &shifts {
            md.push_str(&format!(" {s} |"));
        }
        md.push_str(" lost |\n|---|");
        md.push_str(&"---|".repeat(shifts.len() + 1));
        md.push('\n');
        let base = base_row(&rows, baseline, env);
        for row in &env_rows {
            md.push_str(&format!("| {} |", row.label()));
            for &s in &shifts {
                let setting = Setting::One(s);
                let Some(this) = summary(row, setting) else {
                    md.push_str(" – |");
                    continue;
                };
                spread |= this.spread.is_some();
                let mut text = value_text(&this, true);
                if let Some(b) = base.filter(|b| b.model != row.model) {
                    if let Some(bs) = summary(b, setting) {
                        let p = versus(row, b, setting);
                        unpaired |= p.is_none();
                        text.push_str(&format!(" {}", delta_text(&this, &bs, p.as_ref())));
                    }
                }
                md.push_str(&format!(" {text} |"));
            }
            let lost: usize = row.runs.iter().map(|r| r.totals.lost).sum();
            md.push_str(&format!(" {lost} |\n"));
        }
        md.push('\n');
    }
    md.push_str(&format!(
        "Success rate (%) per setting: the mean over tasks [Wilson 95% interval of the pooled \
         episodes] and n (finished episodes; lost ones are counted beside n and in the last \
         column).{}\n",
        comparison_note(baseline, spread, unpaired)
    ));
    Ok(md)
}

/// One simulator's panel of the report's picture: per row and setting, the value, its interval
/// and each training seed's value.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    pub title: String,
    pub settings: Vec<String>,
    /// (row label, per setting its summary).
    pub series: Vec<(String, Vec<Option<Summary>>)>,
}

/// The panels of the report's picture, one per simulator.
pub fn panels(results: &[Results]) -> Result<Vec<Panel>, EvalError> {
    let rows = rows(results)?;
    let mut out = Vec::new();
    for (env, label) in envs(&rows) {
        let env_rows: Vec<&Row> = rows.iter().filter(|r| r.env == env).collect();
        let shifts = shifts_of(&env_rows);
        out.push(Panel {
            title: label.to_string(),
            settings: shifts.iter().map(Shift::to_string).collect(),
            series: env_rows
                .iter()
                .map(|r| {
                    let v = shifts
                        .iter()
                        .map(|&s| summary(r, Setting::One(s)))
                        .collect();
                    (r.label(), v)
                })
                .collect(),
        });
    }
    Ok(out)
}

/// The whole Markdown report: the main table, the paired tests, the per-setting table, the
/// picture (when `picture` names its file) and each evaluation's own table.
pub fn report_markdown(
    results: &[Results],
    baseline: Option<&str>,
    title: &str,
    picture: Option<&str>,
) -> Result<String, EvalError> {
    let mut md = format!("# {title}\n\n");
    md.push_str(&comparison_table(results, baseline)?);
    if let Some(p) = paired_table(results, baseline)? {
        md.push_str(&format!(
            "\n## Paired tests against {}\n\n",
            baseline.unwrap_or("")
        ));
        md.push_str(&p);
    }
    md.push_str("\n## Per setting\n\n");
    md.push_str(&per_setting_table(results, baseline)?);
    if let Some(p) = picture {
        md.push_str(&format!(
            "\n![Success rate per setting]({p})\n\nSuccess rate per setting: the value of each \
             row (a filled marker) with its 95% interval, and each training seed's value (open \
             circles, for rows of several seeds).\n"
        ));
    }
    for r in results {
        md.push('\n');
        let mut own = r.markdown().replacen("# ", "## ", 1);
        if let Some(s) = r.train_seed {
            own = own.replacen(" on ", &format!(" (training seed {s}) on "), 1);
        }
        md.push_str(&own);
    }
    Ok(md)
}
