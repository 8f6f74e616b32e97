//! `storm serve`: a trained policy over openpi's websocket policy protocol (`src/serve/`), for
//! robot clients on other processes or machines (docs/serve.md).

use std::path::{Path, PathBuf};

use anyhow::Result;

use crate::envs::python;
use crate::policy::export::PolicyInfo;
use crate::serve::{ServeOptions, Server, DEFAULT_MAX_MESSAGE};

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// A policy folder written by `storm train-policy`.
    #[arg(long)]
    pub policy: PathBuf,
    /// Address to listen on: loopback unless another is asked for (0.0.0.0: every interface).
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Port (0: any free one; the chosen address is printed).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Refuse connections without the header `Authorization: Api-Key KEY` (openpi's
    /// `WebsocketClientPolicy(api_key=KEY)`).
    #[arg(long)]
    pub api_key: Option<String>,
    /// Clients served at once, each with its own copy of the policy (memory grows with it);
    /// one more is refused with HTTP 503.
    #[arg(long, default_value_t = 4)]
    pub workers: usize,
    /// Largest message accepted, in MiB (a larger one is answered with an error and closed).
    #[arg(long, default_value_t = DEFAULT_MAX_MESSAGE >> 20)]
    pub max_message_mib: usize,
    #[command(flatten)]
    pub python: super::PythonArgs,
    #[command(flatten)]
    pub compute: super::ComputeArgs,
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
}

pub fn run(args: Args, device: &candle_core::Device, venv: Option<&Path>) -> Result<()> {
    let info = PolicyInfo::read(&args.policy)?;
    if info.slots.is_some() {
        // Slots are conditioned on the prompt's nouns: spaCy, for instructions not seen in training.
        python::start(venv)?;
    }
    let opts = ServeOptions {
        policy: args.policy.clone(),
        addr: format!("{}:{}", args.host, args.port),
        api_key: args.api_key.clone(),
        workers: args.workers,
        max_message: args.max_message_mib << 20,
    };
    let server = Server::bind(&opts, device)?;
    eprintln!(
        "storm serve: {} ({}) on ws://{} with {} workers{}",
        args.policy.display(),
        info.policy.visual,
        server.local_addr()?,
        server.workers(),
        if args.api_key.is_some() {
            ", api key required"
        } else {
            ""
        }
    );
    server.run()?;
    Ok(())
}
