//! The op-test harness (after llama.cpp's `tests/test-backend-ops.cpp`): every op test is a case
//! table (a `cases()` list of shapes, odd sizes and precisions, each with its [`Tol`] and the
//! reason for it) run through [`run_cases`], which calls the op and its independent CPU
//! reference once per case, measures the one error metric [`rel_err`] (max |Δ| / std of the
//! reference), prints one line per case and output (op, case, error, bound, PASS/FAIL) and fails
//! with every failing case listed, not only the first.

/// The scale of a reference: its standard deviation (ddof 0, in f64) or, where it is constant (a
/// single output, say) and so has no spread, its magnitude |want|; never below 1e-12.
pub fn scale(want: &[f32]) -> f64 {
    let n = want.len() as f64;
    let mean = want.iter().map(|&v| v as f64).sum::<f64>() / n;
    let std = (want.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
    let constant = want.iter().all(|&v| v == want[0]);
    let scale = if constant { mean.abs() } else { std };
    scale.max(1e-12)
}

/// max |got − want| in f64.
pub fn max_abs(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len(), "length mismatch");
    got.iter()
        .zip(want)
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .fold(0.0, f64::max)
}

/// The one error metric of every GPU-vs-reference test: max |got − want| / [`scale`]`(want)`,
/// the error on the reference's own scale. Panics on a length mismatch or a non-finite output.
pub fn rel_err(got: &[f32], want: &[f32]) -> f64 {
    assert!(got.iter().all(|v| v.is_finite()), "non-finite output");
    max_abs(got, want) / scale(want)
}

/// A tolerance on [`rel_err`] and the reason for its size. Where an error budget is derived in
/// absolute units (a bound on |Δ| from the magnitude of the inputs), `abs` holds it and the bound
/// on [`rel_err`] is `abs / scale(want)`; a case with both passes only below both.
#[derive(Clone, Copy, Debug)]
pub struct Tol {
    /// Bound on max |Δ| / scale(want).
    pub rel: f64,
    /// Bound on max |Δ| (infinite where there is none).
    pub abs: f64,
    pub why: &'static str,
}

impl Tol {
    /// A bound on the error relative to the reference's scale.
    pub const fn rel(bound: f64, why: &'static str) -> Tol {
        Tol {
            rel: bound,
            abs: f64::INFINITY,
            why,
        }
    }

    /// An absolute error budget, expressed on [`rel_err`] as `bound / scale(want)`.
    pub const fn abs(bound: f64, why: &'static str) -> Tol {
        Tol {
            rel: f64::INFINITY,
            abs: bound,
            why,
        }
    }

    /// Both bounds at once: below `rel` on the reference's scale and below `abs` absolute.
    pub const fn rel_abs(rel: f64, abs: f64, why: &'static str) -> Tol {
        Tol { rel, abs, why }
    }

    /// Bit-identical (an error of exactly 0): copies, gathers, integer arithmetic.
    pub const fn exact(why: &'static str) -> Tol {
        Tol {
            rel: 0.0,
            abs: 0.0,
            why,
        }
    }

    /// The bound on [`rel_err`] for a reference of scale `scale`.
    pub fn bound(&self, scale: f64) -> f64 {
        self.rel.min(self.abs / scale)
    }

    /// Whether an error `err` (a [`rel_err`]) passes: strictly below the bound, or exactly 0.
    pub fn passes(&self, err: f64, scale: f64) -> bool {
        err == 0.0 || err < self.bound(scale)
    }
}

/// f32 kernels against an f64-accumulating reference: f32 rounding of sums over ≲ 10³ terms.
pub const F32_SUM: Tol = Tol::rel(1e-5, "f32 accumulation against an f64 reference");

/// Checks `got` against `want` within `tol` and returns the error; panics when it does not pass.
/// (For checks outside a case table; op tests use [`run_cases`].)
pub fn check(case: &str, got: &[f32], want: &[f32], tol: Tol) -> f64 {
    let e = rel_err(got, want);
    let bound = tol.bound(scale(want));
    assert!(
        tol.passes(e, scale(want)),
        "{case}: error {e:.3e} (max |Δ| / std of the reference) is not below {bound:e} ({})",
        tol.why
    );
    e
}

/// One row of an op's case table: a name (what the case exercises), the op's arguments, and the
/// tolerance of its outputs with its reason.
#[derive(Clone, Debug)]
pub struct Case<S> {
    pub name: String,
    pub shape: S,
    pub tol: Tol,
}

pub fn case<S>(name: impl Into<String>, shape: S, tol: Tol) -> Case<S> {
    Case {
        name: name.into(),
        shape,
        tol,
    }
}

/// One output of one case: what the op computed, what the reference computed, and the tolerance
/// (usually the case's).
pub struct Compare {
    pub output: String,
    pub got: Vec<f32>,
    pub want: Vec<f32>,
    pub tol: Tol,
}

pub fn out(output: impl Into<String>, got: Vec<f32>, want: Vec<f32>, tol: Tol) -> Compare {
    Compare {
        output: output.into(),
        got,
        want,
        tol,
    }
}

/// The measured result of one output of one case.
#[derive(Clone, Debug)]
pub struct Outcome {
    pub case: String,
    pub output: String,
    pub err: f64,
    pub bound: f64,
    pub pass: bool,
}

/// Runs every case of `op`'s table: `run` calls the op and its reference and returns the outputs
/// to compare. Prints one line per case and output; panics at the end, listing every failure,
/// if any output is not within its tolerance (a non-finite output fails). Returns the outcomes
/// (for worst-case summaries).
pub fn run_cases<S>(
    op: &str,
    cases: &[Case<S>],
    mut run: impl FnMut(&Case<S>) -> Vec<Compare>,
) -> Vec<Outcome> {
    assert!(!cases.is_empty(), "{op}: an empty case table tests nothing");
    let mut outcomes = Vec::new();
    for c in cases {
        let outputs = run(c);
        assert!(!outputs.is_empty(), "{op} {}: no output compared", c.name);
        for o in outputs {
            assert_eq!(
                o.got.len(),
                o.want.len(),
                "{op} {} {}: length",
                c.name,
                o.output
            );
            let s = scale(&o.want);
            let finite = o.got.iter().all(|v| v.is_finite());
            let err = if finite {
                max_abs(&o.got, &o.want) / s
            } else {
                f64::INFINITY
            };
            let bound = o.tol.bound(s);
            let pass = finite && o.tol.passes(err, s);
            println!(
                "{op} | {} | {} | err {err:.3e} | bound {bound:.3e} | {} | {}",
                c.name,
                o.output,
                if pass { "PASS" } else { "FAIL" },
                o.tol.why
            );
            outcomes.push(Outcome {
                case: c.name.clone(),
                output: o.output,
                err,
                bound,
                pass,
            });
        }
    }
    let failed: Vec<String> = outcomes
        .iter()
        .filter(|o| !o.pass)
        .map(|o| {
            format!(
                "  {op} | {} | {} | err {:.3e} not below {:.3e}",
                o.case, o.output, o.err, o.bound
            )
        })
        .collect();
    assert!(
        failed.is_empty(),
        "{op}: {} of {} outputs failed (error = max |Δ| / std of the reference):\n{}",
        failed.len(),
        outcomes.len(),
        failed.join("\n")
    );
    outcomes
}

/// The largest error of `outcomes` whose output name is `output`.
pub fn worst(outcomes: &[Outcome], output: &str) -> f64 {
    outcomes
        .iter()
        .filter(|o| o.output == output)
        .map(|o| o.err)
        .fold(0.0, f64::max)
}
