// Shared math, prepended to the kernels that need it (WGSL has no #include).

// erf(x) from erfc's Chebyshev fit (Numerical Recipes `erfcc`): fractional error < 1.2e-7.
fn erf_approx(x: f32) -> f32 {
    let z = abs(x);
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 +
        t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 +
        t * (-0.82215223 + t * 0.17087277))))))));
    let erfc = t * exp(poly);
    return select(erfc - 1.0, 1.0 - erfc, x >= 0.0);
}

// Exact (erf) GELU, as torch.nn.GELU() / ACT2FN["gelu"].
fn gelu(x: f32) -> f32 {
    return 0.5 * x * (1.0 + erf_approx(x * 0.70710678118654752));
}

// SiLU (swish), as ACT2FN["silu"].
fn silu(x: f32) -> f32 {
    return x / (1.0 + exp(-x));
}

// Linear invocation index over a 2-D dispatch grid (grids wider than 65535 workgroups fold into y).
fn linear_id(gid: vec3<u32>, nwg: vec3<u32>, wg_size: u32) -> u32 {
    return gid.x + gid.y * nwg.x * wg_size;
}
