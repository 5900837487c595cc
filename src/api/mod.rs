//! Wire formats shared by both transports: the protobuf messages from `proto/`, the JSON bodies
//! of `POST /register` and `POST /register/clouds` (and the latter's multipart form), and the
//! one mapping of each to and from the core's types. HTTP takes protobuf bodies too, so neither
//! adapter owns a format.
//!
//! One file per wire concern: the pair requests (`pairs`), the clouds requests (`clouds`) and
//! the form that carries them as files (`form`, with its own serde `Deserializer`), the options
//! both kinds of request share (`options`), the answers' encoders (`encode`) and their
//! timings (`timing`). This file holds what they share: the generated messages, the decoded
//! requests, the bound of what decoding holds, and the counting that guards it.

mod clouds;
mod encode;
mod form;
mod options;
mod pairs;
mod timing;

use std::sync::Arc;

use serde::de::{self, Visitor};
use serde::{Deserialize, Serialize};

use crate::core::PairRequest;
use crate::core::clouds::CloudsRequest;
use crate::error::Error;
use crate::limits::RequestMemory;

pub use clouds::{CloudsOptions, decode_clouds_json, decode_clouds_pb, decode_clouds_protobuf};
pub use encode::{
    JsonCloudsResponse, JsonRegisterResponse, ModelRef, Scans, clouds_json, clouds_pb, to_json,
    to_pb,
};
pub use form::{FormPart, MAX_FORM_PARTS, decode_clouds_form, too_many_form_parts};
pub use options::Threshold;
pub use pairs::{JsonRegisterRequest, decode_json, decode_pb, decode_pb_batch, decode_protobuf};
pub use timing::TimingMs;

/// Generated from `proto/detarnet.proto`.
pub mod pb {
    tonic::include_proto!("detarnet.v1");

    /// Encoded descriptors of `proto/`, served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("detarnet_descriptor");
}

/// The bound of `limits::RequestMemory`, counted from the code of each format. A body of B
/// bytes is read into a vector that doubles as it fills, so it has touched at most 2B when
/// it is in; a vector that grows by pushes touches at most twice what it ends with. Then:
///
/// - `/register` JSON: rows of six f64, 48 bytes, from at least 14 bytes each
///   (`[0,0,0,0,0,0],`), pushed: 2 x 48/14 B; their f32 copy, 24 bytes a row: 24/14 B;
///   with the body's 2B, 10.6B. Protobuf (HTTP or gRPC): the body's 2B, its packed floats
///   pushed, 2B: 4B.
/// - `/register/clouds` form: the body's 2B, the form reader's buffer of it and each part's
///   bytes gathered from that buffer, as a vector fills (2B each), then each file's points,
///   24 bytes each and reserved for the count its bytes can hold, from at least 3 bytes a
///   point (a binary PLY or PCD of one-byte x, y, z; ASCII needs 6, NPY 12): 8B; 14B in all. JSON: the body's 2B, points of three f64
///   from at least 8 bytes (`[0,0,0],`), pushed: 6B; 8B. Protobuf: 2B, the floats pushed
///   (2B), the points (2B): 6B.
/// - a `binary_compressed` PCD keeps its x, y and z columns, at most 8 bytes each, then the
///   points: 48 bytes a declared point.
///
/// A body refused for its counts is refused before they are kept (`could_exceed`, the file
/// readers' header checks, `cloud_from_pb`), holding what it had read.
pub const REQUEST_MEMORY: RequestMemory = RequestMemory {
    register_per_body_byte: 11,
    clouds_per_body_byte: 14,
    compressed_pcd_per_point_bytes: 48,
};

/// A decoded registration request, whichever format it came in.
#[derive(Debug)]
pub struct Decoded {
    pub model: Option<String>,
    pub pairs: Vec<PairRequest>,
    pub return_logits: bool,
}

/// A decoded clouds request, whichever format it came in. Shared with the inference thread,
/// which reads it, while the handler keeps it for the answer (`clouds_json`).
#[derive(Debug)]
pub struct DecodedClouds {
    pub model: Option<String>,
    pub request: Arc<CloudsRequest>,
}

/// The number of elements of an array, counted without keeping them.
struct Count(usize);

impl<'de> Deserialize<'de> for Count {
    fn deserialize<D: de::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Counting;
        impl<'de> Visitor<'de> for Counting {
            type Value = Count;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an array")
            }
            fn visit_seq<A: de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> std::result::Result<Count, A::Error> {
                let mut n = 0;
                while seq.next_element::<de::IgnoredAny>()?.is_some() {
                    n += 1;
                }
                Ok(Count(n))
            }
        }
        d.deserialize_seq(Counting)
    }
}

/// Whether a JSON body could hold an array of more than `limit` rows: each row opens with a
/// `[`, as does the array around them, so a body with at most `limit + 1` of them has too few
/// (a scan of its bytes, which every body of an accepted size passes). A body that could is counted
/// first (`Count`, which keeps nothing), so that too many rows are refused before any of them
/// is kept: parsed whole, each row would hold 8 bytes a number, up to 4 times the bytes it
/// was sent in.
fn could_exceed(body: &[u8], limit: usize) -> bool {
    body.iter().filter(|&&b| b == b'[').count() > limit.saturating_add(1)
}

fn malformed(e: serde_json::Error) -> Error {
    Error::Malformed(e.to_string())
}

/// A protobuf string field, `None` when empty (proto3's unset).
fn unset_if_empty(text: &str) -> Option<&str> {
    Some(text).filter(|t| !t.is_empty())
}

/// The error body of every HTTP failure.
#[derive(Debug, Serialize, Deserialize)]
pub struct ErrorBody {
    pub error: String,
    pub error_type: String,
}

impl From<&Error> for ErrorBody {
    fn from(e: &Error) -> Self {
        ErrorBody {
            error: e.to_string(),
            error_type: e.error_type().to_owned(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::limits::Limits;

    fn limits(rows: usize, points: usize) -> Limits {
        use clap::Parser;
        let (rows, points) = (rows.to_string(), points.to_string());
        let argv = ["detarnet", "serve", "--max-correspondences", &rows];
        let argv = [&argv[..], &["--max-cloud-points", &points]].concat();
        let crate::cli::Command::Serve(args) = crate::cli::Cli::parse_from(argv).command else {
            unreachable!("serve parses as serve")
        };
        args.limits()
    }

    #[test]
    fn rows_beyond_the_limit_are_counted_and_refused_before_they_are_kept() {
        let limits = limits(4, 3);
        let rows = |n: usize, numbers: usize| {
            let row = format!("[{}]", vec!["0.5"; numbers].join(","));
            vec![row; n].join(",")
        };
        let pair = |body: String| decode_json(body.as_bytes(), &limits);
        assert!(pair(format!(r#"{{"correspondences": [{}]}}"#, rows(4, 6))).is_ok());
        let too_many = pair(format!(r#"{{"correspondences": [{}]}}"#, rows(5, 6)));
        assert!(
            matches!(
                too_many,
                Err(Error::TooLarge {
                    got: 5,
                    limit: 4,
                    ..
                })
            ),
            "{too_many:?}"
        );
        // Brackets inside a string are no rows: the body is counted, and decoded.
        let named = format!(
            r#"{{"model": "[[[[[[[[", "correspondences": [{}]}}"#,
            rows(4, 6)
        );
        assert_eq!(pair(named).unwrap().model.as_deref(), Some("[[[[[[[["));
        // A body that is no request is refused as the whole parse would refuse it.
        let err = pair("[[[[[[[[".into()).unwrap_err();
        assert!(matches!(err, Error::Malformed(_)), "{err:?}");

        let clouds = |source: usize, target: usize| {
            let body = format!(
                r#"{{"source": [{}], "target": [{}]}}"#,
                rows(source, 3),
                rows(target, 3)
            );
            decode_clouds_json(body.as_bytes(), &limits)
        };
        assert!(clouds(3, 3).is_ok());
        for (source, target, side) in [(4, 3, "source"), (3, 4, "target")] {
            let err = clouds(source, target).unwrap_err();
            let Error::TooLarge { what, got: 4, .. } = &err else {
                panic!("{err:?}")
            };
            assert!(what.contains(side), "{what}");
        }
        let pb = |n: usize| pb::RegisterCloudsRequest {
            source: vec![0.5; 3 * n],
            target: vec![0.5; 9],
            ..Default::default()
        };
        assert!(decode_clouds_pb(pb(3), &limits).is_ok());
        let err = decode_clouds_pb(pb(4), &limits).unwrap_err();
        assert!(matches!(err, Error::TooLarge { got: 4, .. }), "{err:?}");
    }
}
