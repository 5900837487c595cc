//! Inference and solve cost per pair at the service's typical sizes, on the shipped model.
//! Input: the golden pair's correspondences repeated up to N.
//!
//!     cargo bench --bench registration

use std::sync::Arc;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use detarnet::cli;
use detarnet::core::model::{self, Network, SessionThreads};
use detarnet::core::pair::Correspondences;
use detarnet::core::solver::{self, SolveOptions};
use nalgebra::Vector3;

const SIZES: [usize; 3] = [512, 2560, 10_000];

fn pair_of(n: usize) -> Correspondences {
    let text = std::fs::read_to_string("tests/golden/detarnet-indoor.json").expect("golden file");
    let golden: serde_json::Value = serde_json::from_str(&text).unwrap();
    let rows: Vec<[f32; 6]> = serde_json::from_value(golden["correspondences"].clone()).unwrap();
    Correspondences::new(rows.iter().cycle().take(n).flatten().copied().collect()).unwrap()
}

fn network(intra_op: usize) -> Network {
    let env = model::init_runtime(&cli::find_onnxruntime(None).unwrap()).unwrap();
    let files = model::discover(&cli::find_model_dir(None).unwrap()).unwrap();
    let file = files
        .iter()
        .find(|f| f.card.name == "detarnet-indoor")
        .unwrap();
    Network::load(
        &env,
        file,
        SessionThreads {
            intra_op,
            spinning: true,
        },
    )
    .unwrap()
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
        for (name, options) in [
            ("plain", SolveOptions::default()),
            (
                "refine",
                SolveOptions {
                    inlier_threshold: Some(0.1),
                    refine: true,
                },
            ),
        ] {
            solve.bench_function(BenchmarkId::new(name, n), |b| {
                b.iter(|| solver::solve(&pair, &centre, &t, &out.logits, &options))
            });
        }
    }
    solve.finish();
}

criterion_group!(registration, benches);
criterion_main!(registration);
