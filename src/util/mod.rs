//! Level 0: helpers every other layer may use (files, weight resolution, configs, devices).
//! Nothing here knows about models or datasets.

pub mod checksum;
pub mod config;
pub mod device;
pub mod dirs;
pub mod font;
pub mod fs;
pub mod hash;
pub mod hub;
pub mod log;
pub mod malloc;
pub mod progress;
pub mod rng;
pub mod zip;
