//! `storm report DIR... [--baseline NAME] --out R.md`: merge evaluation folders (shards of one
//! evaluation, and evaluations of several visual models) into the paper's table layout (Table II
//! with MetaWorld and LIBERO runs; Tables III / IV with MetaWorld runs alone), with deltas
//! against the baseline and the differences the Wilson intervals cannot resolve flagged, then
//! the same comparison per setting (`none` and each shift).

use std::path::PathBuf;

use anyhow::Result;

use crate::eval::records::{read_records, Manifest};
use crate::eval::results::{comparison_table, per_setting_table, Results};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Evaluation folders (`storm eval --out`); shards of one evaluation are merged.
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// The row the others are compared with (a `--name` of the evaluations, e.g. dinov2).
    #[arg(long)]
    pub baseline: Option<String>,
    /// Markdown report.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the merged results (one object per evaluation) as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Heading of the report.
    #[arg(long, default_value = "Success rates")]
    pub title: String,
}

pub fn run(args: Args) -> Result<()> {
    // Group the folders into evaluations: shards of one evaluation share everything but the shard.
    let mut groups: Vec<Vec<(Manifest, Vec<crate::eval::records::EpisodeRecord>)>> = Vec::new();
    for d in &args.dirs {
        let m = Manifest::read(d)?;
        let (records, _) = read_records(d)?;
        match groups.iter_mut().find(|g| g[0].0.same_evaluation(&m)) {
            Some(g) => {
                if g.iter().any(|(o, _)| o.shard == m.shard) {
                    anyhow::bail!(
                        "{}: shard {} of `{}` is given twice",
                        d.display(),
                        m.shard,
                        m.name
                    );
                }
                g.push((m, records))
            }
            None => groups.push(vec![(m, records)]),
        }
    }
    let results = groups
        .iter()
        .map(|g| Results::from_runs(g))
        .collect::<Result<Vec<_>, _>>()?;
    let mut md = format!("# {}\n\n", args.title);
    md.push_str(&comparison_table(&results, args.baseline.as_deref())?);
    md.push_str("\n## Per setting\n\n");
    md.push_str(&per_setting_table(&results, args.baseline.as_deref()));
    for r in &results {
        md.push('\n');
        md.push_str(&r.markdown().replacen("# ", "## ", 1));
    }
    crate::util::fs::atomic_write(&args.out, md.as_bytes())?;
    if let Some(j) = &args.json {
        let text = serde_json::to_string_pretty(&results)? + "\n";
        crate::util::fs::atomic_write(j, text.as_bytes())?;
    }
    print!("{md}");
    Ok(())
}
