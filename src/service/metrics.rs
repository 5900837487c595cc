//! Prometheus metrics, in a registry of their own so that several servers in one process
//! (tests) do not share counters.

use std::time::Duration;

use crate::core::PairResult;
use crate::core::scan::Matching;

use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts,
    Registry, TextEncoder,
};

/// The stages a registration passes through, each with its own latency histogram.
#[derive(Debug, Clone, Copy)]
pub enum Stage {
    Decode,
    Queue,
    /// Scans to correspondences (voxel grid, normals, FPFH, matching): clouds requests only.
    Preprocessing,
    Inference,
    Solve,
    Total,
}

impl Stage {
    fn label(self) -> &'static str {
        match self {
            Stage::Decode => "decode",
            Stage::Queue => "queue",
            Stage::Preprocessing => "preprocessing",
            Stage::Inference => "inference",
            Stage::Solve => "solve",
            Stage::Total => "total",
        }
    }
}

pub struct Metrics {
    registry: Registry,
    requests: IntCounterVec,
    stages: HistogramVec,
    batch_size: Histogram,
    queue_depth: IntGauge,
    sources: IntCounterVec,
    searches_skipped: IntCounter,
    verdicts: IntCounterVec,
    passes: IntCounterVec,
    confidence: Histogram,
    clouds: IntCounterVec,
}

impl Metrics {
    pub fn new() -> Self {
        let requests = IntCounterVec::new(
            Opts::new(
                "detarnet_requests_total",
                "Requests answered, by transport, route and status",
            ),
            &["transport", "route", "status"],
        )
        .expect("valid metric");
        let stages = HistogramVec::new(
            HistogramOpts::new("detarnet_stage_seconds", "Time spent per request stage").buckets(
                vec![
                    0.0001, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0,
                    2.5, 5.0, 10.0,
                ],
            ),
            &["stage"],
        )
        .expect("valid metric");
        let batch_size = Histogram::with_opts(
            HistogramOpts::new("detarnet_batch_size", "Pairs per network run")
                .buckets(vec![1.0, 2.0, 4.0, 8.0, 16.0, 32.0]),
        )
        .expect("valid metric");
        let queue_depth = IntGauge::new(
            "detarnet_queue_depth",
            "Jobs (pairs, or pairs of scans) waiting for an inference thread",
        )
        .expect("valid metric");
        let sources = IntCounterVec::new(
            Opts::new(
                "detarnet_answers_total",
                "Answers, by the hypothesis they came from (network or consensus)",
            ),
            &["source"],
        )
        .expect("valid metric");
        let searches_skipped = IntCounter::new(
            "detarnet_consensus_searches_skipped_total",
            "Answers taken from the network's estimate, which verified, without the consensus search",
        )
        .expect("valid metric");
        let verdicts = IntCounterVec::new(
            Opts::new(
                "detarnet_verdicts_total",
                "Answers, by validity and reason (none when valid)",
            ),
            &["valid", "reason"],
        )
        .expect("valid metric");
        let passes = IntCounterVec::new(
            Opts::new(
                "detarnet_search_passes_total",
                "Answers, by the search that gave them (first, or the second, wider one)",
            ),
            &["pass"],
        )
        .expect("valid metric");
        let confidence = Histogram::with_opts(
            HistogramOpts::new(
                "detarnet_confidence",
                "The verifier's confidence that an answer is right",
            )
            .buckets((1..=10).map(|k| f64::from(k) / 10.0).collect()),
        )
        .expect("valid metric");
        let clouds = IntCounterVec::new(
            Opts::new(
                "detarnet_clouds_registered_total",
                "Scan pairs registered (clouds requests answered), by matching (both or sampled)",
            ),
            &["matching"],
        )
        .expect("valid metric");
        let registry = Registry::new();
        for collector in [
            Box::new(requests.clone()) as Box<dyn prometheus::core::Collector>,
            Box::new(stages.clone()),
            Box::new(batch_size.clone()),
            Box::new(queue_depth.clone()),
            Box::new(sources.clone()),
            Box::new(searches_skipped.clone()),
            Box::new(verdicts.clone()),
            Box::new(passes.clone()),
            Box::new(confidence.clone()),
            Box::new(clouds.clone()),
        ] {
            registry
                .register(collector)
                .expect("metric names are unique");
        }
        Metrics {
            registry,
            requests,
            stages,
            batch_size,
            queue_depth,
            sources,
            searches_skipped,
            verdicts,
            passes,
            confidence,
            clouds,
        }
    }

    pub fn request(&self, transport: &str, route: &str, status: &str) {
        self.requests
            .with_label_values(&[transport, route, status])
            .inc();
    }

    pub fn stage(&self, stage: Stage, elapsed: Duration) {
        self.stages
            .with_label_values(&[stage.label()])
            .observe(elapsed.as_secs_f64());
    }

    /// One answer: its solve time, the hypothesis it came from, and its verdict.
    pub fn answer(&self, result: &PairResult) {
        self.stage(Stage::Solve, result.solve_time);
        let solution = &result.solution;
        self.sources
            .with_label_values(&[solution.source.as_str()])
            .inc();
        if solution.search_skipped {
            self.searches_skipped.inc();
        }
        let (valid, reason) = match solution.invalid {
            None => ("true", "none"),
            Some(reason) => ("false", reason.as_str()),
        };
        self.verdicts.with_label_values(&[valid, reason]).inc();
        self.passes.with_label_values(&[result.pass.as_str()]).inc();
        self.confidence.observe(result.confidence);
    }

    /// A scan pair registered with `matching`.
    pub fn clouds(&self, matching: Matching) {
        self.clouds.with_label_values(&[matching.as_str()]).inc();
    }

    pub fn batch(&self, size: usize) {
        self.batch_size.observe(size as f64);
    }

    pub fn queue_depth(&self, depth: usize) {
        self.queue_depth.set(depth as i64);
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        let mut out = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut out)
            .expect("text encoding into a Vec cannot fail");
        String::from_utf8(out).expect("the text format is UTF-8")
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}
