//! The answers on the wire: a pair's and two scans' answers, each as JSON and as protobuf,
//! from the core's results.

use serde::Serialize;

use super::{TimingMs, pb};
use crate::core::PairResult;
use crate::core::clouds::{CloudsRequest, CloudsResult};
use crate::core::model::ModelCard;
use crate::core::solver::Solution;
use crate::service::Registered;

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
