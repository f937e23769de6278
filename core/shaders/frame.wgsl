// Camera frame → model input: unpack 8-bit pixels (RGB8, BGR8 or RGBA8, rows `stride` bytes
// apart, packed four bytes to a u32), resize to the model's input with PIL's antialiased
// bilinear filter (a triangle whose support widens by the downscale factor, weights normalised;
// skipped when the sizes match), scale to [0, 1] and normalise with the ImageNet mean and std.
// One invocation per output pixel writes its three CHW channels.

struct Params {
    src_w: u32,
    src_h: u32,
    // bytes between rows
    stride: u32,
    // 0 = RGB8, 1 = BGR8, 2 = RGBA8
    format: u32,
    // byte offset of the frame in `src`
    src_offset: u32,
    dst_w: u32,
    dst_h: u32,
    // float offset of the image in `dst`
    dst_offset: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

const MEAN = vec3<f32>(0.485, 0.456, 0.406);
const STD = vec3<f32>(0.229, 0.224, 0.225);

fn byte_at(b: u32) -> f32 {
    return f32((src[b >> 2u] >> ((b & 3u) * 8u)) & 0xffu);
}

// The pixel (x, y) as RGB levels in [0, 255].
fn pixel(x: u32, y: u32) -> vec3<f32> {
    let bpp = select(3u, 4u, p.format == 2u);
    let b = p.src_offset + y * p.stride + x * bpp;
    let c0 = byte_at(b);
    let c1 = byte_at(b + 1u);
    let c2 = byte_at(b + 2u);
    return select(vec3<f32>(c0, c1, c2), vec3<f32>(c2, c1, c0), p.format == 1u);
}

fn triangle(x: f32) -> f32 {
    return max(0.0, 1.0 - abs(x));
}

// PIL's window of output index `i` (of `n_out`) over `n_in` inputs: [lo, hi), centre, filter scale.
struct Window {
    lo: u32,
    hi: u32,
    center: f32,
    fscale: f32,
}

fn window(i: u32, n_in: u32, n_out: u32) -> Window {
    let scale = f32(n_in) / f32(n_out);
    let fscale = max(scale, 1.0);
    let center = (f32(i) + 0.5) * scale;
    let lo = u32(max(i32(floor(center - fscale + 0.5)), 0));
    let hi = u32(min(i32(floor(center + fscale + 0.5)), i32(n_in)));
    return Window(lo, hi, center, fscale);
}

fn tap(w: Window, x: u32) -> f32 {
    return triangle((f32(x) - w.center + 0.5) / w.fscale);
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_id(gid, nwg, 64u);
    let plane = p.dst_w * p.dst_h;
    if (idx >= plane) {
        return;
    }
    let ox = idx % p.dst_w;
    let oy = idx / p.dst_w;
    var v: vec3<f32>;
    if (p.src_w == p.dst_w && p.src_h == p.dst_h) {
        v = pixel(ox, oy);
    } else {
        let wx = window(ox, p.src_w, p.dst_w);
        let wy = window(oy, p.src_h, p.dst_h);
        var sx = 0.0;
        for (var x = wx.lo; x < wx.hi; x++) {
            sx += tap(wx, x);
        }
        var sy = 0.0;
        for (var y = wy.lo; y < wy.hi; y++) {
            sy += tap(wy, y);
        }
        var acc = vec3<f32>(0.0);
        for (var y = wy.lo; y < wy.hi; y++) {
            var row = vec3<f32>(0.0);
            for (var x = wx.lo; x < wx.hi; x++) {
                row += tap(wx, x) * pixel(x, y);
            }
            acc += tap(wy, y) * row;
        }
        v = acc / (sx * sy);
    }
    let n = (v / 255.0 - MEAN) / STD;
    dst[p.dst_offset + idx] = n.x;
    dst[p.dst_offset + plane + idx] = n.y;
    dst[p.dst_offset + 2u * plane + idx] = n.z;
}
