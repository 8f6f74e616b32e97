//! `storm report DIR... [--baseline NAME] --out R.md`: merge evaluation folders (shards of one
//! evaluation, training seeds of one visual model, and evaluations of several visual models)
//! into the paper's table layout (Table II with MetaWorld and LIBERO runs; Tables III / IV with
//! MetaWorld runs alone), compare every row with the baseline by paired tests on the shared
//! episode seeds, then per setting (`none` and each shift), and draw the picture `R.png`.

use std::path::PathBuf;

use anyhow::Result;

use crate::eval::comparison::{panels, report_markdown};
use crate::eval::plot::write_png;
use crate::eval::results::Results;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Evaluation folders (`storm eval --out`). Shards of one evaluation are merged; evaluations
    /// with the same name of policies trained with different `--seed` become one row.
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// The row the others are compared with (a `--name` of the evaluations, e.g. dinov2).
    #[arg(long)]
    pub baseline: Option<String>,
    /// Markdown report.
    #[arg(long)]
    pub out: PathBuf,
    /// The picture (success per setting, every row); default: --out with the extension `.png`.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Also write the merged results (one object per evaluation) as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Heading of the report.
    #[arg(long, default_value = "Success rates")]
    pub title: String,
}

pub fn run(args: Args) -> Result<()> {
    let results = Results::from_dirs(&args.dirs)?;
    let plot = args.plot.unwrap_or_else(|| args.out.with_extension("png"));
    // The Markdown links the picture by a path relative to itself when it sits beside it.
    let link = match (plot.parent(), args.out.parent()) {
        (Some(a), Some(b)) if a == b => plot.file_name().map(|n| n.to_string_lossy().into_owned()),
        _ => Some(plot.display().to_string()),
    };
    let md = report_markdown(
        &results,
        args.baseline.as_deref(),
        &args.title,
        link.as_deref(),
    )?;
    write_png(&panels(&results)?, &plot)?;
    crate::util::fs::atomic_write(&args.out, md.as_bytes())?;
    if let Some(j) = &args.json {
        let text = serde_json::to_string_pretty(&results)? + "\n";
        crate::util::fs::atomic_write(j, text.as_bytes())?;
    }
    print!("{md}");
    Ok(())
}
