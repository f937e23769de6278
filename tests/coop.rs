//! The cooperative-matrix GEMM (`ops::coop`). Everywhere: its WGSL parses and validates in naga
//! (with the cooperative-matrix capability) and compiles to SPIR-V; the same kernel with the
//! matrix steps emulated by scalar loops matches the CPU on ragged sizes (staging, f16 unpacking,
//! epilogues, scatter); `CoopLinear::new` fails cleanly where the device has no cooperative
//! matrices (lavapipe). On an adapter with them (NVIDIA, AMD RDNA3, Apple; not lavapipe):
//! `cargo test --release --test coop -- --ignored` runs the real kernel against the CPU.

mod common;

use common::op::{case, out, rel_err, run_cases, Case, Compare, Tol};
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

/// The emulated kernel: the reference rounds x and w to f16 as the kernel stages them, so only
/// the f32 accumulation (in another order) differs.
const EMULATED: Tol = Tol::rel(
    1e-4,
    "f16 operands rounded alike in the reference; f32 sums",
);
/// The real kernel: tensor cores may accumulate below IEEE f32 precision.
const TENSOR_CORES: Tol = Tol::rel(1e-3, "f16 operands rounded alike; tensor-core accumulation");
/// Output rows the scatter skips keep what the buffer held.
const UNTOUCHED: Tol = Tol::exact("rows no input row lands on are not written");

/// One launch: the epilogue, the sizes and where the rows land.
#[derive(Clone, Copy, Debug)]
struct Gemm {
    epi: Epilogue,
    mnk: (usize, usize, usize),
    scatter: Scatter,
}

impl Gemm {
    fn out_rows(&self) -> usize {
        self.scatter.row(self.mnk.0 - 1) + 1
    }
}

/// The case table: every epilogue on ragged sizes (K % 8 == 0 and not: both w load paths; M, N
/// across tile edges), contiguous and scattered rows, each within `tol`.
fn cases(tol: Tol) -> Vec<Case<Gemm>> {
    let mut v = Vec::new();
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
                let name = format!("{epi:?} {m}x{n}x{k} scattered {scattered}");
                let g = Gemm {
                    epi,
                    mnk: (m, n, k),
                    scatter,
                };
                v.push(case(name, g, tol));
            }
        }
    }
    v
}

/// The op under test, the one place that calls it: y = epi(x·wᵀ + bias) with w uploaded as f16,
/// into the scattered rows of a buffer holding `y0`; returns the whole buffer.
fn coop_op(g: &Gpu, op: &CoopLinear, c: &Gemm, [x, w, b, gm, y0]: [&[f32]; 5]) -> Vec<f32> {
    let bx = g.upload("x", x).unwrap();
    let bw = upload_f16(g, "w", w);
    let bb = g.upload("b", b).unwrap();
    let bg = g.upload("g", gm).unwrap();
    let by = g.upload("y", y0).unwrap();
    let d = op.record(
        g,
        &linear::Launch {
            epi: c.epi,
            x: &bx,
            w: &bw,
            bias: &bb,
            gamma: &bg,
            y: &by,
            mnk: c.mnk,
            scatter: c.scatter,
        },
    );
    travpro::ops::run(g, &[d]);
    g.download(&by, y0.len()).unwrap()
}

/// The rows of `y` (width n) no input row lands on.
fn skipped_rows(c: &Gemm, y: &[f32]) -> Vec<f32> {
    let (m, n, _) = c.mnk;
    (0..c.out_rows())
        .filter(|&r| (0..m).all(|i| c.scatter.row(i) != r))
        .flat_map(|r| y[r * n..(r + 1) * n].to_vec())
        .collect()
}

/// Runs the case table on `op` against [`coop::cpu`] (which rounds x and w to f16 as the kernel
/// does).
fn check_all(g: &Gpu, what: &str, op: &CoopLinear, tol: Tol) {
    let mut rng = Rng::new(21);
    run_cases(what, &cases(tol), |cs| {
        let c = &cs.shape;
        let (m, n, k) = c.mnk;
        let rows = c.out_rows();
        let x = rng.vec(m * k, 1.0);
        let w = rng.vec(n * k, 0.5);
        let b = rng.vec(n, 0.5);
        let gm = rng.vec(n, 1.0);
        let y0 = rng.vec(rows * n, 1.0);
        let got = coop_op(g, op, c, [&x, &w, &b, &gm, &y0]);
        let mut want = y0.clone();
        coop::cpu(
            &linear::HostLaunch {
                epi: c.epi,
                x: &x,
                w: &w,
                bias: &b,
                gamma: &gm,
                mnk: c.mnk,
                scatter: c.scatter,
            },
            &mut want,
        );
        let mut outs: Vec<Compare> = Vec::new();
        let skipped = skipped_rows(c, &got);
        if !skipped.is_empty() {
            outs.push(out(
                "skipped rows",
                skipped,
                skipped_rows(c, &y0),
                UNTOUCHED,
            ));
        }
        outs.push(out("y", got, want, cs.tol));
        outs
    });
}

/// The f16 rounding is what separates coop's reference from the f32 GEMM's.
fn f16_rounding_is_visible() {
    let mut rng = Rng::new(22);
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
}

#[test]
fn coop_emulated_matches_cpu_ragged_all_epilogues() {
    let g = common::gpu();
    let op = CoopLinear::emulated(&g).expect("SHADER_F16 and SUBGROUP (lavapipe has both)");
    check_all(&g, "coop (emulated)", &op, EMULATED);
    f16_rounding_is_visible();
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
    check_all(&g, "coop", &op, TENSOR_CORES);
}
