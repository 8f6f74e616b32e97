//! `storm synth`: procedural multi-object scenes in COCO format (see `data::synth`).

use std::path::PathBuf;

use anyhow::Result;

use crate::data::synth::{write_coco, SynthConfig};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output folder: images/ and instances.json are written here.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenes to generate (at least 1).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    pub images: u64,
    /// The same seed gives the same scenes, byte for byte.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Square image side in pixels.
    #[arg(long, default_value_t = 224)]
    pub size: usize,
    /// Fewest objects per scene.
    #[arg(long, default_value_t = 2)]
    pub min_objects: usize,
    /// Most objects per scene.
    #[arg(long, default_value_t = 5)]
    pub max_objects: usize,
}

pub fn run(args: Args) -> Result<()> {
    let cfg = SynthConfig {
        images: args.images as usize,
        seed: args.seed,
        size: args.size,
        min_objects: args.min_objects,
        max_objects: args.max_objects,
    };
    let pb = crate::util::progress::bar(cfg.images as u64, "synth");
    let s = write_coco(&args.out, &cfg, || pb.inc(1))?;
    pb.finish_and_clear();
    println!(
        "wrote {}: {} images, {} objects ({} polygons, {} RLE)",
        args.out.display(),
        s.images,
        s.objects,
        s.polygons,
        s.rles
    );
    Ok(())
}
