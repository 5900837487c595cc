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

pub mod metrics;
pub mod queue;

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use ort::environment::Environment;
use serde::Serialize;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, oneshot};

use crate::core::clouds::{CloudsRequest, CloudsResult, register_clouds};
use crate::core::model::{ModelCard, ModelFile, Network, SessionThreads};
use crate::core::pair::Correspondences;
use crate::core::scan::Cloud;
use crate::core::{PairRequest, PairResult, disagreement, register_batch};
use crate::error::{Error, Result, StartError};
use metrics::{Metrics, Stage};
use queue::{Batchable, Batching, JobQueue};

/// Request limits, advertised by `/info`.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Limits {
    /// Most correspondences in one pair.
    pub max_correspondences: usize,
    /// Most pairs in one `RegisterBatch` call.
    pub max_pairs: usize,
    /// Most bytes in one request body or gRPC message, but for clouds requests.
    pub max_body_bytes: usize,
    /// Most points in one cloud of a clouds request, as read (a file's non-finite points are
    /// dropped before it is counted); a file may declare no more than this, dropped points
    /// included, which bounds what its reader allocates before reading a point.
    pub max_cloud_points: usize,
    /// Most correspondences two scans yield with matching `both`: the network's sampled
    /// `NETWORK_N` first (so never fewer), then the other matches. Each is scored by the
    /// network, in runs of its N, and weighed by the consensus, so it bounds a clouds
    /// request's inference and solve as `max_correspondences` bounds a pair's.
    pub max_candidates: usize,
    /// Most bytes in one `/register/clouds` body or `RegisterClouds` message. Scans weigh far
    /// more than correspondences: a point takes 12 bytes in a float32 PLY, PCD or NPY file or
    /// in the protobuf message, 24 in a float64 file and about 30 as JSON text, so one
    /// million-point scan is 12 to 30 MB where a whole pair of `max_correspondences` is 1.5 MB
    /// of JSON. Raising `max_body_bytes` for them would let every `/register` body grow as
    /// large, so clouds have a limit of their own. Its default, 32 MiB, holds two scans of
    /// `max_cloud_points` as float32 files or protobuf (and about a million points in all as
    /// JSON or float64 files), and is half the default body budget, so that one such upload
    /// leaves room for others.
    pub max_cloud_body_bytes: usize,
    /// Most pairs admitted at once, queued or running; beyond it requests are shed. It bounds
    /// an admitted request's wait, so its latency under overload. A batch above it is admitted
    /// alone.
    pub max_in_flight: usize,
    /// Longest a request may take once its body is in, queueing included.
    pub request_timeout_ms: u64,
    /// Longest the whole request body may take to arrive (HTTP).
    pub body_timeout_ms: u64,
    /// Most bytes of request bodies held at once, over all requests of both transports: a
    /// body takes room as its bytes arrive (`BodyMeter`), whatever length it declares, and a
    /// request that finds no room is shed. Stalled uploads can hold no more than this, and
    /// each only what it has sent.
    pub body_budget_bytes: usize,
    /// Most connections open at once, HTTP and gRPC together; one more is closed as soon as
    /// it is accepted.
    pub max_connections: usize,
    /// Longest the request headers may take to arrive on an HTTP connection, from its opening
    /// or from the previous response on it; a slower (or idle) client is disconnected. A gRPC
    /// connection's HTTP/2 preface has as long.
    pub header_timeout_ms: u64,
    /// HTTP connections kept beyond `max_connections` for `/health` and `/ready`, one request
    /// each (`connections::PROBE_RESERVE`; not a flag).
    pub probe_connections: usize,
    /// Most parts in a `/register/clouds` form (`api::MAX_FORM_PARTS`; not a flag): more are
    /// refused at the first one beyond.
    pub max_form_parts: usize,
    /// How far into a `binary_compressed` PCD point its x, y and z must end
    /// (`formats::PCD_COORDINATES_WITHIN_BYTES`; not a flag): what comes after them is never
    /// decompressed, so a file's cost is bounded by its point count.
    pub pcd_coordinates_within_bytes: usize,
    /// The most memory a decoded request holds, per byte of its body (`api::REQUEST_MEMORY`;
    /// not a flag).
    pub request_memory: RequestMemory,
}

/// What a request holds from its first byte until its registration begins, the body and
/// everything decoded from it, counted as if no buffer were freed or reused on the way: at
/// most `*_per_body_byte` times its body, and for each `binary_compressed` PCD file part
/// `compressed_pcd_per_point_bytes` per point its header declares besides (LZF packs up to
/// 88 bytes in 3, so those points are bounded by `max_cloud_points`, not by the body).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RequestMemory {
    /// `POST /register`, gRPC `Register` and `RegisterBatch`.
    pub register_per_body_byte: usize,
    /// `POST /register/clouds` and gRPC `RegisterClouds`.
    pub clouds_per_body_byte: usize,
    pub compressed_pcd_per_point_bytes: usize,
}

impl Limits {
    pub fn request_timeout(&self) -> Duration {
        Duration::from_millis(self.request_timeout_ms)
    }

    pub fn header_timeout(&self) -> Duration {
        Duration::from_millis(self.header_timeout_ms)
    }

    pub fn body_timeout(&self) -> Duration {
        Duration::from_millis(self.body_timeout_ms)
    }

    /// Checks a decoded pair against the limits.
    pub fn check_pair(&self, values: Vec<f32>) -> Result<Correspondences> {
        self.check_pair_rows(values.len() / 6)?;
        Ok(Correspondences::new(values)?)
    }

    /// As `check_pair`, for the numbers a JSON body spells (`Correspondences::from_f64`).
    pub fn check_pair_f64(&self, values: &[f64]) -> Result<Correspondences> {
        self.check_pair_rows(values.len() / 6)?;
        Ok(Correspondences::from_f64(values)?)
    }

    /// A pair of `rows` correspondences; checked before they are kept where the format says
    /// how many there are.
    pub fn check_pair_rows(&self, rows: usize) -> Result<()> {
        let limit = self.max_correspondences;
        if rows > limit {
            return Err(Error::TooLarge {
                what: "number of correspondences".into(),
                got: rows,
                limit,
            });
        }
        Ok(())
    }

    /// Checks a decoded cloud against the limits; `what` names it ("source", "target").
    pub fn check_cloud(&self, what: &str, points: Vec<[f64; 3]>) -> Result<Cloud> {
        self.check_cloud_size(what, points.len())?;
        Ok(Cloud::new(what, points)?)
    }

    /// A cloud of `points` points; checked before they are made where the format says how
    /// many there are.
    pub fn check_cloud_size(&self, what: &str, points: usize) -> Result<()> {
        let limit = self.max_cloud_points;
        if points > limit {
            return Err(Error::TooLarge {
                what: format!("number of points in the {what} cloud"),
                got: points,
                limit,
            });
        }
        Ok(())
    }

    /// Settings that could never be met: a body the budget cannot hold would be shed forever.
    pub fn check(&self) -> Result<(), StartError> {
        for (flag, bytes) in [
            ("--max-body-bytes", self.max_body_bytes),
            ("--max-cloud-body-bytes", self.max_cloud_body_bytes),
        ] {
            if self.body_budget_bytes < bytes {
                return Err(StartError::Config(format!(
                    "--body-budget-bytes {} is below {flag} {bytes}: a body that large could never be read",
                    self.body_budget_bytes
                )));
            }
        }
        Ok(())
    }
}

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

/// Warm-up input size: big enough to touch every kernel, small enough to start fast.
const WARMUP_N: usize = 256;

/// Room in the body budget taken as a body arrives (an HTTP body, a gRPC message), held while
/// it is read and decoded: each byte read is counted, in whole KiB, until it is dropped, so a
/// body holds only what it has sent, whatever it declares.
pub struct BodyMeter {
    budget: Arc<Semaphore>,
    bytes: usize,
    room: Option<OwnedSemaphorePermit>,
}

impl BodyMeter {
    /// Counts `n` more bytes of the body; `Overloaded` once the budget has no room for them
    /// (the body is then refused, and what it held is given back when it is dropped).
    pub fn count(&mut self, n: usize) -> Result<()> {
        self.bytes = self.bytes.saturating_add(n);
        let held = self.room.as_ref().map_or(0, |r| r.num_permits());
        let more = self.bytes.div_ceil(1024).saturating_sub(held);
        if more == 0 {
            return Ok(());
        }
        let room = u32::try_from(more)
            .ok()
            .and_then(|kib| self.budget.clone().try_acquire_many_owned(kib).ok())
            .ok_or(Error::Overloaded)?;
        match &mut self.room {
            Some(held) => held.merge(room),
            None => self.room = Some(room),
        }
        Ok(())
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

/// The x86 vector features that decide which onnxruntime kernels run, for the log.
pub fn cpu_features() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        let features = [
            ("avx2", std::arch::is_x86_feature_detected!("avx2")),
            ("fma", std::arch::is_x86_feature_detected!("fma")),
            ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
            (
                "avx512vnni",
                std::arch::is_x86_feature_detected!("avx512vnni"),
            ),
            ("avxvnni", std::arch::is_x86_feature_detected!("avxvnni")),
        ];
        let present: Vec<&str> = features.iter().filter(|f| f.1).map(|f| f.0).collect();
        if present.is_empty() {
            "x86-64 baseline".into()
        } else {
            present.join(" ")
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        std::env::consts::ARCH.into()
    }
}

/// The models that load and whose answer on their card's golden pair agrees with the card on
/// this CPU. A model that fails either is not served: it is left out, with an error in the log
/// naming it (and for a disagreement, the CPU's features and how); if it is the default model,
/// start-up fails.
pub fn self_checked(
    environment: &Environment,
    files: Vec<ModelFile>,
    default_model: &str,
    threads: SessionThreads,
) -> Result<Vec<ModelFile>, StartError> {
    let mut served = Vec::with_capacity(files.len());
    for file in files {
        let name = file.card.name.clone();
        match self_check(environment, &file, threads) {
            Ok(()) => served.push(file),
            Err(e) if name == default_model => return Err(e),
            Err(e) => tracing::error!(model = %name, error = %e, "model left out"),
        }
    }
    Ok(served)
}

/// Loads one model and checks its answer on its card's golden pair.
fn self_check(
    environment: &Environment,
    file: &ModelFile,
    threads: SessionThreads,
) -> Result<(), StartError> {
    let mut network = Network::load(environment, file, threads)?;
    let name = &file.card.name;
    let checked = guarded(name, || disagreement(&mut network, &file.self_check));
    match checked.map_err(|e| StartError::Config(format!("self-check of model {name:?}: {e}")))? {
        None => Ok(()),
        Some(how) => {
            let cpu = cpu_features();
            tracing::error!(model = %name, cpu, disagreement = %how, "model fails its self-check on this CPU; not served");
            Err(StartError::Config(format!(
                "model {name:?} fails its self-check on this CPU ({cpu}): {how}"
            )))
        }
    }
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
        BodyMeter {
            budget: self.body_budget.clone(),
            bytes: 0,
            room: None,
        }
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

/// One inference thread: its own sessions, pulling batches from the shared queue.
struct Worker {
    networks: Vec<Network>,
    queue: Arc<JobQueue<Job>>,
    metrics: Arc<Metrics>,
    batching: Batching,
}

/// Counts an inference thread as alive until it ends, however it ends.
struct Lifeline(Arc<AtomicUsize>);

impl Drop for Lifeline {
    fn drop(&mut self) {
        if std::thread::panicking() {
            tracing::error!("an inference thread stopped by a panic outside a request");
        }
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// The text of a caught panic, for the log.
fn panic_message(payload: &(dyn std::any::Any + Send)) -> &str {
    payload
        .downcast_ref::<&str>()
        .copied()
        .or_else(|| payload.downcast_ref::<String>().map(String::as_str))
        .unwrap_or("non-string panic payload")
}

/// `work`, with a panic turned into `Error::Internal`: no input may take an inference thread
/// down. The sessions stay usable: onnxruntime reports its failures as errors, not panics, so
/// a panic can only come from the solver or the scans' preprocessing, which keep no state
/// between calls.
fn guarded<T, E: Into<Error>>(model: &str, work: impl FnOnce() -> Result<T, E>) -> Result<T> {
    match catch_unwind(AssertUnwindSafe(work)) {
        Ok(answer) => answer.map_err(Into::into),
        Err(payload) => {
            let message = panic_message(payload.as_ref());
            tracing::error!(model, panic = message, "registration panicked");
            Err(Error::Internal)
        }
    }
}

/// One run of a network and the solver on a fixed input, so that the first request does not
/// pay for session initialisation, and a model or card that cannot answer fails start-up.
fn warm_up(network: &mut Network) -> Result<(), StartError> {
    let values: Vec<f32> = (0..WARMUP_N * 6)
        .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
        .collect();
    let request = PairRequest {
        pair: Correspondences::new(values).expect("warm-up input is finite"),
        options: Default::default(),
    };
    let name = network.card().name.clone();
    guarded(&name, || register_batch(network, &[&request]))
        .map(|_| ())
        .map_err(|e| {
            StartError::Config(format!(
                "model {:?} failed its warm-up run: {e}",
                network.card().name
            ))
        })
}

impl Worker {
    fn run(mut self) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::error::Error as CoreError;

    #[test]
    fn a_body_meter_takes_whole_kib_as_bytes_arrive_and_gives_them_back_when_dropped() {
        let budget = Arc::new(Semaphore::new(4));
        let meter = || BodyMeter {
            budget: budget.clone(),
            bytes: 0,
            room: None,
        };
        let mut first = meter();
        first.count(1).unwrap();
        first.count(1023).unwrap();
        assert_eq!(budget.available_permits(), 3);
        first.count(1).unwrap();
        assert_eq!(budget.available_permits(), 2);
        let mut second = meter();
        second.count(2048).unwrap();
        assert!(matches!(second.count(1), Err(Error::Overloaded)));
        assert!(matches!(meter().count(usize::MAX), Err(Error::Overloaded)));
        drop((first, second));
        assert_eq!(budget.available_permits(), 4);
    }

    #[test]
    fn a_panic_becomes_the_calls_internal_error_and_the_thread_goes_on() {
        let answer = guarded::<u32, Error>("m", || panic!("index out of bounds"));
        assert!(matches!(answer, Err(Error::Internal)));
        let answer = guarded::<u32, Error>("m", || panic!("{}", String::from("formatted")));
        assert!(matches!(answer, Err(Error::Internal)));
        assert_eq!(guarded::<_, Error>("m", || Ok(7)).unwrap(), 7);
        // The core's own failure reaches the request as the same failure.
        let failed = guarded::<u32, _>("m", || Err(CoreError::Inference("run".into())));
        assert!(matches!(failed, Err(Error::Inference(m)) if m == "run"));
    }
}
