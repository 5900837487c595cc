//! Wire formats shared by both transports: the protobuf messages from `proto/`, the JSON bodies
//! of `POST /register` and `POST /register/clouds` (and the latter's multipart form), and the
//! one mapping of each to and from the core's types. HTTP takes protobuf bodies too, so neither
//! adapter owns a format.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use prost::Message;
use serde::de::{self, IntoDeserializer, Visitor};
use serde::{Deserialize, Serialize};

use crate::core::clouds::{CloudsRequest, CloudsResult};
use crate::core::model::ModelCard;
use crate::core::pair::MAX_ABS_COORDINATE;
use crate::core::scan::formats::{self, Format, FormatError};
use crate::core::scan::{Cloud, Matching, VOXEL_RANGE};
use crate::core::solver::{
    Estimator, INLIER_THRESHOLD_BOUNDS, INLIER_THRESHOLD_RANGE, Solution, SolveOptions,
};
use crate::core::{PairRequest, PairResult};
use crate::error::{Error, Result};
use crate::service::{Limits, Registered, RequestMemory};

/// Generated from `proto/detarnet.proto`.
pub mod pb {
    tonic::include_proto!("detarnet.v1");

    /// Encoded descriptors of `proto/`, served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("detarnet_descriptor");
}

/// The bound of `service::RequestMemory`, counted from the code of each format. A body of B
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

/// `POST /register` JSON body (docs/design.md#contracts, `src/openapi.json`).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JsonRegisterRequest {
    /// Checked as spelled, then rounded to f32 as the protobuf carries them
    /// (`Correspondences::from_f64`).
    pub correspondences: Vec<[f64; 6]>,
    pub model: Option<String>,
    pub inlier_threshold: Option<Threshold>,
    #[serde(default)]
    pub refine: bool,
    /// `consensus` (default) or `network`.
    pub estimator: Option<String>,
    /// The confidence at which the answer is valid, 0..1; default the model card's.
    pub min_confidence: Option<f64>,
    /// Search again, wider, where the first answer is not valid; default true.
    pub second_pass: Option<bool>,
    #[serde(default)]
    pub return_logits: bool,
}

/// An inlier threshold as the client sent it: a JSON number (read as the f64 it spells,
/// serde_json's `float_roundtrip`) or a protobuf float. Each is range-checked in its own type
/// (`metres`): a JSON number just beyond a bound would round onto it as f32, and the float
/// nearest a bound (0.0001) is not the bound.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(from = "f64")]
pub enum Threshold {
    Json(f64),
    Float(f32),
}

impl From<f64> for Threshold {
    fn from(spelled: f64) -> Self {
        Threshold::Json(spelled)
    }
}

impl Threshold {
    /// The threshold in metres as the solver takes it, if within range.
    fn metres(self) -> Result<f32> {
        let bounds = INLIER_THRESHOLD_BOUNDS;
        match self {
            Threshold::Json(t) if bounds.contains(&t) => return Ok(t as f32),
            Threshold::Float(t) if INLIER_THRESHOLD_RANGE.contains(&t) => return Ok(t),
            _ => {}
        }
        let got = match self {
            Threshold::Json(t) => t.to_string(),
            Threshold::Float(t) => t.to_string(),
        };
        Err(Error::InvalidInput(format!(
            "inlier_threshold must be between {} and {} metres, got {got}",
            bounds.start(),
            bounds.end()
        )))
    }
}

/// The solver's options, range-checked; `estimator: None` is the default one (protobuf's
/// empty string is `None`, a JSON `""` is not an estimator).
fn options(
    inlier_threshold: Option<Threshold>,
    refine: bool,
    estimator: Option<&str>,
    min_confidence: Option<f64>,
    second_pass: Option<bool>,
) -> Result<SolveOptions> {
    let inlier_threshold = inlier_threshold.map(Threshold::metres).transpose()?;
    if let Some(c) = min_confidence
        && !(0.0..=1.0).contains(&c)
    {
        return Err(Error::InvalidInput(format!(
            "min_confidence must be between 0 and 1, got {c}"
        )));
    }
    let estimator = match estimator {
        None => Estimator::default(),
        Some(name) => Estimator::parse(name).ok_or_else(|| {
            Error::InvalidInput(format!(
                "estimator must be \"consensus\" or \"network\", got {name:?}"
            ))
        })?,
    };
    Ok(SolveOptions {
        inlier_threshold,
        refine,
        estimator,
        min_confidence,
        second_pass: second_pass.unwrap_or(true),
        ..SolveOptions::default()
    })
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

/// The rows of a `/register` JSON body, counted (other fields are skipped unread).
#[derive(Deserialize)]
struct JsonRows {
    correspondences: Option<Count>,
}

/// The points of a `/register/clouds` JSON body, counted.
#[derive(Deserialize)]
struct JsonPoints {
    source: Option<Count>,
    target: Option<Count>,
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

/// Parses and validates a JSON body. JSON has no NaN; numbers are range-checked as they are
/// spelled (`1e39` is beyond the coordinates' range, not an infinite f32), numbers beyond f64
/// fail to parse. Too many rows are refused before they are kept (`could_exceed`).
pub fn decode_json(body: &[u8], limits: &Limits) -> Result<Decoded> {
    if could_exceed(body, limits.max_correspondences) {
        let counted: JsonRows = serde_json::from_slice(body).map_err(malformed)?;
        limits.check_pair_rows(counted.correspondences.map_or(0, |c| c.0))?;
    }
    let request: JsonRegisterRequest = serde_json::from_slice(body).map_err(malformed)?;
    let pair = PairRequest {
        pair: limits.check_pair_f64(request.correspondences.as_flattened())?,
        options: options(
            request.inlier_threshold,
            request.refine,
            request.estimator.as_deref(),
            request.min_confidence,
            request.second_pass,
        )?,
    };
    Ok(Decoded {
        model: request.model,
        pairs: vec![pair],
        return_logits: request.return_logits,
    })
}

fn pair_from_pb(request: pb::RegisterRequest, limits: &Limits) -> Result<PairRequest> {
    Ok(PairRequest {
        pair: limits.check_pair(request.correspondences)?,
        options: options(
            request.inlier_threshold.map(Threshold::Float),
            request.refine,
            unset_if_empty(&request.estimator),
            request.min_confidence,
            request.second_pass,
        )?,
    })
}

/// A protobuf string field, `None` when empty (proto3's unset).
fn unset_if_empty(text: &str) -> Option<&str> {
    Some(text).filter(|t| !t.is_empty())
}

/// Parses and validates a protobuf `RegisterRequest` body (HTTP with a protobuf content type).
pub fn decode_protobuf(body: &[u8], limits: &Limits) -> Result<Decoded> {
    let request = pb::RegisterRequest::decode(body).map_err(|e| Error::Malformed(e.to_string()))?;
    decode_pb(request, limits)
}

pub fn decode_pb(request: pb::RegisterRequest, limits: &Limits) -> Result<Decoded> {
    let (model, return_logits) = (request.model.clone(), request.return_logits);
    Ok(Decoded {
        model: Some(model),
        pairs: vec![pair_from_pb(request, limits)?],
        return_logits,
    })
}

/// All pairs of a batch must share one model and the logits choice: they run as one request.
pub fn decode_pb_batch(request: pb::RegisterBatchRequest, limits: &Limits) -> Result<Decoded> {
    let first = request
        .pairs
        .first()
        .ok_or_else(|| Error::InvalidInput("pairs are empty".into()))?;
    let (model, return_logits) = (first.model.clone(), first.return_logits);
    let pairs = request
        .pairs
        .into_iter()
        .enumerate()
        .map(|(i, pair)| {
            if pair.model != model || pair.return_logits != return_logits {
                return Err(Error::InvalidInput(format!(
                    "pairs[{i}]: all pairs of a batch must name the same model and return_logits"
                )));
            }
            pair_from_pb(pair, limits).map_err(|e| match e {
                Error::InvalidInput(m) => Error::InvalidInput(format!("pairs[{i}]: {m}")),
                other => other,
            })
        })
        .collect::<Result<_>>()?;
    Ok(Decoded {
        model: Some(model),
        pairs,
        return_logits,
    })
}

/// The fields of `POST /register/clouds` (`src/openapi.json`): the JSON body, and the multipart
/// form's text parts, which are the options only (its clouds are file parts).
///
/// One struct refusing unknown fields, rather than the clouds in a struct that flattens the
/// options in: serde's `flatten` buffers every field it does not know, value and all, before
/// the refusal, where this refuses an unknown name before reading its value.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CloudsOptions {
    /// The clouds of a JSON body; None in a form and from protobuf, which carry them apart.
    pub source: Option<Vec<[f64; 3]>>,
    pub target: Option<Vec<[f64; 3]>>,
    /// Metres, within `scan::VOXEL_RANGE`; default the model card's `voxel_size_m`, else
    /// `scan::DEFAULT_VOXEL` (`core::clouds::register_clouds`).
    pub voxel_size: Option<f64>,
    /// Where each sensor was, in its cloud's frame (normals face it); default the origin.
    pub source_viewpoint: Option<[f64; 3]>,
    pub target_viewpoint: Option<[f64; 3]>,
    /// `both` (default) or `sampled`.
    pub matching: Option<String>,
    /// Point-to-plane ICP on the scans after the consensus; default true.
    pub refine_on_scans: Option<bool>,
    #[serde(default)]
    pub return_correspondences: bool,
    pub model: Option<String>,
    pub inlier_threshold: Option<Threshold>,
    #[serde(default)]
    pub refine: bool,
    /// `consensus` (default) or `network`.
    pub estimator: Option<String>,
    /// As in `POST /register`.
    pub min_confidence: Option<f64>,
    pub second_pass: Option<bool>,
}

/// A decoded clouds request, whichever format it came in. Shared with the inference thread,
/// which reads it, while the handler keeps it for the answer (`clouds_json`).
#[derive(Debug)]
pub struct DecodedClouds {
    pub model: Option<String>,
    pub request: Arc<CloudsRequest>,
}

/// Most parts in a `multipart/form-data` body. The form has two files and twelve options, so a
/// form of more is no request of this API, and refusing it before its parts are read bounds
/// the work any form costs.
pub const MAX_FORM_PARTS: usize = 32;

/// The refusal of a form of more than `limit` parts (`Limits::max_form_parts`).
pub fn too_many_form_parts(limit: usize) -> Error {
    Error::InvalidInput(format!(
        "the form has more than {limit} parts: send the two clouds and the options only"
    ))
}

/// One part of a `multipart/form-data` body, as the HTTP adapter read it.
#[derive(Debug)]
pub struct FormPart {
    pub name: Option<String>,
    pub file_name: Option<String>,
    /// As the form reader gave it, not copied out (`REQUEST_MEMORY`).
    pub data: prost::bytes::Bytes,
}

/// A viewpoint: the origin when absent, else finite and within the coordinates' range.
fn viewpoint(what: &str, given: Option<[f64; 3]>) -> Result<[f64; 3]> {
    let v = given.unwrap_or_default();
    let bound = f64::from(MAX_ABS_COORDINATE);
    if v.iter().any(|c| !c.is_finite() || c.abs() > bound) {
        return Err(Error::InvalidInput(format!(
            "{what}_viewpoint must be 3 finite coordinates within ±{bound} m, got {v:?}"
        )));
    }
    Ok(v)
}

impl CloudsOptions {
    /// Checks the options and joins them to the two validated clouds.
    fn with_clouds(self, source: Cloud, target: Cloud, limits: &Limits) -> Result<DecodedClouds> {
        if let Some(voxel) = self.voxel_size
            && !VOXEL_RANGE.contains(&voxel)
        {
            return Err(Error::InvalidInput(format!(
                "voxel_size must be between {} and {} metres, got {voxel}",
                VOXEL_RANGE.start(),
                VOXEL_RANGE.end()
            )));
        }
        let matching = match self.matching.as_deref() {
            None => Matching::default(),
            Some(name) => Matching::parse(name).ok_or_else(|| {
                Error::InvalidInput(format!(
                    "matching must be \"both\" or \"sampled\", got {name:?}"
                ))
            })?,
        };
        let request = CloudsRequest {
            source,
            target,
            source_viewpoint: viewpoint("source", self.source_viewpoint)?,
            target_viewpoint: viewpoint("target", self.target_viewpoint)?,
            voxel: self.voxel_size,
            matching,
            max_candidates: limits.max_candidates,
            refine_on_scans: self.refine_on_scans.unwrap_or(true),
            return_correspondences: self.return_correspondences,
            options: options(
                self.inlier_threshold,
                self.refine,
                self.estimator.as_deref(),
                self.min_confidence,
                self.second_pass,
            )?,
        };
        Ok(DecodedClouds {
            model: self.model,
            request: Arc::new(request),
        })
    }
}

/// Parses and validates a `POST /register/clouds` JSON body; a cloud of too many points is
/// refused before its points are kept (`could_exceed`).
pub fn decode_clouds_json(body: &[u8], limits: &Limits) -> Result<DecodedClouds> {
    if could_exceed(body, limits.max_cloud_points) {
        let counted: JsonPoints = serde_json::from_slice(body).map_err(malformed)?;
        for (what, count) in [("source", counted.source), ("target", counted.target)] {
            limits.check_cloud_size(what, count.map_or(0, |c| c.0))?;
        }
    }
    let mut request: CloudsOptions = serde_json::from_slice(body).map_err(malformed)?;
    let cloud = |what: &str, points: Option<Vec<[f64; 3]>>| {
        let points = points.ok_or_else(|| Error::Malformed(format!("missing field `{what}`")))?;
        limits.check_cloud(what, points)
    };
    let source = cloud("source", request.source.take())?;
    let target = cloud("target", request.target.take())?;
    request.with_clouds(source, target, limits)
}

/// Reads a `POST /register/clouds` multipart form: file parts `source` and `target` (PLY, PCD
/// or NPY, by the file name's extension, else by their first bytes), and a text part per
/// option, with the JSON body's names. A text part holds its option's value as JSON (`0.05`,
/// `true`, `[0, 0, 1.5]`), a string option's as bare text (`sampled`); a name that is no option
/// is refused, as the JSON body refuses an unknown field.
pub fn decode_clouds_form(parts: Vec<FormPart>, limits: &Limits) -> Result<DecodedClouds> {
    if parts.len() > limits.max_form_parts {
        return Err(too_many_form_parts(limits.max_form_parts));
    }
    let mut clouds: [Option<Cloud>; 2] = [None, None];
    let mut texts: BTreeMap<String, String> = BTreeMap::new();
    for part in parts {
        let name = part
            .name
            .ok_or_else(|| Error::InvalidInput("a form part has no name".into()))?;
        let given_twice = || Error::InvalidInput(format!("form part {name:?} is given twice"));
        if let Some(side) = ["source", "target"].iter().position(|s| *s == name) {
            if clouds[side].is_some() {
                return Err(given_twice());
            }
            let format = part.file_name.as_deref().and_then(Format::from_name);
            let points = formats::read_points(&part.data, format, limits.max_cloud_points)
                .map_err(|e| match e {
                    FormatError::TooManyPoints {
                        declared, limit, ..
                    } => Error::TooLarge {
                        what: format!("number of points in the {name} cloud"),
                        got: usize::try_from(declared).unwrap_or(usize::MAX),
                        limit,
                    },
                    e => Error::InvalidInput(format!("form part {name:?}: {e}")),
                })?;
            clouds[side] = Some(limits.check_cloud(&name, points)?);
            continue;
        }
        if texts.contains_key(&name) {
            return Err(given_twice());
        }
        let text = String::from_utf8(part.data.to_vec())
            .map_err(|_| Error::InvalidInput(format!("form part {name:?} is not UTF-8 text")))?;
        texts.insert(name, text);
    }
    let fields = texts
        .iter()
        .map(|(name, text)| (name.as_str(), Text { name, text }));
    let options = CloudsOptions::deserialize(de::value::MapDeserializer::new(fields))
        .map_err(|e: serde_json::Error| Error::Malformed(format!("form: {e}")))?;
    let [Some(source), Some(target)] = clouds else {
        let missing = if clouds[0].is_none() {
            "source"
        } else {
            "target"
        };
        return Err(Error::InvalidInput(format!(
            "the form has no {missing:?} part: send both clouds as files"
        )));
    };
    options.with_clouds(source, target, limits)
}

/// A form's text part as the value of its option: a string is the text as it is, anything
/// else the text read as JSON.
struct Text<'a> {
    name: &'a str,
    text: &'a str,
}

impl<'de> IntoDeserializer<'de, serde_json::Error> for Text<'de> {
    type Deserializer = Self;
    fn into_deserializer(self) -> Self {
        self
    }
}

impl<'de> de::Deserializer<'de> for Text<'de> {
    type Error = serde_json::Error;

    fn deserialize_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Self::Error> {
        let mut json = serde_json::Deserializer::from_str(self.text);
        de::Deserializer::deserialize_any(&mut json, visitor)
            .and_then(|value| json.end().map(|()| value))
            .map_err(|e| de::Error::custom(format_args!("part {:?}: {e}", self.name)))
    }

    fn deserialize_str<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Self::Error> {
        visitor.visit_borrowed_str(self.text)
    }

    fn deserialize_string<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Self::Error> {
        visitor.visit_borrowed_str(self.text)
    }

    /// A part that is there is a value: a form has no null.
    fn deserialize_option<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Self::Error> {
        visitor.visit_some(self)
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char bytes byte_buf unit
        unit_struct newtype_struct seq tuple tuple_struct map struct enum identifier ignored_any
    }
}

/// A protobuf cloud, flat `x, y, z` per point, as a validated cloud.
fn cloud_from_pb(what: &str, values: Vec<f32>, limits: &Limits) -> Result<Cloud> {
    if !values.len().is_multiple_of(3) {
        return Err(Error::InvalidInput(format!(
            "the {what} cloud has {} values, not x, y, z per point",
            values.len()
        )));
    }
    // Before the points are made: each takes twice the bytes of its three floats.
    limits.check_cloud_size(what, values.len() / 3)?;
    let points = values
        .chunks_exact(3)
        .map(|p| [p[0].into(), p[1].into(), p[2].into()])
        .collect();
    limits.check_cloud(what, points)
}

/// A protobuf viewpoint: empty is the origin, else exactly x, y, z.
fn viewpoint_from_pb(what: &str, values: Vec<f64>) -> Result<Option<[f64; 3]>> {
    if values.is_empty() {
        return Ok(None);
    }
    let given = values.len();
    let v: [f64; 3] = values.try_into().map_err(|_| {
        Error::InvalidInput(format!(
            "{what}_viewpoint has {given} values; send none (the origin) or x, y, z"
        ))
    })?;
    Ok(Some(v))
}

/// Validates a protobuf `RegisterCloudsRequest` (gRPC `RegisterClouds`).
pub fn decode_clouds_pb(
    request: pb::RegisterCloudsRequest,
    limits: &Limits,
) -> Result<DecodedClouds> {
    let source = cloud_from_pb("source", request.source, limits)?;
    let target = cloud_from_pb("target", request.target, limits)?;
    let options = CloudsOptions {
        source: None,
        target: None,
        voxel_size: request.voxel_size,
        source_viewpoint: viewpoint_from_pb("source", request.source_viewpoint)?,
        target_viewpoint: viewpoint_from_pb("target", request.target_viewpoint)?,
        matching: unset_if_empty(&request.matching).map(str::to_owned),
        refine_on_scans: request.refine_on_scans,
        return_correspondences: request.return_correspondences,
        model: unset_if_empty(&request.model).map(str::to_owned),
        inlier_threshold: request.inlier_threshold.map(Threshold::Float),
        refine: request.refine,
        estimator: unset_if_empty(&request.estimator).map(str::to_owned),
        min_confidence: request.min_confidence,
        second_pass: request.second_pass,
    };
    options.with_clouds(source, target, limits)
}

/// Parses and validates a protobuf `RegisterCloudsRequest` body (HTTP with a protobuf content
/// type).
pub fn decode_clouds_protobuf(body: &[u8], limits: &Limits) -> Result<DecodedClouds> {
    let request =
        pb::RegisterCloudsRequest::decode(body).map_err(|e| Error::Malformed(e.to_string()))?;
    decode_clouds_pb(request, limits)
}

/// Milliseconds per stage, as in the response and the `server-timing` header.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TimingMs {
    pub decode: f64,
    pub queue: f64,
    /// Scans to correspondences: clouds answers only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preprocessing: Option<f64>,
    pub inference: f64,
    pub solve: f64,
    pub total: f64,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl TimingMs {
    pub fn new(registered: &Registered, decode: Duration, total: Duration) -> Self {
        TimingMs {
            decode: ms(decode),
            queue: ms(registered.queue_time),
            preprocessing: None,
            inference: ms(registered.inference_time),
            solve: ms(registered.result.solve_time),
            total: ms(total),
        }
    }

    /// A clouds answer's: the result's own stages, and the caller's `decode`, `queue` (zero
    /// where nothing queues, offline) and `total`.
    pub fn clouds(
        result: &CloudsResult,
        decode: Duration,
        queue: Duration,
        total: Duration,
    ) -> Self {
        TimingMs {
            decode: ms(decode),
            queue: ms(queue),
            preprocessing: Some(ms(result.preprocessing_time)),
            inference: ms(result.inference_time),
            solve: ms(result.pair.solve_time),
            total: ms(total),
        }
    }

    /// The `server-timing` header's value.
    pub fn server_timing(&self) -> String {
        let stages = [
            ("decode", Some(self.decode)),
            ("queue", Some(self.queue)),
            ("preprocessing", self.preprocessing),
            ("inference", Some(self.inference)),
            ("solve", Some(self.solve)),
            ("total", Some(self.total)),
        ];
        let timed = stages
            .iter()
            .filter_map(|(name, ms)| ms.map(|ms| format!("{name};dur={ms:.3}")));
        timed.collect::<Vec<_>>().join(", ")
    }

    fn to_pb(self) -> pb::Timing {
        pb::Timing {
            decode: self.decode,
            queue: self.queue,
            preprocessing: self.preprocessing,
            inference: self.inference,
            solve: self.solve,
            total: self.total,
        }
    }
}

#[derive(Debug, Serialize)]
pub struct ModelRef {
    pub name: String,
    pub version: String,
}

impl ModelRef {
    fn of(card: &ModelCard) -> Self {
        ModelRef {
            name: card.name.clone(),
            version: card.version.clone(),
        }
    }
}

/// `POST /register` JSON answer (docs/design.md#contracts, `src/openapi.json`).
#[derive(Debug, Serialize)]
pub struct JsonRegisterResponse {
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
    pub transform: [[f64; 4]; 4],
    pub inlier_probability: Vec<f32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub logits: Option<Vec<f32>>,
    pub inliers: Vec<u32>,
    pub num_inliers: usize,
    pub inlier_ratio: f64,
    pub rmse: Option<f64>,
    pub valid: bool,
    /// The probability that the answer is within the model's stated tolerance of the true
    /// motion (`core::verdict`).
    pub confidence: f64,
    pub reason: Option<&'static str>,
    /// The reason in words; null when valid.
    pub explanation: Option<String>,
    /// `network` or `consensus`: the hypothesis the answer came from.
    pub source: &'static str,
    /// `first` or `second`: the search that gave the answer (`core::Pass`).
    pub search_pass: &'static str,
    pub model: ModelRef,
    pub timing_ms: TimingMs,
}

/// `[R t; 0 0 0 1]`, row-major.
fn transform(solution: &Solution) -> [[f64; 4]; 4] {
    let (r, t) = (&solution.rotation, &solution.translation);
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().take(3).enumerate() {
        *row = [r[(i, 0)], r[(i, 1)], r[(i, 2)], t[i]];
    }
    m[3][3] = 1.0;
    m
}

fn inlier_ratio(result: &PairResult) -> f64 {
    result.solution.inliers.len() as f64 / result.correspondences as f64
}

/// A pair's answer in JSON, from the core's result.
fn registration_json(
    result: PairResult,
    model: &ModelCard,
    timing: TimingMs,
    return_logits: bool,
) -> JsonRegisterResponse {
    let m = transform(&result.solution);
    let inlier_ratio = inlier_ratio(&result);
    let s = result.solution;
    JsonRegisterResponse {
        rotation: [0, 1, 2].map(|i| [m[i][0], m[i][1], m[i][2]]),
        translation: [m[0][3], m[1][3], m[2][3]],
        transform: m,
        inlier_probability: result.inlier_probability,
        logits: return_logits.then_some(result.logits),
        num_inliers: s.inliers.len(),
        inliers: s.inliers,
        inlier_ratio,
        rmse: s.rmse,
        valid: s.invalid.is_none(),
        confidence: result.confidence,
        reason: s.invalid.map(|r| r.as_str()),
        explanation: result.explanation,
        source: s.source.as_str(),
        search_pass: result.pass.as_str(),
        model: ModelRef::of(model),
        timing_ms: timing,
    }
}

pub fn to_json(
    registered: Registered,
    timing: TimingMs,
    return_logits: bool,
) -> JsonRegisterResponse {
    registration_json(registered.result, &registered.model, timing, return_logits)
}

/// A pair's answer in protobuf, from the core's result.
fn registration_pb(
    result: PairResult,
    model: &ModelCard,
    timing: TimingMs,
    return_logits: bool,
) -> pb::RegisterResponse {
    let m = transform(&result.solution);
    let inlier_ratio = inlier_ratio(&result);
    let s = result.solution;
    pb::RegisterResponse {
        rotation: m[..3].iter().flat_map(|row| row[..3].to_vec()).collect(),
        translation: m[..3].iter().map(|row| row[3]).collect(),
        transform: m.iter().flatten().copied().collect(),
        inlier_probability: result.inlier_probability,
        num_inliers: s.inliers.len() as u32,
        inliers: s.inliers,
        inlier_ratio,
        rmse: s.rmse,
        valid: s.invalid.is_none(),
        confidence: result.confidence,
        reason: s.invalid.map(|r| r.as_str().to_owned()).unwrap_or_default(),
        explanation: result.explanation.unwrap_or_default(),
        source: s.source.as_str().to_owned(),
        search_pass: result.pass.as_str().to_owned(),
        model: Some(pb::ModelRef {
            name: model.name.clone(),
            version: model.version.clone(),
        }),
        timing_ms: Some(timing.to_pb()),
        logits: if return_logits {
            result.logits
        } else {
            Vec::new()
        },
    }
}

pub fn to_pb(
    registered: Registered,
    timing: TimingMs,
    return_logits: bool,
) -> pb::RegisterResponse {
    registration_pb(registered.result, &registered.model, timing, return_logits)
}

/// What the preprocessing made of the two scans, in a clouds answer.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Scans {
    /// Points of each cloud as read (a file's non-finite points dropped).
    pub source_points: usize,
    pub target_points: usize,
    /// The voxel size the scans were preprocessed at: the request's, else the card's.
    pub voxel_size: f64,
    /// Voxels of each scan after the grid.
    pub source_voxels: usize,
    pub target_voxels: usize,
    /// Correspondences the scans gave, which `inliers` index.
    pub correspondences: usize,
    /// How many of them, from the front, were the network's sampled input.
    pub sampled: usize,
    pub matching: &'static str,
    /// ICP's iterations when it ran and its answer was kept; else null.
    pub refined_iterations: Option<usize>,
}

impl Scans {
    fn of(request: &CloudsRequest, result: &CloudsResult) -> Self {
        Scans {
            source_points: request.source.len(),
            target_points: request.target.len(),
            voxel_size: result.voxel_size,
            source_voxels: result.source_voxels,
            target_voxels: result.target_voxels,
            correspondences: result.pair.correspondences,
            sampled: result.sampled,
            matching: request.matching.as_str(),
            refined_iterations: result.refined_iterations,
        }
    }
}

/// `POST /register/clouds` JSON answer (`src/openapi.json`): the pair's answer over the
/// correspondences the scans gave, and its score on the scans.
#[derive(Debug, Serialize)]
pub struct JsonCloudsResponse {
    #[serde(flatten)]
    pub registration: JsonRegisterResponse,
    /// Source voxels with a target voxel within the inlier threshold under the answer, over
    /// all source voxels (Open3D's `fitness`).
    pub fitness: f64,
    /// RMS distance of those pairs, 0 when there are none (Open3D's `inlier_rmse`).
    pub inlier_rmse: f64,
    /// Open3D's information matrix of the aligned scans, `[rx, ry, rz, tx, ty, tz]`.
    pub information: [[f64; 6]; 6],
    pub scans: Scans,
    /// Rows `x, y, z, x', y', z'`, with `return_correspondences`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub correspondences: Option<Vec<[f32; 6]>>,
}

/// The JSON answer for two scans, from the request, the core's result and the model card: what
/// `POST /register/clouds` sends, and what the offline `detarnet register --json` prints.
pub fn clouds_json(
    request: &CloudsRequest,
    result: CloudsResult,
    model: &ModelCard,
    timing: TimingMs,
) -> JsonCloudsResponse {
    let scans = Scans::of(request, &result);
    let information = std::array::from_fn(|i| std::array::from_fn(|j| result.information[(i, j)]));
    let correspondences = result.correspondences.map(|rows| {
        rows.chunks_exact(6)
            .map(|r| std::array::from_fn(|k| r[k]))
            .collect()
    });
    JsonCloudsResponse {
        registration: registration_json(result.pair, model, timing, false),
        fitness: result.alignment.fitness,
        inlier_rmse: result.alignment.inlier_rmse,
        information,
        scans,
        correspondences,
    }
}

/// The protobuf answer for two scans (gRPC `RegisterClouds`, and HTTP asked for protobuf).
pub fn clouds_pb(
    request: &CloudsRequest,
    result: CloudsResult,
    model: &ModelCard,
    timing: TimingMs,
) -> pb::RegisterCloudsResponse {
    let scans = Scans::of(request, &result);
    // nalgebra is column-major; the wire is row-major.
    let information = result.information.transpose().iter().copied().collect();
    pb::RegisterCloudsResponse {
        registration: Some(registration_pb(result.pair, model, timing, false)),
        fitness: result.alignment.fitness,
        inlier_rmse: result.alignment.inlier_rmse,
        information,
        scans: Some(pb::Scans {
            source_points: scans.source_points as u32,
            target_points: scans.target_points as u32,
            source_voxels: scans.source_voxels as u32,
            target_voxels: scans.target_voxels as u32,
            correspondences: scans.correspondences as u32,
            sampled: scans.sampled as u32,
            matching: scans.matching.to_owned(),
            refined_iterations: scans.refined_iterations.map(|n| n as u32),
            voxel_size: scans.voxel_size,
        }),
        correspondences: result.correspondences.unwrap_or_default(),
    }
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

    #[test]
    fn a_threshold_is_checked_in_the_type_it_was_sent_in() {
        let (low, high) = (
            *INLIER_THRESHOLD_BOUNDS.start(),
            *INLIER_THRESHOLD_BOUNDS.end(),
        );
        // A JSON number just beyond a bound rounds onto it as f32, and is still refused.
        let above = 10.000000000000002;
        assert!(above > high && above as f32 == high as f32);
        assert!(Threshold::Json(above).metres().is_err());
        let below = low * (1.0 - 1e-12);
        assert!(below as f32 == low as f32);
        assert!(Threshold::Json(below).metres().is_err());
        assert_eq!(Threshold::Json(low).metres().unwrap(), low as f32);
        assert_eq!(Threshold::Json(high).metres().unwrap(), high as f32);
        // The float nearest 0.0001 lies below it, and a protobuf client that sent 0.0001 meant it.
        assert!(f64::from(low as f32) < low);
        assert_eq!(Threshold::Float(low as f32).metres().unwrap(), low as f32);
        assert!(Threshold::Float(f32::NAN).metres().is_err());
        let err = Threshold::Json(-1.0).metres().unwrap_err().to_string();
        assert!(
            err.contains("between 0.0001 and 10 metres, got -1"),
            "{err}"
        );
    }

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
