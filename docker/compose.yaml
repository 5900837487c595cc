# detarnet as one service of a reconstruction backend.
#
#   docker compose -f docker/compose.yaml up -d --build     # builds docker/Dockerfile (target runtime)
#   curl -s localhost:8080/ready
#
# Other services of the backend reach it as http://detarnet:8080 and detarnet:50051 (h2c) on
# the compose network; the host ports are bound to loopback only.
name: reconstruction

services:
  detarnet:
    image: ${DETARNET_IMAGE:-detarnet:0.1.0}
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: runtime
    init: false               # detarnet is PID 1 and handles SIGTERM itself
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    ports:
      - "127.0.0.1:${DETARNET_HTTP_PORT:-8080}:8080"     # HTTP: /register /health /ready /info /metrics
      - "127.0.0.1:${DETARNET_GRPC_PORT:-50051}:50051"   # gRPC (h2c)
    environment:
      RUST_LOG: ${RUST_LOG:-info}
      # Inference threads default to the CPUs the container may use (Rust's
      # available_parallelism honours the cgroup quota set by `cpus` below): half of them as
      # workers, the rest as onnxruntime intra-op threads. Override only with reason:
      # DETARNET_WORKERS: "1"
      # DETARNET_INTRA_OP_THREADS: "2"
      # Models from a mounted folder instead of the image's (see volumes).
      # DETARNET_MODEL_DIR: /models
    # volumes:
    #   - ../model:/models:ro
    healthcheck:
      # Same probe as the image's HEALTHCHECK, restated so compose users see and can tune it.
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "--max-time", "2", "http://127.0.0.1:8080/ready"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 30s
    deploy:
      resources:
        limits:
          cpus: "2"
          memory: 1g
        reservations:
          cpus: "1"
          memory: 256m
    restart: unless-stopped
    stop_signal: SIGTERM
    # Longer than the server's own drain deadline, so in-flight registrations finish before
    # the engine sends SIGKILL.
    stop_grace_period: 30s
    ulimits:
      nofile: { soft: 65536, hard: 65536 }
    logging:
      driver: json-file
      options: { max-size: "10m", max-file: "3" }
