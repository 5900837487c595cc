//! The solver's options as a request carries them, pairs' and clouds' alike: the one range
//! check of each.

use serde::Deserialize;

use crate::core::solver::{
    Estimator, INLIER_THRESHOLD_BOUNDS, INLIER_THRESHOLD_RANGE, SolveOptions,
};
use crate::error::{Error, Result};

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
    pub(super) fn metres(self) -> Result<f32> {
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
pub(super) fn options(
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
}
