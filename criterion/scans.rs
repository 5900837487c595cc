//! Cost of two Kinect-class scans to an answer, stage by stage: reading a depth PNG,
//! preprocessing one frame (voxel grid, normals, FPFH), the correspondences, the free space of
//! an answer (the scans verifier's evidence, both range images built anew), and the whole
//! `register_clouds` with the shipped default model, on 1 and 2 threads.
//! Input: `criterion/data/frame-a.png`, `frame-b.png` (written by bench/frames.py).
//!
//!     cargo bench --bench scans

use std::time::Duration;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use detarnet::core::clouds::free_space::Scene;
use detarnet::core::clouds::{CloudsRequest, register_clouds};
use detarnet::core::model::{Network, SessionThreads};
use detarnet::core::scan::formats::{Intrinsics, depth_png_points};
use detarnet::core::scan::{self, Cloud, Matching, Preprocessing, Scan, never_abandoned};
use detarnet::core::solver::SolveOptions;
use detarnet::offline;
use nalgebra::{Matrix3, Vector3};

fn frame(name: &str) -> (Vec<u8>, Cloud) {
    let bytes = std::fs::read(format!("criterion/data/frame-{name}.png")).expect("bench frame");
    let k = Intrinsics::new(585.0, 585.0, 320.0, 240.0, 1000.0, 0.0).unwrap();
    let points = depth_png_points(&bytes, &k).unwrap();
    (bytes, Cloud::new(name, points).unwrap())
}

fn network(intra_op: usize) -> Network {
    let threads = SessionThreads {
        intra_op,
        spinning: true,
    };
    offline::network_named(None, None, "detarnet-indoor-small", threads).unwrap()
}

fn benches(c: &mut Criterion) {
    let (png, a) = frame("a");
    let (_, b) = frame("b");
    let p = Preprocessing::for_voxel(0.05);
    let mut group = c.benchmark_group("scans");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(5));
    let k = Intrinsics::new(585.0, 585.0, 320.0, 240.0, 1000.0, 0.0).unwrap();
    group.bench_function("read-depth-png", |bench| {
        bench.iter(|| depth_png_points(&png, &k).unwrap())
    });
    for threads in [1, 2] {
        group.bench_function(BenchmarkId::new("preprocess-frame", threads), |bench| {
            bench.iter(|| Scan::new(&a, [0.0; 3], &p, threads, &never_abandoned))
        });
        let (sa, sb) = (
            Scan::new(&a, [0.0; 3], &p, threads, &never_abandoned).unwrap(),
            Scan::new(&b, [0.0; 3], &p, threads, &never_abandoned).unwrap(),
        );
        group.bench_function(BenchmarkId::new("free-space", threads), |bench| {
            bench.iter(|| {
                let scene = Scene::new(
                    sa.points(),
                    sb.points(),
                    [0.0; 3],
                    [0.0; 3],
                    p.voxel,
                    threads,
                );
                scene.contradicted(&Matrix3::identity(), &Vector3::zeros(), 0.1)
            })
        });
        for matching in [Matching::Sampled, Matching::Both] {
            let name = format!("correspondences-{}", matching.as_str());
            group.bench_function(BenchmarkId::new(name, threads), |bench| {
                bench.iter(|| {
                    let n = 4 * scan::NETWORK_N;
                    let budget = scan::MatchBudget::default();
                    scan::correspondences(&sa, &sb, matching, n, budget, threads, &never_abandoned)
                })
            });
        }
        let mut net = network(threads);
        for (matching, icp) in [(Matching::Sampled, false), (Matching::Both, true)] {
            let request = CloudsRequest {
                source: a.clone(),
                target: b.clone(),
                source_viewpoint: [0.0; 3],
                target_viewpoint: [0.0; 3],
                voxel: Some(p.voxel),
                matching,
                max_candidates: 4 * scan::NETWORK_N,
                refine_on_scans: icp,
                return_correspondences: false,
                options: SolveOptions::default(),
            };
            let name = format!(
                "register-clouds-{}{}",
                matching.as_str(),
                if icp { "-icp" } else { "" }
            );
            group.bench_function(BenchmarkId::new(name, threads), |bench| {
                bench.iter(|| register_clouds(&mut net, &request, &never_abandoned).unwrap())
            });
        }
    }
    group.finish();
}

criterion_group!(scans, benches);
criterion_main!(scans);
