//! A native device opened as a browser opens one: WebGPU's default limits (`wgpu::Limits::default()`:
//! 8 storage buffers a stage, 16 KiB of workgroup memory, 128 MiB a binding) and no optional
//! feature (no SUBGROUP, no SHADER_F16, no timestamps, no pipeline cache). The student's parity
//! with PyTorch (the embedded fixtures `selftest` checks) and a timed forward of the demo model must
//! hold there, so the kernels a web build runs need nothing the web does not grant (issue 34's first
//! precondition; `tests/limits.rs` checks the same statically from the WGSL).

mod common;

use std::sync::Arc;
use travpro::gpu::Gpu;
use travpro::pipeline::selftest::{self, Status};

fn webgpu_default_device() -> Arc<Gpu> {
    let adapters = travpro::gpu::list_adapters().expect("adapters");
    let i = travpro::gpu::choose_adapter(&adapters, None).expect("an adapter (lavapipe is enough)");
    let adapter = adapters[i].clone();
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("webgpu defaults"),
        required_features: wgpu::Features::empty(),
        required_limits: wgpu::Limits::default(),
        experimental_features: wgpu::ExperimentalFeatures::disabled(),
        memory_hints: wgpu::MemoryHints::Performance,
        trace: wgpu::Trace::Off,
    }))
    .expect("a device at WebGPU's default limits");
    Gpu::from_device(adapter, device, queue)
}

#[test]
fn parity_and_a_forward_hold_at_webgpus_default_limits() {
    let gpu = webgpu_default_device();
    let d = wgpu::Limits::default();
    assert_eq!(
        gpu.limits.max_storage_buffers_per_shader_stage,
        d.max_storage_buffers_per_shader_stage
    );
    assert_eq!(gpu.limits.max_compute_workgroup_storage_size, 16384);
    assert_eq!(
        gpu.limits.max_storage_buffer_binding_size,
        d.max_storage_buffer_binding_size
    );
    assert!(!gpu.coop_matrix());
    let demo = travpro::model::StudentWeights::parse_packed(travpro::DEMO_MODEL, "demo").unwrap();
    let report = selftest::run(&gpu, &demo, "demo", true);
    println!("{}", selftest::format(&report));
    let parity: Vec<_> = report
        .checks
        .iter()
        .filter(|c| c.name.starts_with("parity f32"))
        .collect();
    assert!(parity.len() >= 2, "{report:?}");
    for c in &report.checks {
        match c.name.as_str() {
            // the web device has no SHADER_F16 and no cooperative matrices: those are skipped
            n if n.starts_with("parity f16") || n.starts_with("parity coop") => {
                assert_eq!(c.status, Status::Skipped, "{}: {}", c.name, c.detail)
            }
            _ => assert_eq!(c.status, Status::Pass, "{}: {}", c.name, c.detail),
        }
    }
}
