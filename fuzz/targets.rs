//! The request decoders' contract, checked on arbitrary bytes: a body either decodes into pairs
//! (or two scans) within the service's limits, every coordinate finite and in range, or is
//! refused with an error that answers 4xx (gRPC: a client-side code). Never a panic, never a 5xx.
//! Scan files (PLY, PCD, NPY) are checked as the `source` part of a multipart clouds request.
//!
//! Shared by the libFuzzer targets (`fuzz/fuzz_targets/`, nightly `cargo fuzz`) and by the
//! stable test `tests/decoders.rs`, which replays the committed corpus and mutates it with a
//! fixed budget on every test run.

use detarnet::api::{self, Decoded, DecodedClouds, FormPart, pb};
use detarnet::cli::{Cli, Command};
use detarnet::core::pair::MAX_ABS_COORDINATE;
use detarnet::error::Result;
use detarnet::limits::Limits;
use prost::Message;

/// A decoder under test: its name (the corpus folder) and the check it runs on one input.
pub type Target = (&'static str, fn(&Limits, &[u8]));

pub const TARGETS: [Target; 10] = [
    ("json_request", json_request),
    ("protobuf_request", protobuf_request),
    ("protobuf_batch", protobuf_batch),
    ("clouds_json", clouds_json),
    ("clouds_protobuf", clouds_protobuf),
    ("cloud_file", cloud_file),
    ("ply_file", ply_file),
    ("pcd_file", pcd_file),
    ("npy_file", npy_file),
    ("multipart_form", multipart_form),
];

/// The limits a server started with no flags applies.
pub fn default_limits() -> Limits {
    use clap::Parser;
    let Command::Serve(args) = Cli::parse_from(["detarnet", "serve"]).command else {
        unreachable!("serve parses as serve")
    };
    args.limits()
}

/// `POST /register` with `Content-Type: application/json`.
pub fn json_request(limits: &Limits, data: &[u8]) {
    check(limits, api::decode_json(data, limits));
}

/// `POST /register` with a protobuf body, and gRPC `Register`.
pub fn protobuf_request(limits: &Limits, data: &[u8]) {
    check(limits, api::decode_protobuf(data, limits));
}

/// gRPC `RegisterBatch`: tonic's prost decoding, then the batch's validation.
pub fn protobuf_batch(limits: &Limits, data: &[u8]) {
    if let Ok(request) = pb::RegisterBatchRequest::decode(data) {
        check(limits, api::decode_pb_batch(request, limits));
    }
}

/// `POST /register/clouds` with a JSON body.
pub fn clouds_json(limits: &Limits, data: &[u8]) {
    check_clouds(limits, api::decode_clouds_json(data, limits));
}

/// `POST /register/clouds` with a protobuf body, and gRPC `RegisterClouds`.
pub fn clouds_protobuf(limits: &Limits, data: &[u8]) {
    check_clouds(limits, api::decode_clouds_protobuf(data, limits));
}

/// A scan file of any format, as the `source` part of a multipart form (the format sniffed
/// from its bytes), beside a valid one-point target.
pub fn cloud_file(limits: &Limits, data: &[u8]) {
    scan_file(limits, data, "scan");
}

/// A PLY file: read as one by its part's file name, whatever its first bytes.
pub fn ply_file(limits: &Limits, data: &[u8]) {
    scan_file(limits, data, "scan.ply");
}

/// A PCD file, as `ply_file`.
pub fn pcd_file(limits: &Limits, data: &[u8]) {
    scan_file(limits, data, "scan.pcd");
}

/// An NPY file, as `ply_file`.
pub fn npy_file(limits: &Limits, data: &[u8]) {
    scan_file(limits, data, "scan.npy");
}

/// The boundary of the `multipart_form` corpus's bodies (`fuzz/seeds.py`).
pub const FORM_CONTENT_TYPE: &str = "multipart/form-data; boundary=detarnet-fuzz";

/// A whole `POST /register/clouds` `multipart/form-data` body, split into parts as the HTTP
/// adapter splits it, then decoded as a form.
pub fn multipart_form(limits: &Limits, data: &[u8]) {
    let decoded = detarnet::http::decode_clouds_multipart(FORM_CONTENT_TYPE, data.to_vec(), limits);
    check_clouds(limits, decoded);
}

/// `data` as the `source` part, named `file_name`, of a form beside a valid one-point target.
fn scan_file(limits: &Limits, data: &[u8], file_name: &str) {
    let target = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 1\n";
    let parts = vec![
        FormPart {
            name: Some("source".into()),
            file_name: Some(file_name.into()),
            data: data.to_vec().into(),
        },
        FormPart {
            name: Some("target".into()),
            file_name: Some("target.ply".into()),
            data: target.to_vec().into(),
        },
    ];
    check_clouds(limits, api::decode_clouds_form(parts, limits));
}

fn check_clouds(limits: &Limits, decoded: Result<DecodedClouds>) {
    match decoded {
        Ok(decoded) => {
            let request = &decoded.request;
            for cloud in [&request.source, &request.target] {
                assert!(!cloud.is_empty() && cloud.len() <= limits.max_cloud_points);
                for v in cloud.points().iter().flatten() {
                    assert!(v.is_finite() && v.abs() <= f64::from(MAX_ABS_COORDINATE));
                }
            }
            assert!(
                request
                    .voxel
                    .is_none_or(|v| detarnet::core::scan::VOXEL_RANGE.contains(&v))
            );
        }
        Err(e) => refused(&e),
    }
}

fn check(limits: &Limits, decoded: Result<Decoded>) {
    match decoded {
        Ok(decoded) => {
            assert!(!decoded.pairs.is_empty() && decoded.pairs.len() <= limits.max_pairs);
            for request in &decoded.pairs {
                let pair = &request.pair;
                assert!(pair.len() <= limits.max_correspondences);
                for i in 0..pair.len() {
                    for v in pair.source(i).iter().chain(pair.target(i).iter()) {
                        assert!(v.is_finite() && v.abs() <= f64::from(MAX_ABS_COORDINATE));
                    }
                }
            }
        }
        Err(e) => refused(&e),
    }
}

/// An error a decoder may answer: the client's fault, on both transports.
fn refused(e: &detarnet::error::Error) {
    let status = e.http_status();
    assert!(status.is_client_error(), "{e} answered {status}");
    let code = e.grpc_code();
    assert!(
        matches!(
            code,
            tonic::Code::InvalidArgument | tonic::Code::OutOfRange | tonic::Code::NotFound
        ),
        "{e} answered gRPC {code:?}"
    );
}
