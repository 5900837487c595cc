//! `POST /register` and gRPC `Register` / `RegisterBatch`: JSON and protobuf pair requests
//! into validated pairs.

use prost::Message;
use serde::Deserialize;

use super::options::{Threshold, options};
use super::{Count, Decoded, could_exceed, malformed, pb, unset_if_empty};
use crate::core::PairRequest;
use crate::error::{Error, Result};
use crate::limits::Limits;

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

/// The rows of a `/register` JSON body, counted (other fields are skipped unread).
#[derive(Deserialize)]
struct JsonRows {
    correspondences: Option<Count>,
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
