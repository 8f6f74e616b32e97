//! Level 5: training loops and their pieces (optimiser, schedule, clipping). Each loop calls
//! small named functions (step, validate, save); the CLI only wires them.

pub mod clip_grad;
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
