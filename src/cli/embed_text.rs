//! `storm embed-text`: CLIP text embeddings of the given texts.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};

use crate::backbones::clip::ClipText;
use crate::backbones::tokenizer::ClipTokenizer;
use crate::backbones::Weights;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// CLIP checkpoint (directory, file or hub id).
    #[arg(long)]
    pub model: String,
    /// tokenizer.json or a folder holding it (default: the checkpoint directory).
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// Output .safetensors file.
    #[arg(long)]
    pub out: PathBuf,
    /// The texts to embed.
    #[arg(required = true)]
    pub texts: Vec<String>,
    #[command(flatten)]
    pub compute: super::ComputeArgs,
}

pub fn run(args: Args, device: &Device) -> Result<()> {
    let weights = Weights::resolve(&args.model)?;
    let tok = ClipTokenizer::load(args.tokenizer.as_deref().unwrap_or(&weights.dir))?;
    let model = ClipText::load(&weights, DType::F32, device)?;
    let texts: Vec<&str> = args.texts.iter().map(String::as_str).collect();
    let ids = tok.encode_batch(&texts)?;
    let o = model.forward(&ids)?;
    let n = ids.len();
    let flat: Vec<i64> = ids.iter().flatten().map(|&v| v as i64).collect();
    let mut out: HashMap<String, Tensor> = HashMap::new();
    out.insert(
        "input_ids".into(),
        Tensor::from_vec(flat, (n, tok.context_length), &Device::Cpu)?,
    );
    out.insert("text_last_hidden_state".into(), o.last_hidden_state);
    out.insert("text_pooled".into(), o.pooled);
    out.insert("text_embeds".into(), o.embeds);
    crate::util::fs::save_safetensors(&args.out, &out)?;
    println!("wrote {}: {n} texts", args.out.display());
    Ok(())
}
