//! The registration itself, free of any transport or scheduling: centring, the ONNX network,
//! the weighted SVD. Everything here is synchronous and keeps no threads (the consensus borrows
//! scoped helpers for the length of a call, as many as its options allow), so the service layer
//! decides where it runs and on how many cores, and benches call it directly.

pub mod clouds;
mod dispatch;
pub mod error;
pub mod model;
pub mod pair;
pub mod scan;
pub mod solver;
pub mod verdict;

use std::time::{Duration, Instant};

use nalgebra::Vector3;

use clouds::free_space::Scene;
use error::Result;
use model::{Network, SelfCheck};
use pair::{Centre, Correspondences};
use solver::{Estimator, Search, Solution, SolveOptions};
use verdict::{Verdict, Verifier};

/// One pair to register, with its solver options.
#[derive(Debug, Clone)]
pub struct PairRequest {
    pub pair: Correspondences,
    pub options: SolveOptions,
}

/// The answer for one pair, before any wire format.
#[derive(Debug, Clone)]
pub struct PairResult {
    pub solution: Solution,
    /// How many correspondences the pair had.
    pub correspondences: usize,
    /// One per correspondence, or none when the network's output was not finite.
    pub logits: Vec<f32>,
    /// `sigmoid(logit)` per correspondence, or none with the logits.
    pub inlier_probability: Vec<f32>,
    /// The verifier's probability that the answer is right (`verdict`); 0 where there is none.
    pub confidence: f64,
    /// Why the answer is not valid, in words; `None` when valid.
    pub explanation: Option<String>,
    /// The search that gave the answer.
    pub pass: Pass,
    pub solve_time: Duration,
}

/// Which search gave the answer: the first, or the wide one (`Search::WIDE`) spent where the
/// first answer was not valid and taken where the verifier rates it higher.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pass {
    First,
    Second,
}

impl Pass {
    pub fn as_str(self) -> &'static str {
        match self {
            Pass::First => "first",
            Pass::Second => "second",
        }
    }
}

/// Runs pairs of one common `N` through `network` as one batch, then solves each.
/// Returns the per-pair results and the time the network took for the whole batch.
pub fn register_batch(
    network: &mut Network,
    requests: &[&PairRequest],
) -> Result<(Vec<PairResult>, Duration)> {
    let n = requests.first().map_or(0, |r| r.pair.len());
    // Labelling by residual without a threshold in the request uses the one the model was
    // trained with.
    let trained_threshold = network.card().inlier_threshold;
    // The solve runs on the cores the network has just released.
    let threads = network.threads().intra_op;
    let verifier = network.card().verifier.clone();
    let options = |request: &PairRequest| SolveOptions {
        inlier_threshold: request
            .options
            .labels_by_residual()
            .then(|| request.options.threshold(trained_threshold)),
        threads,
        ..request.options
    };
    let pairs: Vec<&Correspondences> = requests.iter().map(|r| &r.pair).collect();
    let (centres, output, inference_time) = infer(network, &pairs)?;

    let results = requests
        .iter()
        .zip(&centres)
        .enumerate()
        .map(|(b, (request, c))| {
            answer(
                request,
                c,
                &output.translation[3 * b..3 * b + 3],
                &output.logits[b * n..(b + 1) * n],
                &options(request),
                verifier.as_deref(),
                None,
            )
        })
        .collect();
    Ok((results, inference_time))
}

/// Runs pairs of one common `N` through `network` as one batch, each centred as its card says:
/// the centres, the raw outputs, and the time the network took.
fn infer(
    network: &mut Network,
    pairs: &[&Correspondences],
) -> Result<(Vec<Centre>, model::NetworkOutput, Duration)> {
    let n = pairs.first().map_or(0, |p| p.len());
    debug_assert!(pairs.iter().all(|p| p.len() == n));
    let centering = network.card().centering;
    let centres: Vec<Centre> = pairs.iter().map(|p| p.centre(centering)).collect();
    let mut input = Vec::with_capacity(pairs.len() * n * 6);
    for (pair, c) in pairs.iter().zip(&centres) {
        pair.write_centred(c, &mut input);
    }
    let started = Instant::now();
    let output = network.run(&input, pairs.len(), n)?;
    Ok((centres, output, started.elapsed()))
}

/// Solves one pair from the network's output for it and judges the answer with the card's
/// `verifier`, the free space of the two scans' `scene` in its evidence where the pair came from
/// scans. An output holding NaN or infinity (a fault of the graph on this input) answers
/// `network_non_finite` with no logits, so that no NaN reaches the wire.
fn answer(
    request: &PairRequest,
    centre: &Centre,
    translation: &[f32],
    logits: &[f32],
    options: &SolveOptions,
    verifier: Option<&Verifier>,
    scene: Option<&Scene>,
) -> PairResult {
    let started = Instant::now();
    let correspondences = request.pair.len();
    if !logits.iter().chain(translation).all(|v| v.is_finite()) {
        let solution = Solution::network_non_finite(options);
        return PairResult {
            explanation: solution.invalid.map(verdict::explain_unanswered),
            solution,
            correspondences,
            logits: Vec::new(),
            inlier_probability: Vec::new(),
            confidence: 0.0,
            pass: Pass::First,
            solve_time: started.elapsed(),
        };
    }
    let t = Vector3::new(
        translation[0].into(),
        translation[1].into(),
        translation[2].into(),
    );
    let solve = |options: &SolveOptions| {
        let mut solution = solver::solve(&request.pair, centre, &t, logits, options);
        if let (Some(scene), Some(evidence)) = (scene, solution.evidence.as_mut()) {
            let (r, t, margin) = (
                &solution.rotation,
                &solution.translation,
                evidence.threshold,
            );
            evidence.free_space = Some(scene.contradicted(r, t, margin));
        }
        let verdict = Verdict::of(&solution, verifier, options.min_confidence);
        (solution, verdict)
    };
    let (mut solution, mut verdict) = solve(options);
    let mut pass = Pass::First;
    // A pair whose first answer is not valid gets a wider search; the answer the verifier
    // rates higher stands, valid at the card's stricter point for the second search
    // (`bench/second_pass.py` measures what this buys, and costs).
    let second_point = verifier.and_then(|v| {
        let asked = options.min_confidence.unwrap_or(v.min_confidence);
        v.second_pass_min_confidence.map(|c| c.max(asked))
    });
    if let Some(second_point) = second_point
        && verdict.invalid.is_some()
        && options.second_pass
        && options.estimator == Estimator::Consensus
    {
        let (second, judged) = solve(&SolveOptions {
            search: Search::WIDE,
            min_confidence: Some(second_point),
            ..*options
        });
        if judged.confidence > verdict.confidence {
            (solution, verdict, pass) = (second, judged, Pass::Second);
        }
    }
    solution.invalid = verdict.invalid;
    PairResult {
        solution,
        correspondences,
        logits: logits.to_vec(),
        inlier_probability: logits.iter().map(|l| 1.0 / (1.0 + (-l).exp())).collect(),
        confidence: verdict.confidence,
        explanation: verdict.explanation,
        pass,
        solve_time: started.elapsed(),
    }
}

/// Runs `check`'s golden pair through `network` and the default estimator, as a request would
/// be; `None` when the answer agrees with the golden one within its tolerances (the same
/// inliers, R and t, and the logits), else how it disagrees.
pub fn disagreement(network: &mut Network, check: &SelfCheck) -> Result<Option<String>> {
    let request = PairRequest {
        pair: Correspondences::new(check.correspondences.clone())?,
        options: Default::default(),
    };
    let (results, _) = register_batch(network, &[&request])?;
    let answer = &results[0];
    let mut found = Vec::new();
    let logits = answer
        .logits
        .iter()
        .zip(&check.logits)
        .map(|(a, b)| f64::from((a - b).abs()))
        .fold(0.0, worst);
    if !within(logits, check.logit_tolerance) {
        found.push(format!(
            "logits differ by up to {logits:.3} (tolerance {})",
            check.logit_tolerance
        ));
    }
    let s = &answer.solution;
    let rotation = (0..9)
        .map(|k| (s.rotation[(k / 3, k % 3)] - check.rotation[k / 3][k % 3]).abs())
        .chain((0..3).map(|k| (s.translation[k] - check.translation[k]).abs()))
        .fold(0.0, worst);
    if !within(rotation, check.tolerance) {
        found.push(format!(
            "R and t differ by up to {rotation:.2e} (tolerance {:.0e})",
            check.tolerance
        ));
    }
    if s.inliers != check.inliers {
        found.push(format!(
            "{} inliers against {}",
            s.inliers.len(),
            check.inliers.len()
        ));
    }
    Ok((!found.is_empty()).then(|| found.join("; ")))
}

/// The larger of two differences, NaN once either is NaN (`f64::max` would drop it).
fn worst(most: f64, difference: f64) -> f64 {
    if difference > most || difference.is_nan() {
        difference
    } else {
        most
    }
}

/// `difference <= tolerance`, false for NaN.
fn within(difference: f64, tolerance: f64) -> bool {
    difference
        .partial_cmp(&tolerance)
        .is_some_and(|o| o.is_le())
}

/// The unit tests' reader of `tests/golden/`.
#[cfg(test)]
mod golden;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::pair::Centering;
    use crate::core::solver::Estimator;

    fn request(estimator: Estimator) -> PairRequest {
        let values = (0..60)
            .map(|k| (k % 7) as f32 * 0.3 + k as f32 * 0.01)
            .collect();
        PairRequest {
            pair: Correspondences::new(values).unwrap(),
            options: SolveOptions {
                estimator,
                ..SolveOptions::default()
            },
        }
    }

    #[test]
    fn a_non_finite_network_output_is_an_invalid_answer_without_nan() {
        for estimator in [Estimator::Consensus, Estimator::Network] {
            let request = request(estimator);
            let centre = request.pair.centre(Centering::PerCloudMean);
            let finite_logits = vec![1.0; 10];
            let mut nan_logits = finite_logits.clone();
            nan_logits[3] = f32::NAN;
            for (translation, logits) in [
                ([0.0, f32::INFINITY, 0.0], &finite_logits),
                ([0.0, 0.0, 0.0], &nan_logits),
            ] {
                let result = answer(
                    &request,
                    &centre,
                    &translation,
                    logits,
                    &request.options,
                    None,
                    None,
                );
                let s = &result.solution;
                assert_eq!(s.invalid.map(|r| r.as_str()), Some("network_non_finite"));
                assert!(
                    s.rotation
                        .iter()
                        .chain(s.translation.iter())
                        .all(|v| v.is_finite())
                );
                assert!(s.inliers.is_empty() && s.rmse.is_none());
                assert!(result.logits.is_empty() && result.inlier_probability.is_empty());
                assert_eq!(result.correspondences, 10);
            }
        }
    }
}
