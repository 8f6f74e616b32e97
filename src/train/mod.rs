//! Level 5: training loops and their pieces (optimiser, schedule, clipping). Each loop calls
//! small named functions (step, validate, save); the CLI only wires them.

pub mod clip_grad;
pub mod optim;
pub mod pretrain;
pub mod schedule;
