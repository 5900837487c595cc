//! Shared by the integration tests: an in-process server on ephemeral ports with the shipped
//! model, its clients, the OpenAPI check of its answers, and the golden file.

#![allow(dead_code)] // each test binary uses its own subset

use std::path::PathBuf;

use clap::Parser;
use detarnet::api::pb::registration_client::RegistrationClient;
use detarnet::cli::{Cli, Command};
use detarnet::server::{self, Running};
use reqwest::StatusCode;
use serde::Deserialize;
use serde_json::{Value, json};
use tonic::transport::Channel;

pub fn repo_path(relative: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(relative)
}

/// A model directory holding copies of the shipped small model, its card edited by `edit`.
pub fn model_dir_with(test: &str, edit: impl Fn(&mut serde_json::Value)) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("detarnet-{test}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let name = "detarnet-indoor-small";
    let shipped = repo_path("model");
    std::fs::copy(
        shipped.join(format!("{name}.onnx")),
        dir.join(format!("{name}.onnx")),
    )
    .unwrap();
    let text = std::fs::read_to_string(shipped.join(format!("{name}.json"))).unwrap();
    let mut card: serde_json::Value = serde_json::from_str(&text).unwrap();
    // The golden pair stays where the repository keeps it (an absolute path wins the join).
    let golden = shipped.join(card["golden"].as_str().unwrap());
    card["golden"] = golden.to_str().unwrap().into();
    edit(&mut card);
    std::fs::write(dir.join(format!("{name}.json")), card.to_string()).unwrap();
    dir
}

/// Starts a server on `127.0.0.1:0` for both transports with `extra` flags (the shipped
/// `model/` unless they name a `--model-dir`); it is ready once started.
pub async fn start(extra: &[&str]) -> Running {
    let model_dir = repo_path("model");
    let mut argv = vec![
        "detarnet",
        "serve",
        "--http",
        "127.0.0.1:0",
        "--grpc",
        "127.0.0.1:0",
    ];
    if !extra.contains(&"--model-dir") {
        argv.extend(["--model-dir", model_dir.to_str().unwrap()]);
    }
    argv.extend_from_slice(extra);
    let Command::Serve(args) = Cli::parse_from(argv).command else {
        unreachable!("serve parses as serve")
    };
    server::start(&args).await.expect("server starts")
}

/// A gRPC client of `running`, taking answers of any size.
pub async fn grpc_client(running: &Running) -> RegistrationClient<Channel> {
    RegistrationClient::connect(format!("http://{}", running.grpc_addr))
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20)
}

/// The schema the OpenAPI document gives for `path`/`method` answering `status` with JSON.
fn response_schema(doc: &Value, path: &str, method: &str, status: u16) -> Value {
    let mut response = &doc["paths"][path][method]["responses"][status.to_string()];
    if let Some(reference) = response["$ref"].as_str() {
        let name = reference.rsplit('/').next().unwrap();
        response = &doc["components"]["responses"][name];
    }
    let schema = &response["content"]["application/json"]["schema"];
    assert!(
        schema.is_object(),
        "{method} {path} {status} is not documented"
    );
    // Resolve `#/components/...` references against the whole document.
    let mut root = doc.clone();
    root.as_object_mut()
        .unwrap()
        .insert("$ref".into(), json!("#/$defs/answer"));
    root.as_object_mut()
        .unwrap()
        .insert("$defs".into(), json!({"answer": schema}));
    root
}

/// Asserts `body` is what the OpenAPI document promises for this path, method and status.
pub fn assert_conforms(doc: &Value, path: &str, method: &str, status: StatusCode, body: &Value) {
    let schema = response_schema(doc, path, method, status.as_u16());
    let validator = jsonschema::draft202012::new(&schema).expect("OpenAPI schema compiles");
    let errors: Vec<String> = validator.iter_errors(body).map(|e| e.to_string()).collect();
    assert!(
        errors.is_empty(),
        "{method} {path} {status}: {errors:?}\n{body}"
    );
}

/// Asserts that `response`, to the request `name`, is the refusal `status` with `error_type`
/// and an error body as OpenAPI documents it for `POST path`; returns the body.
pub async fn assert_refusal(
    response: reqwest::Response,
    (name, status, error_type): (&str, StatusCode, &str),
    doc: &Value,
    path: &str,
) -> Value {
    assert_eq!(response.status(), status, "{name}");
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["error_type"], json!(error_type), "{name}: {body}");
    assert_conforms(doc, path, "post", status, &body);
    body
}

/// The names of the models `/info` lists, in its order.
pub fn model_names(info: &serde_json::Value) -> Vec<String> {
    let models = info["models"].as_array().expect("/info lists models");
    models
        .iter()
        .map(|m| m["card"]["name"].as_str().unwrap().to_owned())
        .collect()
}

/// The protobuf media type, as the server takes and answers it.
pub const PROTOBUF: &str = "application/x-protobuf";

/// POSTs `message` as protobuf asking for protobuf back; the answer's bytes, after checking
/// that it is a 200 in protobuf.
pub async fn post_protobuf(url: &str, message: &impl prost::Message) -> Vec<u8> {
    let response = reqwest::Client::new()
        .post(url)
        .header("content-type", PROTOBUF)
        .header("accept", PROTOBUF)
        .body(message.encode_to_vec())
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    assert_eq!(response.headers()["content-type"], PROTOBUF);
    response.bytes().await.unwrap().to_vec()
}

/// GETs `url` and reads its body as JSON.
pub async fn get_json(url: impl reqwest::IntoUrl) -> Value {
    reqwest::get(url).await.unwrap().json().await.unwrap()
}

/// POSTs `body` as JSON to `url`; the answer must be a 200, read as JSON.
pub async fn post_json(url: impl reqwest::IntoUrl, body: &Value) -> Value {
    let response = reqwest::Client::new()
        .post(url)
        .json(body)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), reqwest::StatusCode::OK);
    response.json().await.unwrap()
}

/// The Prometheus text of the server at `url`.
pub async fn metrics(url: &str) -> String {
    reqwest::get(format!("{url}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap()
}

pub fn base_url(running: &Running) -> String {
    format!("http://{}", running.http_addr)
}

/// A rotation and translation as the golden file writes them.
#[derive(Debug, Deserialize)]
pub struct Transform {
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

/// `model/golden/<model>.json` (training/export.py): top level is the service's default
/// answer (consensus estimator), `network` the paper's estimator.
#[derive(Debug, Deserialize)]
pub struct Golden {
    pub model: String,
    pub n: usize,
    pub correspondences: Vec<[f32; 6]>,
    pub logits: Vec<f32>,
    #[serde(flatten)]
    pub consensus: Transform,
    pub inliers: Vec<u32>,
    /// Which hypothesis the default answer came from (`network` or `consensus`).
    pub source: String,
    pub network: Transform,
    /// For the transforms.
    pub tolerance: f64,
    /// For the logits: the fp32 model's `tolerance`, an int8 variant's much looser (its
    /// roundings flip with the last bit of the input; training/quantize.py).
    pub logit_tolerance: f64,
}

/// The default model's golden file.
pub fn golden() -> Golden {
    golden_of("detarnet-indoor-small")
}

/// `model/golden/<model>.json`, written by training/export.py.
pub fn golden_of(model: &str) -> Golden {
    let path = repo_path(&format!("model/golden/{model}.json"));
    let text = std::fs::read_to_string(&path).expect("golden file written by training/");
    serde_json::from_str(&text).expect("golden file format of ARCHITECTURE.md")
}

/// What a shipped model must answer on its card's golden pair. An fp32 export has its own
/// golden file. A quantised variant is held to its fp32 source's file, never to one taken
/// of itself on one CPU: the same inliers, R and t within the source's tolerance, and the
/// logits within the looser tolerance its card states.
pub fn golden_of_card(card: &serde_json::Value) -> Golden {
    let golden = |path: &serde_json::Value| {
        let relative = path.as_str().expect("card names its golden file");
        let path = repo_path("model").join(relative);
        let text = std::fs::read_to_string(&path).expect("golden file written by training/");
        serde_json::from_str::<Golden>(&text).expect("golden file format of ARCHITECTURE.md")
    };
    let mut found = golden(&card["golden"]);
    if let Some(tolerance) = card["quantization"]["logit_tolerance"].as_f64() {
        found.logit_tolerance = tolerance;
    }
    found
}

impl Golden {
    pub fn flat(&self) -> Vec<f32> {
        self.correspondences.iter().flatten().copied().collect()
    }

    /// Asserts a default (consensus) answer: transform and logits within the file's
    /// tolerance, and the same inliers.
    pub fn check(&self, rotation: &[f64], translation: &[f64], logits: &[f32], inliers: &[u32]) {
        self.check_transform(&self.consensus, rotation, translation);
        self.check_logits(logits);
        assert_eq!(inliers, self.inliers.as_slice());
    }

    /// Asserts an `estimator: "network"` answer.
    pub fn check_network(&self, rotation: &[f64], translation: &[f64], logits: &[f32]) {
        self.check_transform(&self.network, rotation, translation);
        self.check_logits(logits);
    }

    fn check_transform(&self, want: &Transform, rotation: &[f64], translation: &[f64]) {
        let tol = self.tolerance;
        let expected_r: Vec<f64> = want.rotation.iter().flatten().copied().collect();
        assert_eq!(rotation.len(), 9);
        for (got, want) in rotation.iter().zip(&expected_r) {
            assert!(
                (got - want).abs() <= tol,
                "rotation {rotation:?} vs {expected_r:?}"
            );
        }
        for (got, expected) in translation.iter().zip(&want.translation) {
            assert!(
                (got - expected).abs() <= tol,
                "translation {translation:?} vs {:?}",
                want.translation
            );
        }
    }

    fn check_logits(&self, logits: &[f32]) {
        assert_eq!(logits.len(), self.n);
        for (i, (got, want)) in logits.iter().zip(&self.logits).enumerate() {
            assert!(
                (got - want).abs() as f64 <= self.logit_tolerance,
                "logit {i}: {got} vs {want}"
            );
        }
    }
}

/// A synthetic pair: `n` points of a box and their images under a fixed rigid motion.
pub fn synthetic(n: usize) -> Vec<[f32; 6]> {
    (0..n)
        .map(|i| {
            let f = i as f32;
            let x = [
                (f * 0.37).sin() * 2.0,
                (f * 0.91).cos() * 1.5,
                (f * 0.13).sin(),
            ];
            // 90 degrees about z, then a shift.
            [x[0], x[1], x[2], -x[1] + 0.5, x[0] - 0.25, x[2] + 1.0]
        })
        .collect()
}

/// `detarnet serve` as a child process (the binary cargo built for the tests) on ephemeral
/// ports with `extra` flags, its JSON log read until it is ready; killed if still running
/// when dropped.
pub struct Spawned {
    pub child: std::process::Child,
    /// `host:port` of each transport.
    pub http: String,
    pub grpc: String,
}

pub fn spawn(extra: &[&str]) -> Spawned {
    use std::io::{BufRead, BufReader};
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_detarnet"))
        .args(["serve", "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0"])
        .args(["--log-format", "json"])
        .arg("--model-dir")
        .arg(repo_path("model"))
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("binary starts");
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let (mut http, mut grpc, mut ready) = (None, None, false);
    while !(ready && http.is_some()) {
        let line = lines.next().expect("server logs until ready").unwrap();
        let log: Value = serde_json::from_str(&line).expect("json logs");
        let fields = &log["fields"];
        if fields["message"] == "listening" {
            http = fields["http_addr"].as_str().map(str::to_owned);
            grpc = fields["grpc_addr"].as_str().map(str::to_owned);
        }
        ready |= fields["message"] == "ready";
    }
    // Keep reading logs so the child never blocks on a full pipe.
    std::thread::spawn(move || lines.for_each(drop));
    Spawned {
        child,
        http: http.unwrap(),
        grpc: grpc.unwrap(),
    }
}

impl Spawned {
    pub fn wait(&mut self) -> std::process::ExitStatus {
        self.child.wait().unwrap()
    }
}

impl Drop for Spawned {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
