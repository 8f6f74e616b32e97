//! `storm nouns "TEXT" …`: the nouns STORM conditions its slots on (spaCy + "robot arm"), one per
//! line; several instructions are separated by an empty line.

use std::path::Path;

use anyhow::{Context, Result};

use crate::envs::{nouns, python};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Instructions, e.g. "pick up the puck and place it at the goal".
    #[arg(required = true)]
    pub text: Vec<String>,
    #[command(flatten)]
    pub python: super::PythonArgs,
}

pub fn run(args: Args, venv: Option<&Path>) -> Result<()> {
    python::start(venv)?;
    for (i, text) in args.text.iter().enumerate() {
        if i > 0 {
            println!();
        }
        for n in nouns::nouns(text).with_context(|| format!("nouns of {text:?}"))? {
            println!("{n}");
        }
    }
    Ok(())
}
