//! The ops check tensors' shapes, not only byte sizes: a GEMM on [`GpuTensor`]s whose shapes
//! disagree is refused with the tensor and both shapes named (even when every buffer is big
//! enough), LayerNorm, the heads, patchify/prefix, pool, GLU and RoPE panic on a mismatched
//! tensor, and a tensor is never wrapped
//! around a buffer smaller than its shape. The one positive case checks the tensor GEMM
//! against the f64 CPU reference.

mod common;
use common::{check, gpu, F32_SUM};
use travpro::ops::linear::{self, Epilogue, GemmArgs, HostLaunch, Linear, Scatter};
use travpro::ops::{self, embed, glu, heads, layernorm, pool, rope, Affine, DType, GpuTensor};
use travpro::seed::Rng;

fn t(data: &[f32], shape: &[usize]) -> GpuTensor {
    GpuTensor::upload(&gpu(), "t", data, shape).unwrap()
}

fn zeros(shape: &[usize]) -> GpuTensor {
    t(&vec![0.0; shape.iter().product()], shape)
}

fn affine(n: usize, k: usize) -> Affine {
    let mut rng = Rng::new(5);
    Affine {
        weight: t(&rng.vec(n * k, 0.5), &[n, k]),
        bias: t(&rng.vec(n, 0.1), &[n]),
    }
}

fn err(lin: &Linear, gemm: GemmArgs) -> String {
    let e = lin
        .record_gemm(&gpu(), &gemm)
        .err()
        .expect("a mismatched GEMM must be refused");
    format!("{e:#}")
}

#[test]
fn gemm_on_tensors_matches_the_reference() {
    let g = gpu();
    let lin = Linear::new(&g).unwrap();
    let (m, n, k) = (9, 12, 20);
    let mut rng = Rng::new(1);
    let x = rng.vec(m * k, 1.0);
    let a = affine(n, k);
    let gamma = rng.vec(n, 1.0);
    let y0 = rng.vec(m * n, 1.0);
    let (tx, tg, ty) = (t(&x, &[m, k]), t(&gamma, &[n]), t(&y0, &[m, n]));
    let gemm = GemmArgs {
        epi: Epilogue::Residual,
        x: &tx,
        affine: &a,
        gamma: Some(&tg),
        y: &ty,
        scatter: Scatter::contiguous(m),
    };
    ops::run(&g, &[lin.record_gemm(&g, &gemm).unwrap()]);
    let got = g.download(&ty.buffer, m * n).unwrap();
    let (w, b) = (
        g.download(&a.weight.buffer, n * k).unwrap(),
        g.download(&a.bias.buffer, n).unwrap(),
    );
    let mut want = y0.clone();
    let host = HostLaunch {
        epi: Epilogue::Residual,
        x: &x,
        w: &w,
        bias: &b,
        gamma: &gamma,
        mnk: (m, n, k),
        scatter: Scatter::contiguous(m),
    };
    linear::cpu(&host, &mut want);
    check("tensor GEMM", &got, &want, F32_SUM);
}

#[test]
fn gemm_refuses_mismatched_shapes() {
    let g = gpu();
    let lin = Linear::new(&g).unwrap();
    let (m, n, k) = (8, 12, 16);
    let (x, y, gamma) = (zeros(&[m, k]), zeros(&[m, n]), zeros(&[n]));
    let a = affine(n, k);
    let all = Scatter::contiguous(m);
    let ok = GemmArgs {
        epi: Epilogue::Bias,
        x: &x,
        affine: &a,
        gamma: None,
        y: &y,
        scatter: all,
    };
    assert!(lin.record_gemm(&g, &ok).is_ok());
    // the weight transposed: [k, n] holds n·k floats, as many bytes as [n, k]
    let at = Affine {
        weight: zeros(&[k, n]),
        bias: zeros(&[n]),
    };
    let e = err(&lin, GemmArgs { affine: &at, ..ok });
    assert!(
        e.contains("weight [16, 12]") && e.contains("[n, 16]"),
        "{e}"
    );
    // a bias of the wrong length
    let ab = Affine {
        weight: zeros(&[n, k]),
        bias: zeros(&[k]),
    };
    let e = err(&lin, GemmArgs { affine: &ab, ..ok });
    assert!(e.contains("bias: shape [16], expected [12]"), "{e}");
    // y reshaped: [n, m] holds the same bytes as [m, n]
    let yt = zeros(&[n, m]);
    let e = err(&lin, GemmArgs { y: &yt, ..ok });
    assert!(e.contains("y [12, 8] has not 12 columns"), "{e}");
    // a scatter writing past y's rows
    let sc = Scatter {
        rows_per_group: 4,
        group_stride: 5,
        group_offset: 1,
    };
    let e = err(&lin, GemmArgs { scatter: sc, ..ok });
    assert!(e.contains("has 8 rows, the scatter writes row 9"), "{e}");
    // the residual needs γ [n]; other epilogues take none
    let res = GemmArgs {
        epi: Epilogue::Residual,
        ..ok
    };
    assert!(err(&lin, res).contains("needs gamma"));
    let short = zeros(&[n - 1]);
    let e = err(
        &lin,
        GemmArgs {
            gamma: Some(&short),
            ..res
        },
    );
    assert!(e.contains("gamma: shape [11], expected [12]"), "{e}");
    let e = err(
        &lin,
        GemmArgs {
            gamma: Some(&gamma),
            ..ok
        },
    );
    assert!(e.contains("gamma given to a Bias epilogue"), "{e}");
    // f16 weights to an f32 GEMM
    let a16 = Affine {
        weight: GpuTensor::upload_as(&g, "w16", &vec![0.0; n * k], &[n, k], DType::F16).unwrap(),
        bias: zeros(&[n]),
    };
    let e = err(&lin, GemmArgs { affine: &a16, ..ok });
    assert!(e.contains("is F16, the kernel reads F32"), "{e}");
}

#[test]
fn tensors_refuse_short_buffers_and_wrong_lengths() {
    let g = gpu();
    let buf = g.storage("small", 16).unwrap();
    let e = GpuTensor::new(buf, &[2, 3], DType::F32).unwrap_err();
    assert!(format!("{e:#}").contains("the shape needs 24"), "{e:#}");
    let e = GpuTensor::upload(&g, "x", &[1.0; 5], &[2, 3]).unwrap_err();
    assert!(
        format!("{e:#}").contains("5 values for shape [2, 3]"),
        "{e:#}"
    );
    let x = zeros(&[2, 3, 4]);
    assert_eq!((x.rows(), x.cols(), x.len(), x.bytes()), (6, 4, 24, 96));
}

#[test]
#[should_panic(expected = "layernorm of x [4, 8]: weight: shape [7], expected [8]")]
fn layernorm_refuses_a_mismatched_affine() {
    let g = gpu();
    let ln = layernorm::LayerNorm::new(&g).unwrap();
    let a = Affine {
        weight: zeros(&[7]),
        bias: zeros(&[8]),
    };
    let (x, y) = (zeros(&[4, 8]), zeros(&[4, 8]));
    let _ = ln.record(&g, &x, &a, &y, 1e-5);
}

#[test]
#[should_panic(expected = "heads of phi [6, 5]: weight: shape [2, 5], expected [3, 5]")]
fn heads_refuse_a_missing_row() {
    let g = gpu();
    let h = heads::Heads::new(&g).unwrap();
    let a = Affine {
        weight: zeros(&[2, 5]),
        bias: zeros(&[4]),
    };
    let (phi, pi, d) = (zeros(&[6, 5]), zeros(&[6]), zeros(&[6]));
    let _ = h.record(&g, &phi, &a, &pi, &d);
}

// The embedding, pooling, GLU and RoPE launches check their tensors too: each case below has
// buffers big enough for the kernel, only the shape is wrong (a transposed or short tensor).

/// A zeroed f32 tensor of `shape` on a buffer of `floats` values (more than the shape needs).
fn roomy(shape: &[usize], floats: usize) -> GpuTensor {
    GpuTensor::new(
        gpu().storage("roomy", floats as u64 * 4).unwrap(),
        shape,
        DType::F32,
    )
    .unwrap()
}

#[test]
#[should_panic(expected = "patchify: image: shape [1, 3, 32, 16], expected [1, 3, 16, 32]")]
fn patchify_refuses_a_transposed_image() {
    let g = gpu();
    let e = embed::Embed::new(&g).unwrap();
    let s = embed::Shape {
        batch: 1,
        channels: 3,
        height: 16,
        width: 32,
        patch: 16,
        prefix: 1,
        hidden: 4,
    };
    let _ = e.record_patchify(&g, &s, &zeros(&[1, 3, 32, 16]), &zeros(&[2, 768]));
}

#[test]
#[should_panic(expected = "prefix: x: shape [3, 4], expected [6, 4]")]
fn prefix_refuses_a_short_residual_stream() {
    let g = gpu();
    let e = embed::Embed::new(&g).unwrap();
    let s = embed::Shape {
        batch: 2,
        channels: 3,
        height: 32,
        width: 16,
        patch: 16,
        prefix: 1,
        hidden: 4,
    };
    let _ = e.record_prefix(&g, &s, &zeros(&[1, 4]), &roomy(&[3, 4], 24));
}

#[test]
#[should_panic(expected = "pool: cells: shape [2, 8], expected [4, 4]")]
fn pool_refuses_a_wrong_grid() {
    let g = gpu();
    let p = pool::Pool::new(&g).unwrap();
    let s = pool::Shape {
        batch: 1,
        tokens: 5,
        prefix: 1,
        hp: 2,
        wp: 2,
        gh: 2,
        gw: 2,
        d: 4,
    };
    let _ = p.record(&g, &s, &zeros(&[5, 4]), &zeros(&[2, 8]));
}

#[test]
#[should_panic(expected = "glu: gate and up: shape [3, 8], expected [3, 12]")]
fn glu_refuses_gate_up_of_another_width() {
    let g = gpu();
    let k = glu::Glu::new(&g, glu::Act::Silu).unwrap();
    let _ = k.record(&g, &roomy(&[3, 8], 36), &zeros(&[3, 6]));
}

#[test]
#[should_panic(expected = "rope: cos: shape [8, 4], expected [4, 8]")]
fn rope_refuses_transposed_tables() {
    let g = gpu();
    let r = rope::Rope::new(&g).unwrap();
    let s = rope::Shape {
        batch: 1,
        tokens: 5,
        prefix: 1,
        hp: 2,
        wp: 2,
        heads: 1,
        head_dim: 8,
    };
    let _ = r.record(&g, &s, &zeros(&[8, 4]), &zeros(&[4, 8]), &zeros(&[5, 24]));
}
