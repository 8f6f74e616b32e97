//! `storm eval-masks`: score any model's soft masks against GT with the OCLF object-discovery
//! protocol (FG-ARI, mBO^i, mBO^c, CorLoc; binding hits when the GT has `selected_indices`).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};

use crate::eval::io::TensorFile;
use crate::eval::{GtMasks, MetricAccumulator, MetricConfig, MetricsReport, SoftMasks};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Safetensors file with `pred_masks` (B, K, h, w): soft slot masks at any grid size.
    #[arg(long)]
    pub pred: PathBuf,
    /// Safetensors file with `gt_instances` (B, C, H, W), `gt_classes` (B, C), optional `ignore`
    /// (B, 1, H, W) and optional `selected_indices` (B, S). May be the same file as --pred.
    #[arg(long)]
    pub gt: PathBuf,
    /// Write the metrics JSON here (atomically).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Count FG-ARI only on images with at least this many GT objects: 0 = every image (OCLF,
    /// the default); 2 = CTRL-O's `instance_ari_min2` variant.
    #[arg(long, default_value_t = 0)]
    pub ari_min_objects: usize,
    /// Images read and scored per step.
    #[arg(long, default_value_t = 64)]
    pub chunk: usize,
    /// Row label of the printed table.
    #[arg(long, default_value = "model")]
    pub name: String,
    #[command(flatten)]
    pub threads: super::ThreadsArgs,
}

pub fn run(args: Args, threads: Option<usize>) -> Result<()> {
    if args.chunk == 0 {
        bail!("--chunk must be at least 1");
    }
    let pred = TensorFile::open(&args.pred)?;
    let gt = if args.gt == args.pred {
        None
    } else {
        Some(TensorFile::open(&args.gt)?)
    };
    let gt = gt.as_ref().unwrap_or(&pred);

    let (_, pshape) = pred.require("pred_masks")?;
    let (_, ishape) = gt.require("gt_instances")?;
    let (_, cshape) = gt.require("gt_classes")?;
    let ignore = gt.info("ignore")?;
    let selected = gt.info("selected_indices")?;
    let (Some(&b), Some(&bg)) = (pshape.first(), ishape.first()) else {
        bail!(
            "{}: pred_masks {pshape:?} / gt_instances {ishape:?} must be (B, K, h, w) / (B, C, H, W)",
            args.pred.display()
        );
    };
    if b != bg {
        bail!(
            "pred_masks in {} has {b} images but gt_instances in {} has {bg}",
            args.pred.display(),
            args.gt.display()
        );
    }

    let cfg = MetricConfig {
        ari_min_objects: args.ari_min_objects,
        threads: threads.unwrap_or(0),
        ..MetricConfig::default()
    };
    let mut acc = MetricAccumulator::new(cfg);
    let bar = crate::util::progress::bar(b as u64, "scoring");
    let mut start = 0;
    while start < b {
        let n = args.chunk.min(b - start);
        let with_rows = |shape: &[usize]| {
            let mut s = shape.to_vec();
            if let Some(first) = s.first_mut() {
                *first = n;
            }
            s
        };
        let p = pred.read_f32("pred_masks", start, n)?;
        let inst = gt.read_mask("gt_instances", start, n)?;
        let cls = gt.read_i64("gt_classes", start, n)?;
        let ign = match &ignore {
            Some(_) => Some(gt.read_mask("ignore", start, n)?),
            None => None,
        };
        let sel = match &selected {
            Some(_) => Some(gt.read_i64("selected_indices", start, n)?),
            None => None,
        };
        let ignore_shape = ignore.as_ref().map(|(_, s)| with_rows(s));
        let masks = SoftMasks::new("pred_masks", &p, &with_rows(&pshape))
            .with_context(|| format!("in {}", args.pred.display()))?;
        let mut g = GtMasks::new(
            &inst,
            &with_rows(&ishape),
            &cls,
            &with_rows(&cshape),
            ign.as_deref().zip(ignore_shape.as_deref()),
        )
        .with_context(|| format!("in {}", args.gt.display()))?;
        if let (Some(sel), Some((_, sshape))) = (&sel, &selected) {
            g = g
                .with_selected(sel, &with_rows(sshape))
                .with_context(|| format!("in {}", args.gt.display()))?;
        }
        acc.update(&masks, &g)
            .with_context(|| format!("scoring images {start}..{}", start + n))?;
        start += n;
        bar.set_position(start as u64);
    }
    bar.finish_and_clear();

    let report = MetricsReport::new(&acc);
    print!("{}", report.markdown(&args.name));
    if let Some(out) = &args.out {
        report.write_json(out)?;
        println!("wrote {}", out.display());
    }
    Ok(())
}
