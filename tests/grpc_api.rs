//! The gRPC API end to end: a real server on an ephemeral port, a real tonic client.

mod common;

use detarnet::api::pb;
use detarnet::api::pb::registration_client::RegistrationClient;
use tonic::Code;
use tonic::transport::Channel;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

async fn client(server: &detarnet::server::Running) -> RegistrationClient<Channel> {
    RegistrationClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20)
}

fn request(values: Vec<f32>) -> pb::RegisterRequest {
    pb::RegisterRequest {
        correspondences: values,
        ..Default::default()
    }
}

#[tokio::test]
async fn golden_pair_through_register_and_register_batch() {
    let server = common::start(&["--max-batch", "4", "--batch-window-us", "2000"]).await;
    let mut client = client(&server).await;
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
    let mut client = client(&server).await;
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
async fn overload_is_resource_exhausted() {
    let server = common::start(&["--max-in-flight", "1", "--max-pairs", "1"]).await;
    // The one admission slot is taken, as by a request still running.
    let _taken = server.engine().try_admit(1).unwrap();
    let mut client = client(&server).await;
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
async fn a_client_deadline_shorter_than_the_servers_is_honoured() {
    let server = common::start(&[]).await;
    let mut client = client(&server).await;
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
