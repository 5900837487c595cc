//! Start-up and shutdown: finds the runtime and models, starts the engine, binds both
//! listeners, and on shutdown drains in order (not ready -> stop accepting -> finish in-flight
//! requests -> finish queued inference -> join threads).

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::net::TcpListener;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use tonic_health::server::HealthReporter;

use crate::api::pb::registration_server::RegistrationServer;
use crate::cli::{self, ServeArgs};
use crate::connections;
use crate::core::model;
use crate::error::StartError;

type Result<T> = std::result::Result<T, StartError>;
use crate::grpc::GrpcService;
use crate::service::metrics::Metrics;
use crate::service::queue::Batching;
use crate::service::{Engine, EngineConfig, self_checked};

/// Connections still open this long after shutdown began are dropped.
const DRAIN_GRACE: Duration = Duration::from_secs(5);

/// A started server. Dropping it does not stop it; call [`Running::shutdown`].
pub struct Running {
    pub http_addr: SocketAddr,
    pub grpc_addr: SocketAddr,
    engine: Arc<Engine>,
    health: HealthReporter,
    stop: CancellationToken,
    http: JoinHandle<()>,
    grpc: JoinHandle<std::result::Result<(), tonic::transport::Error>>,
}

/// Loads everything, runs each model once, and starts serving. Returns once both listeners
/// are bound, ready.
pub async fn start(args: &ServeArgs) -> Result<Running> {
    let started = Instant::now();
    let library = cli::find_onnxruntime(args.onnxruntime_lib.as_deref())?;
    let environment = model::init_runtime(&library)?;
    let model_dir = cli::find_model_dir(args.model_dir.as_deref())?;
    let files = model::discover(&model_dir, &args.default_model)?;
    let limits = args.limits();
    let (workers, intra_op) = args.inference_threads();
    limits.check()?;
    let config = EngineConfig {
        limits,
        workers,
        threads: model::SessionThreads {
            intra_op,
            spinning: args.intra_op_spinning,
        },
        batching: Batching {
            max_size: args.max_batch,
            window: Duration::from_micros(args.batch_window_us),
        },
    };
    let default_model = args.default_model.clone();
    let engine = tokio::task::spawn_blocking(move || {
        let files = self_checked(&environment, files, &default_model, config.threads)?;
        Engine::start(
            &environment,
            &files,
            &default_model,
            config,
            Arc::new(Metrics::new()),
        )
    })
    .await
    .map_err(|e| StartError::Config(format!("engine start-up panicked: {e}")))??;
    let models: Vec<&str> = engine.models().iter().map(|m| m.name.as_str()).collect();
    tracing::info!(
        library = %library.display(), model_dir = %model_dir.display(), ?models,
        cpu = %crate::service::cpu_features(),
        workers, intra_op_threads = intra_op, intra_op_spinning = args.intra_op_spinning,
        max_batch = args.max_batch, "models loaded"
    );

    let listen = |addr: std::net::SocketAddr| async move {
        TcpListener::bind(addr)
            .await
            .map_err(|e| StartError::Config(format!("cannot listen on {addr}: {e}")))
    };
    let http_listener = listen(args.http).await?;
    let grpc_listener = listen(args.grpc).await?;
    let (http_addr, grpc_addr) = (http_listener.local_addr()?, grpc_listener.local_addr()?);
    let stop = CancellationToken::new();

    let cap = connections::Cap::new(&limits);
    let router = crate::http::router(engine.clone());
    let http = tokio::spawn(connections::serve(
        http_listener,
        router,
        limits,
        cap.clone(),
        stop.clone(),
    ));

    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_not_serving::<RegistrationServer<GrpcService>>()
        .await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::api::pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| StartError::Config(format!("gRPC reflection: {e}")))?;
    let grpc = tokio::spawn(
        tonic::transport::Server::builder()
            // Bounds a whole call, message upload included (slow clients); tonic also ends a
            // call at the client's `grpc-timeout` when that is sooner.
            .timeout(limits.request_timeout() + limits.body_timeout())
            .layer(tower::util::MapRequestLayer::new(
                crate::grpc::meter_bodies(engine.clone()),
            ))
            .add_service(health_service)
            .add_service(reflection)
            .add_service(crate::grpc::service(engine.clone()))
            .serve_with_incoming_shutdown(
                connections::incoming(grpc_listener, cap, limits),
                stop.clone().cancelled_owned(),
            ),
    );
    tokio::spawn(follow_readiness(
        engine.clone(),
        health.clone(),
        stop.clone(),
    ));
    tracing::info!(elapsed_ms = started.elapsed().as_millis() as u64, "ready");
    tracing::info!(%http_addr, %grpc_addr, "listening");
    Ok(Running {
        http_addr,
        grpc_addr,
        engine,
        health,
        stop,
        http,
        grpc,
    })
}

impl Running {
    pub fn engine(&self) -> &Arc<Engine> {
        &self.engine
    }

    /// Serves until SIGTERM or Ctrl-C, then shuts down gracefully.
    pub async fn run_until_signal(self) -> Result<()> {
        shutdown_signal().await?;
        tracing::info!("shutdown signal received, draining");
        self.shutdown().await
    }

    /// Stops accepting, lets in-flight requests finish (for up to the request timeout plus a
    /// grace period), finishes queued inference, and joins the inference threads.
    pub async fn shutdown(self) -> Result<()> {
        self.engine.begin_drain();
        self.health
            .set_not_serving::<RegistrationServer<GrpcService>>()
            .await;
        self.stop.cancel();
        let grace = self.engine.limits().request_timeout() + DRAIN_GRACE;
        let servers = async {
            let http = self.http.await;
            let grpc = self.grpc.await;
            (http, grpc)
        };
        match tokio::time::timeout(grace, servers).await {
            Err(_) => tracing::warn!("connections still open after the drain period; closing"),
            Ok((http, grpc)) => {
                if let Err(e) = http {
                    tracing::error!(error = %e, "http server failed");
                }
                if let Ok(Err(e)) = grpc {
                    tracing::error!(error = %e, "grpc server failed");
                }
            }
        }
        let engine = self.engine.clone();
        tokio::task::spawn_blocking(move || engine.shutdown())
            .await
            .map_err(|e| StartError::Config(format!("engine shutdown panicked: {e}")))?;
        tracing::info!("shut down");
        Ok(())
    }
}

/// How often gRPC health is brought in line with the engine's readiness.
const HEALTH_POLL: Duration = Duration::from_millis(500);

/// Keeps gRPC health equal to `/ready`: serving while every inference thread is alive and the
/// server is not draining; shutdown reports not serving itself.
async fn follow_readiness(engine: Arc<Engine>, health: HealthReporter, stop: CancellationToken) {
    let mut serving = None;
    loop {
        let ready = engine.is_ready();
        if serving != Some(ready) {
            if ready {
                health
                    .set_serving::<RegistrationServer<GrpcService>>()
                    .await;
            } else {
                health
                    .set_not_serving::<RegistrationServer<GrpcService>>()
                    .await;
            }
            serving = Some(ready);
        }
        tokio::select! {
            _ = stop.cancelled() => return,
            _ = tokio::time::sleep(HEALTH_POLL) => {}
        }
    }
}

async fn shutdown_signal() -> Result<()> {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    tokio::select! {
        result = tokio::signal::ctrl_c() => result?,
        _ = term.recv() => {}
    }
    Ok(())
}
