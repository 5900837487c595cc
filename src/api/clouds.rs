//! `POST /register/clouds` and gRPC `RegisterClouds`: JSON and protobuf clouds requests, and
//! the options every clouds request (the form's too) is checked through.

use std::sync::Arc;

use prost::Message;
use serde::Deserialize;

use super::options::{Threshold, options};
use super::{Count, DecodedClouds, could_exceed, malformed, pb, unset_if_empty};
use crate::core::clouds::CloudsRequest;
use crate::core::pair::MAX_ABS_COORDINATE;
use crate::core::scan::{Cloud, Matching, VOXEL_RANGE};
use crate::error::{Error, Result};
use crate::limits::Limits;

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
    /// Where each sensor was, in its cloud's frame (normals face it, and the verdict reads the
    /// space it saw through); default the origin.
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
    pub(super) fn with_clouds(
        self,
        source: Cloud,
        target: Cloud,
        limits: &Limits,
    ) -> Result<DecodedClouds> {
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

/// The points of a `/register/clouds` JSON body, counted.
#[derive(Deserialize)]
struct JsonPoints {
    source: Option<Count>,
    target: Option<Count>,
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
