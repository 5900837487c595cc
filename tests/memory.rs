//! The memory a request holds until its registration begins, on the real binary at the largest
//! bodies: the process's peak RSS growth (`/proc/PID/status` VmHWM, reset before each request
//! through `clear_refs`) within the bound `/info` states (`limits.request_memory`), and a body
//! refused for its counts holding little more than its bytes. Each admitted request names a
//! model the server lacks, so it is decoded whole and answered 404 before any registration:
//! what is measured is the request, not the network or the preprocessing.

mod common;

use detarnet::api::pb;
use detarnet::api::pb::registration_client::RegistrationClient;
use prost::Message;
use serde_json::Value;

const MIB: usize = 1 << 20;

fn status_kib(pid: u32, field: &str) -> usize {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status
        .lines()
        .find(|l| l.starts_with(field))
        .unwrap_or_else(|| panic!("no {field} in /proc/{pid}/status"));
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

/// The growth of the server's peak RSS, in bytes, while `work` runs.
async fn peak_growth<F: std::future::Future<Output = ()>>(pid: u32, work: F) -> usize {
    // 5: reset the peak to the current RSS (Linux >= 4.0).
    std::fs::write(format!("/proc/{pid}/clear_refs"), "5").expect("reset VmHWM");
    let before = status_kib(pid, "VmRSS:");
    work.await;
    1024 * status_kib(pid, "VmHWM:").saturating_sub(before)
}

async fn post(url: &str, content_type: &str, body: Vec<u8>) -> (reqwest::StatusCode, Value) {
    let response = reqwest::Client::new()
        .post(url)
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .unwrap();
    let status = response.status();
    (status, response.json().await.unwrap())
}

/// `rows` short JSON rows of `numbers` zeros, `[0,0,0],` each, the densest a body holds them.
fn short_rows(rows: usize, numbers: usize) -> String {
    let row = format!("[{}]", vec!["0"; numbers].join(","));
    vec![row; rows].join(",")
}

/// A binary PLY of `points` points with one-byte x, y, z: 3 bytes a point, the fewest of any
/// format that spells its points out.
fn uchar_ply(points: usize, seed: u8) -> Vec<u8> {
    let mut file = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {points}\n\
         property uchar x\nproperty uchar y\nproperty uchar z\nend_header\n"
    )
    .into_bytes();
    file.extend((0..3 * points).map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed)));
    file
}

/// LZF that inflates to `len` zero bytes, 88 to 3 at best: one literal zero, then
/// back-references at distance 1 of 264 bytes each, the last one shorter.
fn lzf_zeros(len: usize) -> Vec<u8> {
    let mut lzf = vec![0u8, 0];
    let mut left = len - 1;
    while left > 0 {
        let run = left.min(264);
        match run {
            1 | 2 => lzf.extend(
                [run as u8 - 1]
                    .into_iter()
                    .chain(std::iter::repeat_n(0, run)),
            ),
            3..=8 => lzf.extend([((run - 2) as u8) << 5, 0]),
            _ => lzf.extend([0xE0, (run - 9) as u8, 0]),
        }
        left -= run;
    }
    lzf
}

/// A `binary_compressed` PCD of `points` float32 points at the origin, packed by `lzf_zeros`.
fn compressed_pcd(points: usize) -> Vec<u8> {
    let bytes = 12 * points;
    let lzf = lzf_zeros(bytes);
    let mut file = format!(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n\
         WIDTH {points}\nHEIGHT 1\nPOINTS {points}\nDATA binary_compressed\n"
    )
    .into_bytes();
    file.extend((lzf.len() as u32).to_le_bytes());
    file.extend((bytes as u32).to_le_bytes());
    file.extend(lzf);
    file
}

fn form(parts: &[(&str, Option<&str>, &[u8])]) -> (String, Vec<u8>) {
    let boundary = "memory-test-boundary";
    let mut body = Vec::new();
    for (name, file_name, data) in parts {
        let file = file_name.map_or(String::new(), |f| format!("; filename=\"{f}\""));
        body.extend(
            format!(
                "--{boundary}\r\ncontent-disposition: form-data; name=\"{name}\"{file}\r\n\r\n"
            )
            .bytes(),
        );
        body.extend_from_slice(data);
        body.extend(b"\r\n");
    }
    body.extend(format!("--{boundary}--\r\n").bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// Asserts `grown` is within `bound`, and says both.
fn assert_within(what: &str, grown: usize, bound: usize, body: usize) {
    eprintln!(
        "{what}: body {:.1} MiB, peak RSS grew {:.1} MiB ({:.2}x the body), bound {:.1} MiB",
        body as f64 / MIB as f64,
        grown as f64 / MIB as f64,
        grown as f64 / body as f64,
        bound as f64 / MIB as f64
    );
    assert!(grown <= bound, "{what}: grew {grown} bytes, above {bound}");
}

/// A body refused for holding more rows or points than the limits is refused before they are
/// kept: it holds what it sent (read into a vector that doubles as it fills) and no more.
#[tokio::test]
async fn a_body_of_too_many_rows_holds_no_more_than_its_bytes() {
    let server = common::spawn(&[]);
    let pid = server.child.id();
    let url = format!("http://{}", server.http);
    let info: Value = common::get_json(format!("{url}/info")).await;
    let limits = &info["limits"];
    let max_body = limits["max_body_bytes"].as_u64().unwrap() as usize;
    let max_cloud_body = limits["max_cloud_body_bytes"].as_u64().unwrap() as usize;
    let cases = [
        (
            "/register",
            format!(
                r#"{{"correspondences": [{}]}}"#,
                short_rows(max_body / 14 - 3, 6)
            ),
        ),
        (
            "/register/clouds",
            format!(
                r#"{{"source": [{}], "target": [[0,0,0]]}}"#,
                short_rows(max_cloud_body / 8 - 8, 3)
            ),
        ),
    ];
    for (route, body) in cases {
        let bytes = body.len();
        let mut answer = None;
        let grown = peak_growth(pid, async {
            answer = Some(post(&format!("{url}{route}"), "application/json", body.into()).await);
        })
        .await;
        let (status, answer) = answer.unwrap();
        assert_eq!(
            status,
            reqwest::StatusCode::UNPROCESSABLE_ENTITY,
            "{answer}"
        );
        assert_eq!(answer["error_type"], "too_large", "{answer}");
        assert_within(&format!("{route}, too many rows"), grown, 3 * bytes, bytes);
    }
}

/// A request as the test sends it.
enum Call {
    Http {
        route: &'static str,
        content_type: String,
        body: Vec<u8>,
    },
    GrpcClouds(pb::RegisterCloudsRequest),
    GrpcPair(pb::RegisterRequest),
}

impl Call {
    fn bytes(&self) -> usize {
        match self {
            Call::Http { body, .. } => body.len(),
            Call::GrpcClouds(m) => m.encoded_len(),
            Call::GrpcPair(m) => m.encoded_len(),
        }
    }

    /// Sends it to `server` and asserts the refusal of its unknown model (404 `unknown_model`,
    /// gRPC NOT_FOUND), which comes once it has been decoded whole.
    async fn send(self, server: &common::Spawned) {
        let grpc = || async {
            RegistrationClient::connect(format!("http://{}", server.grpc))
                .await
                .unwrap()
                .max_encoding_message_size(usize::MAX)
        };
        let refusal = match self {
            Call::Http {
                route,
                content_type,
                body,
            } => {
                let url = format!("http://{}{route}", server.http);
                let (status, answer) = post(&url, &content_type, body).await;
                assert_eq!(status, reqwest::StatusCode::NOT_FOUND, "{answer}");
                assert_eq!(answer["error_type"], "unknown_model", "{answer}");
                return;
            }
            Call::GrpcClouds(m) => grpc().await.register_clouds(m).await.err(),
            Call::GrpcPair(m) => grpc().await.register(m).await.err(),
        };
        let status = refusal.expect("an unknown model is refused");
        assert_eq!(status.code(), tonic::Code::NotFound, "{status:?}");
    }
}

/// Every route and format at its largest body and its densest rows or points, decoded whole:
/// within `limits.request_memory` of `/info`. Each on a server of its own, so that no request
/// finds memory an earlier one left to the allocator.
#[tokio::test]
async fn a_request_at_the_largest_bodies_holds_within_the_stated_bound() {
    // Limits that admit the densest body of each route at its largest size, so the decoding is
    // measured at its worst; a model the server lacks then refuses each one (404) unregistered.
    let flags = [
        "--max-correspondences",
        "1300000",
        "--max-cloud-points",
        "6000000",
        "--request-timeout-ms",
        "120000",
        "--body-timeout-ms",
        "120000",
    ];
    let server = common::spawn(&flags);
    let info: Value = common::get_json(format!("http://{}/info", server.http)).await;
    drop(server);
    let limits = &info["limits"];
    let bound = &limits["request_memory"];
    let per_byte = |key: &str| bound[key].as_u64().unwrap() as usize;
    let (register, clouds) = (
        per_byte("register_per_body_byte"),
        per_byte("clouds_per_body_byte"),
    );
    let per_compressed_point = per_byte("compressed_pcd_per_point_bytes");
    let max_body = limits["max_body_bytes"].as_u64().unwrap() as usize;
    let max_cloud_body = limits["max_cloud_body_bytes"].as_u64().unwrap() as usize;

    let http = |route, content_type: &str, body: String| Call::Http {
        route,
        content_type: content_type.to_owned(),
        body: body.into_bytes(),
    };
    let pairs = format!(
        r#"{{"model": "none", "correspondences": [{}]}}"#,
        short_rows(max_body / 14 - 3, 6)
    );
    let points = (max_cloud_body / 8 - 8) / 2;
    let clouds_json = format!(
        r#"{{"model": "none", "source": [{}], "target": [{}]}}"#,
        short_rows(points, 3),
        short_rows(points, 3)
    );
    let floats = (max_cloud_body - 64) / 4 / 6 * 3;
    let cloud_pb = pb::RegisterCloudsRequest {
        model: "none".into(),
        source: (0..floats).map(|i| (i % 1000) as f32).collect(),
        target: (0..floats).map(|i| (i % 997) as f32).collect(),
        ..Default::default()
    };
    let ply_points = (max_cloud_body - 4096) / 6;
    let (ply_type, ply_form) = form(&[
        ("model", None, b"none"),
        ("source", Some("s.ply"), &uchar_ply(ply_points, 1)),
        ("target", Some("t.ply"), &uchar_ply(ply_points, 2)),
    ]);
    let pcd_points = 1_000_000;
    let pcd = compressed_pcd(pcd_points);
    let (pcd_type, pcd_form) = form(&[
        ("model", None, b"none"),
        ("source", Some("s.pcd"), &pcd),
        ("target", Some("t.pcd"), &pcd),
    ]);
    let pair_pb = pb::RegisterRequest {
        model: "none".into(),
        correspondences: (0..(max_body - 64) / 24 * 6)
            .map(|i| (i % 1000) as f32)
            .collect(),
        ..Default::default()
    };
    let form_call = |content_type: String, body| Call::Http {
        route: "/register/clouds",
        content_type,
        body,
    };
    let cases = [
        (
            "/register JSON",
            http("/register", "application/json", pairs),
            register,
            0,
        ),
        (
            "/register/clouds JSON",
            http("/register/clouds", "application/json", clouds_json),
            clouds,
            0,
        ),
        (
            "/register/clouds protobuf",
            Call::Http {
                route: "/register/clouds",
                content_type: common::PROTOBUF.to_owned(),
                body: cloud_pb.encode_to_vec(),
            },
            clouds,
            0,
        ),
        (
            "/register/clouds form, uchar PLY",
            form_call(ply_type, ply_form),
            clouds,
            0,
        ),
        (
            "/register/clouds form, binary_compressed PCD",
            form_call(pcd_type, pcd_form),
            clouds,
            2 * pcd_points * per_compressed_point,
        ),
        ("gRPC RegisterClouds", Call::GrpcClouds(cloud_pb), clouds, 0),
        ("gRPC Register", Call::GrpcPair(pair_pb), register, 0),
    ];
    for (what, call, per_body_byte, besides) in cases {
        let server = common::spawn(&flags);
        let bytes = call.bytes();
        let grown = peak_growth(server.child.id(), call.send(&server)).await;
        assert_within(what, grown, per_body_byte * bytes + besides, bytes);
    }
}
