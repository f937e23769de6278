//! The unified-memory upload path, forced with `TRAVPRO_UNIFIED_MEMORY=1` (lavapipe offers
//! `MAPPABLE_PRIMARY_BUFFERS`): every batch is staged through the slot's mapped frame buffer, the
//! buffer is mapped again right after its readback, so a stream of pushes never waits on the
//! queue for a mapping (counted, not timed), and the maps equal the copy path's.

mod common;
use travpro::pipeline::preprocess;
use travpro::{Engine, EngineOptions};

#[test]
fn forced_unified_memory_streams_without_queue_waits() {
    // the only test in this binary: the variable is read when the adapter is opened
    std::env::set_var("TRAVPRO_UNIFIED_MEMORY", "1");
    let g = travpro::gpu::Gpu::new().unwrap();
    assert!(
        g.unified_memory,
        "{}: TRAVPRO_UNIFIED_MEMORY=1 did not take the unified-memory path",
        g.describe()
    );
    let w = travpro::model::StudentWeights::parse_packed(travpro::DEMO_MODEL, "demo").unwrap();
    let mut uma = Engine::with_gpu(g, &w, EngineOptions::default()).unwrap();
    let copy_gpu = travpro::gpu::Gpu::open(Some(false)).unwrap();
    assert!(!copy_gpu.unified_memory);
    let mut copy = Engine::with_gpu(copy_gpu, &w, EngineOptions::default()).unwrap();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/images");
    let mut paths: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "png" || e == "jpg"))
        .collect();
    paths.sort();
    let imgs: Vec<_> = paths
        .iter()
        .map(|p| preprocess::decode(p).unwrap())
        .collect();
    let frames = preprocess::frames(&imgs);
    // a stream of pushes: frame i+1 is staged (two slots) while frame i runs
    let rounds = 3;
    let mut got = Vec::new();
    for _ in 0..rounds {
        for f in &frames {
            got.extend(uma.push(f).unwrap());
        }
    }
    got.extend(uma.flush().unwrap());
    let pushed = rounds * frames.len();
    assert_eq!(got.len(), pushed);
    let (uploads, waits) = uma.student().unified_uploads();
    println!("{pushed} frames pushed: {uploads} mapped uploads, {waits} queue waits for a mapping");
    assert_eq!(uploads, pushed, "not every batch took the mapped path");
    assert_eq!(
        waits, 0,
        "submits waited on the queue for the frame buffer's mapping"
    );
    for (i, m) in got.iter().enumerate() {
        assert_eq!(
            m,
            &copy.infer(&frames[i % frames.len()]).unwrap(),
            "frame {i}"
        );
    }
    assert_eq!(copy.student().unified_uploads(), (0, 0));
}
