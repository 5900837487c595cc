//! The gRPC API end to end: a real server on an ephemeral port, a real tonic client.

mod common;

use detarnet::api::pb;
use tonic::Code;
use tonic::transport::Channel;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

fn request(values: Vec<f32>) -> pb::RegisterRequest {
    pb::RegisterRequest {
        correspondences: values,
        ..Default::default()
    }
}

#[tokio::test]
async fn golden_pair_through_register_and_register_batch() {
    let server = common::start(&["--max-batch", "4", "--batch-window-us", "2000"]).await;
    let mut client = common::grpc_client(&server).await;
    let golden = common::golden();
    let mut req = request(golden.flat());
    req.return_logits = true;

    let answer = client.register(req.clone()).await.unwrap().into_inner();
    golden.check(
        &answer.rotation,
        &answer.translation,
        &answer.logits,
        &answer.inliers,
    );
    assert_eq!(answer.source, golden.source);
    let mut network = req.clone();
    network.estimator = "network".into();
    let answer_network = client.register(network).await.unwrap().into_inner();
    assert_eq!(answer_network.source, "network");
    golden.check_network(
        &answer_network.rotation,
        &answer_network.translation,
        &answer_network.logits,
    );
    assert_eq!(answer.transform.len(), 16);
    assert_eq!(answer.inlier_probability.len(), golden.n);
    assert_eq!(answer.model.unwrap().name, golden.model);
    assert!(answer.timing_ms.unwrap().total > 0.0);

    // Equal-N pairs share network runs; each answer must still be its own.
    let mut other = request(common::synthetic(golden.n).into_iter().flatten().collect());
    other.return_logits = true;
    let batch = pb::RegisterBatchRequest {
        pairs: vec![req.clone(), other.clone(), req.clone(), other],
    };
    let results = client
        .register_batch(batch)
        .await
        .unwrap()
        .into_inner()
        .results;
    assert_eq!(results.len(), 4);
    for r in [&results[0], &results[2]] {
        golden.check(&r.rotation, &r.translation, &r.logits, &r.inliers);
        assert_eq!(r.source, golden.source);
    }
    assert_eq!(results[1].logits, results[3].logits);
    assert_ne!(results[0].logits, results[1].logits);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn errors_map_to_grpc_codes() {
    let server = common::start(&["--max-correspondences", "100", "--max-pairs", "2"]).await;
    let mut client = common::grpc_client(&server).await;
    let ok = || request(common::synthetic(8).into_iter().flatten().collect());
    let mut nan = ok();
    nan.correspondences[4] = f32::NAN;
    let mut inf = ok();
    inf.correspondences[0] = f32::NEG_INFINITY;
    let mut unknown = ok();
    unknown.model = "nope".into();
    let mut unknown_estimator = ok();
    unknown_estimator.estimator = "ransac".into();
    let cases = [
        ("NaN", nan.clone(), Code::InvalidArgument),
        ("inf", inf, Code::InvalidArgument),
        ("ragged", request(vec![0.0; 13]), Code::InvalidArgument),
        ("empty", request(vec![]), Code::InvalidArgument),
        (
            "unknown estimator",
            unknown_estimator,
            Code::InvalidArgument,
        ),
        ("unknown model", unknown, Code::NotFound),
        (
            "N above limit",
            request(vec![0.5; 6 * 101]),
            Code::OutOfRange,
        ),
    ];
    for (name, req, code) in cases {
        let status = client.register(req).await.unwrap_err();
        assert_eq!(status.code(), code, "{name}: {status:?}");
        assert!(status.metadata().get("error-type").is_some(), "{name}");
    }
    let batch = |pairs| pb::RegisterBatchRequest { pairs };
    let status = client.register_batch(batch(vec![])).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    let status = client
        .register_batch(batch(vec![ok(), nan]))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status.message().contains("pairs[1]"),
        "{}",
        status.message()
    );
    let status = client
        .register_batch(batch(vec![ok(), ok(), ok()]))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::OutOfRange);
    assert_eq!(
        client
            .register(ok())
            .await
            .unwrap()
            .into_inner()
            .inlier_probability
            .len(),
        8
    );
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn each_method_has_its_routes_message_limit() {
    let server = common::start(&[
        "--max-body-bytes",
        "65536",
        "--max-cloud-body-bytes",
        "1048576",
    ])
    .await;
    let mut client = common::grpc_client(&server).await;
    // 70 kB of correspondences: over the pair limit, though within the clouds one.
    let pair = request(common::synthetic(2920).into_iter().flatten().collect());
    let status = client.register(pair.clone()).await.unwrap_err();
    assert_eq!(status.code(), Code::OutOfRange, "{status:?}");
    assert_eq!(
        status.metadata().get("error-type").unwrap(),
        "body_too_large"
    );
    let batch = pb::RegisterBatchRequest { pairs: vec![pair] };
    let status = client.register_batch(batch).await.unwrap_err();
    assert_eq!(status.code(), Code::OutOfRange, "{status:?}");
    // 120 kB of scans are within theirs.
    let grid: Vec<f32> = (0..15_000).map(|i| (i % 97) as f32 * 0.01).collect();
    let clouds = pb::RegisterCloudsRequest {
        source: grid.clone(),
        target: grid,
        ..Default::default()
    };
    assert!(client.register_clouds(clouds).await.is_ok());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn overload_is_resource_exhausted() {
    let server = common::start(&["--max-in-flight", "1", "--max-pairs", "1"]).await;
    // The one admission slot is taken, as by a request still running.
    let _taken = server.engine().try_admit(1).unwrap();
    let mut client = common::grpc_client(&server).await;
    let status = client
        .register(request(
            common::synthetic(8).into_iter().flatten().collect(),
        ))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_batch_above_max_in_flight_is_admitted_alone() {
    let server = common::start(&["--max-in-flight", "2", "--max-pairs", "6"]).await;
    let mut client = common::grpc_client(&server).await;
    let pair = || request(common::synthetic(64).into_iter().flatten().collect());
    let batch = pb::RegisterBatchRequest {
        pairs: (0..6).map(|_| pair()).collect(),
    };
    // On an idle engine the whole batch is admitted and answered...
    let results = client.register_batch(batch.clone()).await.unwrap();
    assert_eq!(results.into_inner().results.len(), 6);
    // ...but not beside any other pair in flight, nor is a pair beside it.
    let taken = server.engine().try_admit(1).unwrap();
    let status = client.register_batch(batch).await.unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted);
    drop(taken);
    let alone = server.engine().try_admit(6).unwrap();
    let status = client.register(pair()).await.unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted);
    drop(alone);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_client_deadline_shorter_than_the_servers_is_honoured() {
    let server = common::start(&[]).await;
    let mut client = common::grpc_client(&server).await;
    let big = || request(common::synthetic(10_000).into_iter().flatten().collect());
    // No network run on N=10000 finishes within 5 ms; the server's own timeout is 10 s.
    // tonic's server enforces `grpc-timeout` by ending the call (CANCELLED, "Timeout expired").
    let mut short = tonic::Request::new(big());
    short
        .metadata_mut()
        .insert("grpc-timeout", "5m".parse().unwrap());
    let started = std::time::Instant::now();
    let status = client.register(short).await.unwrap_err();
    assert_eq!(status.code(), Code::Cancelled, "{status:?}");
    assert!(status.message().contains("Timeout expired"), "{status:?}");
    assert!(started.elapsed() < std::time::Duration::from_secs(5));
    // A generous client deadline changes nothing, and the server kept serving.
    let mut long = tonic::Request::new(big());
    long.metadata_mut()
        .insert("grpc-timeout", "60S".parse().unwrap());
    assert!(client.register(long).await.is_ok());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn health_and_reflection() {
    let server = common::start(&[]).await;
    let channel = Channel::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = HealthClient::new(channel.clone());
    // Serving is reported by a task that follows warm-up; give it a moment.
    let service = "detarnet.v1.Registration".to_owned();
    let mut status = ServingStatus::Unknown;
    for _ in 0..50 {
        let check = HealthCheckRequest {
            service: service.clone(),
        };
        status = health.check(check).await.unwrap().into_inner().status();
        if status == ServingStatus::Serving {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    assert_eq!(status, ServingStatus::Serving);

    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut reflection = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = reflection
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let response = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = response.message_response else {
        panic!("unexpected reflection answer");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&service), "{names:?}");
    assert!(
        names.contains(&"grpc.health.v1.Health".to_owned()),
        "{names:?}"
    );

    server.shutdown().await.unwrap();
}

/// Opens a gRPC `Register` call on its own HTTP/2 connection and sends the first `sent` bytes
/// of a message declared `declared` bytes long, then stalls; the call's answer, once it comes.
async fn stalled_call(
    server: &detarnet::server::Running,
    declared: u32,
    sent: usize,
) -> (
    h2::client::ResponseFuture,
    h2::SendStream<axum::body::Bytes>,
) {
    let tcp = tokio::net::TcpStream::connect(server.grpc_addr)
        .await
        .unwrap();
    let (client, connection) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(connection);
    let mut client = client.ready().await.unwrap();
    let request = http::Request::post(format!(
        "http://{}/detarnet.v1.Registration/Register",
        server.grpc_addr
    ))
    .header("content-type", "application/grpc")
    .header("te", "trailers")
    .body(())
    .unwrap();
    let (answer, mut upload) = client.send_request(request, false).unwrap();
    let mut message = vec![0u8];
    message.extend_from_slice(&declared.to_be_bytes());
    message.resize(5 + sent, 0);
    upload.send_data(message.into(), false).unwrap();
    (answer, upload)
}

#[tokio::test]
async fn stalled_grpc_uploads_hold_no_more_than_the_body_budget() {
    let server = common::start(&[
        "--max-body-bytes",
        "1048576",
        "--max-cloud-body-bytes",
        "1048576",
        "--body-budget-bytes",
        "2097152",
    ])
    .await;
    let wait = std::time::Duration::from_millis(1500);
    // Two uploads of 900 KiB fit the 2 MiB budget and wait for the rest of their message...
    let mut stalled = Vec::new();
    for _ in 0..2 {
        let (answer, upload) = stalled_call(&server, 1_000_000, 900 << 10).await;
        stalled.push((answer, upload));
    }
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    for (answer, _) in &mut stalled {
        assert!(
            tokio::time::timeout(std::time::Duration::from_millis(200), answer)
                .await
                .is_err()
        );
    }
    // ...a third finds no room and is refused as overload, while it uploads.
    let (answer, _upload) = stalled_call(&server, 1_000_000, 900 << 10).await;
    let answer = tokio::time::timeout(wait, answer).await.unwrap().unwrap();
    assert_eq!(
        answer.headers()["grpc-status"],
        "8",
        "{:?}",
        answer.headers()
    );
    // Once the stalled clients go, their room is back.
    drop(stalled);
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let answer = common::grpc_client(&server)
        .await
        .register(request(common::golden().flat()))
        .await
        .unwrap();
    assert!(answer.into_inner().valid);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn the_connection_cap_counts_http_and_grpc_together() {
    let server = common::start(&["--max-connections", "2"]).await;
    let mut http_idle = tokio::net::TcpStream::connect(server.http_addr)
        .await
        .unwrap();
    let grpc = common::grpc_client(&server).await;
    // Both places are taken: one more gRPC connection is closed at once, and one more HTTP
    // connection takes a probe's place, which answers nothing but the probes.
    let mut extra = tokio::net::TcpStream::connect(server.grpc_addr)
        .await
        .unwrap();
    let mut buffer = [0u8; 64];
    let read = tokio::time::timeout(
        std::time::Duration::from_secs(2),
        tokio::io::AsyncReadExt::read(&mut extra, &mut buffer),
    )
    .await
    .expect("the connection over the cap is closed");
    assert!(matches!(read, Ok(0) | Err(_)), "{read:?}");
    let info = reqwest::get(format!("{}/info", common::base_url(&server)))
        .await
        .unwrap();
    assert_eq!(info.status(), reqwest::StatusCode::SERVICE_UNAVAILABLE);
    // Those already open are served.
    let answer = grpc
        .clone()
        .register(request(common::golden().flat()))
        .await;
    assert!(answer.unwrap().into_inner().valid);
    tokio::io::AsyncWriteExt::write_all(
        &mut http_idle,
        b"GET /health HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n",
    )
    .await
    .unwrap();
    let mut reply = Vec::new();
    tokio::io::AsyncReadExt::read_to_end(&mut http_idle, &mut reply)
        .await
        .unwrap();
    assert!(
        reply.starts_with(b"HTTP/1.1 200"),
        "{}",
        String::from_utf8_lossy(&reply)
    );
    server.shutdown().await.unwrap();
}
