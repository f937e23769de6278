//! The GEMM (`ops::linear`) in every variant against its CPU reference on random inputs with
//! ragged sizes: f32 / f16 × vec4 / scalar path × every tile × every epilogue, the scattered
//! output rows, the f16 weight format, the buffer-size checks and the precision choice.
//!
//! Tolerances (`common::rel_err`: max |gpu − ref| / std(ref)):
//! - f32: 1e-5 against `linear::cpu` (f64 accumulation);
//! - f16: 1e-5 against `linear::cpu` on x and w rounded to f16 first (`linear::round_f16`): the
//!   kernel multiplies the f16 values exactly in f32 and sums in f32, so only f32 summation error
//!   remains; and 5e-3 against the unrounded reference (the f16 quantisation of x and w: about
//!   2⁻¹¹ relative per factor, a few σ of its sum over k).

mod common;
use common::{check, gpu, Tol, F32_SUM};
use travpro::gpu::Gpu;
use travpro::model::Precision;
use travpro::ops::linear::{Epilogue, Linear, Scatter, Tile};
use travpro::ops::{self, linear};
use travpro::seed::Rng;

/// f16 against the unrounded f32 reference: the f16 quantisation of x and w (about 2⁻¹¹
/// relative per factor), a few σ of its sum over k.
const F16_QUANTISATION: Tol = Tol {
    bound: 5e-3,
    why: "f16 rounding of x and w against the unrounded reference",
};

/// n % 4 == 0 and k % 4 == 0: the vec4 path. m, n, k straddle every tile edge (64, 128) and BK.
const VEC4_SHAPES: &[(usize, usize, usize)] = &[
    (1, 4, 4),
    (3, 132, 20),
    (5, 68, 132),
    (17, 260, 36),
    (63, 64, 8),
    (65, 128, 68),
    (129, 196, 16),
];

/// k % 4 != 0 or n % 4 != 0 (or k = 0: y = epi(bias)): the scalar path.
const SCALAR_SHAPES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (3, 8, 0),
    (3, 5, 17),
    (5, 129, 3),
    (17, 65, 63),
    (63, 3, 129),
    (65, 64, 33),
    (129, 17, 64),
];

fn precisions(g: &Gpu) -> Vec<Precision> {
    let mut p = vec![Precision::F32];
    if Precision::F16.supported(g) {
        p.push(Precision::F16);
    } else {
        println!("adapter has no SHADER_F16: f16 variants not tested");
    }
    p
}

fn tiles(p: Precision) -> Vec<Tile> {
    let mut t = Tile::tiled().to_vec();
    if p == Precision::F32 {
        t.push(Tile::Legacy64);
    }
    t
}

fn upload_w(g: &Gpu, p: Precision, w: &[f32]) -> wgpu::Buffer {
    match p {
        Precision::F32 => g.upload("w", w).unwrap(),
        Precision::F16 => g.upload_f16("w", w).unwrap(),
    }
}

/// Runs one GEMM on the GPU and checks it; returns the error against the reference (f16: the
/// rounded one) and, for f16, against the unrounded one.
#[allow(clippy::too_many_arguments)]
fn check_one(
    g: &Gpu,
    lin: &Linear,
    rng: &mut Rng,
    epi: Epilogue,
    (m, n, k): (usize, usize, usize),
    scatter: Scatter,
    out_rows: usize,
    what: &str,
) -> (f64, f64) {
    let p = lin.precision();
    let x = rng.vec(m * k, 1.0);
    let w = rng.vec(n * k, 0.5);
    let bias = rng.vec(n, 0.5);
    let gamma = rng.vec(n, 1.0);
    let y0 = rng.vec(out_rows * n, 1.0);
    let bx = g.upload("x", &x).unwrap();
    let bw = upload_w(g, p, &w);
    let bb = g.upload("b", &bias).unwrap();
    let bg = g.upload("g", &gamma).unwrap();
    let by = g.upload("y", &y0).unwrap();
    let d = lin
        .try_record(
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
        )
        .unwrap();
    ops::run(g, &[d]);
    let got = g.download(&by, out_rows * n).unwrap();
    let (xr, wr) = match p {
        Precision::F32 => (x.clone(), w.clone()),
        Precision::F16 => (linear::round_f16(&x), linear::round_f16(&w)),
    };
    let mut want = y0.clone();
    linear::cpu(
        &linear::HostLaunch {
            epi,
            x: &xr,
            w: &wr,
            bias: &bias,
            gamma: &gamma,
            mnk: (m, n, k),
            scatter,
        },
        &mut want,
    );
    // f16: the reference on the f16-rounded x and w, so only f32 summation error remains
    let e = check(what, &got, &want, F32_SUM);
    // rows no input row lands on are untouched
    let mut hit = vec![false; out_rows];
    for r in 0..m {
        hit[scatter.row(r)] = true;
    }
    for (r, _) in hit.iter().enumerate().filter(|(_, h)| !**h) {
        assert_eq!(
            got[r * n..(r + 1) * n],
            y0[r * n..(r + 1) * n],
            "{what}: row {r} was written"
        );
    }
    if p == Precision::F16 {
        let mut exact = y0.clone();
        linear::cpu(
            &linear::HostLaunch {
                epi,
                x: &x,
                w: &w,
                bias: &bias,
                gamma: &gamma,
                mnk: (m, n, k),
                scatter,
            },
            &mut exact,
        );
        let q = check(
            &format!("{what} (unrounded)"),
            &got,
            &exact,
            F16_QUANTISATION,
        );
        return (e, q);
    }
    (e, 0.0)
}

#[test]
fn every_variant_every_epilogue_ragged() {
    let g = gpu();
    let mut rng = Rng::new(11);
    for p in precisions(&g) {
        for tile in tiles(p) {
            let lin = Linear::with_config(&g, p, tile).unwrap();
            // worst (rel err, f16 quantisation error) per path
            let mut worst = [(0f64, 0f64); 2];
            for (i, (path, shapes)) in [("vec4", VEC4_SHAPES), ("scalar", SCALAR_SHAPES)]
                .into_iter()
                .enumerate()
            {
                for &(m, n, k) in shapes {
                    assert_eq!(linear::vec4_path(n, k), path == "vec4");
                    for epi in Epilogue::ALL {
                        let what = format!("{p} {tile:?} {path} {epi:?} {m}x{n}x{k}");
                        let (e, q) = check_one(
                            &g,
                            &lin,
                            &mut rng,
                            epi,
                            (m, n, k),
                            Scatter::contiguous(m),
                            m,
                            &what,
                        );
                        worst[i].0 = worst[i].0.max(e);
                        worst[i].1 = worst[i].1.max(q);
                    }
                }
            }
            let paths = if tile == Tile::Legacy64 {
                "scalar-only kernel, both shape sets"
            } else {
                "vec4 / scalar path"
            };
            print!(
                "{p} {tile:?}: worst rel err {:.2e} / {:.2e} ({paths})",
                worst[0].0, worst[1].0
            );
            if p == Precision::F16 {
                print!(
                    "; against the unrounded f32 reference {:.2e} / {:.2e}",
                    worst[0].1, worst[1].1
                );
            }
            println!();
        }
    }
}

#[test]
fn scattered_rows_every_variant() {
    // patch-embedding layout: 3 images × 43 patches behind 5 prefix rows of 48-row sequences
    let g = gpu();
    let mut rng = Rng::new(12);
    let sc = Scatter {
        rows_per_group: 43,
        group_stride: 48,
        group_offset: 5,
    };
    let m = 3 * 43;
    for p in precisions(&g) {
        for tile in tiles(p) {
            let lin = Linear::with_config(&g, p, tile).unwrap();
            for (n, k) in [(68, 48), (37, 27)] {
                for epi in [Epilogue::Bias, Epilogue::Residual] {
                    let what = format!("scatter {p} {tile:?} {epi:?} {m}x{n}x{k}");
                    check_one(&g, &lin, &mut rng, epi, (m, n, k), sc, 3 * 48, &what);
                }
            }
        }
    }
}

#[test]
fn tiles_agree_bit_for_bit_in_f32() {
    // every f32 tile (the legacy kernel too) accumulates each output over k in the same order
    let g = gpu();
    let mut rng = Rng::new(13);
    let (m, n, k) = (70, 132, 44);
    let x = g.upload("x", &rng.vec(m * k, 1.0)).unwrap();
    let w = g.upload("w", &rng.vec(n * k, 1.0)).unwrap();
    let b = g.upload("b", &rng.vec(n, 1.0)).unwrap();
    let mut outs = Vec::new();
    for tile in tiles(Precision::F32) {
        let lin = Linear::with_config(&g, Precision::F32, tile).unwrap();
        let y = g.storage("y", (m * n * 4) as u64).unwrap();
        let d = lin.record(
            &g,
            &linear::Launch {
                epi: Epilogue::Bias,
                x: &x,
                w: &w,
                bias: &b,
                gamma: &b,
                y: &y,
                mnk: (m, n, k),
                scatter: Scatter::contiguous(m),
            },
        );
        ops::run(&g, &[d]);
        outs.push(g.download(&y, m * n).unwrap());
    }
    let diff = outs[1..]
        .iter()
        .flat_map(|o| o.iter().zip(&outs[0]).map(|(a, b)| (a - b).abs()))
        .fold(0f32, f32::max);
    println!("max difference between f32 tiles: {diff:e}");
    // bit for bit: the same bits, not merely close values
    for (t, o) in outs.iter().enumerate().skip(1) {
        for (i, (a, b)) in o.iter().zip(&outs[0]).enumerate() {
            assert_eq!(
                a.to_bits(),
                b.to_bits(),
                "tile {t} differs from tile 0 at output {i}: {a:e} vs {b:e}"
            );
        }
    }
}

#[test]
fn auto_tile_fills_the_grid() {
    assert_eq!(Tile::Auto.resolve(8 * 1029, 2304), Tile::T128x128);
    assert_eq!(Tile::Auto.resolve(1029, 2304), Tile::T128x64);
    assert_eq!(Tile::Auto.resolve(1029, 768), Tile::T64x64);
    assert_eq!(Tile::Auto.resolve(1, 1), Tile::T64x64);
    assert_eq!(Tile::T128x128.resolve(1, 1), Tile::T128x128);
    for t in Tile::tiled() {
        for p in [Precision::F32, Precision::F16] {
            assert!(t.workgroup_bytes(p) <= 16 * 1024, "{t:?} {p}");
        }
    }
}

#[test]
fn f16_weight_format() {
    let g = gpu();
    for len in [1usize, 7, 8, 9, 100] {
        let v: Vec<f32> = (0..len).map(|i| i as f32 * 0.37 - 3.0).collect();
        let b = g.upload_f16("w", &v).unwrap();
        assert_eq!(b.size() % 16, 0, "len {len}: {} bytes", b.size());
        assert!(b.size() as usize >= 2 * len);
        let words = g.download(&b, b.size() as usize / 4).unwrap();
        let halves: Vec<half::f16> = words
            .iter()
            .flat_map(|w| {
                let u = w.to_bits();
                [
                    half::f16::from_bits(u as u16),
                    half::f16::from_bits((u >> 16) as u16),
                ]
            })
            .collect();
        for (i, h) in halves.iter().enumerate() {
            let want = if i < len {
                half::f16::from_f32(v[i])
            } else {
                half::f16::ZERO
            };
            assert_eq!(h.to_bits(), want.to_bits(), "len {len} element {i}");
        }
    }
}

#[test]
fn undersized_buffers_are_refused() {
    let g = gpu();
    let lin = Linear::new(&g).unwrap();
    let (m, n, k) = (10, 8, 12);
    let x = g.storage("x", (m * k * 4) as u64).unwrap();
    let w = g.storage("w", (n * k * 4) as u64).unwrap();
    let b = g.storage("b", (n * 4) as u64).unwrap();
    let small = g.storage("y", ((m - 1) * n * 4) as u64).unwrap();
    let sc = Scatter::contiguous(m);
    let e = lin
        .try_record(
            &g,
            &linear::Launch {
                epi: Epilogue::Bias,
                x: &x,
                w: &w,
                bias: &b,
                gamma: &b,
                y: &small,
                mnk: (m, n, k),
                scatter: sc,
            },
        )
        .err()
        .expect("a y buffer one row short must be refused")
        .to_string();
    assert!(e.contains("buffer y"), "{e}");
    // scattered rows need the rows they land on
    let y = g.storage("y", (m * n * 4) as u64).unwrap();
    let sc = Scatter {
        rows_per_group: 5,
        group_stride: 6,
        group_offset: 1,
    };
    assert!(lin
        .try_record(
            &g,
            &linear::Launch {
                epi: Epilogue::Bias,
                x: &x,
                w: &w,
                bias: &b,
                gamma: &b,
                y: &y,
                mnk: (m, n, k),
                scatter: sc
            }
        )
        .is_err());
    assert_eq!(sc.max_row(m), 11);
    let e = lin
        .try_record(
            &g,
            &linear::Launch {
                epi: Epilogue::Residual,
                x: &x,
                w: &w,
                bias: &b,
                gamma: &small,
                y: &y,
                mnk: (m, n, k),
                scatter: Scatter::contiguous(m),
            },
        )
        .map(|_| ());
    assert!(e.is_ok(), "gamma of n floats is enough");
    let tiny = g.storage("g", 4).unwrap();
    let e = lin
        .try_record(
            &g,
            &linear::Launch {
                epi: Epilogue::Residual,
                x: &x,
                w: &w,
                bias: &b,
                gamma: &tiny,
                y: &y,
                mnk: (m, n, k),
                scatter: Scatter::contiguous(m),
            },
        )
        .err()
        .expect("a gamma shorter than n must be refused for Residual")
        .to_string();
    assert!(e.contains("buffer gamma"), "{e}");
    // on the vec4 path (n, k % 4 == 0) even an unread gamma is bound as a vec4 array
    let e = lin
        .try_record(
            &g,
            &linear::Launch {
                epi: Epilogue::Bias,
                x: &x,
                w: &w,
                bias: &b,
                gamma: &tiny,
                y: &y,
                mnk: (m, n, k),
                scatter: Scatter::contiguous(m),
            },
        )
        .err()
        .expect("a 4-byte gamma cannot bind as vec4")
        .to_string();
    assert!(e.contains("buffer gamma"), "{e}");
    // a scatter of 0 rows per group is an error, not a division by zero
    let zero = Scatter {
        rows_per_group: 0,
        group_stride: 1,
        group_offset: 0,
    };
    let e = lin
        .try_record(
            &g,
            &linear::Launch {
                epi: Epilogue::Bias,
                x: &x,
                w: &w,
                bias: &b,
                gamma: &b,
                y: &y,
                mnk: (m, n, k),
                scatter: zero,
            },
        )
        .err()
        .expect("0 rows per group")
        .to_string();
    assert!(e.contains("0 rows per group"), "{e}");
}

#[test]
fn precision_choice() {
    use travpro::model::PrecisionChoice;
    let g = gpu();
    assert_eq!(
        PrecisionChoice::parse("f32").unwrap(),
        PrecisionChoice::Fixed(Precision::F32)
    );
    assert_eq!(
        "F16".parse::<PrecisionChoice>().unwrap(),
        PrecisionChoice::Fixed(Precision::F16)
    );
    assert_eq!(
        PrecisionChoice::parse("auto").unwrap(),
        PrecisionChoice::Auto
    );
    assert!(PrecisionChoice::parse("bf16").is_err());
    assert_eq!(Precision::parse("f32", &g).unwrap(), Precision::F32);
    let f16 = g.device.features().contains(wgpu::Features::SHADER_F16);
    assert_eq!(
        Precision::auto(&g),
        if f16 { Precision::F16 } else { Precision::F32 }
    );
    assert_eq!(Precision::parse("auto", &g).unwrap(), Precision::auto(&g));
    assert_eq!(Precision::F16.to_string(), "f16");
}

/// A device opened without `SHADER_F16`: F16 is refused with a message that says why, auto
/// falls back to F32.
#[test]
fn f16_without_shader_f16_is_an_error() {
    let g = gpu();
    let (device, queue) = pollster::block_on(g.adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("no-f16"),
        required_features: wgpu::Features::empty(),
        required_limits: g.limits.clone(),
        ..Default::default()
    }))
    .unwrap();
    let plain = Gpu::from_device(g.adapter.clone(), device, queue);
    assert_eq!(Precision::auto(&plain), Precision::F32);
    let e = Linear::with_config(&plain, Precision::F16, Tile::Auto)
        .err()
        .expect("f16 without SHADER_F16")
        .to_string();
    assert!(e.contains("SHADER_F16"), "{e}");
    assert!(Linear::with_config(&plain, Precision::F32, Tile::Auto).is_ok());
}

// The default GEMM (f32, `Tile::Auto`), as the student builds it (moved from tests/ops.rs).
#[test]
fn auto_tile_all_epilogues_ragged() {
    let g = gpu();
    let lin = linear::Linear::new(&g).unwrap();
    let mut rng = Rng::new(1);
    for &(m, n, k) in &[
        (1, 1, 1),
        (65, 67, 17),
        (130, 5, 200),
        (7, 129, 48),
        (200, 96, 96),
    ] {
        for epi in [
            linear::Epilogue::Bias,
            linear::Epilogue::Gelu,
            linear::Epilogue::Residual,
            linear::Epilogue::Silu,
        ] {
            let x = rng.vec(m * k, 1.0);
            let w = rng.vec(n * k, 0.5);
            let bias = rng.vec(n, 0.5);
            let gamma = rng.vec(n, 1.0);
            let y0 = rng.vec(m * n, 1.0);
            let bx = g.upload("x", &x).unwrap();
            let bw = g.upload("w", &w).unwrap();
            let bb = g.upload("b", &bias).unwrap();
            let bg = g.upload("g", &gamma).unwrap();
            let by = g.upload("y", &y0).unwrap();
            let sc = linear::Scatter::contiguous(m);
            let dsp = lin.record(
                &g,
                &linear::Launch {
                    epi,
                    x: &bx,
                    w: &bw,
                    bias: &bb,
                    gamma: &bg,
                    y: &by,
                    mnk: (m, n, k),
                    scatter: sc,
                },
            );
            ops::run(&g, &[dsp]);
            let got = g.download(&by, m * n).unwrap();
            let mut want = y0.clone();
            linear::cpu(
                &linear::HostLaunch {
                    epi,
                    x: &x,
                    w: &w,
                    bias: &bias,
                    gamma: &gamma,
                    mnk: (m, n, k),
                    scatter: sc,
                },
                &mut want,
            );
            check(&format!("linear {epi:?} {m}x{n}x{k}"), &got, &want, F32_SUM);
        }
    }
}

#[test]
fn auto_tile_scattered_rows() {
    // patch-embedding layout: 2 images × 6 patches written behind 3 prefix rows of 9-row sequences
    let g = gpu();
    let lin = linear::Linear::new(&g).unwrap();
    let mut rng = Rng::new(2);
    let (m, n, k) = (12, 10, 33);
    let sc = linear::Scatter {
        rows_per_group: 6,
        group_stride: 9,
        group_offset: 3,
    };
    let x = rng.vec(m * k, 1.0);
    let w = rng.vec(n * k, 1.0);
    let bias = rng.vec(n, 1.0);
    let y0 = vec![7.0f32; 18 * n];
    let (bx, bw, bb, by) = (
        g.upload("x", &x).unwrap(),
        g.upload("w", &w).unwrap(),
        g.upload("b", &bias).unwrap(),
        g.upload("y", &y0).unwrap(),
    );
    ops::run(
        &g,
        &[lin.record(
            &g,
            &linear::Launch {
                epi: linear::Epilogue::Bias,
                x: &bx,
                w: &bw,
                bias: &bb,
                gamma: &bb,
                y: &by,
                mnk: (m, n, k),
                scatter: sc,
            },
        )],
    );
    let got = g.download(&by, 18 * n).unwrap();
    let mut want = y0.clone();
    linear::cpu(
        &linear::HostLaunch {
            epi: linear::Epilogue::Bias,
            x: &x,
            w: &w,
            bias: &bias,
            gamma: &bias,
            mnk: (m, n, k),
            scatter: sc,
        },
        &mut want,
    );
    check("scattered rows", &got, &want, F32_SUM);
    // prefix rows untouched
    assert!(got[..3 * n].iter().all(|&v| v == 7.0));
    assert!(got[9 * n..12 * n].iter().all(|&v| v == 7.0));
}
