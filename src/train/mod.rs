//! Level 6: training, stage 1 and stage 2, on one loop ([`learner::fit`]) and its pieces
//! (optimiser, schedule, clipping, checkpoints of several models). A stage says what one step
//! and one validation are ([`learner::TrainStep`]); the CLI only wires them.

pub mod clip_grad;
pub mod learner;
pub mod optim;
pub mod policy;
pub mod pretrain;
pub mod run;
pub mod schedule;

impl From<crate::viz::VizError> for crate::pipeline::Error {
    fn from(e: crate::viz::VizError) -> Self {
        crate::pipeline::Error::Other(Box::new(e))
    }
}
