//! The cooperative-matrix GEMM (`ops::coop`). Everywhere: its WGSL parses and validates in naga
//! (with the cooperative-matrix capability) and compiles to SPIR-V; the same kernel with the
//! matrix steps emulated by scalar loops matches the CPU on ragged sizes (staging, f16 unpacking,
//! epilogues, scatter); `CoopLinear::new` fails cleanly where the device has no cooperative
//! matrices (lavapipe). On an adapter with them (NVIDIA, AMD RDNA3, Apple; not lavapipe):
//! `cargo test --release --test coop -- --ignored` runs the real kernel against the CPU.

mod common;

use common::rel_err;
use travpro::gpu::Gpu;
use travpro::ops::coop::{self, CoopLinear};
use travpro::ops::linear::{self, Epilogue, Scatter};
use travpro::seed::Rng;

const EPILOGUES: [Epilogue; 4] = [
    Epilogue::Bias,
    Epilogue::Gelu,
    Epilogue::Residual,
    Epilogue::Silu,
];

/// Parses and validates `src`, then writes SPIR-V with the override constant `EPI` set to `epi`.
fn validate(src: &str, epi: Epilogue) -> naga::Module {
    let module = naga::front::wgsl::parse_str(src).unwrap_or_else(|e| {
        panic!("coop WGSL does not parse:\n{}", e.emit_to_string(src));
    });
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("coop WGSL does not validate:\n{}", e.emit_to_string(src)));
    // the SPIR-V backend (what the Vulkan device receives) accepts it too, EPI set as the
    // pipeline sets it
    let mut constants = naga::back::PipelineConstants::default();
    constants.insert(
        "EPI".to_string(),
        coop::source(epi, 64, false).constants()[0].1,
    );
    let (specialised, info) = naga::back::pipeline_constants::process_overrides(
        &module,
        &info,
        Some((naga::ShaderStage::Compute, "main")),
        &constants,
    )
    .expect("EPI applies");
    naga::back::spv::write_vec(
        &specialised,
        &info,
        &naga::back::spv::Options::default(),
        None,
    )
    .expect("coop module writes SPIR-V");
    module
}

#[test]
fn coop_wgsl_validates_in_naga() {
    // workgroups of 4 subgroups at 32 (NVIDIA, AMD RDNA), 64 (AMD wave64) and 16 (Intel)
    for wg in [128, 256, 64] {
        for e in EPILOGUES {
            validate(&coop::full_wgsl(e, wg, false), e);
            validate(&coop::full_wgsl(e, wg, true), e);
        }
    }
    // it really is a cooperative-matrix kernel: without the capability naga refuses it
    let src = coop::full_wgsl(Epilogue::Bias, 128, false);
    let module = naga::front::wgsl::parse_str(&src).unwrap();
    let caps = naga::valid::Capabilities::all() - naga::valid::Capabilities::COOPERATIVE_MATRIX;
    assert!(
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps)
            .validate(&module)
            .is_err()
    );
}

#[test]
fn coop_new_fails_cleanly_without_the_feature() {
    let g = common::gpu();
    if g.coop_matrix() {
        eprintln!(
            "{} has cooperative matrices: nothing to check",
            g.describe()
        );
        return;
    }
    let err = CoopLinear::new(&g)
        .err()
        .expect("CoopLinear::new must fail");
    let msg = format!("{err:#}");
    assert!(msg.contains("cooperative"), "{msg}");
}

/// f16 weights in the format `ops::coop` reads: row-major, byte size rounded up to 16, zero padded.
fn upload_f16(g: &Gpu, label: &str, data: &[f32]) -> wgpu::Buffer {
    let mut h: Vec<half::f16> = data.iter().map(|&v| half::f16::from_f32(v)).collect();
    h.resize(data.len().max(1).div_ceil(8) * 8, half::f16::ZERO);
    let buf = g.storage(label, (h.len() * 2) as u64).unwrap();
    g.queue.write_buffer(&buf, 0, bytemuck::cast_slice(&h));
    buf
}

/// Every epilogue on ragged sizes (K % 8 == 0 and not: both w load paths; M, N across tile
/// edges), contiguous and scattered rows; returns the worst error on the reference's scale.
fn check_all(g: &Gpu, op: &CoopLinear, tol: f64) -> f64 {
    let mut rng = Rng::new(21);
    let mut worst = 0f64;
    for &(m, n, k) in &[
        (1, 1, 1),
        (5, 7, 3),
        (64, 64, 64),
        (65, 63, 40),
        (70, 130, 33),
        (129, 72, 200),
        (33, 200, 768),
    ] {
        for epi in EPILOGUES {
            for scattered in [false, true] {
                let scatter = if scattered {
                    // rows land behind a 3-row prefix in groups of 5 (the patch-embedding shape)
                    Scatter {
                        rows_per_group: 5,
                        group_stride: 8,
                        group_offset: 3,
                    }
                } else {
                    Scatter::contiguous(m)
                };
                let rows = scatter.row(m - 1) + 1;
                let x = rng.vec(m * k, 1.0);
                let w = rng.vec(n * k, 0.5);
                let b = rng.vec(n, 0.5);
                let gm = rng.vec(n, 1.0);
                let y0 = rng.vec(rows * n, 1.0);
                let bx = g.upload("x", &x).unwrap();
                let bw = upload_f16(g, "w", &w);
                let bb = g.upload("b", &b).unwrap();
                let bg = g.upload("g", &gm).unwrap();
                let by = g.upload("y", &y0).unwrap();
                let d = op.record(
                    g,
                    &linear::Launch {
                        epi,
                        x: &bx,
                        w: &bw,
                        bias: &bb,
                        gamma: &bg,
                        y: &by,
                        mnk: (m, n, k),
                        scatter,
                    },
                );
                travpro::ops::run(g, &[d]);
                let got = g.download(&by, rows * n).unwrap();
                let mut want = y0.clone();
                coop::cpu(
                    &linear::HostLaunch {
                        epi,
                        x: &x,
                        w: &w,
                        bias: &b,
                        gamma: &gm,
                        mnk: (m, n, k),
                        scatter,
                    },
                    &mut want,
                );
                let e = rel_err(&got, &want);
                worst = worst.max(e);
                // f16 operands, f32 accumulation: the reference rounds x and w alike, so only
                // the accumulation differs (tensor cores may accumulate below IEEE f32 precision)
                assert!(
                    e < tol,
                    "{epi:?} m {m} n {n} k {k} scattered {scattered}: {e}"
                );
                // rows the scatter skips are untouched
                if scattered {
                    for r in 0..rows {
                        if (0..m).all(|i| scatter.row(i) != r) {
                            assert_eq!(&got[r * n..][..n], &y0[r * n..][..n], "row {r}");
                        }
                    }
                }
            }
        }
    }
    // and the f16 rounding is what separates it from the f32 GEMM's reference
    let (m, n, k) = (40, 50, 96);
    let x = rng.vec(m * k, 1.0);
    let w = rng.vec(n * k, 0.5);
    let zeros = vec![0.0; n];
    let (mut exact, mut rounded) = (vec![0.0; m * n], vec![0.0; m * n]);
    let all = Scatter::contiguous(m);
    let mnk = (m, n, k);
    linear::cpu(
        &linear::HostLaunch {
            epi: Epilogue::Bias,
            x: &x,
            w: &w,
            bias: &zeros,
            gamma: &zeros,
            mnk,
            scatter: all,
        },
        &mut exact,
    );
    coop::cpu(
        &linear::HostLaunch {
            epi: Epilogue::Bias,
            x: &x,
            w: &w,
            bias: &zeros,
            gamma: &zeros,
            mnk,
            scatter: all,
        },
        &mut rounded,
    );
    let e = rel_err(&rounded, &exact);
    assert!(e > 1e-5 && e < 1e-2, "f16 rounding error {e}");
    worst
}

#[test]
fn coop_emulated_matches_cpu_ragged_all_epilogues() {
    let g = common::gpu();
    let op = CoopLinear::emulated(&g).expect("SHADER_F16 and SUBGROUP (lavapipe has both)");
    let e = check_all(&g, &op, 1e-4);
    eprintln!("emulated coop GEMM: worst error {e:.2e}");
}

#[test]
#[ignore = "needs an adapter with cooperative matrix (not lavapipe); run: cargo test --release --test coop -- --ignored"]
fn coop_matches_cpu_ragged_all_epilogues() {
    travpro::gpu::request_coop_matrix(true);
    let g = Gpu::new().unwrap();
    assert!(
        g.coop_matrix(),
        "{} offers no cooperative matrices (16×16×16 f16→f32), or TRAVPRO_COOP_MATRIX=0 is set",
        g.describe()
    );
    let op = CoopLinear::new(&g).unwrap();
    eprintln!(
        "{}: cooperative-matrix GEMM, {} invocations per workgroup",
        g.describe(),
        op.workgroup_size()
    );
    let e = check_all(&g, &op, 1e-3);
    eprintln!("coop GEMM: worst error {e:.2e}");
}
