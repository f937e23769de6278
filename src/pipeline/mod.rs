//! Layer 4: the pipeline around the model: decoding and preprocessing ([`preprocess`]), finding
//! inputs and naming outputs ([`inputs`]), writing maps ([`output`]), and the batch driver
//! ([`score`]) behind `travpro score`; token files ([`tokens`]) and the teacher drivers
//! ([`teacher`]) behind `travpro teacher` and `travpro teacher-norm`; the benchmark ([`mod@bench`])
//! behind `travpro bench`; the commands themselves ([`command`]: one function per CLI command,
//! taking a plain option struct), which `src/main.rs` only parses flags into; pairs, masks and
//! non-ground labels built from existing annotations ([`annotations`]) behind `travpro pairs`.

pub mod adapt;
pub mod annotations;
pub mod bag;
pub mod bank;
pub mod bench;
pub mod bev;
pub mod cdr;
pub mod command;
pub mod engine;
pub mod evaluate;
pub mod fit_teacher;
pub mod grid_masks;
pub mod inputs;
pub mod jpeg;
pub mod output;
pub mod pairs;
pub mod preprocess;
pub mod score;
pub mod selftest;
pub mod teacher;
pub mod tokens;
