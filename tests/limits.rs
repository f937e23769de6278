//! Every kernel within the limits of the adapters travpro has met, and of the one it runs on.
//! What a kernel needs is read from its WGSL by naga (workgroup memory of the variables its entry
//! point uses, storage buffers it binds, invocations per workgroup), not taken from travpro's own
//! sizing; the adapters' limits are those `travpro info` printed on each driver stack
//! (`.ci/drivers.sh`) and wgpu's defaults (WebGPU's minimums). `.ci/drivers.sh` runs this file on
//! SwiftShader and the GL backend too.

mod common;

use travpro::ops::{self, attention, KernelSource};

/// What one kernel asks of the adapter.
#[derive(Debug)]
struct Needs {
    workgroup_bytes: u32,
    storage_buffers: u32,
    invocations: u32,
}

fn needs(k: &KernelSource) -> Needs {
    let key = k.key();
    let (module, info) = common::naga_module(k);
    let (index, entry) = module
        .entry_points
        .iter()
        .enumerate()
        .find(|(_, e)| e.name == k.entry_point())
        .unwrap_or_else(|| panic!("{key}: no entry point"));
    let uses = info.get_entry_point(index);
    let (mut workgroup_bytes, mut storage_buffers) = (0, 0);
    for (h, g) in module.global_variables.iter() {
        if uses[h].is_empty() {
            continue;
        }
        match g.space {
            naga::AddressSpace::WorkGroup => {
                workgroup_bytes += module.types[g.ty].inner.size(module.to_ctx())
            }
            naga::AddressSpace::Storage { .. } => storage_buffers += 1,
            _ => {}
        }
    }
    Needs {
        workgroup_bytes,
        storage_buffers,
        invocations: entry.workgroup_size.iter().product(),
    }
}

/// An adapter's compute limits: (name, workgroup bytes, storage buffers per stage, invocations).
type Profile = (&'static str, u32, u32, u32);

/// The adapters met so far (`travpro info` on each; `.ci/drivers.sh`, `.ci/aarch64.sh`) and
/// wgpu's defaults, the least any WebGPU adapter offers.
const PROFILES: [Profile; 5] = [
    ("wgpu defaults (WebGPU minimum)", 16384, 8, 256),
    ("lavapipe (Mesa 22.3.6, Vulkan)", 32768, 32, 1024),
    ("SwiftShader (Vulkan)", 32768, 10, 256),
    ("llvmpipe (Mesa 22.3.6, GL)", 32768, 16, 1024),
    ("llvmpipe 128-bit (aarch64, Vulkan)", 32768, 32, 1024),
];

/// Cooperative-matrix kernels run only where the adapter offers matrices and check their own
/// workgroup memory at build (`ops::coop`, `ops::coop_attention`); attention sizes its key tile
/// to the budget (checked apart).
fn sized_elsewhere(k: &KernelSource) -> bool {
    let key = k.key();
    key.starts_with("linear_coop") || key.starts_with("attention")
}

#[test]
fn the_defaults_profile_is_wgpus() {
    // the first profile must stay what wgpu asks for when an adapter offers no more
    let d = wgpu::Limits::default();
    assert_eq!(
        (
            d.max_compute_workgroup_storage_size,
            d.max_storage_buffers_per_shader_stage,
            d.max_compute_invocations_per_workgroup
        ),
        (PROFILES[0].1, PROFILES[0].2, PROFILES[0].3)
    );
}

#[test]
fn every_fixed_kernel_fits_every_adapter_met() {
    let mut bad = vec![];
    for k in ops::catalog().iter().filter(|k| !sized_elsewhere(k)) {
        let n = needs(k);
        // the GEMM tiles stay within 12 KiB (room beside anything a future fusion adds)
        if k.key().starts_with("linear") && n.workgroup_bytes > 12 * 1024 {
            bad.push(format!(
                "{}: {} bytes of GEMM tile > 12 KiB",
                k.key(),
                n.workgroup_bytes
            ));
        }
        for (name, wg, storage, inv) in PROFILES {
            if n.workgroup_bytes > wg || n.storage_buffers > storage || n.invocations > inv {
                bad.push(format!("{}: {n:?} exceeds {name}", k.key()));
            }
        }
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}

const HEAD_DIMS: [usize; 8] = [20, 24, 48, 64, 80, 128, 256, 512];

#[test]
fn attention_key_tile_fits_each_adapters_budget() {
    for (name, budget, storage, inv) in PROFILES {
        for hd in HEAD_DIMS {
            let tk = attention::key_tile(hd, budget as usize);
            for entry in ["main", "merge"] {
                let k = attention::source(hd, tk, hd % 8 == 0, entry);
                let n = needs(&k);
                assert!(
                    n.workgroup_bytes <= budget
                        && n.storage_buffers <= storage
                        && n.invocations <= inv,
                    "{name}: head dim {hd}, key tile {tk}: {n:?}"
                );
                // the largest tile that fits: twice as many keys would not
                if tk < 32 && entry == "main" {
                    let twice = needs(&attention::source(hd, 2 * tk, hd % 8 == 0, entry));
                    assert!(
                        twice.workgroup_bytes > budget,
                        "{name}: head dim {hd}: tile {tk} is not the largest"
                    );
                }
            }
        }
    }
    // ViT-B (head dim 64) keeps the full 32-key tile even at WebGPU's 16 KiB
    assert_eq!(attention::key_tile(64, 16384), 32);
}

/// On the adapter the tests run on (lavapipe in CI; SwiftShader and GL in `.ci/drivers.sh`):
/// every kernel the student may build here fits its limits, and attention at every head dim
/// compiles with the key tile its budget allows.
#[test]
fn kernels_fit_this_adapter() {
    let g = common::gpu();
    let l = &g.limits;
    println!("limits: checking on {}", g.describe());
    let f16 = travpro::model::Precision::F16.supported(&g);
    let mut bad = vec![];
    for k in ops::catalog().iter().filter(|k| !sized_elsewhere(k)) {
        if !f16 && k.key().contains(".f16") {
            continue;
        }
        let n = needs(k);
        if n.workgroup_bytes > l.max_compute_workgroup_storage_size
            || n.storage_buffers > l.max_storage_buffers_per_shader_stage
            || n.invocations > l.max_compute_invocations_per_workgroup
        {
            bad.push(format!("{}: {n:?}", k.key()));
        }
    }
    assert!(
        bad.is_empty(),
        "{} exceeded by:\n{}",
        g.describe(),
        bad.join("\n")
    );
    for hd in HEAD_DIMS {
        let a = attention::Attention::new(&g, hd)
            .unwrap_or_else(|e| panic!("attention head dim {hd} on {}: {e:#}", g.describe()));
        let budget = l.max_compute_workgroup_storage_size;
        assert_eq!(a.key_tile(), attention::key_tile(hd, budget as usize));
        let n = needs(&attention::source(hd, a.key_tile(), hd % 8 == 0, "main"));
        assert!(
            n.workgroup_bytes <= budget,
            "head dim {hd}: {n:?} > {budget}"
        );
    }
}
