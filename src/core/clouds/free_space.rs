//! Free space: how much of one scan an answer puts where the other scan's sensor saw through.
//! Evidence that two scans give and correspondences cannot (`training/free_space.py` is the
//! twin).
//!
//! A sensor that measured a surface at range r in some direction saw empty space up to r. Under
//! the true motion the other scan's surfaces lie on or behind what it saw, never in that empty
//! space, however little the scans overlap; a wrong motion that the correspondences support
//! (a slide along a floor and a wall, a room turned onto its twin) moves some surface in front
//! of what the sensor saw. Each scan's voxels, seen from its viewpoint, fill a range image of
//! `BIN_DEG` bins of azimuth and elevation holding the nearest range there, about a pole of its
//! own: of the frame's three axes, the one along which the voxels' directions spread least
//! (the least sum of squares of that component of the unit directions). That is z for a LiDAR,
//! whose view is a band about the horizon, and the image's vertical or horizontal axis for a
//! depth camera in its own frame, which looks along +z: about z, the middle of a camera's view
//! would lie near the pole, where a bin of azimuth is a sliver, few bins hold a voxel and the
//! measure would rest on the edges of the view. A voxel fills every
//! bin its cube covers as seen from the sensor (up to `SPLAT_BINS` either side of its own), not
//! only the bin of its centre: a near surface of coarse voxels spans many bins, and the bins
//! between its centres would otherwise hold only what lies behind it, which the other scan's
//! voxels of the same surface would then contradict under the true motion. A voxel of the other
//! scan, moved by the answer, contradicts it where its own bin holds a voxel (the sensor looked
//! there) and it lies more than the margin (the inlier threshold) nearer the sensor than every
//! voxel of that bin and its eight neighbours (so that the edge of a surface, where a bin's
//! nearest range jumps, never counts). The measure is the larger of the two shares: the source
//! moved into the target's image, the target moved back into the source's.

use nalgebra::{Matrix3, Vector3};

use crate::core::dispatch::in_threads;

/// Bins of this many degrees of azimuth and of elevation: finer than a voxel at the ranges of
/// the regimes (5 cm at 3 m is about 1 degree, 30 cm at 30 m about 0.6).
pub const BIN_DEG: f64 = 0.5;
/// 360 / BIN_DEG: azimuth wraps round.
const AZIMUTH_BINS: i64 = 720;
/// A voxel fills at most this many bins either side of its own, each way (2 degrees): only a
/// voxel nearer the sensor than about 14 voxel sides covers more, and the bound keeps a scan's
/// image at most (2 x SPLAT_BINS + 1)^2 writes a voxel.
pub const SPLAT_BINS: i64 = 4;

/// The nearest range of a scan's voxels in each bin, seen from its viewpoint: a dense image of
/// every azimuth over the rows of elevation its voxels cover, and one row more each side, so
/// that the neighbours of a bin that holds a voxel are inside it. At most 371 x 720 bins
/// whatever the scan, and a lookup is one index instead of a search.
#[derive(Debug, Clone)]
struct RangeImage {
    viewpoint: Vector3<f64>,
    /// The axis (0, 1, 2: x, y, z) that elevation is measured from; azimuth turns about it from
    /// the next axis along (x, y, z cyclically).
    pole: usize,
    /// The elevation bin of row 0.
    lowest: i64,
    rows: i64,
    /// Row-major, `AZIMUTH_BINS` a row; infinity where no voxel lies.
    nearest: Vec<f64>,
}

/// A point's offset from the viewpoint and its range; `None` at the viewpoint itself (or a
/// point not finite).
fn offset(point: &Vector3<f64>, viewpoint: &Vector3<f64>) -> Option<(Vector3<f64>, f64)> {
    let d = point - viewpoint;
    let r = d.norm();
    (r.is_finite() && r > 0.0).then_some((d, r))
}

/// The azimuth and elevation (radians) of an offset `d` of range `r` about `pole`.
fn angles(d: &Vector3<f64>, r: f64, pole: usize) -> (f64, f64) {
    let (first, second) = (d[(pole + 1) % 3], d[(pole + 2) % 3]);
    (second.atan2(first), (d[pole] / r).clamp(-1.0, 1.0).asin())
}

/// The axis along which the directions of `offsets` spread least (the first of equals).
fn least_spread(offsets: &[(Vector3<f64>, f64)]) -> usize {
    let mut squares = [0.0; 3];
    for (d, r) in offsets {
        for (axis, sum) in squares.iter_mut().enumerate() {
            let u = d[axis] / r;
            *sum += u * u;
        }
    }
    (0..3).fold(0, |least, axis| {
        if squares[axis] < squares[least] {
            axis
        } else {
            least
        }
    })
}

/// The bin of an angle, unwrapped.
fn bin_of(angle: f64) -> i64 {
    floor(angle / BIN_DEG.to_radians())
}

/// The bins, along one angle, of a voxel whose centre lies at `angle` and whose half side
/// subtends `half_width`: those it reaches, at most `SPLAT_BINS` either side of its centre's.
fn covered(angle: f64, half_width: f64) -> std::ops::RangeInclusive<i64> {
    let own = bin_of(angle);
    bin_of(angle - half_width).max(own - SPLAT_BINS)
        ..=bin_of(angle + half_width).min(own + SPLAT_BINS)
}

/// `x.floor()` for the few hundred bins either side of 0: the same number, without the library
/// call that the baseline x86-64 target makes of it.
fn floor(x: f64) -> i64 {
    let truncated = x as i64;
    truncated - i64::from((truncated as f64) > x)
}

impl RangeImage {
    /// `points` are voxels of side `voxel` (0: points, each filling only its own bin).
    fn new(points: &[[f64; 3]], viewpoint: [f64; 3], voxel: f64) -> Self {
        let viewpoint = Vector3::from(viewpoint);
        let offsets: Vec<_> = points
            .iter()
            .filter_map(|p| offset(&Vector3::from(*p), &viewpoint))
            .collect();
        let pole = least_spread(&offsets);
        // Each voxel's bins of azimuth and of elevation, and its range.
        let splats: Vec<_> = offsets
            .iter()
            .map(|&(d, r)| {
                let (azimuth, elevation) = angles(&d, r, pole);
                let half_width = (0.5 * voxel / r).atan();
                let azimuths = covered(azimuth, half_width);
                (azimuths, covered(elevation, half_width), r)
            })
            .collect();
        let (low, high) = splats
            .iter()
            .fold((i64::MAX, i64::MIN), |(l, h), (_, e, _)| {
                (l.min(*e.start()), h.max(*e.end()))
            });
        let (lowest, rows) = if splats.is_empty() {
            (0, 0)
        } else {
            (low - 1, high - low + 3)
        };
        let mut image = RangeImage {
            viewpoint,
            pole,
            lowest,
            rows,
            nearest: vec![f64::INFINITY; (rows * AZIMUTH_BINS) as usize],
        };
        let width = AZIMUTH_BINS as usize;
        for (azimuths, elevations, r) in splats {
            // At most 2 x SPLAT_BINS + 1 azimuths: one run of a row, or two where they wrap round.
            let first = azimuths.start().rem_euclid(AZIMUTH_BINS) as usize;
            let end = first + (azimuths.end() - azimuths.start() + 1) as usize;
            let runs = [first..end.min(width), 0..end.saturating_sub(width)];
            for e in elevations {
                let row = image.index(0, e).expect("inside its own rows");
                for run in runs.clone() {
                    for bin in &mut image.nearest[row + run.start..row + run.end] {
                        *bin = bin.min(r);
                    }
                }
            }
        }
        image
    }

    /// The bin's place in `nearest` (its azimuth in 0..AZIMUTH_BINS); `None` outside the rows.
    fn index(&self, azimuth: i64, elevation: i64) -> Option<usize> {
        let row = elevation - self.lowest;
        (0..self.rows)
            .contains(&row)
            .then(|| (row * AZIMUTH_BINS + azimuth) as usize)
    }

    /// The share of `points` (in this image's frame) whose own bin holds a voxel that lie more
    /// than `margin` nearer than every voxel of that bin and its neighbours; 0 where none does.
    fn contradicted(&self, points: impl Iterator<Item = Vector3<f64>>, margin: f64) -> f64 {
        let (mut seen, mut contradicting) = (0usize, 0usize);
        let width = AZIMUTH_BINS as usize;
        for p in points {
            let Some((d, r)) = offset(&p, &self.viewpoint) else {
                continue;
            };
            let (azimuth, elevation) = angles(&d, r, self.pole);
            let a = bin_of(azimuth).rem_euclid(AZIMUTH_BINS);
            let Some(own) = self
                .index(a, bin_of(elevation))
                .filter(|&i| self.nearest[i].is_finite())
            else {
                continue;
            };
            seen += 1;
            // A bin that holds a voxel is never in the first or last row: its neighbours are
            // inside the image, the azimuth's wrapped round.
            let column = own % width;
            let left = if column == 0 { width - 1 } else { column - 1 };
            let right = if column == width - 1 { 0 } else { column + 1 };
            let row = own - column;
            let nearest = [row - width, row, row + width]
                .into_iter()
                .flat_map(|start| [start + left, start + column, start + right])
                .map(|i| self.nearest[i])
                .fold(f64::INFINITY, f64::min);
            contradicting += usize::from(r < nearest - margin);
        }
        if seen == 0 {
            0.0
        } else {
            contradicting as f64 / seen as f64
        }
    }
}

/// Two scans' voxels and range images: what an answer for them is checked against.
#[derive(Debug, Clone)]
pub struct Scene<'a> {
    source: &'a [[f64; 3]],
    target: &'a [[f64; 3]],
    source_image: RangeImage,
    target_image: RangeImage,
    /// Two or more: each scan's half of the work (its image, then the other scan moved into
    /// it) on a thread of its own; the halves share nothing, so the bits are the same.
    threads: usize,
}

impl<'a> Scene<'a> {
    /// `source` and `target` are each scan's voxels (of side `voxel`), in its own frame; each
    /// viewpoint is where its sensor was, in that frame.
    pub fn new(
        source: &'a [[f64; 3]],
        target: &'a [[f64; 3]],
        source_viewpoint: [f64; 3],
        target_viewpoint: [f64; 3],
        voxel: f64,
        threads: usize,
    ) -> Self {
        let (source_image, target_image) = halves(threads, |half| match half {
            0 => RangeImage::new(source, source_viewpoint, voxel),
            _ => RangeImage::new(target, target_viewpoint, voxel),
        });
        Scene {
            source,
            target,
            source_image,
            target_image,
            threads,
        }
    }

    /// The larger of the two shares under `y = R x + t` (see the module docs), in [0, 1].
    pub fn contradicted(&self, r: &Matrix3<f64>, t: &Vector3<f64>, margin: f64) -> f64 {
        let inverse = r.transpose();
        let (forward, backward) = halves(self.threads, |half| match half {
            0 => self.target_image.contradicted(
                self.source.iter().map(|x| r * Vector3::from(*x) + t),
                margin,
            ),
            _ => self.source_image.contradicted(
                self.target
                    .iter()
                    .map(|y| inverse * (Vector3::from(*y) - t)),
                margin,
            ),
        });
        forward.max(backward)
    }
}

/// `work(0)` and `work(1)`, side by side where there are two threads.
fn halves<T: Send>(threads: usize, work: impl Fn(usize) -> T + Sync) -> (T, T) {
    if threads < 2 {
        return (work(0), work(1));
    }
    let mut both = in_threads(2, work);
    let second = both.pop().expect("two halves");
    (both.pop().expect("two halves"), second)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wall 3 m in front of a sensor at the origin (facing +x), 5 cm voxels.
    fn wall(x: f64) -> Vec<[f64; 3]> {
        let mut points = Vec::new();
        for i in -20..=20 {
            for j in -20..=20 {
                points.push([x, 0.05 * f64::from(i), 0.05 * f64::from(j)]);
            }
        }
        points
    }

    /// The scene's share under a translation `by` alone.
    fn share(scene: &Scene, by: [f64; 3], margin: f64) -> f64 {
        scene.contradicted(&Matrix3::identity(), &Vector3::from(by), margin)
    }

    #[test]
    fn the_true_motion_contradicts_nothing_and_a_surface_moved_into_seen_space_does() {
        let (source, target) = (wall(3.0), wall(3.0));
        let scene = Scene::new(&source, &target, [0.0; 3], [0.0; 3], 0.05, 1);
        assert_eq!(share(&scene, [0.0; 3], 0.1), 0.0);
        // Half a metre towards the target's sensor: every source voxel floats in space it saw
        // through (the outermost ring's bins are the edge's, looked at only by neighbours).
        assert!(share(&scene, [-0.5, 0.0, 0.0], 0.1) > 0.9);
        // Within the margin: no contradiction.
        assert_eq!(share(&scene, [-0.08, 0.0, 0.0], 0.1), 0.0);
    }

    #[test]
    fn behind_a_surface_or_outside_the_view_is_no_contradiction() {
        let (source, target) = (wall(3.0), wall(3.0));
        let scene = Scene::new(&source, &target, [0.0; 3], [0.0; 3], 0.05, 1);
        // Half a metre behind the target's wall, where its sensor could not see; but then the
        // target's wall lies in front of the source's, as the source's sensor saw it, and the
        // larger share counts.
        assert!(share(&scene, [0.5, 0.0, 0.0], 0.1) > 0.9);
        // Sideways out of view (10 m along y): no voxel lands in a bin either sensor looked at.
        assert_eq!(share(&scene, [0.0, 10.0, 0.0], 0.1), 0.0);
    }

    #[test]
    fn a_slide_along_the_seen_surface_contradicts_nothing_and_the_viewpoint_counts() {
        let (source, target) = (wall(3.0), wall(3.0));
        let scene = Scene::new(&source, &target, [0.0; 3], [0.0; 3], 0.05, 1);
        assert_eq!(share(&scene, [0.0, 0.3, 0.0], 0.1), 0.0);
        // The same scans seen from 2.5 m behind their frames' origins: the wall 5.5 m away.
        let far = Scene::new(
            &source,
            &target,
            [-2.5, 0.0, 0.0],
            [-2.5, 0.0, 0.0],
            0.05,
            2,
        );
        assert!(share(&far, [-0.5, 0.0, 0.0], 0.1) > 0.9);
        assert_eq!(share(&far, [-0.5, 0.0, 0.0], 1.0), 0.0);
    }

    /// A square of `side` metres at `x` ahead, on a grid of `voxel` offset by `shift` in y and z.
    fn square(x: f64, side: f64, voxel: f64, shift: f64) -> Vec<[f64; 3]> {
        let n = (side / voxel).round() as i32;
        let at = |i: i32| shift + voxel * f64::from(i - n / 2);
        (0..=n)
            .flat_map(|i| (0..=n).map(move |j| [x, at(i), at(j)]))
            .collect()
    }

    #[test]
    fn a_near_surface_of_coarse_voxels_hides_what_lies_behind_it_between_their_centres() {
        // 30 cm voxels of a wall 5 m ahead (3.4 degrees apart, seven bins) before a far wall at
        // 30 m; the other scan sampled the near wall half a voxel along. Under the true motion
        // its voxels land between the target's centres, in bins whose centres are the far wall's.
        let voxel = 0.3;
        let mut target = square(5.0, 3.0, voxel, 0.0);
        target.extend(square(30.0, 24.0, voxel, 0.0));
        let source = square(5.0, 3.0, voxel, 0.5 * voxel);
        assert_eq!(
            Scene::new(&source, &target, [0.0; 3], [0.0; 3], voxel, 2).contradicted(
                &Matrix3::identity(),
                &Vector3::zeros(),
                2.0 * voxel
            ),
            0.0
        );
        // Read as points, each filling only its centre's bin, most of the source contradicts.
        let points = Scene::new(&source, &target, [0.0; 3], [0.0; 3], 0.0, 1);
        assert!(points.contradicted(&Matrix3::identity(), &Vector3::zeros(), 2.0 * voxel) > 0.5);
    }

    #[test]
    fn the_bins_floor_is_the_librarys() {
        for x in [
            -361.0, -2.5, -1.0, -0.999_999, -1e-300, -0.0, 0.0, 1e-300, 0.5, 1.0, 359.999,
        ] {
            assert_eq!(floor(x), x.floor() as i64, "{x}");
        }
    }

    #[test]
    fn free_space_matches_its_python_twin() {
        // Written by training/export.py (golden.free_space_case); pytest checks the Python side.
        let golden = crate::core::golden::read("free-space.json");
        let numbers = crate::core::golden::numbers;
        let points = |v: &serde_json::Value| -> Vec<[f64; 3]> {
            numbers(v).chunks(3).map(|p| [p[0], p[1], p[2]]).collect()
        };
        let viewpoint = |v: &serde_json::Value| -> [f64; 3] { points(v)[0] };
        let (source, target) = (points(&golden["source"]), points(&golden["target"]));
        let on_threads = |threads| {
            Scene::new(
                &source,
                &target,
                viewpoint(&golden["source_viewpoint"]),
                viewpoint(&golden["target_viewpoint"]),
                golden["voxel"].as_f64().unwrap(),
                threads,
            )
        };
        // The same scene with each scan's half on a thread of its own too.
        let (scene, halves) = (on_threads(1), on_threads(2));
        let margin = golden["margin"].as_f64().unwrap();
        let cases = golden["cases"].as_array().unwrap();
        assert_eq!(cases.len(), 4);
        for case in cases {
            let r = Matrix3::from_row_slice(&numbers(&case["rotation"]));
            let t = Vector3::from_column_slice(&numbers(&case["translation"]));
            let share = scene.contradicted(&r, &t, margin);
            assert_eq!(
                share.to_bits(),
                halves.contradicted(&r, &t, margin).to_bits()
            );
            // A voxel on a bin's edge may fall either side of it in another libm's last bit.
            let voxel = 1.0 / source.len().min(target.len()) as f64;
            let twin = case["free_space"].as_f64().unwrap();
            assert!(
                (share - twin).abs() <= voxel,
                "{}: {share} against {twin}",
                case["motion"]
            );
        }
        // Under the true motion nothing contradicts; turned, a third of a scan does.
        assert_eq!(cases[0]["free_space"], serde_json::json!(0.0));
        assert!(cases[2]["free_space"].as_f64().unwrap() > 0.3);
    }

    fn at(azimuth_deg: f64, range: f64) -> Vector3<f64> {
        let (a, e) = (azimuth_deg.to_radians(), 0.25f64.to_radians());
        range * Vector3::new(e.cos() * a.cos(), e.cos() * a.sin(), e.sin())
    }

    #[test]
    fn azimuth_wraps_round_where_its_bins_start() {
        // The target saw a surface at 2 m just right of +x (the last azimuth bin) and one at
        // 4 m just left of it (the first bin), and two more to either side, so that it looked
        // round the horizon and its pole is z: a point at 3 m in the first bin is behind the
        // nearer surface of a neighbouring bin, one at 1.5 m in front of both.
        let target =
            [-0.25, 0.25, 90.0, -90.0].map(|a| at(a, if a < 0.0 { 2.0 } else { 4.0 }).into());
        let image = RangeImage::new(&target, [0.0; 3], 0.0);
        assert_eq!(image.pole, 2);
        assert_eq!(image.contradicted([at(0.25, 3.0)].into_iter(), 0.1), 0.0);
        assert_eq!(image.contradicted([at(0.25, 1.5)].into_iter(), 0.1), 1.0);
        // A direction it did not look in is not counted at all.
        assert_eq!(image.contradicted([at(180.0, 1.0)].into_iter(), 0.1), 0.0);
    }

    #[test]
    fn each_image_turns_about_the_axis_its_directions_spread_least_along() {
        // A depth camera in its own frame looks along +z: a wall 3 m ahead, wider (x) than
        // tall (y), is binned about y; a LiDAR's band about the horizon, about z.
        let wall: Vec<[f64; 3]> = (-20..=20)
            .flat_map(|i| (-12..=12).map(move |j| [0.05 * f64::from(i), 0.05 * f64::from(j), 3.0]))
            .collect();
        assert_eq!(RangeImage::new(&wall, [0.0; 3], 0.05).pole, 1);
        let band: Vec<[f64; 3]> = (0..360)
            .map(|a| at(f64::from(a), 10.0 + f64::from(a % 7)).into())
            .collect();
        assert_eq!(RangeImage::new(&band, [0.0; 3], 0.3).pole, 2);
        // About y the camera's wall behaves as the sideways wall about z does: nothing under the
        // true motion, nearly all of it moved half a metre towards the sensor.
        let scene = Scene::new(&wall, &wall, [0.0; 3], [0.0; 3], 0.05, 1);
        assert_eq!(share(&scene, [0.0; 3], 0.1), 0.0);
        assert!(share(&scene, [0.0, 0.0, -0.5], 0.1) > 0.9);
    }
}
