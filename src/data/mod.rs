//! Level 1: datasets and their on-disk formats. Nothing here knows the models.

pub mod episodes;
pub mod image;
