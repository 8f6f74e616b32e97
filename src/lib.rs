//! # storm
//!
//! A Rust implementation of STORM (Chapin, Dellandrea & Chen: *Slot-based Task-aware
//! Object-centric Representation for robotic Manipulation*) on candle.
//!
//! | paper | module |
//! |---|---|
//! | §III-A frozen DINOv2 features `F = B(I)`, CLIP text `z_emb`, dense CLIP `F_CLIP` | [`backbones`] |
//! | shared layers (fused softmax / LayerNorm / GELU kernels with gradients, attention, transformer layer, resampling) | [`nn`] |
//! | image, dataset and demonstration formats; training windows | [`data`] |
//! | §III-A the STORM module: noun-initialised slot attention, MLP decoder, `l_rec`, `l_sem`, `l_pen` | [`slots`] |
//! | §IV-B simulators (MetaWorld, LIBERO through embedded Python), OOD shifts, instruction nouns (§III-C) | [`envs`] |
//! | the module with its frozen backbones, exported and loaded | [`pipeline`] |
//! | §III-C the policy: tokens, mask encodings, transformer decoder, GMM / MSE head; the `Policy` trait | [`policy`] |
//! | §IV object discovery (Table I) and success rates in and out of distribution (Tables II–IV) | [`eval`] |
//! | `storm serve`: a trained policy over openpi's websocket protocol | [`serve`] |
//! | stage 1 (§IV-A pre-training) and stage 2 (§III-C joint slot–policy training) | [`train`] |
//!
//! Imports point one way, from `util` up to `cli` (see docs/architecture.md;
//! `tests/layering.rs` enforces it).

pub mod backbones;
pub mod checkpoint;
pub mod cli;
pub mod data;
pub mod envs;
pub mod eval;
pub mod nn;
pub mod pipeline;
pub mod policy;
pub mod serve;
pub mod slots;
pub mod train;
pub mod util;
pub mod viz;
