//! A validated set of correspondences and the centring contract.
//!
//! Validation happens once, when a request is decoded, so everything downstream (batching,
//! inference, the solver) may assume finite coordinates and whole rows.

use nalgebra::Vector3;

use crate::core::model::Centering;
use crate::error::{Error, Result};

/// `N` correspondences `(x_i, y_i)`, row-major `[N][6]`, all finite, `N >= 1`.
#[derive(Debug, Clone, PartialEq)]
pub struct Correspondences {
    values: Vec<f32>,
}

impl Correspondences {
    pub fn new(values: Vec<f32>) -> Result<Self> {
        if values.is_empty() {
            return Err(Error::InvalidInput("correspondences are empty".into()));
        }
        if !values.len().is_multiple_of(6) {
            return Err(Error::InvalidInput(format!(
                "correspondences hold {} numbers, not a multiple of 6 (x, y, z, x', y', z' per row)",
                values.len()
            )));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "correspondence {} has a non-finite coordinate",
                i / 6
            )));
        }
        Ok(Correspondences { values })
    }

    pub fn len(&self) -> usize {
        self.values.len() / 6
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// Source point `x_i` in f64.
    pub fn source(&self, i: usize) -> Vector3<f64> {
        let r = &self.values[6 * i..6 * i + 3];
        Vector3::new(r[0].into(), r[1].into(), r[2].into())
    }

    /// Target point `y_i` in f64.
    pub fn target(&self, i: usize) -> Vector3<f64> {
        let r = &self.values[6 * i + 3..6 * i + 6];
        Vector3::new(r[0].into(), r[1].into(), r[2].into())
    }

    /// The common point `c` subtracted from both clouds before the network.
    pub fn centre(&self, centering: Centering) -> Vector3<f64> {
        match centering {
            Centering::None => Vector3::zeros(),
            Centering::MeanOfBothClouds => {
                let sum = (0..self.len()).fold(Vector3::zeros(), |acc, i| {
                    acc + self.source(i) + self.target(i)
                });
                sum / (2 * self.len()) as f64
            }
        }
    }

    /// Appends the network input, every point minus `c`, to `out`.
    pub fn write_centred(&self, c: &Vector3<f64>, out: &mut Vec<f32>) {
        out.extend(
            self.values
                .iter()
                .enumerate()
                .map(|(k, v)| (f64::from(*v) - c[k % 3]) as f32),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_empty_ragged_and_non_finite() {
        assert!(Correspondences::new(vec![]).is_err());
        assert!(Correspondences::new(vec![0.0; 7]).is_err());
        let mut v = vec![0.0; 12];
        v[8] = f32::NAN;
        let err = Correspondences::new(v).unwrap_err().to_string();
        assert!(err.contains("correspondence 1"), "{err}");
        assert!(Correspondences::new(vec![0.0, 0.0, f32::INFINITY, 0.0, 0.0, 0.0]).is_err());
    }

    #[test]
    fn centres_on_the_mean_of_both_clouds() {
        let pair = Correspondences::new(vec![0.0, 0.0, 0.0, 2.0, 4.0, 6.0]).unwrap();
        let c = pair.centre(Centering::MeanOfBothClouds);
        assert_eq!(c, Vector3::new(1.0, 2.0, 3.0));
        assert_eq!(pair.centre(Centering::None), Vector3::zeros());
        let mut out = Vec::new();
        pair.write_centred(&c, &mut out);
        assert_eq!(out, vec![-1.0, -2.0, -3.0, 1.0, 2.0, 3.0]);
    }
}
