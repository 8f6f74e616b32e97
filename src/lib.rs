//! # storm
//!
//! A Rust implementation of STORM (Chapin, Dellandrea & Chen: *Slot-based Task-aware
//! Object-centric Representation for robotic Manipulation*) on candle.
//!
//! | paper | module |
//! |---|---|
//! | §III-A frozen DINOv2 features `F = B(I)`, CLIP text `z_emb`, dense CLIP `F_CLIP` | [`backbones`] |
//! | shared layers (LayerNorm with gradients, attention, resampling) | [`nn`] |
//! | image and dataset formats | [`data`] |
//! | §IV-B simulators (MetaWorld through embedded Python), OOD shifts, instruction nouns (§III-C) | [`envs`] |
//!
//! Imports point one way: `util` ← `nn`, `data` ← `backbones` ← `cli` (see the README's
//! architecture section; `tests/layering.rs` enforces it).

pub mod backbones;
pub mod checkpoint;
pub mod cli;
pub mod data;
pub mod envs;
pub mod eval;
pub mod nn;
pub mod pipeline;
pub mod policy;
pub mod slots;
pub mod train;
pub mod util;
pub mod viz;
