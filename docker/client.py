"""Client side of docker/test.sh: talks to a running detarnet container over HTTP and gRPC.

    python client.py http   --http PORT --golden FILE
    python client.py grpc   --grpc PORT --golden FILE --stubs DIR
    python client.py drain  --http PORT --grpc PORT --golden FILE --stubs DIR --pid HOSTPID

Each check prints one `ok ...` or `FAIL ...` line; the exit status is the number of failures.
Needs grpcio (+ grpcio-health-checking, grpcio-reflection) for the gRPC parts only; HTTP uses
the standard library.
"""

import argparse
import http.client
import json
import math
import os
import signal
import sys
import threading
import time

failures = 0


def check(ok, what, detail=""):
    global failures
    print(("ok   " if ok else "FAIL ") + what + (f"  ({detail})" if detail else ""), flush=True)
    if not ok:
        failures += 1
    return ok


def load_golden(path):
    with open(path) as f:
        g = json.load(f)
    return g


def mat3(flat_or_rows):
    m = flat_or_rows
    if len(m) == 9:
        m = [m[0:3], m[3:6], m[6:9]]
    return [[float(v) for v in row] for row in m]


def det3(m):
    return (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )


def orthonormality_error(m):
    worst = 0.0
    for i in range(3):
        for j in range(3):
            dot = sum(m[k][i] * m[k][j] for k in range(3))
            worst = max(worst, abs(dot - (1.0 if i == j else 0.0)))
    return worst


def check_answer(tag, rotation, translation, golden, tol):
    r = mat3(rotation)
    t = [float(v) for v in translation]
    check(
        len(t) == 3 and all(math.isfinite(v) for row in r for v in row + t),
        f"{tag}: rotation 3x3 and translation 3, all finite",
    )
    check(
        orthonormality_error(r) < 1e-4 and abs(det3(r) - 1.0) < 1e-4,
        f"{tag}: rotation is a proper rotation (R^T R = I, det R = 1)",
        f"|R^T R - I|max={orthonormality_error(r):.2e}, det={det3(r):.6f}",
    )
    gr, gt = mat3(golden["rotation"]), [float(v) for v in golden["translation"]]
    dr = max(abs(r[i][j] - gr[i][j]) for i in range(3) for j in range(3))
    dt = max(abs(t[i] - gt[i]) for i in range(3))
    check(
        dr < tol and dt < tol,
        f"{tag}: matches the golden rotation and translation to {tol:g}",
        f"max|dR|={dr:.2e}, max|dt|={dt:.2e}",
    )


# ------------------------------------------------------------------------------------ HTTP
def http_body(golden):
    return json.dumps({"correspondences": golden["correspondences"]}).encode()


def http_register(conn, body):
    conn.request("POST", "/register", body=body, headers={"Content-Type": "application/json"})
    resp = conn.getresponse()
    data = resp.read()
    return resp.status, data


def cmd_http(args):
    golden = load_golden(args.golden)
    conn = http.client.HTTPConnection("127.0.0.1", args.http, timeout=30)
    for path in ("/health", "/ready", "/info", "/metrics"):
        conn.request("GET", path)
        resp = conn.getresponse()
        data = resp.read()
        check(resp.status == 200, f"http: GET {path} -> 200", f"got {resp.status}, {len(data)} bytes")
    t0 = time.perf_counter()
    status, data = http_register(conn, http_body(golden))
    ms = (time.perf_counter() - t0) * 1e3
    if not check(
        status == 200, "http: POST /register (golden pair, JSON) -> 200", f"got {status}, {ms:.1f} ms"
    ):
        print(data[:500].decode(errors="replace"))
        return
    answer = json.loads(data)
    print(
        "     answer: "
        + json.dumps(
            {
                k: answer.get(k)
                for k in ("rotation", "translation", "valid", "num_inliers", "model", "timing_ms")
            }
        ),
        flush=True,
    )
    check(answer.get("valid") is True, "http: answer says valid", f"reason={answer.get('reason')!r}")
    served = (answer.get("model") or {}).get("name")
    check(served == golden["model"], f"http: answered by {golden['model']}", f"got {served!r}")
    check_answer("http", answer["rotation"], answer["translation"], golden, args.tol)
    status, data = http_register(conn, b'{"correspondences": [[1, 2, 3]]}')
    check(400 <= status < 500, "http: malformed pair -> 4xx", f"got {status}")


# ------------------------------------------------------------------------------------ gRPC
def grpc_modules(stubs):
    sys.path.insert(0, stubs)
    import detarnet_pb2
    import detarnet_pb2_grpc
    import grpc

    return grpc, detarnet_pb2, detarnet_pb2_grpc


def grpc_request(pb2, golden):
    flat = [float(v) for row in golden["correspondences"] for v in row]
    return pb2.RegisterRequest(correspondences=flat)


def cmd_grpc(args):
    grpc, pb2, pb2_grpc = grpc_modules(args.stubs)
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    golden = load_golden(args.golden)
    channel = grpc.insecure_channel(f"127.0.0.1:{args.grpc}")
    grpc.channel_ready_future(channel).result(timeout=10)

    health = health_pb2_grpc.HealthStub(channel)
    for service in ("", "detarnet.v1.Registration"):
        try:
            st = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=5).status
            check(
                st == health_pb2.HealthCheckResponse.SERVING,
                f"grpc: health.Check({service!r}) -> SERVING",
                health_pb2.HealthCheckResponse.ServingStatus.Name(st),
            )
        except grpc.RpcError as e:
            check(False, f"grpc: health.Check({service!r})", f"{e.code()}: {e.details()}")

    # tonic-reflection serves grpc.reflection.v1; grpcio-reflection ships only the v1alpha
    # messages, which are the same on the wire, so call the v1 method with them.
    from grpc_reflection.v1alpha import reflection_pb2 as rpb2

    names, errors = [], []
    for package in ("grpc.reflection.v1", "grpc.reflection.v1alpha"):
        call = channel.stream_stream(
            f"/{package}.ServerReflection/ServerReflectionInfo",
            request_serializer=rpb2.ServerReflectionRequest.SerializeToString,
            response_deserializer=rpb2.ServerReflectionResponse.FromString,
        )
        try:
            for r in call(iter([rpb2.ServerReflectionRequest(list_services="")]), timeout=5):
                names += [s.name for s in r.list_services_response.service]
            break
        except grpc.RpcError as e:
            errors.append(f"{package}: {e.code()}")
    check(
        "detarnet.v1.Registration" in names,
        f"grpc: reflection ({package}) lists detarnet.v1.Registration",
        ", ".join(names) or "; ".join(errors),
    )

    stub = pb2_grpc.RegistrationStub(channel)
    t0 = time.perf_counter()
    try:
        resp = stub.Register(grpc_request(pb2, golden), timeout=30)
    except grpc.RpcError as e:
        check(False, "grpc: Register(golden pair) -> OK", f"{e.code()}: {e.details()}")
        return
    ms = (time.perf_counter() - t0) * 1e3
    check(True, "grpc: Register(golden pair) -> OK", f"{ms:.1f} ms")
    print(
        "     answer: "
        + json.dumps(
            {
                "rotation": list(resp.rotation),
                "translation": list(resp.translation),
                "valid": resp.valid,
                "num_inliers": resp.num_inliers,
                "model": f"{resp.model.name} {resp.model.version}",
            }
        ),
        flush=True,
    )
    check(resp.valid, "grpc: answer says valid", f"reason={resp.reason!r}")
    check(
        resp.model.name == golden["model"], f"grpc: answered by {golden['model']}", f"got {resp.model.name!r}"
    )
    check_answer("grpc", list(resp.rotation), list(resp.translation), golden, args.tol)

    batch = pb2.RegisterBatchRequest(pairs=[grpc_request(pb2, golden)] * 3)
    try:
        out = stub.RegisterBatch(batch, timeout=30)
        check(len(out.results) == 3, "grpc: RegisterBatch(3 pairs) -> 3 results", f"{len(out.results)}")
        check_answer(
            "grpc batch[2]", list(out.results[2].rotation), list(out.results[2].translation), golden, args.tol
        )
    except grpc.RpcError as e:
        check(False, "grpc: RegisterBatch", f"{e.code()}: {e.details()}")

    try:
        stub.Register(pb2.RegisterRequest(correspondences=[1.0, 2.0, 3.0]), timeout=10)
        check(False, "grpc: malformed pair -> INVALID_ARGUMENT", "call succeeded")
    except grpc.RpcError as e:
        check(
            e.code() == grpc.StatusCode.INVALID_ARGUMENT,
            "grpc: malformed pair -> INVALID_ARGUMENT",
            str(e.code()),
        )


# ----------------------------------------------------------------------------------- drain
def cmd_drain(args):
    """A steady burst over HTTP and gRPC; SIGTERM in the middle of it. Every request that was
    in flight when the signal went out must still complete successfully."""
    grpc, pb2, pb2_grpc = grpc_modules(args.stubs)
    golden = load_golden(args.golden)
    # Bigger pairs than the golden one (its correspondences tiled), so that each request is
    # still running for a while when the signal lands and the drain has real work to wait for.
    big = {"correspondences": golden["correspondences"] * args.tile}
    body = http_body(big)
    greq = grpc_request(pb2, big)
    stop = threading.Event()
    sigterm_at = [None]
    lock = threading.Lock()
    # (kind, start, end, ok, detail)
    records = []

    def http_worker():
        conn = http.client.HTTPConnection("127.0.0.1", args.http, timeout=60)
        while not stop.is_set():
            t0 = time.monotonic()
            try:
                status, data = http_register(conn, body)
                ok, detail = status == 200, str(status)
                if status != 200:
                    detail += " " + data[:120].decode(errors="replace")
            except Exception as e:  # noqa: BLE001
                ok, detail = False, type(e).__name__ + ": " + str(e)
                conn.close()
                conn = http.client.HTTPConnection("127.0.0.1", args.http, timeout=60)
            with lock:
                records.append(("http", t0, time.monotonic(), ok, detail))

    def grpc_worker():
        channel = grpc.insecure_channel(f"127.0.0.1:{args.grpc}")
        stub = pb2_grpc.RegistrationStub(channel)
        while not stop.is_set():
            t0 = time.monotonic()
            try:
                stub.Register(greq, timeout=60)
                ok, detail = True, "OK"
            except grpc.RpcError as e:
                ok, detail = False, f"{e.code()}: {e.details()}"
            with lock:
                records.append(("grpc", t0, time.monotonic(), ok, detail))
        channel.close()

    threads = [threading.Thread(target=http_worker) for _ in range(args.http_clients)]
    threads += [threading.Thread(target=grpc_worker) for _ in range(args.grpc_clients)]
    for t in threads:
        t.start()
    time.sleep(args.before)
    # SIGTERM straight to the container's PID 1 (its host PID), as the runtime's stop does, so
    # the time stamp is the moment of delivery.
    sigterm_at[0] = time.monotonic()
    os.kill(args.pid, signal.SIGTERM)
    stop.set()  # each client finishes the request it has in flight, then stops
    for t in threads:
        t.join(timeout=90)
    ts = sigterm_at[0]
    deadline = ts + 60
    while os.path.exists(f"/proc/{args.pid}") and time.monotonic() < deadline:
        time.sleep(0.005)
    gone = time.monotonic() - ts
    print(
        f"     PID 1 gone {gone:.3f} s after SIGTERM"
        if gone < 60
        else "     PID 1 still running 60 s after SIGTERM",
        flush=True,
    )
    before = [r for r in records if r[2] < ts]
    inflight = [r for r in records if r[1] < ts <= r[2]]
    after = [r for r in records if r[1] >= ts]
    check(
        all(r[3] for r in before) and len(before) > 0,
        "drain: requests before SIGTERM all succeeded",
        f"{sum(r[3] for r in before)}/{len(before)} pairs of {len(big['correspondences'])} in {args.before:.1f} s, "
        f"{len(before) / args.before:.0f} req/s with {len(threads)} clients",
    )
    bad = [r for r in inflight if not r[3]]
    by_kind = {k: sum(1 for r in inflight if r[0] == k) for k in ("http", "grpc")}
    check(
        len(inflight) > 0 and not bad,
        "drain: requests in flight at SIGTERM all completed (HTTP 200 / gRPC OK)",
        f"{len(inflight) - len(bad)}/{len(inflight)} (http {by_kind['http']}, grpc {by_kind['grpc']}); "
        f"started up to {ts - min((r[1] for r in inflight), default=ts):.3f} s before it, "
        f"last finished {max((r[2] for r in inflight), default=ts) - ts:.3f} s after it"
        + (f"; failures: {sorted({r[4] for r in bad})[:3]}" if bad else ""),
    )
    if after:
        print(
            f"     {len(after)} request(s) raced the signal (sent after it): "
            f"{sum(r[3] for r in after)} succeeded, others: {sorted({r[4] for r in after if not r[3]})[:2]}"
        )
    if failures:
        for r in records[-5:]:
            print("     ", r)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=["http", "grpc", "drain"])
    p.add_argument("--http", type=int)
    p.add_argument("--grpc", type=int)
    p.add_argument("--golden", required=True)
    p.add_argument("--stubs")
    p.add_argument("--tol", type=float, default=1e-3)
    p.add_argument("--pid", type=int, help="host PID of the container's PID 1 (drain)")
    p.add_argument("--before", type=float, default=2.0, help="seconds of burst before SIGTERM")
    p.add_argument("--tile", type=int, default=4, help="drain: repeat the golden pair's correspondences")
    p.add_argument("--http-clients", type=int, default=4)
    p.add_argument("--grpc-clients", type=int, default=4)
    args = p.parse_args()
    {"http": cmd_http, "grpc": cmd_grpc, "drain": cmd_drain}[args.mode](args)
    sys.exit(min(failures, 100))


if __name__ == "__main__":
    main()
