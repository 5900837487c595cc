//! SIGTERM on the real binary: in-flight work finishes, new work is refused, exit status 0.

mod common;

use std::process::Command;
use std::time::Duration;

use detarnet::api::pb;
use detarnet::api::pb::registration_client::RegistrationClient;

#[tokio::test]
async fn sigterm_drains_in_flight_requests_and_exits_zero() {
    let mut child = common::spawn(&[
        "--workers",
        "1",
        "--max-pairs",
        "12",
        "--max-in-flight",
        "12",
        "--request-timeout-ms",
        "60000",
    ]);
    let (http, grpc) = (child.http.clone(), child.grpc.clone());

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
        .args(["-TERM", &child.child.id().to_string()])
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
