# syntax=docker/dockerfile:1
# detarnet service image. Build from the repository root:
#
#   docker build -f docker/Dockerfile -t detarnet .                 # full build (target: runtime)
#
# Targets
#   build              Rust toolchain + protoc + onnxruntime from the PyPI wheel; cargo build --locked
#   runtime            (default) slim Debian, non-root, binary + libonnxruntime + models
#   runtime-prebuilt   the same runtime, but binary, library and models come from the build
#                      context instead of the build stage. For machines that reach no registry
#                      (no rust image) or that built the binary already. Context layout:
#                        bin/detarnet  lib/libonnxruntime.so.<ORT_VERSION>  model/*.onnx  model/*.json
#                        model/golden/detarnet-*.json (each card's golden pair, run at start-up)
#                      docker/test.sh lays out such a folder and builds this target with podman.
#
# Base images are build arguments, so a mirror or a locally made base can stand in:
#   --build-arg RUST_IMAGE=...  --build-arg RUNTIME_IMAGE=...
# The binary is built for the generic x86-64 baseline (no -C target-cpu=native): the image
# must run on any node. The heavy kernels live in onnxruntime, which picks AVX2/AVX-512 at run
# time anyway (see docker/README.md).

ARG RUST_IMAGE=rust:1.95-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim
# The default must equal ONNXRUNTIME_VERSION (training/tests/test_pins.py checks it);
# docker/test.sh passes that file's value.
ARG ORT_VERSION=1.31.1

# ---------------------------------------------------------------------------------------------
FROM ${RUST_IMAGE} AS build
ARG ORT_VERSION
# sha256 of onnxruntime/capi/libonnxruntime.so.<ORT_VERSION> in the cp311 manylinux_2_28 wheel
# for x86_64. Other architectures: pass their own (or an empty value to skip the check).
ARG ORT_LIB_SHA256_amd64=fc44112fbe06d7d689c57e11d3862031f64711007e4ee020f8eed5185fd2c1d3
ARG ORT_LIB_SHA256_arm64=
ARG TARGETARCH=amd64
RUN set -eux; \
    apt-get update; \
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        protobuf-compiler python3 python3-pip; \
    rm -rf /var/lib/apt/lists/*
# onnxruntime's shared library, taken from the pinned PyPI wheel (the same file scripts/setup.sh
# uses). The wheel is selected explicitly (cp311, manylinux_2_28) so its content is reproducible.
RUN set -eux; \
    case "${TARGETARCH}" in amd64) arch=x86_64; sum="${ORT_LIB_SHA256_amd64}" ;; \
                            arm64) arch=aarch64; sum="${ORT_LIB_SHA256_arm64}" ;; \
                            *) echo "unsupported arch ${TARGETARCH}"; exit 1 ;; esac; \
    python3 -m pip download --no-cache-dir --no-deps --only-binary=:all: \
        --implementation cp --python-version 3.11 --abi cp311 --platform "manylinux_2_28_${arch}" \
        -d /tmp/ort "onnxruntime==${ORT_VERSION}"; \
    mkdir -p /opt/ort; \
    python3 -c 'import glob, sys, zipfile; \
w = glob.glob("/tmp/ort/onnxruntime-*.whl")[0]; n = "onnxruntime/capi/libonnxruntime.so." + sys.argv[1]; \
open("/opt/ort/" + n.rsplit("/", 1)[1], "wb").write(zipfile.ZipFile(w).read(n))' "${ORT_VERSION}"; \
    if [ -n "$sum" ]; then echo "$sum  /opt/ort/libonnxruntime.so.${ORT_VERSION}" | sha256sum -c -; fi; \
    rm -rf /tmp/ort
WORKDIR /src
# .dockerignore lets through only what the build needs (Cargo files, build.rs, proto, src, ...).
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    set -eux; \
    cargo build --release --locked --bin detarnet; \
    install -D -m 0755 target/release/detarnet /out/detarnet

# ---------------------------------------------------------------------------------------------
FROM ${RUNTIME_IMAGE} AS runtime-base
ARG ORT_VERSION
# curl serves the HEALTHCHECK only (debian:*-slim has none; a base that has it skips the install).
RUN set -eux; \
    if ! command -v curl >/dev/null; then \
        apt-get update; \
        DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends curl ca-certificates; \
        rm -rf /var/lib/apt/lists/*; \
    fi; \
    groupadd --gid 10001 detarnet; \
    useradd --uid 10001 --gid 10001 --home-dir /opt/detarnet --no-create-home \
        --shell /usr/sbin/nologin detarnet
# Configuration is by environment variable (each one mirrors a `detarnet serve` flag; see
# docker/README.md). Listen on all interfaces inside the container.
ENV DETARNET_HTTP=0.0.0.0:8080 \
    DETARNET_GRPC=0.0.0.0:50051 \
    DETARNET_MODEL_DIR=/opt/detarnet/model \
    ORT_DYLIB_PATH=/usr/local/lib/libonnxruntime.so.${ORT_VERSION} \
    DETARNET_LOG_FORMAT=json \
    RUST_LOG=info \
    NO_COLOR=1
WORKDIR /opt/detarnet
EXPOSE 8080/tcp 50051/tcp
# Readiness (model loaded, not draining), not mere liveness: a container that cannot serve
# should show as unhealthy.
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD ["curl", "-fsS", "-o", "/dev/null", "--max-time", "2", "http://127.0.0.1:8080/ready"]
STOPSIGNAL SIGTERM
USER 10001:10001
# Exec form: detarnet is PID 1 and gets SIGTERM itself (graceful drain), no shell in between.
ENTRYPOINT ["/usr/local/bin/detarnet"]
CMD ["serve"]

# ---------------------------------------------------------------------------------------------
FROM runtime-base AS runtime-prebuilt
ARG ORT_VERSION
COPY --chmod=0755 bin/detarnet /usr/local/bin/detarnet
COPY --chmod=0644 lib/libonnxruntime.so.${ORT_VERSION} /usr/local/lib/
COPY --chmod=0644 model/*.onnx model/*.json /opt/detarnet/model/
# Each card names its golden pair, model/golden/<name>.json; the service runs it at start-up and
# does not serve a model that disagrees with it on this CPU.
COPY --chmod=0644 model/golden/detarnet-*.json /opt/detarnet/model/golden/

# ---------------------------------------------------------------------------------------------
FROM runtime-base AS runtime
ARG ORT_VERSION
COPY --from=build /out/detarnet /usr/local/bin/detarnet
COPY --from=build /opt/ort/libonnxruntime.so.${ORT_VERSION} /usr/local/lib/
COPY --chmod=0644 model/*.onnx model/*.json /opt/detarnet/model/
COPY --chmod=0644 model/golden/detarnet-*.json /opt/detarnet/model/golden/
