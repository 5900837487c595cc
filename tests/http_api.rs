//! The HTTP API end to end: a real server on an ephemeral port, a real HTTP client.

mod common;
use common::PROTOBUF;

use detarnet::api::pb;
use prost::Message;
use reqwest::StatusCode;
use serde_json::{Value, json};

const JSON: &str = "application/json";

async fn post(url: &str, content_type: &str, body: impl Into<reqwest::Body>) -> reqwest::Response {
    reqwest::Client::new()
        .post(format!("{url}/register"))
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .unwrap()
}

/// Rotation (row-major), translation and logits of a JSON answer.
fn transform_and_logits(answer: &Value) -> (Vec<f64>, Vec<f64>, Vec<f32>) {
    let rotation = answer["rotation"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|row| row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
        .collect();
    let translation = serde_json::from_value(answer["translation"].clone()).unwrap();
    let logits = serde_json::from_value(answer["logits"].clone()).unwrap();
    (rotation, translation, logits)
}

/// A `/register` error body: the expected `error_type`, and the shape OpenAPI documents.
/// A connection that has sent a `/register` head declaring `declared` body bytes and then
/// only `sent` of them.
async fn stalled_upload(
    addr: std::net::SocketAddr,
    declared: usize,
    sent: &[u8],
) -> tokio::net::TcpStream {
    use tokio::io::AsyncWriteExt;
    let mut stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    let head = format!(
        "POST /register HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n\
         content-length: {declared}\r\n\r\n"
    );
    stream.write_all(head.as_bytes()).await.unwrap();
    stream.write_all(sent).await.unwrap();
    stream
}

/// A normal registration on a new request is answered.
async fn assert_still_serving(url: &str) {
    let pair = json!({"correspondences": common::synthetic(64)}).to_string();
    assert_eq!(post(url, JSON, pair).await.status(), StatusCode::OK);
}

fn assert_register_error(body: &Value, status: StatusCode, error_type: &str) {
    assert_eq!(body["error_type"], json!(error_type), "{body}");
    let doc: Value = serde_json::from_str(detarnet::http::OPENAPI).unwrap();
    common::assert_conforms(&doc, "/register", "post", status, body);
}

#[tokio::test]
async fn every_shipped_variant_answers_its_own_golden_pair() {
    let server = common::start(&[]).await;
    let url = common::base_url(&server);
    let fp32 = common::golden();
    let variants = detarnet::core::model::discover(&common::repo_path("model"), &fp32.model)
        .unwrap()
        .into_iter()
        .map(|found| found.card)
        .filter(|card| card.name != fp32.model)
        .collect::<Vec<_>>();
    assert!(
        !variants.is_empty(),
        "model/ ships variants besides the default"
    );
    for card in variants {
        let name = &card.name;
        let golden = common::golden_of_card(&card.raw);
        let body = json!({
            "correspondences": golden.correspondences,
            "return_logits": true,
            "model": name,
        });
        let response = post(&url, JSON, body.to_string()).await;
        assert_eq!(response.status(), StatusCode::OK, "{name}");
        let answer: Value = response.json().await.unwrap();
        assert_eq!(answer["model"]["name"], json!(name));
        let (rotation, translation, logits) = transform_and_logits(&answer);
        let inliers: Vec<u32> = serde_json::from_value(answer["inliers"].clone()).unwrap();
        golden.check(&rotation, &translation, &logits, &inliers);
        assert_eq!(answer["source"], json!(golden.source), "{name}");
        // Its logits are not the default model's: the variant really ran.
        let moved = logits
            .iter()
            .zip(&fp32.logits)
            .filter(|(a, b)| (*a - *b).abs() > 1e-3);
        assert!(moved.count() > golden.n / 2, "{name}");
    }
}

#[tokio::test]
async fn golden_pair_through_json_and_protobuf_bodies() {
    let server = common::start(&[]).await;
    let url = common::base_url(&server);
    let golden = common::golden();

    let body = json!({"correspondences": golden.correspondences, "return_logits": true});
    let response = post(&url, JSON, body.to_string()).await;
    assert_eq!(response.status(), StatusCode::OK);
    let timing = response.headers()["server-timing"]
        .to_str()
        .unwrap()
        .to_owned();
    assert!(
        timing.contains("inference;dur=") && timing.contains("total;dur="),
        "{timing}"
    );
    let answer: Value = response.json().await.unwrap();
    let (rotation, translation, logits) = transform_and_logits(&answer);
    let inliers: Vec<u32> = serde_json::from_value(answer["inliers"].clone()).unwrap();
    golden.check(&rotation, &translation, &logits, &inliers);
    assert_eq!(answer["source"], json!(golden.source));
    let probability: Vec<f32> =
        serde_json::from_value(answer["inlier_probability"].clone()).unwrap();
    for (p, l) in probability.iter().zip(&golden.logits) {
        assert!((p - 1.0 / (1.0 + (-l).exp())).abs() < 1e-5);
    }
    assert_eq!(answer["num_inliers"], json!(inliers.len()));
    assert_eq!(answer["model"]["name"], json!(golden.model));
    let transform = &answer["transform"];
    assert_eq!(transform[3], json!([0.0, 0.0, 0.0, 1.0]));
    assert_eq!(transform[0][3], answer["translation"][0]);

    let request = pb::RegisterRequest {
        correspondences: golden.flat(),
        return_logits: true,
        ..Default::default()
    };
    let body = common::post_protobuf(&format!("{url}/register"), &request).await;
    let answer = pb::RegisterResponse::decode(body.as_slice()).unwrap();
    golden.check(
        &answer.rotation,
        &answer.translation,
        &answer.logits,
        &answer.inliers,
    );

    // The paper's estimator: the network's translation and the weighted SVD; inliers by logit.
    let body = json!({
        "correspondences": golden.correspondences,
        "return_logits": true,
        "estimator": "network",
    });
    let answer: Value = post(&url, JSON, body.to_string())
        .await
        .json()
        .await
        .unwrap();
    let (rotation, translation, logits) = transform_and_logits(&answer);
    golden.check_network(&rotation, &translation, &logits);
    assert_eq!(answer["source"], json!("network"));
    let positive = golden.logits.iter().filter(|&&l| l > 0.0).count();
    let inliers = answer["inliers"].as_array().unwrap().len();
    // A logit within the tolerance of 0 may fall either way.
    let borderline = golden
        .logits
        .iter()
        .filter(|l| l.abs() as f64 <= golden.logit_tolerance)
        .count();
    assert!(inliers.abs_diff(positive) <= borderline);

    // A protobuf request answered in JSON when the client does not ask for protobuf.
    let response = post(&url, PROTOBUF, request.encode_to_vec()).await;
    assert_eq!(response.headers()["content-type"], JSON);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn bad_inputs_get_4xx_with_error_type_and_the_server_keeps_serving() {
    let server =
        common::start(&["--max-correspondences", "100", "--max-body-bytes", "65536"]).await;
    let url = common::base_url(&server);
    let doc: Value = serde_json::from_str(detarnet::http::OPENAPI).unwrap();
    let row = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
    let cases: Vec<(&str, &str, Vec<u8>, StatusCode, &str)> = vec![
        (
            "inf via overflow",
            JSON,
            br#"{"correspondences": [[1e999, 0, 0, 0, 0, 0]]}"#.to_vec(),
            StatusCode::BAD_REQUEST,
            "malformed_body",
        ),
        (
            "f32 overflow",
            JSON,
            br#"{"correspondences": [[1e39, 0, 0, 0, 0, 0]]}"#.to_vec(),
            StatusCode::BAD_REQUEST,
            "invalid_input",
        ),
        (
            "row of 5",
            JSON,
            br#"{"correspondences": [[1, 2, 3, 4, 5]]}"#.to_vec(),
            StatusCode::BAD_REQUEST,
            "malformed_body",
        ),
        (
            "row of 7",
            JSON,
            br#"{"correspondences": [[1, 2, 3, 4, 5, 6, 7]]}"#.to_vec(),
            StatusCode::BAD_REQUEST,
            "malformed_body",
        ),
        (
            "string coordinate",
            JSON,
            br#"{"correspondences": [["1", 2, 3, 4, 5, 6]]}"#.to_vec(),
            StatusCode::BAD_REQUEST,
            "malformed_body",
        ),
        (
            "empty",
            JSON,
            br#"{"correspondences": []}"#.to_vec(),
            StatusCode::BAD_REQUEST,
            "invalid_input",
        ),
        (
            "missing field",
            JSON,
            b"{}".to_vec(),
            StatusCode::BAD_REQUEST,
            "malformed_body",
        ),
        (
            "unknown field",
            JSON,
            json!({"correspondences": [row], "colour": 1})
                .to_string()
                .into_bytes(),
            StatusCode::BAD_REQUEST,
            "malformed_body",
        ),
        (
            "truncated json",
            JSON,
            br#"{"correspondences": [[1, 2"#.to_vec(),
            StatusCode::BAD_REQUEST,
            "malformed_body",
        ),
        (
            "negative threshold",
            JSON,
            json!({"correspondences": [row], "inlier_threshold": -1})
                .to_string()
                .into_bytes(),
            StatusCode::BAD_REQUEST,
            "invalid_input",
        ),
        (
            "threshold below range",
            JSON,
            json!({"correspondences": [row], "inlier_threshold": 1e-19})
                .to_string()
                .into_bytes(),
            StatusCode::BAD_REQUEST,
            "invalid_input",
        ),
        (
            "threshold above range",
            JSON,
            json!({"correspondences": [row], "inlier_threshold": 1e30})
                .to_string()
                .into_bytes(),
            StatusCode::BAD_REQUEST,
            "invalid_input",
        ),
        (
            "threshold just above range, which rounds onto it as f32",
            JSON,
            json!({"correspondences": [row], "inlier_threshold": 10.000000000000002})
                .to_string()
                .into_bytes(),
            StatusCode::BAD_REQUEST,
            "invalid_input",
        ),
        (
            "coordinate just beyond range, which rounds onto it as f32",
            JSON,
            json!({"correspondences": [row, [100000.00000000001, 0, 0, 0, 0, 0]]})
                .to_string()
                .into_bytes(),
            StatusCode::BAD_REQUEST,
            "invalid_input",
        ),
        (
            "coordinate beyond range",
            JSON,
            json!({"correspondences": [row, [1e19, 0, 0, 1e19, 0, 0]]})
                .to_string()
                .into_bytes(),
            StatusCode::BAD_REQUEST,
            "invalid_input",
        ),
        (
            "unknown estimator",
            JSON,
            json!({"correspondences": [row], "estimator": "ransac"})
                .to_string()
                .into_bytes(),
            StatusCode::BAD_REQUEST,
            "invalid_input",
        ),
        (
            "unknown model",
            JSON,
            json!({"correspondences": [row], "model": "nope"})
                .to_string()
                .into_bytes(),
            StatusCode::NOT_FOUND,
            "unknown_model",
        ),
        (
            "N above limit",
            JSON,
            json!({"correspondences": vec![row; 101]})
                .to_string()
                .into_bytes(),
            StatusCode::UNPROCESSABLE_ENTITY,
            "too_large",
        ),
        (
            "body above limit",
            JSON,
            vec![b' '; 70_000],
            StatusCode::PAYLOAD_TOO_LARGE,
            "body_too_large",
        ),
        (
            "wrong content type",
            "text/plain",
            b"hello".to_vec(),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
        ),
        (
            "malformed protobuf",
            PROTOBUF,
            vec![0xff, 0xff, 0xff],
            StatusCode::BAD_REQUEST,
            "malformed_body",
        ),
        (
            "protobuf NaN",
            PROTOBUF,
            pb::RegisterRequest {
                correspondences: vec![0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0],
                ..Default::default()
            }
            .encode_to_vec(),
            StatusCode::BAD_REQUEST,
            "invalid_input",
        ),
        (
            "protobuf ragged",
            PROTOBUF,
            pb::RegisterRequest {
                correspondences: vec![0.0; 7],
                ..Default::default()
            }
            .encode_to_vec(),
            StatusCode::BAD_REQUEST,
            "invalid_input",
        ),
    ];
    for (name, content_type, body, status, error_type) in cases {
        let response = post(&url, content_type, body).await;
        common::assert_refusal(response, (name, status, error_type), &doc, "/register").await;
    }
    let response = reqwest::get(format!("{url}/nowhere")).await.unwrap();
    assert_eq!(response.status(), StatusCode::NOT_FOUND);
    assert_eq!(
        response.json::<Value>().await.unwrap()["error_type"],
        json!("not_found")
    );

    // Degenerate but well-formed input is answered, not refused.
    let response = post(
        &url,
        JSON,
        json!({"correspondences": [row, row]}).to_string(),
    )
    .await;
    assert_eq!(response.status(), StatusCode::OK);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["valid"], json!(false));
    assert_eq!(body["reason"], json!("too_few_correspondences"));
    common::assert_conforms(&doc, "/register", "post", StatusCode::OK, &body);

    assert_still_serving(&url).await;
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn responses_conform_to_the_openapi_document() {
    let server = common::start(&[]).await;
    let url = common::base_url(&server);
    let doc: Value = common::get_json(format!("{url}/openapi.json")).await;
    assert_eq!(doc["openapi"], json!("3.1.0"));

    for path in ["/health", "/ready", "/info"] {
        let response = reqwest::get(format!("{url}{path}")).await.unwrap();
        let status = response.status();
        assert_eq!(status, StatusCode::OK, "{path}");
        let body: Value = response.json().await.unwrap();
        common::assert_conforms(&doc, path, "get", status, &body);
    }
    let info: Value = common::get_json(format!("{url}/info")).await;
    assert_eq!(info["default_model"], json!("detarnet-indoor-small"));
    let names = common::model_names(&info);
    assert!(
        names.iter().any(|n| n == "detarnet-indoor-small"),
        "{names:?}"
    );
    assert!(names.is_sorted(), "{names:?}");
    assert!(info["limits"]["max_correspondences"].as_u64().unwrap() >= 10_000);

    let options = [
        json!({}),
        json!({"inlier_threshold": 0.1}),
        json!({"refine": true}),
        json!({"refine": true, "inlier_threshold": 0.2, "return_logits": true, "model": "detarnet-indoor"}),
        json!({"estimator": "network"}),
        json!({"estimator": "network", "refine": true}),
        json!({"estimator": "consensus", "inlier_threshold": 0.05}),
    ];
    let mut by_source = std::collections::BTreeMap::<String, usize>::new();
    for extra in options.iter() {
        let mut body = json!({"correspondences": common::synthetic(300)});
        body.as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        let response = post(&url, JSON, body.to_string()).await;
        let status = response.status();
        let answer: Value = response.json().await.unwrap();
        assert_eq!(status, StatusCode::OK, "{answer}");
        common::assert_conforms(&doc, "/register", "post", status, &answer);
        assert_eq!(answer["inlier_probability"].as_array().unwrap().len(), 300);
        *by_source
            .entry(answer["source"].as_str().unwrap().to_owned())
            .or_default() += 1;
    }

    let metrics = reqwest::get(format!("{url}/metrics")).await.unwrap();
    assert!(
        metrics.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/plain")
    );
    let text = metrics.text().await.unwrap();
    let answered = options.len();
    for needle in [
        &format!(
            r#"detarnet_requests_total{{route="/register",status="200",transport="http"}} {answered}"#
        ),
        r#"detarnet_stage_seconds_count{stage="inference"}"#,
        r#"detarnet_stage_seconds_count{stage="decode"}"#,
        r#"detarnet_stage_seconds_count{stage="queue"}"#,
        r#"detarnet_stage_seconds_count{stage="solve"}"#,
        &format!(r#"detarnet_stage_seconds_count{{stage="total"}} {answered}"#),
        "detarnet_batch_size_count",
        "detarnet_queue_depth",
        "detarnet_consensus_searches_skipped_total",
    ] {
        assert!(text.contains(needle), "metrics lack {needle}:\n{text}");
    }
    for (source, count) in by_source {
        let needle = format!(r#"detarnet_answers_total{{source="{source}"}} {count}"#);
        assert!(text.contains(&needle), "metrics lack {needle}:\n{text}");
    }

    server.engine().begin_drain();
    let response = reqwest::get(format!("{url}/ready")).await.unwrap();
    assert_eq!(response.status(), StatusCode::SERVICE_UNAVAILABLE);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body, json!({"ready": false}));
    common::assert_conforms(
        &doc,
        "/ready",
        "get",
        StatusCode::SERVICE_UNAVAILABLE,
        &body,
    );
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_full_queue_sheds_with_503_and_retry_after() {
    let server = common::start(&["--max-in-flight", "1", "--max-pairs", "1"]).await;
    // The one admission slot is taken, as by a request still running.
    let _taken = server.engine().try_admit(1).unwrap();
    let url = common::base_url(&server);
    let response = post(
        &url,
        JSON,
        json!({"correspondences": common::synthetic(16)}).to_string(),
    )
    .await;
    assert_eq!(response.status(), StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(response.headers()["retry-after"], "1");
    let body: Value = response.json().await.unwrap();
    assert_register_error(&body, StatusCode::SERVICE_UNAVAILABLE, "overloaded");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_request_past_its_deadline_gets_504() {
    // No network run on N=10000 finishes within a millisecond.
    let server = common::start(&["--request-timeout-ms", "1"]).await;
    let url = common::base_url(&server);
    let body = json!({"correspondences": common::synthetic(10_000)}).to_string();
    let response = post(&url, JSON, body).await;
    assert_eq!(response.status(), StatusCode::GATEWAY_TIMEOUT);
    let body: Value = response.json().await.unwrap();
    assert_register_error(&body, StatusCode::GATEWAY_TIMEOUT, "deadline_exceeded");
    server.shutdown().await.unwrap();
}

// The server's own runtime is multi-threaded; the client's 64 MiB must not have to share one
// thread with the server that reads it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_far_over_the_limit_sent_whole_gets_a_readable_413() {
    let server = common::start(&[
        "--max-body-bytes",
        "65536",
        "--max-cloud-body-bytes",
        "65536",
        "--body-budget-bytes",
        "65536",
    ])
    .await;
    let url = common::base_url(&server);
    // 64 MiB sent at once, without waiting for 100 Continue, with and without a length.
    let response = post(&url, JSON, vec![b' '; 64 << 20]).await;
    assert_eq!(response.status(), StatusCode::PAYLOAD_TOO_LARGE);
    let body: Value = response.json().await.unwrap();
    assert_register_error(&body, StatusCode::PAYLOAD_TOO_LARGE, "body_too_large");
    let stream = tokio::net::TcpStream::connect(server.http_addr)
        .await
        .unwrap();
    let (mut reader, mut writer) = stream.into_split();
    let sender = tokio::spawn(async move {
        use tokio::io::AsyncWriteExt;
        let head = b"POST /register HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n\
                     transfer-encoding: chunked\r\nconnection: close\r\n\r\n";
        writer.write_all(head).await?;
        let chunk = [b"10000\r\n".as_slice(), &[b' '; 1 << 16], b"\r\n"].concat();
        for _ in 0..1024 {
            writer.write_all(&chunk).await?;
        }
        writer.write_all(b"0\r\n\r\n").await?;
        // Kept open: the server takes a client that shuts its sending side as gone.
        Ok::<_, std::io::Error>(writer)
    });
    let mut answer = Vec::new();
    tokio::io::AsyncReadExt::read_to_end(&mut reader, &mut answer)
        .await
        .unwrap();
    drop(sender.await.unwrap().unwrap());
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
    // Neither held its room in the budget: a normal request still gets in.
    assert_still_serving(&url).await;
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn stalled_uploads_hold_only_what_they_sent_and_no_more_than_the_body_budget() {
    let server = common::start(&[
        "--max-body-bytes",
        "65536",
        "--max-cloud-body-bytes",
        "65536",
        "--body-budget-bytes",
        "131072",
        "--body-timeout-ms",
        "1500",
    ])
    .await;
    let url = common::base_url(&server);
    // Four uploads declare the largest body, twice the budget together, and send one byte:
    // they hold what they sent, and a normal request gets in.
    let mut stalled = Vec::new();
    for _ in 0..4 {
        stalled.push(stalled_upload(server.http_addr, 65536, b"{").await);
    }
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    assert_still_serving(&url).await;
    // Two that send all but the last byte of theirs hold the whole budget.
    drop(stalled);
    let mut full = Vec::new();
    for _ in 0..2 {
        full.push(stalled_upload(server.http_addr, 65536, &[b' '; 65535]).await);
    }
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let pair = json!({"correspondences": common::synthetic(64)}).to_string();
    let shed = post(&url, JSON, pair).await;
    assert_eq!(shed.status(), StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(shed.headers()["retry-after"], "1");
    let body: Value = shed.json().await.unwrap();
    assert_register_error(&body, StatusCode::SERVICE_UNAVAILABLE, "overloaded");
    // Once their body deadline has passed, their room is back.
    tokio::time::sleep(std::time::Duration::from_millis(1800)).await;
    assert_still_serving(&url).await;
    drop(full);
    server.shutdown().await.unwrap();
}

/// A client that waits for `100 Continue` before sending a body declared over the route's
/// limit gets the 413 at once, never the `100`.
#[tokio::test]
async fn a_body_declared_over_the_limit_is_refused_before_100_continue() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let server = common::start(&["--body-timeout-ms", "60000"]).await;
    let mut stream = tokio::net::TcpStream::connect(server.http_addr)
        .await
        .unwrap();
    let head = format!(
        "POST /register HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n\
         content-length: {}\r\nexpect: 100-continue\r\n\r\n",
        (16 << 20) + 1
    );
    stream.write_all(head.as_bytes()).await.unwrap();
    let mut answer = vec![0; 4096];
    // Generous: the refusal needs no byte of the body, the body deadline is a minute.
    let read = tokio::time::timeout(std::time::Duration::from_secs(5), stream.read(&mut answer))
        .await
        .expect("answered before the body deadline")
        .unwrap();
    let answer = String::from_utf8_lossy(&answer[..read]);
    assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_body_trickling_past_the_body_deadline_gets_408() {
    use tokio::io::AsyncReadExt;
    let server = common::start(&["--body-timeout-ms", "300"]).await;
    // Promise 1000 bytes, send 10, then keep the connection open without sending the rest.
    let mut stream = stalled_upload(server.http_addr, 1000, b"{\"correspon").await;
    let mut answer = Vec::new();
    let read = tokio::time::timeout(
        std::time::Duration::from_secs(10),
        stream.read_to_end(&mut answer),
    );
    // The server answers and closes; a short read error after the answer is fine too.
    let _ = read
        .await
        .expect("the server answers a slow body within its deadline");
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    let body: Value = serde_json::from_str(answer.split("\r\n\r\n").nth(1).unwrap()).unwrap();
    assert_register_error(&body, StatusCode::REQUEST_TIMEOUT, "body_timeout");

    // Nothing else broke: a normal request on a new connection is answered.
    let url = common::base_url(&server);
    assert_still_serving(&url).await;
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn several_models_are_served_by_name() {
    let dir = std::env::temp_dir().join(format!("detarnet-models-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let shipped = common::repo_path("model");
    for name in ["detarnet-indoor", "detarnet-copy"] {
        std::fs::copy(
            shipped.join("detarnet-indoor.onnx"),
            dir.join(format!("{name}.onnx")),
        )
        .unwrap();
        let text = std::fs::read_to_string(shipped.join("detarnet-indoor.json")).unwrap();
        let mut card: Value = serde_json::from_str(&text).unwrap();
        card["name"] = json!(name);
        card["version"] = json!(format!("{name}-v"));
        card["golden"] = json!(common::repo_path("model/golden/detarnet-indoor.json"));
        std::fs::write(dir.join(format!("{name}.json")), card.to_string()).unwrap();
    }
    let server = common::start(&[
        "--model-dir",
        dir.to_str().unwrap(),
        "--default-model",
        "detarnet-copy",
    ])
    .await;
    let url = common::base_url(&server);
    let info: Value = common::get_json(format!("{url}/info")).await;
    assert_eq!(info["default_model"], json!("detarnet-copy"));
    assert_eq!(info["models"].as_array().unwrap().len(), 2);
    let pair = common::synthetic(32);
    for (model, expected) in [
        (None, "detarnet-copy"),
        (Some("detarnet-indoor"), "detarnet-indoor"),
    ] {
        let mut body = json!({"correspondences": pair});
        if let Some(model) = model {
            body["model"] = json!(model);
        }
        let answer: Value = post(&url, JSON, body.to_string())
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(
            answer["model"],
            json!({"name": expected, "version": format!("{expected}-v")})
        );
    }
    server.shutdown().await.unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test]
async fn a_nan_inside_the_network_is_an_invalid_answer_and_never_nan_on_the_wire() {
    // The fixture's logits are log(x0 + 1000): NaN for a source x below -1000 m.
    let model_dir = common::repo_path("tests/fixtures/nan-network");
    let server = common::start(&[
        "--model-dir",
        model_dir.to_str().unwrap(),
        "--default-model",
        "nan-network",
    ])
    .await;
    let url = common::base_url(&server);
    let doc: Value = serde_json::from_str(include_str!("../src/openapi.json")).unwrap();
    let mut rows = common::synthetic(64);
    for (poisoned, reason) in [(false, None), (true, Some("network_non_finite"))] {
        if poisoned {
            rows[5][0] = -5000.0;
        }
        let body = json!({"correspondences": rows, "return_logits": true}).to_string();
        let response = post(&url, JSON, body).await;
        assert_eq!(response.status(), StatusCode::OK);
        let text = response.text().await.unwrap();
        assert!(!text.contains("NaN"), "{text}");
        // serde_json writes a NaN as null, which the schema's numbers refuse.
        let answer: Value = serde_json::from_str(&text).unwrap();
        common::assert_conforms(&doc, "/register", "post", StatusCode::OK, &answer);
        let reported = answer["reason"].as_str();
        if let Some(reason) = reason {
            assert_eq!(reported, Some(reason), "{answer}");
            assert_eq!(answer["valid"], json!(false));
            assert_eq!(answer["logits"], json!([]));
            assert_eq!(answer["num_inliers"], json!(0));
        } else {
            assert_ne!(reported, Some("network_non_finite"), "{answer}");
            assert_eq!(answer["logits"].as_array().unwrap().len(), 64);
        }
    }
    server.shutdown().await.unwrap();
}
