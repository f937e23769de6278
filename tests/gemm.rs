//! The GEMM (`ops::linear`) in every variant against its CPU reference on random inputs with
//! ragged sizes: f32 / f16 × vec4 / scalar path × every tile × every epilogue, the scattered
//! output rows, the f16 weight format, the buffer-size checks and the precision choice.
//!
//! One case table ([`cases`]) run by `common::op::run_cases`, the GEMM called through one
//! adapter ([`gemm_op`]). Tolerances (`common::op::rel_err`: max |gpu − ref| / std(ref)):
//! - f32: 1e-5 against `linear::cpu` (f64 accumulation);
//! - f16: 1e-5 against `linear::cpu` on x and w rounded to f16 first (`linear::round_f16`): the
//!   kernel multiplies the f16 values exactly in f32 and sums in f32, so only f32 summation error
//!   remains; and 5e-3 against the unrounded reference (the f16 quantisation of x and w: about
//!   2⁻¹¹ relative per factor, a few σ of its sum over k);
//! - rows no input row lands on: bit-identical to what the buffer held.

mod common;
use common::gpu;
use common::op::{case, out, run_cases, Case, Compare, Tol, F32_SUM};
use travpro::gpu::Gpu;
use travpro::model::Precision;
use travpro::ops::linear::{Epilogue, Linear, Scatter, Tile};
use travpro::ops::{self, linear};
use travpro::seed::Rng;

/// f16 against the unrounded f32 reference (shared with the bench).
const F16_QUANTISATION: Tol = common::cases::F16_QUANTISATION;
/// Output rows the scatter skips keep what the buffer held.
const UNTOUCHED: Tol = Tol::exact("rows no input row lands on are not written");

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

/// The default GEMM (f32, `Tile::Auto`) as the student builds it.
const AUTO_SHAPES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (65, 67, 17),
    (130, 5, 200),
    (7, 129, 48),
    (200, 96, 96),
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

/// One GEMM launch: the kernel variant, the epilogue, the sizes, where the rows land and how
/// many rows the output buffer has.
#[derive(Clone, Copy, Debug)]
struct Gemm {
    precision: Precision,
    tile: Tile,
    epi: Epilogue,
    mnk: (usize, usize, usize),
    scatter: Scatter,
    out_rows: usize,
}

impl Gemm {
    fn contiguous(
        precision: Precision,
        tile: Tile,
        epi: Epilogue,
        mnk: (usize, usize, usize),
    ) -> Gemm {
        let scatter = Scatter::contiguous(mnk.0);
        Gemm {
            precision,
            tile,
            epi,
            mnk,
            scatter,
            out_rows: mnk.0,
        }
    }
}

/// The case table: every precision × tile × path (vec4 / scalar) × epilogue on ragged sizes;
/// scattered rows (the patch-embedding layout: 3 images × 43 patches behind 5 prefix rows of
/// 48-row sequences) for every variant; the default GEMM (`Linear::new`) on its own shapes and
/// on scattered rows (2 images × 6 patches behind 3 prefix rows of 9-row sequences).
fn cases(g: &Gpu) -> Vec<Case<Gemm>> {
    let mut v = Vec::new();
    for p in precisions(g) {
        for tile in tiles(p) {
            for (path, shapes) in [("vec4", VEC4_SHAPES), ("scalar", SCALAR_SHAPES)] {
                for &(m, n, k) in shapes {
                    assert_eq!(linear::vec4_path(n, k), path == "vec4");
                    for epi in Epilogue::ALL {
                        let name = format!("{p} {tile:?} {path} {epi:?} {m}x{n}x{k}");
                        v.push(case(
                            name,
                            Gemm::contiguous(p, tile, epi, (m, n, k)),
                            F32_SUM,
                        ));
                    }
                }
            }
            let scatter = Scatter {
                rows_per_group: 43,
                group_stride: 48,
                group_offset: 5,
            };
            for (n, k) in [(68, 48), (37, 27)] {
                for epi in [Epilogue::Bias, Epilogue::Residual] {
                    let c = Gemm {
                        scatter,
                        out_rows: 3 * 48,
                        ..Gemm::contiguous(p, tile, epi, (3 * 43, n, k))
                    };
                    let name = format!("scatter {p} {tile:?} {epi:?} 129x{n}x{k}");
                    v.push(case(name, c, F32_SUM));
                }
            }
        }
    }
    for &(m, n, k) in AUTO_SHAPES {
        for epi in Epilogue::ALL {
            let c = Gemm::contiguous(Precision::F32, Tile::Auto, epi, (m, n, k));
            v.push(case(format!("default {epi:?} {m}x{n}x{k}"), c, F32_SUM));
        }
    }
    let scatter = Scatter {
        rows_per_group: 6,
        group_stride: 9,
        group_offset: 3,
    };
    let c = Gemm {
        scatter,
        out_rows: 18,
        ..Gemm::contiguous(Precision::F32, Tile::Auto, Epilogue::Bias, (12, 10, 33))
    };
    v.push(case("default scattered rows 12x10x33", c, F32_SUM));
    v
}

/// The GEMM's operands: x [m, k], w [n, k], bias and gamma [n], and the output buffer's
/// contents before the launch (read by the residual epilogue, kept where no row lands).
struct Operands {
    x: Vec<f32>,
    w: Vec<f32>,
    bias: Vec<f32>,
    gamma: Vec<f32>,
    y0: Vec<f32>,
}

fn upload_w(g: &Gpu, p: Precision, w: &[f32]) -> wgpu::Buffer {
    match p {
        Precision::F32 => g.upload("w", w).unwrap(),
        Precision::F16 => g.upload_f16("w", w).unwrap(),
    }
}

/// The op under test, the one place that calls it: y = epi(x·wᵀ + bias) into the scattered
/// rows of a buffer holding `o.y0`; returns the whole buffer.
fn gemm_op(g: &Gpu, lin: &Linear, c: &Gemm, o: &Operands) -> Vec<f32> {
    let bx = g.upload("x", &o.x).unwrap();
    let bw = upload_w(g, lin.precision(), &o.w);
    let bb = g.upload("b", &o.bias).unwrap();
    let bg = g.upload("g", &o.gamma).unwrap();
    let by = g.upload("y", &o.y0).unwrap();
    let d = lin
        .try_record(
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
        )
        .unwrap();
    ops::run(g, &[d]);
    g.download(&by, o.y0.len()).unwrap()
}

/// The reference: `linear::cpu` in f64 on (x, w), into a copy of `o.y0`.
fn reference(c: &Gemm, o: &Operands, x: &[f32], w: &[f32]) -> Vec<f32> {
    let mut want = o.y0.clone();
    linear::cpu(
        &linear::HostLaunch {
            epi: c.epi,
            x,
            w,
            bias: &o.bias,
            gamma: &o.gamma,
            mnk: c.mnk,
            scatter: c.scatter,
        },
        &mut want,
    );
    want
}

/// The rows of `y` (width n) no input row lands on.
fn skipped_rows(c: &Gemm, y: &[f32]) -> Vec<f32> {
    let (m, n, _) = c.mnk;
    let mut hit = vec![false; c.out_rows];
    for r in 0..m {
        hit[c.scatter.row(r)] = true;
    }
    (0..c.out_rows)
        .filter(|&r| !hit[r])
        .flat_map(|r| y[r * n..(r + 1) * n].to_vec())
        .collect()
}

#[test]
fn gemm_case_table() {
    let g = gpu();
    let mut rng = Rng::new(11);
    let mut kernels: Vec<((Precision, Tile), Linear)> = Vec::new();
    run_cases("linear", &cases(&g), |cs| {
        let c = &cs.shape;
        let key = (c.precision, c.tile);
        if !kernels.iter().any(|(k, _)| *k == key) {
            kernels.push((key, Linear::with_config(&g, c.precision, c.tile).unwrap()));
        }
        let lin = &kernels.iter().find(|(k, _)| *k == key).unwrap().1;
        assert_eq!(lin.precision(), c.precision);
        let (m, n, k) = c.mnk;
        let o = Operands {
            x: rng.vec(m * k, 1.0),
            w: rng.vec(n * k, 0.5),
            bias: rng.vec(n, 0.5),
            gamma: rng.vec(n, 1.0),
            y0: rng.vec(c.out_rows * n, 1.0),
        };
        let got = gemm_op(&g, lin, c, &o);
        let mut outs: Vec<Compare> = Vec::new();
        let skipped = skipped_rows(c, &got);
        if !skipped.is_empty() {
            outs.push(out(
                "skipped rows",
                skipped,
                skipped_rows(c, &o.y0),
                UNTOUCHED,
            ));
        }
        match c.precision {
            Precision::F32 => outs.push(out("y", got, reference(c, &o, &o.x, &o.w), cs.tol)),
            Precision::F16 => {
                // the reference on the f16-rounded x and w, so only f32 summation error remains
                let (xr, wr) = (linear::round_f16(&o.x), linear::round_f16(&o.w));
                let exact = reference(c, &o, &o.x, &o.w);
                outs.push(out("y", got.clone(), reference(c, &o, &xr, &wr), cs.tol));
                outs.push(out("y (unrounded ref)", got, exact, F16_QUANTISATION));
            }
        }
        outs
    });
}

#[test]
fn tiles_agree_bit_for_bit_in_f32() {
    // every f32 tile (the legacy kernel too) accumulates each output over k in the same order
    let g = gpu();
    let mut rng = Rng::new(13);
    let (m, n, k) = (70, 132, 44);
    let bias = rng.vec(n, 1.0);
    let o = Operands {
        x: rng.vec(m * k, 1.0),
        w: rng.vec(n * k, 1.0),
        gamma: bias.clone(),
        bias,
        y0: vec![0.0; m * n],
    };
    let mut outs = Vec::new();
    for tile in tiles(Precision::F32) {
        let lin = Linear::with_config(&g, Precision::F32, tile).unwrap();
        let c = Gemm::contiguous(Precision::F32, tile, Epilogue::Bias, (m, n, k));
        outs.push(gemm_op(&g, &lin, &c, &o));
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
