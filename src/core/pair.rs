//! A validated set of correspondences and the centring contract.
//!
//! Validation happens once, when a request is decoded, so everything downstream (batching,
//! inference, the solver) may assume finite coordinates and whole rows.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::error::{Error, Result};

/// How the caller must shift coordinates before the graph (ARCHITECTURE.md, "Network input
/// preprocessing").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Centering {
    /// Subtract each cloud's own mean from it.
    PerCloudMean,
    /// Subtract `c = (mean x + mean y) / 2` from both clouds.
    MeanOfBothClouds,
    /// Feed coordinates as given.
    None,
}

/// The largest coordinate magnitude accepted, in metres. float32 resolves 8 mm at 100 km, so
/// beyond it the input can no longer carry a registration at indoor thresholds; clouds in
/// geo-referenced coordinates are to be shifted to a local origin first. Everything
/// downstream (the solver's squares and products, the overlap grid) is safe within it.
pub const MAX_ABS_COORDINATE: f32 = 1.0e5;

/// Whole rows, at least one, each coordinate finite and within `±MAX_ABS_COORDINATE`, on the
/// values as sent (f32 or f64).
fn check<T: Copy + Into<f64> + std::fmt::Display>(values: &[T]) -> Result<()> {
    if values.is_empty() {
        return Err(Error::InvalidInput("correspondences are empty".into()));
    }
    if !values.len().is_multiple_of(6) {
        return Err(Error::InvalidInput(format!(
            "correspondences hold {} numbers, not a multiple of 6 (x, y, z, x', y', z' per row)",
            values.len()
        )));
    }
    if let Some(i) = values.iter().position(|&v| !v.into().is_finite()) {
        return Err(Error::InvalidInput(format!(
            "correspondence {} has a non-finite coordinate",
            i / 6
        )));
    }
    let bound = f64::from(MAX_ABS_COORDINATE);
    if let Some(i) = values.iter().position(|&v| v.into().abs() > bound) {
        return Err(Error::InvalidInput(format!(
            "correspondence {} has a coordinate of {}, beyond the accepted ±{MAX_ABS_COORDINATE} m",
            i / 6,
            values[i]
        )));
    }
    Ok(())
}

/// `N` correspondences `(x_i, y_i)`, row-major `[N][6]`, each coordinate within
/// `±MAX_ABS_COORDINATE`, `N >= 1`.
#[derive(Debug, Clone, PartialEq)]
pub struct Correspondences {
    values: Vec<f32>,
}

impl Correspondences {
    /// From the f32 values a protobuf body carries.
    pub fn new(values: Vec<f32>) -> Result<Self> {
        check(&values)?;
        Ok(Correspondences { values })
    }

    /// From the numbers a JSON body spells, checked as spelled and then rounded once to f32:
    /// checked after rounding, a number just beyond the bound (100000.00000000001) would round
    /// onto it and in.
    pub fn from_f64(values: &[f64]) -> Result<Self> {
        check(values)?;
        let values = values.iter().map(|&v| v as f32).collect();
        Ok(Correspondences { values })
    }

    pub fn len(&self) -> usize {
        self.values.len() / 6
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// Row `i` as sent: `x, y, z, x', y', z'`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.values[6 * i..6 * i + 6]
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

    /// The points subtracted from the source and the target cloud before the network.
    pub fn centre(&self, centering: Centering) -> Centre {
        let mean = |point: fn(&Self, usize) -> Vector3<f64>| {
            (0..self.len()).fold(Vector3::zeros(), |acc, i| acc + point(self, i))
                / self.len() as f64
        };
        match centering {
            Centering::None => Centre {
                source: Vector3::zeros(),
                target: Vector3::zeros(),
            },
            Centering::PerCloudMean => Centre {
                source: mean(Self::source),
                target: mean(Self::target),
            },
            Centering::MeanOfBothClouds => {
                let c = (mean(Self::source) + mean(Self::target)) / 2.0;
                Centre {
                    source: c,
                    target: c,
                }
            }
        }
    }

    /// Appends the network input, source points minus `c_x` and target points minus `c_y`.
    pub fn write_centred(&self, c: &Centre, out: &mut Vec<f32>) {
        out.extend(self.values.iter().enumerate().map(|(k, v)| {
            let shift = if k % 6 < 3 {
                c.source[k % 3]
            } else {
                c.target[k % 3]
            };
            (f64::from(*v) - shift) as f32
        }));
    }
}

/// The shift applied to each cloud: the network sees `x - source` and `y - target`, so its
/// translation `t'` maps back as `t = t' + target - R source`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Centre {
    pub source: Vector3<f64>,
    pub target: Vector3<f64>,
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
    fn accepts_coordinates_up_to_the_bound_and_no_further() {
        let at = |v: f32| Correspondences::new(vec![0.0, 0.0, 0.0, v, 0.0, -v]);
        assert!(at(MAX_ABS_COORDINATE).is_ok());
        let err = at(MAX_ABS_COORDINATE * 1.001).unwrap_err().to_string();
        assert!(
            err.contains("correspondence 0") && err.contains("beyond"),
            "{err}"
        );
        assert!(at(1e19).is_err());
    }

    #[test]
    fn json_numbers_are_checked_as_spelled_not_as_their_f32() {
        let bound = f64::from(MAX_ABS_COORDINATE);
        let just_beyond = 100000.00000000001;
        assert!(just_beyond > bound && just_beyond as f32 == MAX_ABS_COORDINATE);
        let at = |v: f64| Correspondences::from_f64(&[0.0, 0.0, 0.0, v, 0.0, -v]);
        assert_eq!(at(bound).unwrap().row(0)[3], MAX_ABS_COORDINATE);
        let err = at(just_beyond).unwrap_err().to_string();
        assert!(err.contains("beyond"), "{err}");
        assert!(
            at(1e39).is_err(),
            "beyond f32 is beyond the bound, not infinite"
        );
        assert_eq!(at(0.1).unwrap().row(0)[3], 0.1f32, "rounded once");
    }

    #[test]
    fn centres_by_each_convention() {
        let pair = Correspondences::new(vec![
            0.0, 0.0, 0.0, 2.0, 4.0, 6.0, //
            2.0, 0.0, 0.0, 4.0, 4.0, 6.0,
        ])
        .unwrap();
        let both = pair.centre(Centering::MeanOfBothClouds);
        assert_eq!(both.source, Vector3::new(2.0, 2.0, 3.0));
        assert_eq!(both.target, both.source);
        let none = pair.centre(Centering::None);
        assert_eq!(
            (none.source, none.target),
            (Vector3::zeros(), Vector3::zeros())
        );
        let per_cloud = pair.centre(Centering::PerCloudMean);
        assert_eq!(per_cloud.source, Vector3::new(1.0, 0.0, 0.0));
        assert_eq!(per_cloud.target, Vector3::new(3.0, 4.0, 6.0));
        let mut out = Vec::new();
        pair.write_centred(&per_cloud, &mut out);
        assert_eq!(
            out,
            vec![-1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0]
        );
    }
}
