//! One inference thread: its own sessions, pulling batches from its lane's queue and
//! answering each job, a panic caught around every batch.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use super::guard::guarded;
use super::metrics::{Metrics, Stage};
use super::queue::{Batching, JobQueue};
use super::{Job, Pending, Registered, RegisteredClouds, Work};
use crate::core::clouds::{CloudsRequest, register_clouds};
use crate::core::model::Network;
use crate::core::{PairRequest, register_batch};
use crate::error::Error;

/// One inference thread: its own sessions, pulling batches from the shared queue.
pub(super) struct Worker {
    pub(super) networks: Vec<Network>,
    pub(super) queue: Arc<JobQueue<Job>>,
    pub(super) metrics: Arc<Metrics>,
    pub(super) batching: Batching,
}

/// Counts an inference thread as alive until it ends, however it ends.
pub(super) struct Lifeline(pub(super) Arc<AtomicUsize>);

impl Drop for Lifeline {
    fn drop(&mut self) {
        if std::thread::panicking() {
            tracing::error!("an inference thread stopped by a panic outside a request");
        }
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Worker {
    pub(super) fn run(mut self) {
        while let Some(batch) = self.queue.next_batch(self.batching) {
            self.metrics.queue_depth(self.queue.depth());
            // A batch is of one key, so of one model.
            let Some(model) = batch.first().map(|job| job.model) else {
                continue;
            };
            let started = Instant::now();
            let mut pairs = Vec::with_capacity(batch.len());
            for job in batch {
                let queue_time = started - job.enqueued;
                match job.work {
                    // Callers that gave up (deadline, disconnect) dropped their receiver.
                    Work::Pair(pair) if pair.abandoned() => {}
                    Work::Clouds(clouds) if clouds.abandoned() => {}
                    Work::Pair(pair) => {
                        self.metrics.stage(Stage::Queue, queue_time);
                        pairs.push((pair, queue_time));
                    }
                    // Keyless, so alone in its batch.
                    Work::Clouds(clouds) => {
                        self.metrics.stage(Stage::Queue, queue_time);
                        self.run_clouds(model, clouds, queue_time);
                    }
                }
            }
            if !pairs.is_empty() {
                self.run_pairs(model, pairs);
            }
        }
    }

    fn run_pairs(
        &mut self,
        model: usize,
        batch: Vec<(Pending<PairRequest, Registered>, Duration)>,
    ) {
        let batch_size = batch.len();
        self.metrics.batch(batch_size);
        let requests: Vec<&PairRequest> = batch.iter().map(|(pair, _)| &pair.request).collect();
        let network = &mut self.networks[model];
        let card = network.card().clone();
        match guarded(&card.name, || register_batch(network, &requests)) {
            Ok((results, inference_time)) => {
                self.metrics.stage(Stage::Inference, inference_time);
                for ((pair, queue_time), result) in batch.into_iter().zip(results) {
                    self.metrics.answer(&result);
                    pair.send(Ok(Registered {
                        result,
                        model: card.clone(),
                        queue_time,
                        inference_time,
                    }));
                }
            }
            Err(e) => {
                let told = failure(&card.name, e, batch_size);
                for (pair, _) in batch {
                    pair.send(Err(told()));
                }
            }
        }
    }

    fn run_clouds(
        &mut self,
        model: usize,
        clouds: Pending<Arc<CloudsRequest>, RegisteredClouds>,
        queue_time: Duration,
    ) {
        let network = &mut self.networks[model];
        let card = network.card().clone();
        let registered = guarded(&card.name, || {
            register_clouds(network, &clouds.request, &|| clouds.abandoned())
        });
        let answer = match registered {
            // The caller has gone: nothing is owed, and the worker moves on.
            Ok(None) => return,
            Ok(Some(result)) => {
                self.metrics
                    .stage(Stage::Preprocessing, result.preprocessing_time);
                self.metrics.stage(Stage::Inference, result.inference_time);
                self.metrics.answer(&result.pair);
                self.metrics.clouds(clouds.request.matching);
                Ok(RegisteredClouds {
                    result,
                    model: card,
                    queue_time,
                })
            }
            Err(e) => Err(failure(&card.name, e, 1)()),
        };
        clouds.send(answer);
    }
}

/// Logs a failed run of `batch_size` jobs, once; returns what each of its callers is told:
/// onnxruntime's failure as it is, anything else (a caught panic) as `Internal`, whose details
/// stay in the log.
fn failure(model: &str, e: Error, batch_size: usize) -> impl Fn() -> Error {
    tracing::error!(model, error = %e, batch_size, "inference failed");
    move || match &e {
        Error::Inference(message) => Error::Inference(message.clone()),
        _ => Error::Internal,
    }
}
