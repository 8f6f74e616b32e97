//! Level 1: datasets and their on-disk formats. Nothing here knows the models.

pub mod feature_cache;
pub mod image;
