//! The verdict end to end (src/core/verdict.rs): a real server with the shipped default model
//! and its card's verifier, over HTTP JSON, protobuf over HTTP and gRPC.

mod common;

use detarnet::api::pb;
use prost::Message;
use reqwest::StatusCode;
use serde_json::{Value, json};

async fn register(url: &str, body: Value) -> Value {
    common::post_json(format!("{url}/register"), &body).await
}

/// The default model's verifier, as `/info` serves its card.
async fn verifier(url: &str) -> Value {
    let info: Value = common::get_json(format!("{url}/info")).await;
    let default = info["default_model"].as_str().unwrap().to_owned();
    let model = info["models"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["name"] == json!(default))
        .unwrap();
    model["card"]["verifier"].clone()
}

fn assert_invalid(answer: &Value, reason: &str, words: &str) {
    assert_eq!(answer["valid"], json!(false), "{answer:#}");
    assert_eq!(answer["reason"], json!(reason), "{}", answer["explanation"]);
    let explanation = answer["explanation"].as_str().unwrap();
    assert!(explanation.contains(words), "{explanation}");
    let confidence = answer["confidence"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&confidence));
    // An invalid answer still carries its best transform.
    assert_eq!(answer["transform"][3], json!([0.0, 0.0, 0.0, 1.0]));
}

/// Points spread through a room-sized box, deterministic.
fn room_points(n: usize) -> Vec<[f32; 3]> {
    (0..n)
        .map(|i| {
            let f = i as f32;
            [
                3.0 * ((f * 0.618_034).fract()),
                2.0 * ((f * 0.414_214 + 0.3).fract()),
                2.5 * ((f * 0.732_051 + 0.7).fract()),
            ]
        })
        .collect()
}

/// `y = R_z(degrees) x + t`.
fn moved(p: [f32; 3], degrees: f32, t: [f32; 3]) -> [f32; 3] {
    let (s, c) = degrees.to_radians().sin_cos();
    [
        c * p[0] - s * p[1] + t[0],
        s * p[0] + c * p[1] + t[1],
        p[2] + t[2],
    ]
}

fn row(x: [f32; 3], y: [f32; 3]) -> [f32; 6] {
    [x[0], x[1], x[2], y[0], y[1], y[2]]
}

#[tokio::test]
async fn a_clean_pair_is_valid_with_the_same_confidence_on_every_transport() {
    let server = common::start(&[]).await;
    let url = common::base_url(&server);
    let golden = common::golden();
    let min_confidence = verifier(&url).await["min_confidence"].as_f64().unwrap();

    let json_answer = register(&url, json!({"correspondences": golden.correspondences})).await;
    assert_eq!(json_answer["valid"], json!(true), "{json_answer:#}");
    assert_eq!(json_answer["reason"], Value::Null);
    assert_eq!(json_answer["explanation"], Value::Null);
    assert_eq!(json_answer["search_pass"], json!("first"));
    let confidence = json_answer["confidence"].as_f64().unwrap();
    assert!(
        confidence >= min_confidence,
        "{confidence} < {min_confidence}"
    );

    let request = pb::RegisterRequest {
        correspondences: golden.flat(),
        ..Default::default()
    };
    let body = common::post_protobuf(&format!("{url}/register"), &request).await;
    let protobuf = pb::RegisterResponse::decode(body.as_slice()).unwrap();
    let mut grpc = common::grpc_client(&server).await;
    let over_grpc = grpc.register(request.clone()).await.unwrap().into_inner();
    for answer in [&protobuf, &over_grpc] {
        assert!(answer.valid);
        assert_eq!(answer.confidence, confidence);
        assert!(answer.reason.is_empty() && answer.explanation.is_empty());
        assert_eq!(answer.search_pass, "first");
    }

    // A request may ask for its own operating point; above the answer's confidence it is not
    // valid, and says why. Without the second pass the answer is the first search's; with it
    // the wide search's answer stands only where the verifier rates it higher.
    if confidence < 1.0 {
        let strict = json!({"correspondences": golden.correspondences, "min_confidence": 1.0});
        let mut first_only = strict.clone();
        first_only["second_pass"] = json!(false);
        let first_only = register(&url, first_only).await;
        assert_eq!(first_only["valid"], json!(false));
        assert_eq!(first_only["confidence"].as_f64().unwrap(), confidence);
        assert_eq!(first_only["search_pass"], json!("first"));
        assert!(first_only["explanation"].is_string());
        let both = register(&url, strict).await;
        assert_eq!(both["valid"], json!(false));
        match both["search_pass"].as_str().unwrap() {
            "first" => assert_eq!(both["confidence"].as_f64().unwrap(), confidence),
            "second" => assert!(both["confidence"].as_f64().unwrap() > confidence),
            other => panic!("search_pass {other}"),
        }
        let strict = grpc
            .register(pb::RegisterRequest {
                min_confidence: Some(1.0),
                second_pass: Some(false),
                ..request
            })
            .await
            .unwrap()
            .into_inner();
        assert!(!strict.valid && !strict.reason.is_empty());
        assert_eq!(
            (strict.confidence, strict.search_pass.as_str()),
            (confidence, "first")
        );
    }

    let metrics = common::metrics(&url).await;
    assert!(
        metrics.contains(r#"detarnet_verdicts_total{reason="none",valid="true"}"#),
        "{metrics}"
    );
    assert!(metrics.contains("detarnet_confidence_bucket"), "{metrics}");
    assert!(
        metrics.contains(r#"detarnet_search_passes_total{pass="first"}"#),
        "{metrics}"
    );
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn the_second_pass_is_a_request_option_of_every_route_and_checked() {
    let server = common::start(&[]).await;
    let url = common::base_url(&server);
    let golden = common::golden();
    let client = reqwest::Client::new();
    let refused = client
        .post(format!("{url}/register"))
        .json(&json!({"correspondences": golden.correspondences, "second_pass": "yes"}))
        .send()
        .await
        .unwrap();
    assert_eq!(refused.status(), StatusCode::BAD_REQUEST);
    // The scans route takes it too (as a form's text part: tests/clouds_api.rs).
    let cloud: Vec<[f32; 3]> = room_points(600);
    let target: Vec<[f32; 3]> = cloud
        .iter()
        .map(|&p| moved(p, 5.0, [0.1, 0.0, 0.0]))
        .collect();
    let answer: Value = client
        .post(format!("{url}/register/clouds"))
        .json(&json!({"source": cloud, "target": target, "second_pass": false}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(answer["search_pass"], json!("first"), "{answer:#}");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_scene_no_larger_than_the_threshold_is_invalid() {
    let server = common::start(&[]).await;
    let url = common::base_url(&server);
    let golden = common::golden();

    // A threshold of 10 m on a room: every correspondence fits every motion.
    let answer = register(
        &url,
        json!({"correspondences": golden.correspondences, "inlier_threshold": 10}),
    )
    .await;
    assert_invalid(
        &answer,
        "scene_smaller_than_threshold",
        "threshold of 10.000 m",
    );

    // The same pair shrunk to an object of a few centimetres, at the model's 0.1 m.
    let small: Vec<[f32; 6]> = golden
        .correspondences
        .iter()
        .map(|r| r.map(|v| v * 0.01))
        .collect();
    let answer = register(&url, json!({"correspondences": small})).await;
    assert_invalid(&answer, "scene_smaller_than_threshold", "inliers spread");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_planar_scene_is_invalid() {
    let server = common::start(&[]).await;
    let url = common::base_url(&server);
    // A floor: every point on one plane, moved exactly.
    let pair: Vec<[f32; 6]> = room_points(1024)
        .into_iter()
        .map(|p| {
            let x = [p[0], p[1], 0.0];
            row(x, moved(x, 20.0, [0.3, -0.2, 0.1]))
        })
        .collect();
    let answer = register(&url, json!({"correspondences": pair})).await;
    assert_invalid(&answer, "planar_inliers", "one plane");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn two_equally_supported_motions_are_ambiguous() {
    let server = common::start(&[]).await;
    let url = common::base_url(&server);
    // A third of the correspondences follow one motion, a third another 40 degrees away, the
    // rest are random: each motion explains the data as well as the other.
    let points = room_points(1536);
    let pair: Vec<[f32; 6]> = points
        .iter()
        .enumerate()
        .map(|(i, &x)| match i % 3 {
            0 => row(x, moved(x, 10.0, [0.2, 0.1, 0.0])),
            1 => row(x, moved(x, 50.0, [0.2, 0.1, 0.0])),
            _ => row(x, points[(i * 7 + 11) % points.len()]),
        })
        .collect();
    let answer = register(&url, json!({"correspondences": pair})).await;
    assert_invalid(&answer, "ambiguous", "40 degrees");
    // Stopped by the ambiguity gate, which the explanation says: no operating point makes the
    // answer valid.
    let gate = "(a gate: invalid at any min_confidence)";
    assert!(answer["explanation"].as_str().unwrap().ends_with(gate));
    let lenient = register(
        &url,
        json!({"correspondences": pair, "min_confidence": 0.0}),
    )
    .await;
    assert_invalid(&lenient, "ambiguous", gate);
    server.shutdown().await.unwrap();
}
