//! Level 4: stage 2 of STORM (paper §III-C, Fig. 1b): a policy that acts from slots.
//!
//! Every policy, learned or fixed, implements [`Policy`]: `reset` at the start of an episode,
//! `act` once per environment step (a learned policy predicts a chunk of actions and queues
//! them, as LeRobot's `select_action` does), or `act_chunk` once per chunk (`storm serve`).
//! The episode loop of `storm collect`, `storm rollout` and `storm eval` drives this trait and
//! nothing else.
//!
//! | file | owns |
//! |---|---|
//! | [`fixed`] | the scripted expert, zero and random policies |
//! | [`net`] | [`net::PolicyConfig`] and the transformer-decoder policy ([`net::PolicyNet`]) |
//! | [`visual`] | the visual models (storm, storm-frozen, slots-scratch, dinosaur, dinov2, dinov2-ft, state, none) |
//! | [`mask_encoding`] | center / bbox / mask / none codes of each slot's mask |
//! | [`head`], [`gmm`] | the action head: MSE or robomimic's GMM |
//! | [`normalize`] | action and proprioception normalisation from demo statistics |
//! | [`export`] | the exported policy folder ([`export::PolicyInfo`]) |
//! | [`visual_model`] | [`visual_model::VisualModel`]: the one path from frames to visual tokens, for training and acting |
//! | [`rollout`] | [`rollout::LearnedPolicy`]: history, action queue, temporal ensembling |

pub mod export;
pub mod fixed;
pub mod gmm;
pub mod head;
pub mod mask_encoding;
pub mod net;
pub mod normalize;
pub mod rollout;
pub mod visual;
pub mod visual_model;

pub use crate::envs::Observation;

/// A policy as the episode loop sees it.
pub trait Policy {
    /// For logs and result tables: `expert`, `zero`, `random` or the learned policy's name.
    fn name(&self) -> String;
    /// Start an episode of `instruction`: clear the frame history and queued actions; `seed`
    /// (the episode's) seeds whatever the policy samples.
    fn reset(&mut self, instruction: &str, seed: u64) -> Result<(), PolicyError>;
    /// The action to apply now (the env's action size).
    fn act(&mut self, obs: &Observation) -> Result<Vec<f32>, PolicyError>;
    /// The actions to apply from now until the policy needs its next observation, for a
    /// caller that executes a whole chunk per query (`storm serve`). `frames` are the
    /// observations since the previous call, oldest first, the last one now: the earlier ones
    /// only join the frame history, so a caller that passes every frame it saw drives the
    /// policy exactly as `act` once per step does. Default: one action, `act` on the last frame.
    fn act_chunk(&mut self, frames: &[Observation]) -> Result<Vec<Vec<f32>>, PolicyError> {
        let now = frames
            .last()
            .ok_or_else(|| PolicyError::Usage("act_chunk without an observation".into()))?;
        Ok(vec![self.act(now)?])
    }
    /// What the policy's slots looked at in the newest frame it encoded, for recordings
    /// (`storm eval --record` in a rerun build). `None` for policies without slots.
    fn slot_view(&self) -> Option<&SlotView> {
        None
    }
}

/// The slot-attention masks of one encoded frame: the masks the paper's Table I protocol scores,
/// and what the policy's slot tokens pool. `masks` is `(K, grid_h, grid_w)` row-major on the
/// backbone's patch grid; `labels[k]` names slot `k` (its noun, or `slot k` when unconditioned).
#[derive(Debug, Clone, PartialEq)]
pub struct SlotView {
    /// The episode step (index of the action about to be chosen) whose frame was encoded.
    pub step: usize,
    pub masks: Vec<f32>,
    pub grid_h: usize,
    pub grid_w: usize,
    pub labels: Vec<String>,
}

impl SlotView {
    pub fn num_slots(&self) -> usize {
        self.labels.len()
    }

    /// The masks bilinearly resized to `(K, h, w)` (the frame's size), as discovery resizes them.
    pub fn resized(&self, h: usize, w: usize) -> candle_core::Result<Vec<f32>> {
        let k = self.num_slots();
        let t = candle_core::Tensor::from_slice(
            &self.masks,
            (1, k, self.grid_h, self.grid_w),
            &candle_core::Device::Cpu,
        )?;
        crate::nn::interp::resize(&t, h, w, crate::nn::interp::Filter::Bilinear)?
            .flatten_all()?
            .to_vec1::<f32>()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Env(#[from] crate::envs::EnvError),
    #[error("{0}")]
    Usage(String),
    #[error("{path}: {message}")]
    File {
        path: std::path::PathBuf,
        message: String,
    },
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
}

impl From<crate::envs::EnvError> for crate::pipeline::Error {
    fn from(e: crate::envs::EnvError) -> Self {
        crate::pipeline::Error::Other(Box::new(e))
    }
}

impl From<PolicyError> for crate::pipeline::Error {
    fn from(e: PolicyError) -> Self {
        crate::pipeline::Error::Other(Box::new(e))
    }
}
