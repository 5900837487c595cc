//! Cost of each stage of a request at the service's typical sizes, on the shipped model:
//! decode (JSON, protobuf) with validation, inference, solve, encode (JSON, protobuf).
//! Input: the golden pair's correspondences repeated up to N, and one generated scan pair.
//!
//!     cargo bench --bench registration

use std::sync::Arc;

use std::time::Duration;

use clap::Parser;
use criterion::{BatchSize, BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use detarnet::api::{self, TimingMs, pb};
use detarnet::cli::{Cli, Command};
use detarnet::core::model::{Network, SessionThreads};
use detarnet::core::pair::Correspondences;
use detarnet::core::solver::{self, Estimator, SolveOptions};
use detarnet::core::{PairRequest, register_batch};
use detarnet::limits::Limits;
use detarnet::offline;
use detarnet::service::Registered;
use nalgebra::Vector3;
use prost::Message;

const SIZES: [usize; 3] = [512, 2560, 10_000];

fn rows_of(n: usize) -> Vec<[f32; 6]> {
    let text = std::fs::read_to_string("model/golden/detarnet-indoor.json").expect("golden file");
    let golden: serde_json::Value = serde_json::from_str(&text).unwrap();
    let rows: Vec<[f32; 6]> = serde_json::from_value(golden["correspondences"].clone()).unwrap();
    rows.into_iter().cycle().take(n).collect()
}

fn pair_of(n: usize) -> Correspondences {
    Correspondences::new(rows_of(n).into_iter().flatten().collect()).unwrap()
}

const SCAN_PAIR_N: usize = 2560;

/// `criterion/data/val4-pair5.f32`: pair 5 of the generated val4 set (`training/DATA.md`; FPFH
/// correspondences between two simulated Kinect frames, 5% inliers), little-endian f32 [N, 6].
fn scan_pair() -> Correspondences {
    let bytes = std::fs::read("criterion/data/val4-pair5.f32").expect("scan pair");
    let values: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    Correspondences::new(values).unwrap()
}

fn network(intra_op: usize) -> Network {
    let threads = SessionThreads {
        intra_op,
        spinning: true,
    };
    offline::network_named(None, None, "detarnet-indoor", threads).unwrap()
}

fn benches(c: &mut Criterion) {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut net = network(threads);
    let card: Arc<_> = net.card().clone();
    let mut inference = c.benchmark_group("inference");
    inference.sample_size(10);
    for n in SIZES {
        let pair = pair_of(n);
        let centre = pair.centre(card.centering);
        let mut input = Vec::new();
        pair.write_centred(&centre, &mut input);
        inference.throughput(Throughput::Elements(n as u64));
        inference.bench_with_input(BenchmarkId::from_parameter(n), &input, |b, input| {
            b.iter(|| net.run(input, 1, n).unwrap())
        });
    }
    inference.finish();

    let mut solve = c.benchmark_group("solve");
    for n in SIZES {
        let pair = pair_of(n);
        let centre = pair.centre(card.centering);
        let mut input = Vec::new();
        pair.write_centred(&centre, &mut input);
        let out = net.run(&input, 1, n).unwrap();
        let t = Vector3::new(
            out.translation[0].into(),
            out.translation[1].into(),
            out.translation[2].into(),
        );
        solve.throughput(Throughput::Elements(n as u64));
        if n == SCAN_PAIR_N {
            // The tiled golden pair repeats its points; a scan pair's are distinct, which is
            // what the consensus's overlap check pays for.
            let scan = scan_pair();
            let c = scan.centre(card.centering);
            let mut input = Vec::new();
            scan.write_centred(&c, &mut input);
            let out = net.run(&input, 1, n).unwrap();
            for threads in [1, 2] {
                let options = SolveOptions {
                    threads,
                    ..SolveOptions::default()
                };
                // One thread keeps the name earlier measurements were recorded under.
                let name = match threads {
                    1 => "consensus-scan".to_string(),
                    _ => format!("consensus-scan-{threads}-threads"),
                };
                solve.bench_function(BenchmarkId::new(name, n), |b| {
                    b.iter(|| solver::solve(&scan, &c, &t, &out.logits, &options))
                });
            }
        }
        for (name, options) in [
            ("consensus", SolveOptions::default()),
            (
                "network",
                SolveOptions {
                    estimator: Estimator::Network,
                    ..SolveOptions::default()
                },
            ),
            (
                "network-refine",
                SolveOptions {
                    inlier_threshold: Some(0.1),
                    refine: true,
                    estimator: Estimator::Network,
                    ..SolveOptions::default()
                },
            ),
        ] {
            solve.bench_function(BenchmarkId::new(name, n), |b| {
                b.iter(|| solver::solve(&pair, &centre, &t, &out.logits, &options))
            });
        }
    }
    solve.finish();

    let limits = default_limits();
    let mut decode = c.benchmark_group("decode");
    for n in SIZES {
        let rows = rows_of(n);
        let json = serde_json::to_vec(&serde_json::json!({ "correspondences": rows })).unwrap();
        let protobuf = pb::RegisterRequest {
            correspondences: rows.iter().flatten().copied().collect(),
            ..Default::default()
        }
        .encode_to_vec();
        decode.throughput(Throughput::Elements(n as u64));
        decode.bench_function(BenchmarkId::new("json", n), |b| {
            b.iter(|| api::decode_json(&json, &limits).unwrap())
        });
        decode.bench_function(BenchmarkId::new("protobuf", n), |b| {
            b.iter(|| {
                let request = pb::RegisterRequest::decode(protobuf.as_slice()).unwrap();
                api::decode_pb(request, &limits).unwrap()
            })
        });
    }
    decode.finish();

    let mut encode = c.benchmark_group("encode");
    for n in SIZES {
        let request = PairRequest {
            pair: pair_of(n),
            options: SolveOptions::default(),
        };
        let (mut results, inference_time) = register_batch(&mut net, &[&request]).unwrap();
        let registered = Registered {
            result: results.pop().unwrap(),
            model: card.clone(),
            queue_time: Duration::ZERO,
            inference_time,
        };
        let timing = TimingMs::new(&registered, Duration::ZERO, inference_time);
        encode.throughput(Throughput::Elements(n as u64));
        let fresh = || registered.clone();
        encode.bench_function(BenchmarkId::new("json", n), |b| {
            b.iter_batched(
                fresh,
                |r| serde_json::to_vec(&api::to_json(r, timing, false)).unwrap(),
                BatchSize::SmallInput,
            )
        });
        encode.bench_function(BenchmarkId::new("protobuf", n), |b| {
            b.iter_batched(
                fresh,
                |r| api::to_pb(r, timing, false).encode_to_vec(),
                BatchSize::SmallInput,
            )
        });
    }
    encode.finish();
}

/// The limits `detarnet serve` runs with by default.
fn default_limits() -> Limits {
    let Command::Serve(args) = Cli::parse_from(["detarnet", "serve"]).command else {
        unreachable!("serve parses as serve")
    };
    args.limits()
}

criterion_group!(registration, benches);
criterion_main!(registration);
