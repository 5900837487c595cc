//! SIGTERM on the real binary: in-flight work finishes, new work is refused, exit status 0.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::Duration;

use detarnet::api::pb;
use detarnet::api::pb::registration_client::RegistrationClient;
use serde_json::Value;

/// Kills the server if the test fails before it exits by itself.
struct KillOnDrop(Child);

impl KillOnDrop {
    fn wait(mut self) -> ExitStatus {
        self.0.wait().unwrap()
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

#[tokio::test]
async fn sigterm_drains_in_flight_requests_and_exits_zero() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_detarnet"))
        .args([
            "serve",
            "--http",
            "127.0.0.1:0",
            "--grpc",
            "127.0.0.1:0",
            "--log-format",
            "json",
        ])
        .arg("--model-dir")
        .arg(common::repo_path("model"))
        .args([
            "--workers",
            "1",
            "--max-pairs",
            "12",
            "--max-in-flight",
            "12",
            "--request-timeout-ms",
            "60000",
        ])
        .stdout(Stdio::piped())
        .spawn()
        .expect("binary starts");
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let child = KillOnDrop(child);
    let (mut http, mut grpc) = (None, None);
    let mut ready = false;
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
    let (http, grpc) = (http.unwrap(), grpc.unwrap());
    // Keep reading logs so the child never blocks on a full pipe.
    std::thread::spawn(move || lines.for_each(drop));

    // One worker and 12 pairs of N=2000 through the C = 128 model: about a second of work in
    // flight when the signal lands.
    let pair = pb::RegisterRequest {
        correspondences: common::synthetic(2000).into_iter().flatten().collect(),
        model: "detarnet-indoor".into(),
        ..Default::default()
    };
    let batch = pb::RegisterBatchRequest {
        pairs: vec![pair; 12],
    };
    let mut client = RegistrationClient::connect(format!("http://{grpc}"))
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20);
    let in_flight = tokio::spawn(async move { client.register_batch(batch).await });
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(
        !in_flight.is_finished(),
        "the batch must still be running at SIGTERM"
    );

    let killed = Command::new("kill")
        .args(["-TERM", &child.0.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());

    let results = in_flight
        .await
        .unwrap()
        .expect("in-flight batch completes")
        .into_inner()
        .results;
    assert_eq!(results.len(), 12);
    assert!(results.iter().all(|r| r.inlier_probability.len() == 2000));

    let status = tokio::task::spawn_blocking(move || child.wait())
        .await
        .unwrap();
    assert!(status.success(), "exit status {status}");
    let refused = reqwest::get(format!("http://{http}/health")).await;
    assert!(refused.is_err(), "nothing listens after shutdown");
}
