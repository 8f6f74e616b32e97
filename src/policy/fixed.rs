//! The fixed policies every learned policy is compared with: MetaWorld's scripted `expert`,
//! `zero` (all-zero actions: the arm holds still; LIBERO's settle action) and `random` (uniform in
//! [-1, 1], drawn from the episode's seed).

use super::{Policy, PolicyError};
use crate::envs::{metaworld, Observation};
use crate::util::rng::Rng;

/// The names `storm rollout --policy` and `storm eval --policy` accept besides a policy folder.
pub const FIXED: &[&str] = &["expert", "zero", "random"];

/// MetaWorld's scripted policy for one task, queried on each frame's observation vector.
#[derive(Debug, Clone)]
pub struct Expert {
    task: String,
}

impl Expert {
    /// `task` is a MetaWorld v3 name; LIBERO's demonstrations are human teleoperation and it
    /// ships no scripted policies.
    pub fn new(env: &str, task: &str) -> Result<Self, PolicyError> {
        if env != "metaworld" {
            return Err(PolicyError::Usage(format!(
                "the expert policy exists for MetaWorld only (env `{env}`): use zero or random"
            )));
        }
        metaworld::instruction(task)?;
        Ok(Self { task: task.into() })
    }
}

impl Policy for Expert {
    fn name(&self) -> String {
        "expert".into()
    }
    fn reset(&mut self, _instruction: &str, _seed: u64) -> Result<(), PolicyError> {
        Ok(())
    }
    fn act(&mut self, obs: &Observation) -> Result<Vec<f32>, PolicyError> {
        Ok(metaworld::expert_action_for(&self.task, &obs.frame.state)?)
    }
}

/// All-zero actions.
#[derive(Debug, Clone)]
pub struct Zero {
    action_dim: usize,
}

impl Zero {
    pub fn new(action_dim: usize) -> Self {
        Self { action_dim }
    }
}

impl Policy for Zero {
    fn name(&self) -> String {
        "zero".into()
    }
    fn reset(&mut self, _instruction: &str, _seed: u64) -> Result<(), PolicyError> {
        Ok(())
    }
    fn act(&mut self, _obs: &Observation) -> Result<Vec<f32>, PolicyError> {
        Ok(vec![0.0; self.action_dim])
    }
}

/// Uniform actions in [-1, 1]; episode `seed` gives the same actions every time.
#[derive(Debug, Clone)]
pub struct Random {
    action_dim: usize,
    rng: Rng,
}

impl Random {
    pub fn new(action_dim: usize) -> Self {
        Self {
            action_dim,
            rng: Rng::stream(0, "rollout-policy"),
        }
    }
}

impl Policy for Random {
    fn name(&self) -> String {
        "random".into()
    }
    fn reset(&mut self, _instruction: &str, seed: u64) -> Result<(), PolicyError> {
        self.rng = Rng::stream(seed, "rollout-policy");
        Ok(())
    }
    fn act(&mut self, _obs: &Observation) -> Result<Vec<f32>, PolicyError> {
        Ok(self.rng.uniform_vec(self.action_dim, -1.0, 1.0))
    }
}

/// A fixed policy by name (`expert`, `zero`, `random`) for `task` of `env`.
pub fn fixed(
    name: &str,
    env: &str,
    task: &str,
    action_dim: usize,
) -> Result<Box<dyn Policy>, PolicyError> {
    Ok(match name {
        "expert" => Box::new(Expert::new(env, task)?),
        "zero" => Box::new(Zero::new(action_dim)),
        "random" => Box::new(Random::new(action_dim)),
        other => {
            return Err(PolicyError::Usage(format!(
                "unknown fixed policy `{other}`: expected one of {} or a policy folder",
                FIXED.join(", ")
            )))
        }
    })
}
