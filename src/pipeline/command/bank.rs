//! `travpro bank` (k-means prototype bank), `travpro fit-teacher` (the readout fit, then a
//! complete bank) and `travpro grid-masks` (PNG masks to token-grid ground masks): progress bars
//! and reports around [`crate::pipeline::bank`], [`crate::pipeline::fit_teacher`] and
//! [`crate::pipeline::grid_masks`].

use super::{print_errors, step_bar, Outcome};
use crate::gpu::Gpu;
use crate::pipeline::bank::BankRequest;
use crate::pipeline::fit_teacher::FitRequest;
use anyhow::Result;
use std::path::{Path, PathBuf};

/// Runs `bank` with a progress bar; prints the result (as JSON with `json`).
pub fn run_bank(req: &BankRequest, json: bool) -> Result<()> {
    let gpu = Gpu::new()?;
    let pb = step_bar(req.iters, "k-means");
    let o = crate::pipeline::bank::run_bank(gpu, req, &mut |it, inertia| {
        pb.set_position(it as u64);
        pb.set_message(format!("inertia {inertia:.6}"));
    });
    pb.finish_and_clear();
    let o = o?;
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&o.json(&req.output)).unwrap_or_default()
        );
    } else {
        let r = &o.result;
        println!(
            "wrote {}: K = {}, C = {}, {} tokens from {} files, {} iterations, inertia {:.6} → {:.6} \
             (final {:.6}), {} empty clusters re-seeded, {:.0} tokens/s per iteration",
            req.output.display(),
            o.bank.k,
            o.bank.c,
            r.tokens,
            o.files,
            r.iterations,
            r.inertia.first().copied().unwrap_or(f64::NAN),
            r.inertia.last().copied().unwrap_or(f64::NAN),
            r.final_inertia,
            r.reseeded.len(),
            o.tokens_per_second()
        );
    }
    Ok(())
}

/// Runs `fit-teacher` with a progress bar; prints the result (as JSON with `json`). Skipped
/// pair lines: [`Outcome::SomeFailed`].
pub fn run_fit_teacher(req: &FitRequest, json: bool) -> Result<Outcome> {
    if req.opts.batch_pairs == Some(0) {
        anyhow::bail!("--batch-pairs must be at least 1");
    }
    let gpu = Gpu::new()?;
    let pb = step_bar(req.opts.steps, "fit");
    let o = crate::pipeline::fit_teacher::run_fit(
        gpu,
        req,
        &mut |w| pb.suspend(|| eprintln!("travpro: warning: {w}")),
        &mut |step, loss| {
            pb.set_position(step as u64);
            pb.set_message(format!("batch loss {loss:.4}"));
        },
    );
    pb.finish_and_clear();
    let o = o?;
    print_errors(&o.errors);
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&o.json(&req.output)).unwrap_or_default()
        );
    } else {
        let f = &o.fit;
        println!(
            "wrote {}: {} pairs used ({} skipped), {} steps, loss {:.4}, train accuracy {:.4}{}, τ = {:.4}, \
             {} of {} prototypes got gradient, m = {:.6}, σ_f = {:.6} over {} tokens",
            req.output.display(),
            o.pairs_used,
            o.errors.len(),
            f.step_loss.len(),
            f.final_loss,
            f.train_accuracy,
            f.report_curve
                .last()
                .map_or(String::new(), |(_, acc)| format!(", report accuracy {acc:.4}")),
            f.readout.log_tau.exp(),
            f.prototypes_with_gradient,
            o.bank.k,
            o.bank.map_mean,
            o.bank.map_std,
            o.norm_tokens
        );
    }
    Ok(Outcome::of(o.errors.is_empty()))
}

/// Runs `grid-masks` at a grid of `h` × `w` tokens. Some masks failed: [`Outcome::SomeFailed`].
pub fn run_grid_masks(masks: &[PathBuf], output: &Path, h: usize, w: usize) -> Result<Outcome> {
    let o = crate::pipeline::grid_masks::grid_masks(masks, output, h, w)?;
    for (p, e) in &o.failed {
        eprintln!("travpro: {}: {e}", p.display());
    }
    println!(
        "wrote {} ground masks at {h}x{w} to {}{}",
        o.written.len(),
        output.display(),
        if o.failed.is_empty() {
            String::new()
        } else {
            format!(" ({} failed)", o.failed.len())
        }
    );
    Ok(Outcome::of(o.failed.is_empty()))
}
