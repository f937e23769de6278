//! The Engine (frames in, maps out; sites; the two-slot stream) lives in `travpro-core`
//! ([`travpro_core::engine`]), which builds for the browser too; this module adds what needs the
//! native pipeline: decoded images shrunk on the CPU, and the `eval`/`adapt` pass over pair files.

pub use travpro_core::engine::*;

use crate::model::Maps;
use crate::pipeline::evaluate::{self, Evaluation, Request};
use crate::pipeline::preprocess;
use anyhow::Result;
use image::RgbImage;

/// The [`Engine`]'s native-pipeline methods.
pub trait EngineExt {
    /// Decoded images (any size; one bigger than a GPU staging buffer is shrunk on the CPU
    /// first, as `travpro score` does) through the student with the active site, in chunks of
    /// `Student::max_batch`: π, d (d′) and, when `want_features`, φ.
    fn maps_of(&mut self, images: &[RgbImage], want_features: bool) -> Result<Vec<Maps>>;

    /// `eval`'s and `adapt`'s pass over pair and non-ground files
    /// ([`evaluate::evaluate_with`]) on this engine's student, with the active site;
    /// `progress(done, total)` after every batch of images.
    fn evaluate(&mut self, req: &Request<'_>, progress: &mut dyn FnMut(usize, usize))
        -> Evaluation;
}

impl EngineExt for Engine {
    fn maps_of(&mut self, images: &[RgbImage], want_features: bool) -> Result<Vec<Maps>> {
        let (w, h) = self.input_size();
        let limit = self.student().max_frame_bytes();
        let shrunk: Vec<_> = images
            .iter()
            .map(|o| preprocess::shrink_for_gpu(o, limit, w, h))
            .collect();
        let frames = preprocess::frames_or_shrunk(images, &shrunk);
        self.infer_batch_with(&frames, want_features)
    }

    fn evaluate(
        &mut self,
        req: &Request<'_>,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Evaluation {
        evaluate::evaluate_with(self.student_mut(), req, progress)
    }
}
