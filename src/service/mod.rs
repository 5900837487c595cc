//! Scheduling around the core: admission limits, the bounded queue, inference threads that
//! each own their sessions, batching of same-`N` work, deadlines, readiness and metrics.
//!
//! Two kinds of job share admission and deadlines: a pair of correspondences
//! (`Engine::register`) and a pair of scans (`Engine::register_clouds`), which never batches.
//! Each has its own lane: pairs go to the `--workers` inference threads, scans to one thread of
//! their own, which preprocesses them into correspondences itself, so that seconds of a large
//! scan's preprocessing never keep a pair waiting behind it.
//!
//! Inference runs on dedicated OS threads, never on the async executor: a network run takes
//! tens of milliseconds of CPU. Each thread owns one session per model, so concurrent
//! requests run in parallel without a lock around `Session::run` (which needs `&mut`).
//!
//! `Engine` here; the body budget (`budget`), the inference threads (`worker`) and the panic
//! guard around their work (`guard`), the start-up self-check (`selfcheck`), the CPU's features
//! for the log (`cpu`), the queue and the metrics each in a file of its own. The limits the
//! decoders check are `crate::limits`, beside the wire formats rather than under the scheduler.

mod budget;
mod cpu;
mod guard;
pub mod metrics;
pub mod queue;
mod selfcheck;
mod worker;

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use ort::environment::Environment;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, oneshot};

use crate::core::clouds::{CloudsRequest, CloudsResult};
use crate::core::model::{ModelCard, ModelFile, Network, SessionThreads};
use crate::core::{PairRequest, PairResult};
use crate::error::{Error, Result, StartError};
use crate::limits::Limits;
use metrics::Metrics;
use queue::{Batchable, Batching, JobQueue};
use selfcheck::warm_up;
use worker::{Lifeline, Worker};

pub use budget::BodyMeter;
pub use cpu::cpu_features;
pub use selfcheck::self_checked;

#[derive(Debug, Clone, Copy)]
pub struct EngineConfig {
    pub limits: Limits,
    /// Inference threads, each with its own session per model.
    pub workers: usize,
    pub threads: SessionThreads,
    pub batching: Batching,
}

/// A finished pair with the times spent on its way.
#[derive(Debug, Clone)]
pub struct Registered {
    pub result: PairResult,
    pub model: Arc<ModelCard>,
    pub queue_time: Duration,
    pub inference_time: Duration,
}

/// A finished pair of scans with the time it waited for an inference thread (the result
/// times the rest).
#[derive(Debug, Clone)]
pub struct RegisteredClouds {
    pub result: CloudsResult,
    pub model: Arc<ModelCard>,
    pub queue_time: Duration,
}

struct Job {
    model: usize,
    enqueued: Instant,
    work: Work,
}

/// A request and where its answer goes.
struct Pending<R, T> {
    request: R,
    reply: oneshot::Sender<Result<T>>,
}

impl<R, T> Pending<R, T> {
    /// The caller stopped waiting (deadline, disconnect) and dropped its receiver.
    fn abandoned(&self) -> bool {
        self.reply.is_closed()
    }

    fn send(self, answer: Result<T>) {
        // The receiver may have gone meanwhile; nothing is owed to it then.
        let _ = self.reply.send(answer);
    }
}

enum Work {
    Pair(Pending<PairRequest, Registered>),
    Clouds(Pending<Arc<CloudsRequest>, RegisteredClouds>),
}

impl Batchable for Job {
    type Key = (usize, usize);
    /// Pairs of one model and one `N` may share network runs. Scans never batch: their
    /// network runs are already a batch of their own correspondences' chunks, and their
    /// preprocessing takes the thread's cores, so they run one at a time.
    fn key(&self) -> Option<(usize, usize)> {
        match &self.work {
            Work::Pair(pair) => Some((self.model, pair.request.pair.len())),
            Work::Clouds(_) => None,
        }
    }
    fn enqueued(&self) -> Instant {
        self.enqueued
    }
}

/// Room for some pairs in the engine, held from before decoding until the answer.
pub struct Admission {
    _permit: OwnedSemaphorePermit,
    pairs: usize,
}

pub struct Engine {
    models: Vec<Arc<ModelCard>>,
    default_model: usize,
    config: EngineConfig,
    in_flight: Arc<Semaphore>,
    /// `body_budget_bytes` in KiB.
    body_budget: Arc<Semaphore>,
    /// Pairs, for the `workers` inference threads.
    queue: Arc<JobQueue<Job>>,
    /// Scans, for the one thread of their lane.
    clouds_queue: Arc<JobQueue<Job>>,
    metrics: Arc<Metrics>,
    workers: Mutex<Vec<JoinHandle<()>>>,
    /// Inference threads still pulling work, both lanes'; readiness needs every one of them.
    alive: Arc<AtomicUsize>,
    draining: AtomicBool,
}

impl Engine {
    /// Creates every session and runs each once (so a broken model or card fails start-up,
    /// not the first request), then starts the inference threads. The engine is ready when
    /// this returns.
    pub fn start(
        environment: &Environment,
        files: &[ModelFile],
        default_model: &str,
        config: EngineConfig,
        metrics: Arc<Metrics>,
    ) -> Result<Arc<Engine>, StartError> {
        let models: Vec<Arc<ModelCard>> = files.iter().map(|f| f.card.clone()).collect();
        let default_model = models
            .iter()
            .position(|m| m.name == default_model)
            .ok_or_else(|| {
                let names: Vec<&str> = models.iter().map(|m| m.name.as_str()).collect();
                StartError::Config(format!(
                    "default model {default_model:?} is not among {names:?}"
                ))
            })?;
        let queue = Arc::new(JobQueue::new());
        let clouds_queue = Arc::new(JobQueue::new());
        let in_flight = Arc::new(Semaphore::new(config.limits.max_in_flight));
        let body_budget = Arc::new(Semaphore::new(
            config.limits.body_budget_bytes.div_ceil(1024),
        ));
        let alive = Arc::new(AtomicUsize::new(0));
        let mut workers = Vec::with_capacity(config.workers + 1);
        let lanes = (0..config.workers)
            .map(|index| (format!("inference-{index}"), &queue))
            .chain([("clouds".to_owned(), &clouds_queue)]);
        for (name, queue) in lanes {
            let mut networks = files
                .iter()
                .map(|f| Network::load(environment, f, config.threads))
                .collect::<Result<Vec<_>, _>>()?;
            for network in &mut networks {
                warm_up(network)?;
            }
            let worker = Worker {
                networks,
                queue: queue.clone(),
                metrics: metrics.clone(),
                batching: config.batching,
            };
            alive.fetch_add(1, Ordering::AcqRel);
            let lifeline = Lifeline(alive.clone());
            let handle = std::thread::Builder::new().name(name).spawn(move || {
                let _lifeline = lifeline;
                worker.run();
            })?;
            workers.push(handle);
        }
        Ok(Arc::new(Engine {
            models,
            default_model,
            config,
            in_flight,
            body_budget,
            queue,
            clouds_queue,
            metrics,
            workers: Mutex::new(workers),
            alive,
            draining: AtomicBool::new(false),
        }))
    }

    pub fn models(&self) -> &[Arc<ModelCard>] {
        &self.models
    }

    pub fn default_model(&self) -> &Arc<ModelCard> {
        &self.models[self.default_model]
    }

    pub fn limits(&self) -> &Limits {
        &self.config.limits
    }

    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }

    /// Every inference thread alive, and not draining.
    pub fn is_ready(&self) -> bool {
        self.alive.load(Ordering::Acquire) == self.config.workers + 1
            && !self.draining.load(Ordering::Acquire)
    }

    /// Marks the engine not ready; in-flight and queued work still completes.
    pub fn begin_drain(&self) {
        self.draining.store(true, Ordering::Release);
    }

    /// Refuses new work, lets the inference threads finish the queue, and joins them.
    pub fn shutdown(&self) {
        self.begin_drain();
        self.queue.close();
        self.clouds_queue.close();
        let workers = std::mem::take(&mut *self.workers.lock().unwrap_or_else(|p| p.into_inner()));
        for worker in workers {
            if worker.join().is_err() {
                tracing::error!("an inference thread panicked");
            }
        }
    }

    /// A meter taking room in the body budget as a body arrives (see `BodyMeter`).
    pub fn meter_body(&self) -> BodyMeter {
        BodyMeter::new(self.body_budget.clone())
    }

    /// Reserves room for `pairs`, or sheds the request at once. Called before decoding, so
    /// that an overloaded server spends next to nothing on requests it refuses. A batch larger
    /// than `max_in_flight` takes every place: it is admitted alone, on an idle engine.
    pub fn try_admit(&self, pairs: usize) -> Result<Admission> {
        if self.draining.load(Ordering::Acquire) {
            return Err(Error::ShuttingDown);
        }
        let limit = self.config.limits.max_pairs;
        if pairs > limit {
            return Err(Error::TooLarge {
                what: "number of pairs".into(),
                got: pairs,
                limit,
            });
        }
        let permit = u32::try_from(pairs.clamp(1, self.config.limits.max_in_flight))
            .ok()
            .and_then(|n| self.in_flight.clone().try_acquire_many_owned(n).ok())
            .ok_or(Error::Overloaded)?;
        Ok(Admission {
            _permit: permit,
            pairs,
        })
    }

    /// Registers `requests` with the named model (or the default) and waits for every result
    /// within the request deadline. Work whose caller stopped waiting (this deadline, a
    /// gRPC client's shorter `grpc-timeout`, which tonic enforces by dropping the call, or a
    /// disconnect) is skipped by the inference threads.
    pub async fn register(
        &self,
        admission: Admission,
        model: Option<&str>,
        requests: Vec<PairRequest>,
    ) -> Result<Vec<Registered>> {
        debug_assert!(requests.len() <= admission.pairs);
        let model = self.model_index(model)?;
        let (works, replies): (Vec<Work>, Vec<_>) = requests
            .into_iter()
            .map(|request| {
                let (reply, rx) = oneshot::channel();
                (Work::Pair(Pending { request, reply }), rx)
            })
            .unzip();
        let deadline = self.submit(&self.queue, model, works)?;
        let mut results = Vec::with_capacity(replies.len());
        for reply in replies {
            results.push(self.answer(deadline, reply).await?);
        }
        Ok(results)
    }

    /// Registers two scans with the named model (or the default), as `register` does a pair:
    /// one admitted place, the same queue and deadline, skipped once its caller has gone. The
    /// caller keeps its share of `request` for the answer (the clouds' sizes, the matching).
    pub async fn register_clouds(
        &self,
        admission: Admission,
        model: Option<&str>,
        request: Arc<CloudsRequest>,
    ) -> Result<RegisteredClouds> {
        debug_assert!(admission.pairs == 1);
        let model = self.model_index(model)?;
        let (reply, rx) = oneshot::channel();
        let work = Work::Clouds(Pending { request, reply });
        let deadline = self.submit(&self.clouds_queue, model, vec![work])?;
        self.answer(deadline, rx).await
    }

    /// The index of the named model; the default's when none is named.
    fn model_index(&self, model: Option<&str>) -> Result<usize> {
        match model.filter(|m| !m.is_empty()) {
            None => Ok(self.default_model),
            Some(name) => self
                .models
                .iter()
                .position(|m| m.name == name)
                .ok_or_else(|| Error::UnknownModel(name.to_owned())),
        }
    }

    /// Queues `works` for `model` together on `queue`; returns the deadline their caller waits
    /// until.
    fn submit(
        &self,
        queue: &JobQueue<Job>,
        model: usize,
        works: Vec<Work>,
    ) -> Result<tokio::time::Instant> {
        let deadline = tokio::time::Instant::now() + self.config.limits.request_timeout();
        let enqueued = Instant::now();
        let jobs = works
            .into_iter()
            .map(|work| Job {
                model,
                enqueued,
                work,
            })
            .collect();
        let depth = queue.push_all(jobs)?;
        self.metrics.queue_depth(depth);
        Ok(deadline)
    }

    /// A job's answer, or `DeadlineExceeded` once `deadline` has passed; the receiver is then
    /// dropped, which tells the inference threads to skip the job if they have not begun it.
    async fn answer<T>(
        &self,
        deadline: tokio::time::Instant,
        reply: oneshot::Receiver<Result<T>>,
    ) -> Result<T> {
        match tokio::time::timeout_at(deadline, reply).await {
            Err(_) => Err(Error::DeadlineExceeded(
                self.config.limits.request_timeout_ms,
            )),
            Ok(Err(_)) => Err(Error::Internal),
            Ok(Ok(result)) => result,
        }
    }
}
