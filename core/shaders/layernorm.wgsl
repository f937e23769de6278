// y = (x − mean) / sqrt(var + eps) · weight + bias over the last dimension; one workgroup per row,
// two passes (mean, then centred variance) like torch.nn.LayerNorm.

struct Params {
    rows: u32,
    d: u32,
    eps: f32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

const WG: u32 = 256u;
var<workgroup> red: array<f32, 256>;

fn workgroup_sum(v: f32, li: u32) -> f32 {
    red[li] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s / 2u) {
        if (li < s) {
            red[li] = red[li] + red[li + s];
        }
        workgroupBarrier();
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let row = wg.x + wg.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.d;
    var s = 0.0;
    for (var d = li; d < p.d; d += WG) {
        s += x[base + d];
    }
    let mean = workgroup_sum(s, li) / f32(p.d);
    var v = 0.0;
    for (var d = li; d < p.d; d += WG) {
        let c = x[base + d] - mean;
        v += c * c;
    }
    let inv = inverseSqrt(workgroup_sum(v, li) / f32(p.d) + p.eps);
    for (var d = li; d < p.d; d += WG) {
        y[base + d] = (x[base + d] - mean) * inv * weight[d] + bias[d];
    }
}
