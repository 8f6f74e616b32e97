//! Stage 2 (paper §III-C, §IV-B): joint slot–policy training. The policy learns by imitation
//! on slots the module produces from frozen DINOv2 features of the demonstration frames; the
//! imitation loss is stopped at the slots, and the module is refined in parallel by its own
//! stage-1 loss on the robot frames at a small learning rate (1e-5), with its own optimiser.
//! DINOv2 stays frozen, so its features (and dense CLIP's, for `l_sem`) are computed once into
//! the feature cache and reused across epochs and runs.
//!
//! | file | owns |
//! |---|---|
//! | `config.rs` | [`PolicyTrainConfig`] (the TOML) and [`PolicyTrainOptions`] |
//! | `demos.rs` | [`load_demos`]: the demonstrations, their frame-feature caches; [`Split`] |
//! | `trainer.rs` | [`Trainer`]: the models, one step, validation |
//! | `export.rs` | the policy folder ([`Trainer::export`]) |
//! | `fit.rs` | [`fit_policy`]: a whole run on the shared loop ([`crate::train::learner`]) |

mod config;
mod demos;
mod export;
mod fit;
mod trainer;

pub use config::{PolicyTrainConfig, PolicyTrainOptions, RefineConfig};
pub use demos::{load_demos, Demos, Split};
pub use export::FINETUNED_DINOV2;
pub use fit::{fit_policy, resolve_models, train, LoadedModule, PolicyRngs, PolicyRunSummary};
pub use trainer::{PolicyBatch, PolicyStepStats, PolicyValidation, Trainer};

pub use crate::pipeline::{Error, Result};

fn err(msg: impl Into<String>) -> Error {
    Error::Invalid(msg.into())
}
