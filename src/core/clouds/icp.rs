//! Fine registration and scoring of a coarse rigid transform on the scans themselves:
//! point-to-plane ICP with a Tukey kernel, Open3D's `evaluate_registration` terms and its
//! pose-graph information matrix.
//!
//! The nearest-neighbour searches split over threads, each source point's search on its own;
//! every sum then runs sequentially in source-index order over plain `f64` arithmetic (no
//! fused multiply-add), and the k-d tree breaks distance ties by index, so the answer is the
//! same bit for bit on every CPU and thread count.

use nalgebra::{Isometry3, Matrix6, Point3, Vector3, Vector6};

use crate::core::dispatch;
use crate::core::scan::{self, kdtree::KdTree};

/// A Jacobi-scaled Cholesky pivot below this means a direction of the 6-DoF update is not
/// constrained by the geometry (a plane, a line, too few weighted pairs). Rounding leaves
/// exactly degenerate systems with pivots around 1e-16..1e-13; real scenes stay far above.
const MIN_PIVOT: f64 = 1e-10;

/// Options of the refinement. Defaults are a function of the voxel size.
#[derive(Debug, Clone, Copy)]
pub struct IcpOptions {
    /// Correspondence gate: a source point pairs with its nearest target point strictly
    /// within this distance (m). Also the distance `evaluate` counts inliers at.
    pub max_distance: f64,
    pub max_iterations: usize,
    /// Tukey bisquare scale `k` on the point-to-plane residual (m): pairs with `|r| >= k`
    /// get no weight. Infinite disables the kernel (plain least squares); 0 weighs nothing.
    pub kernel_scale: f64,
    /// Stop when fitness changes by less than this between iterations *and* inlier RMSE by
    /// less than `relative_rmse`. Open3D calls them relative; like Open3D, they compare
    /// absolute differences (fitness is already a ratio, the RMSE is in metres).
    pub relative_fitness: f64,
    pub relative_rmse: f64,
    /// The iterations pair an even stride of at most this many source points (all of them in
    /// a smaller scan), and `Refined::alignment` scores those: six degrees of freedom are
    /// pinned down by thousands of pairs as well as by a hundred thousand, at a fraction of
    /// the searches.
    pub max_points: usize,
}

impl IcpOptions {
    /// Gate of 2 voxels (0.1 m at 5 cm: the service's inlier threshold), 30 iterations and
    /// 1e-6 thresholds as Open3D's `ICPConvergenceCriteria`, and a Tukey scale of half the
    /// gate, one voxel. Why that wide: once aligned, a genuine pair lies on one surface with
    /// its points at most about a voxel apart along it, so its point-to-plane residual (sensor
    /// noise, curvature over that distance) is a fraction of a voxel and keeps weight near 1;
    /// and while the coarse estimate (off by up to the gate) is being corrected, the pairs
    /// within a voxel of their plane already pull the right way and the rest join as the
    /// pairs are re-made each iteration. Why not wider: a residual beyond a voxel can then only
    /// be a wrong pair (the nearest point across an edge, on a surface with another normal,
    /// or an outlier that happens to fall within the gate), which least squares would let
    /// pull quadratically, and a kernel as wide as the gate would still give one at 60 % of
    /// it 40 % weight.
    pub fn for_voxel(voxel: f64) -> Self {
        let max_distance = 2.0 * voxel;
        Self {
            max_distance,
            max_iterations: 30,
            kernel_scale: max_distance / 2.0,
            relative_fitness: 1e-6,
            relative_rmse: 1e-6,
            max_points: MAX_POINTS,
        }
    }
}

/// `IcpOptions::max_points` by default: `scan::MAX_QUERIES`, the matching's own bound on a scan.
pub const MAX_POINTS: usize = scan::MAX_QUERIES;

/// How well a transform aligns source to target on the scans: Open3D's `RegistrationResult`
/// terms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    /// Source points with a target point within `max_distance`, over all source points.
    pub fitness: f64,
    /// RMS distance of those pairs; 0 when there are none.
    pub inlier_rmse: f64,
    pub correspondences: usize,
}

#[derive(Debug, Clone)]
pub struct Refined {
    pub transform: Isometry3<f64>,
    /// The alignment of `transform`, at `max_distance`, over the source points the iterations
    /// paired (`IcpOptions::max_points`).
    pub alignment: Alignment,
    /// Updates applied.
    pub iterations: usize,
    /// Whether the stopping test was met, rather than the iteration limit, a singular system
    /// or a loss of every correspondence.
    pub converged: bool,
}

/// Point-to-plane ICP (target normals, one per target point) with a Tukey kernel, refining
/// `init`, which maps source into target coordinates.
///
/// Each iteration pairs every moved source point `p` (of an even stride of at most
/// `max_points` of them) with its nearest target point `q`
/// within the gate, weighs the residual `r = (p - q)·n_q` by `w = (1 - (r/k)²)²` (0 for
/// `|r| >= k`) and takes the Gauss-Newton step `ξ = [ω, t]` of the linearised residual
/// `r + (p × n)·ω + n·t` (Open3D's `TransformationEstimationPointToPlane` with a
/// `TukeyLoss`). The step is applied as `x ↦ R(ω) x + t` with `R(ω)` the exact rotation of
/// the axis-angle `ω`, composed on the left (`T ← step · T`), which matches the
/// linearisation to first order and stays a rigid motion however large the step. Stops as
/// Open3D's `ICPConvergenceCriteria` or at `max_iterations`; where the normal equations are
/// singular (a plane or a line leaves directions unobservable, fewer than 6 weighted pairs)
/// it stops there and keeps the last transform rather than inventing motion along them.
///
/// # Panics
/// If `target_normals` does not hold one normal per target point.
pub fn refine_point_to_plane(
    source: &[[f64; 3]],
    target: &KdTree,
    target_normals: &[[f64; 3]],
    init: &Isometry3<f64>,
    options: &IcpOptions,
    threads: usize,
) -> Refined {
    assert_eq!(
        target_normals.len(),
        target.len(),
        "one normal per target point"
    );
    let source: Vec<[f64; 3]> = scan::stride(source.len(), options.max_points)
        .map(|i| source[i])
        .collect();
    let source = &source[..];
    let mut pairs = Vec::with_capacity(source.len());
    let mut transform = *init;
    let gate = options.max_distance;
    let mut alignment = correspond(source, target, &transform, gate, threads, |p, t| {
        pairs.push((p, t))
    });
    let mut iterations = 0;
    let mut converged = false;
    while iterations < options.max_iterations && alignment.correspondences > 0 {
        let Some(step) = gauss_newton_step(&pairs, target, target_normals, options.kernel_scale)
        else {
            break;
        };
        let update = Isometry3::new(
            step.fixed_rows::<3>(3).into(),
            step.fixed_rows::<3>(0).into(),
        );
        transform = update * transform;
        iterations += 1;
        pairs.clear();
        let previous = alignment;
        alignment = correspond(source, target, &transform, gate, threads, |p, t| {
            pairs.push((p, t))
        });
        if (alignment.fitness - previous.fitness).abs() < options.relative_fitness
            && (alignment.inlier_rmse - previous.inlier_rmse).abs() < options.relative_rmse
        {
            converged = alignment.correspondences > 0;
            break;
        }
    }
    Refined {
        transform,
        alignment,
        iterations,
        converged,
    }
}

/// Fitness and RMSE of `transform` (Open3D's `evaluate_registration`).
pub fn evaluate(
    source: &[[f64; 3]],
    target: &KdTree,
    transform: &Isometry3<f64>,
    max_distance: f64,
    threads: usize,
) -> Alignment {
    correspond(source, target, transform, max_distance, threads, |_, _| {})
}

/// [`evaluate`] and, from the same pairs, the 6×6 information matrix of the aligned pair, as
/// Open3D's `get_information_matrix_from_point_clouds`: the sum over the pairs of `transform`
/// (source point moved, nearest target point `q` within `max_distance`) of `GᵀG`, with
/// `G = [-[q]ₓ | I₃]`, the Jacobian of `q ↦ R(ω) q + t` at `ξ = 0`, its rows
/// `[0, qz, -qy, 1, 0, 0]`, `[-qz, 0, qx, 0, 1, 0]`, `[qy, -qx, 0, 0, 0, 1]`.
/// Order `[rx, ry, rz, tx, ty, tz]` (rotation first, about the target frame's origin), as
/// Open3D's pose graphs read it; entry (3, 3) is the number of pairs.
pub fn evaluate_with_information(
    source: &[[f64; 3]],
    target: &KdTree,
    transform: &Isometry3<f64>,
    max_distance: f64,
    threads: usize,
) -> (Alignment, Matrix6<f64>) {
    let points = target.points();
    let mut gtg = Matrix6::zeros();
    let alignment = correspond(source, target, transform, max_distance, threads, |_, t| {
        let [x, y, z] = points[t];
        for g in [
            [0.0, z, -y, 1.0, 0.0, 0.0],
            [-z, 0.0, x, 0.0, 1.0, 0.0],
            [y, -x, 0.0, 0.0, 0.0, 1.0],
        ] {
            for a in 0..6 {
                for b in 0..6 {
                    gtg[(a, b)] += g[a] * g[b];
                }
            }
        }
    });
    (alignment, gtg)
}

/// Pairs every source point moved by `transform` with its nearest target point strictly
/// within `max_distance` (Open3D's one-neighbour hybrid search), handing `pair` the moved
/// point and the target index in source order, and scores the pairs. The searches split over
/// `threads` contiguous runs of the source; the pairs are handed on and summed after them, in
/// source order.
fn correspond(
    source: &[[f64; 3]],
    target: &KdTree,
    transform: &Isometry3<f64>,
    max_distance: f64,
    threads: usize,
    mut pair: impl FnMut(Vector3<f64>, usize),
) -> Alignment {
    let mut error2 = 0.0;
    let mut count = 0;
    // A non-positive gate pairs nothing, as Open3D; its square would not.
    if max_distance > 0.0 {
        let n = source.len();
        let parts = threads.clamp(1, n.max(1));
        let runs = dispatch::in_threads(parts, |part| {
            source[part * n / parts..(part + 1) * n / parts]
                .iter()
                .map(|p| {
                    let p = (transform * Point3::from(*p)).coords;
                    let nearest = target.nearest(&[p.x, p.y, p.z], max_distance);
                    nearest.map(|n| (p, n))
                })
                .collect::<Vec<_>>()
        });
        for (p, n) in runs.into_iter().flatten().flatten() {
            error2 += n.distance2;
            count += 1;
            pair(p, n.index);
        }
    }
    if count == 0 {
        return Alignment {
            fitness: 0.0,
            inlier_rmse: 0.0,
            correspondences: 0,
        };
    }
    Alignment {
        fitness: count as f64 / source.len() as f64,
        inlier_rmse: (error2 / count as f64).sqrt(),
        correspondences: count,
    }
}

/// The weighted Gauss-Newton step `[ω, t]` of the point-to-plane residuals of `pairs`, or
/// `None` where the normal equations do not determine it.
fn gauss_newton_step(
    pairs: &[(Vector3<f64>, usize)],
    target: &KdTree,
    normals: &[[f64; 3]],
    kernel_scale: f64,
) -> Option<Vector6<f64>> {
    let points = target.points();
    let mut jtj = Matrix6::<f64>::zeros();
    let mut jtr = Vector6::zeros();
    let mut weighted = 0;
    for &(p, t) in pairs {
        let n = Vector3::from(normals[t]);
        let r = (p - Vector3::from(points[t])).dot(&n);
        let u = r / kernel_scale;
        // A NaN ratio (zero scale and residual) fails the test too and weighs nothing.
        let w = if u.abs() < 1.0 {
            (1.0 - u * u) * (1.0 - u * u)
        } else {
            continue;
        };
        let c = p.cross(&n);
        let j = [c.x, c.y, c.z, n.x, n.y, n.z];
        for a in 0..6 {
            let wj = w * j[a];
            for b in a..6 {
                jtj[(a, b)] += wj * j[b];
            }
            jtr[a] += wj * r;
        }
        weighted += 1;
    }
    if weighted < 6 {
        return None;
    }
    // Solve on the Jacobi-scaled system so that the pivot test does not depend on units or
    // on how far the scene is from the origin (rotation columns grow with it, translation
    // columns do not).
    let mut scale = Vector6::zeros();
    for a in 0..6 {
        let d = jtj[(a, a)];
        if !(d > 0.0 && d.is_finite()) {
            return None;
        }
        scale[a] = 1.0 / d.sqrt();
    }
    // Only the upper triangle was summed.
    let scaled = Matrix6::from_fn(|a, b| jtj[(a.min(b), a.max(b))] * scale[a] * scale[b]);
    let cholesky = scaled.cholesky()?;
    let l = cholesky.l_dirty();
    if !(0..6).all(|a| l[(a, a)] * l[(a, a)] >= MIN_PIVOT) {
        return None;
    }
    let step = cholesky
        .solve(&(-jtr).component_mul(&scale))
        .component_mul(&scale);
    step.iter().all(|x| x.is_finite()).then_some(step)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3x6, Translation3};
    use rand::{Rng, SeedableRng, rngs::StdRng};
    use std::f64::consts::PI;

    /// `n` points and their unit normals, uniform by area, on the inner corner of a 2 m box
    /// (floor z = -1, walls x = -1 and y = -1) and a sphere of radius 0.4 standing in it: the
    /// walls fix every degree of freedom, the sphere adds curved surface.
    fn scene(n: usize, rng: &mut StdRng) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
        let (centre, radius) = ([0.2, 0.2, -0.3], 0.4);
        let sphere = 4.0 * PI * radius * radius;
        (0..n)
            .map(|_| {
                let a: f64 = rng.random_range(-1.0..1.0);
                let b: f64 = rng.random_range(-1.0..1.0);
                match rng.random_range(0.0..12.0 + sphere) {
                    s if s < 4.0 => ([a, b, -1.0], [0.0, 0.0, 1.0]),
                    s if s < 8.0 => ([-1.0, a, b], [1.0, 0.0, 0.0]),
                    s if s < 12.0 => ([a, -1.0, b], [0.0, 1.0, 0.0]),
                    _ => {
                        // Uniform height and azimuth are uniform on a sphere (Archimedes).
                        let (s, phi) = ((1.0 - a * a).sqrt(), b * PI);
                        let n = [s * phi.cos(), s * phi.sin(), a];
                        (std::array::from_fn(|k| centre[k] + radius * n[k]), n)
                    }
                }
            })
            .unzip()
    }

    /// 2.5° about a skew axis and 5.4 cm: what a right coarse estimate leaves to refine.
    fn truth() -> Isometry3<f64> {
        let axis = Vector3::new(1.0, -2.0, 1.5).normalize();
        Isometry3::new(Vector3::new(0.03, -0.04, 0.02), axis * 2.5f64.to_radians())
    }

    /// `points` moved by `truth⁻¹` (so that `truth` aligns them back) plus up to ±2 mm noise.
    fn source_of(points: &[[f64; 3]], rng: &mut StdRng) -> Vec<[f64; 3]> {
        let inverse = truth().inverse();
        points
            .iter()
            .map(|p| {
                let q = inverse * Point3::from(*p);
                std::array::from_fn(|k| q[k] + rng.random_range(-0.002..0.002))
            })
            .collect()
    }

    /// Rotation error (degrees) and translation error (m) of `estimate` against the truth.
    fn errors(estimate: &Isometry3<f64>) -> (f64, f64) {
        let truth = truth();
        let angle = (estimate.rotation.inverse() * truth.rotation).angle();
        let offset = estimate.translation.vector - truth.translation.vector;
        (angle.to_degrees(), offset.norm())
    }

    fn is_finite(r: &Refined) -> bool {
        let t = r.transform.to_homogeneous();
        t.iter().all(|x| x.is_finite())
            && r.alignment.fitness.is_finite()
            && r.alignment.inlier_rmse.is_finite()
    }

    const NONE: Alignment = Alignment {
        fitness: 0.0,
        inlier_rmse: 0.0,
        correspondences: 0,
    };

    #[test]
    fn recovers_a_known_transform_from_identity() {
        let mut rng = StdRng::seed_from_u64(1);
        let (target, normals) = scene(3000, &mut rng);
        // An independent sampling of the same surfaces, as a second scan would be.
        let source = source_of(&scene(3000, &mut rng).0, &mut rng);
        let tree = KdTree::new(&target);
        let options = IcpOptions::for_voxel(0.05);
        let refine = |options: &IcpOptions, threads| {
            refine_point_to_plane(
                &source,
                &tree,
                &normals,
                &Isometry3::identity(),
                options,
                threads,
            )
        };
        let refined = refine(&options, 1);
        let (degrees, metres) = errors(&refined.transform);
        assert!(refined.converged, "{refined:?}");
        assert!(degrees < 0.2 && metres < 0.005, "{degrees}° {metres} m");
        assert!(refined.alignment.fitness > 0.95, "{refined:?}");
        assert_eq!(
            refined.alignment,
            evaluate(&source, &tree, &refined.transform, options.max_distance, 1)
        );
        // A stride of a third of the points finds the same motion, scored over the stride.
        let few = IcpOptions {
            max_points: 1000,
            ..options
        };
        let strided = refine(&few, 1);
        let (degrees, metres) = errors(&strided.transform);
        assert!(degrees < 0.2 && metres < 0.005, "{degrees}° {metres} m");
        let stride: Vec<[f64; 3]> = (0..1000).map(|i| source[i * 3000 / 1000]).collect();
        assert_eq!(
            strided.alignment,
            evaluate(&stride, &tree, &strided.transform, options.max_distance, 1)
        );
        // The same bits again, and on any number of threads.
        for threads in [1, 3] {
            let again = refine(&options, threads);
            assert_eq!(again.transform, refined.transform);
            assert_eq!(again.alignment, refined.alignment);
            assert_eq!(
                evaluate_with_information(&source, &tree, &again.transform, 0.1, threads),
                evaluate_with_information(&source, &tree, &refined.transform, 0.1, 1)
            );
        }
    }

    #[test]
    fn evaluate_scores_the_truth_high_and_a_wrong_transform_low() {
        let mut rng = StdRng::seed_from_u64(2);
        let target = scene(3000, &mut rng).0;
        let source = source_of(&target, &mut rng);
        let tree = KdTree::new(&target);
        let right = evaluate(&source, &tree, &truth(), 0.1, 1);
        assert_eq!(right.fitness, 1.0);
        assert_eq!(right.correspondences, source.len());
        // Each point is within √3 · 2 mm of its own original.
        assert!(
            right.inlier_rmse > 0.0 && right.inlier_rmse < 0.0035,
            "{right:?}"
        );
        let wrong = Translation3::new(0.25, -0.25, 0.25) * truth();
        let wrong = evaluate(&source, &tree, &wrong, 0.1, 1);
        assert!(wrong.fitness < 0.2, "{wrong:?}");
    }

    #[test]
    fn information_matrix_is_open3d_formula_symmetric_and_semidefinite() {
        let mut rng = StdRng::seed_from_u64(3);
        let target: Vec<[f64; 3]> = (0..7)
            .map(|_| std::array::from_fn(|_| rng.random_range(-2.0..2.0)))
            .collect();
        // Near copies of the target points (some beyond the gate) and two far points.
        let mut source = source_of(&target, &mut rng);
        source
            .iter_mut()
            .for_each(|p| p[0] += rng.random_range(-0.4..0.4));
        source.extend([[9.0, 9.0, 9.0], [-9.0, 0.0, 0.0]]);
        let (tree, d) = (KdTree::new(&target), 0.3);
        let mut brute = Matrix6::zeros();
        let mut pairs = 0;
        for p in &source {
            let p = truth() * Point3::from(*p);
            let nearest = target
                .iter()
                .map(|q| (Point3::from(*q) - p).norm())
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((t, _)) = nearest.filter(|n| n.1 < d) {
                let mut g = Matrix3x6::zeros();
                let q = Vector3::from(target[t]);
                g.fixed_view_mut::<3, 3>(0, 0).copy_from(&-q.cross_matrix());
                g.fixed_view_mut::<3, 3>(0, 3).fill_with_identity();
                brute += g.transpose() * g;
                pairs += 1;
            }
        }
        assert!(pairs >= 3 && pairs < source.len(), "{pairs}");
        let (alignment, info) = evaluate_with_information(&source, &tree, &truth(), d, 1);
        assert!((info - brute).abs().max() < 1e-12, "{info}{brute}");
        assert_eq!(alignment, evaluate(&source, &tree, &truth(), d, 1));
        for a in 3..6 {
            assert_eq!(info[(a, a)], pairs as f64);
        }
        // On a whole scene: exactly symmetric, no negative eigenvalue beyond rounding.
        let target = scene(3000, &mut rng).0;
        let source = source_of(&target, &mut rng);
        let tree = KdTree::new(&target);
        let (alignment, info) = evaluate_with_information(&source, &tree, &truth(), 0.1, 1);
        assert_eq!(info, info.transpose());
        let eigen = info.symmetric_eigenvalues();
        assert!(eigen.min() > -1e-9 * eigen.max(), "{eigen}");
        assert_eq!(info[(3, 3)], alignment.correspondences as f64);
    }

    #[test]
    fn degenerate_inputs_neither_panic_nor_nan() {
        let options = IcpOptions::for_voxel(0.05);
        let init = Isometry3::new(Vector3::new(0.01, 0.0, -0.02), Vector3::new(0.0, 0.01, 0.0));
        let unmoved = |r: &Refined| r.transform == init && r.iterations == 0 && !r.converged;
        let empty = KdTree::new(&[]);
        let one = KdTree::new(&[[0.0, 0.0, 0.0]]);
        let up = [[0.0, 0.0, 1.0]];
        // Empty source, empty target, a lone point, nothing within the gate.
        for (source, tree, normals) in [
            (&[][..], &one, &up[..]),
            (&[[0.0, 0.0, 0.0]][..], &empty, &[][..]),
            (&[[0.0, 0.0, 0.01]][..], &one, &up[..]),
            (&[[5.0, 5.0, 5.0]][..], &one, &up[..]),
        ] {
            let r = refine_point_to_plane(source, tree, normals, &init, &options, 1);
            assert!(unmoved(&r) && is_finite(&r), "{r:?}");
            let (_, info) = evaluate_with_information(source, tree, &init, options.max_distance, 1);
            assert_eq!(info[(3, 3)], r.alignment.correspondences as f64);
        }
        let far = refine_point_to_plane(&[[5.0; 3]], &one, &up, &init, &options, 1);
        assert_eq!(far.alignment, NONE);
        for gate in [0.0, -1.0] {
            assert_eq!(evaluate(&[[0.0; 3]], &one, &init, gate, 1), NONE);
        }

        // A tilted plane (rotation about its normal and sliding along it are unobservable)
        // and a line (more so): the step is refused, not made up.
        let mut rng = StdRng::seed_from_u64(4);
        let n = Vector3::new(1.0, 2.0, 3.0).normalize();
        let u = n.cross(&Vector3::x()).normalize();
        let v = n.cross(&u);
        let plane: Vec<[f64; 3]> = (0..2000)
            .map(|_| (u * rng.random_range(-1.0..1.0) + v * rng.random_range(-1.0..1.0)).into())
            .collect();
        let line: Vec<[f64; 3]> = (0..200).map(|i| (u * (i as f64 * 0.01)).into()).collect();
        for points in [&plane, &line] {
            let tree = KdTree::new(points);
            let normals = vec![<[f64; 3]>::from(n); points.len()];
            let source: Vec<[f64; 3]> = points
                .iter()
                .map(|p| (Vector3::from(*p) + n * 0.02).into())
                .collect();
            let r = refine_point_to_plane(&source, &tree, &normals, &init, &options, 1);
            assert!(unmoved(&r) && is_finite(&r), "{r:?}");
            // Normals that noise has tilted make the system regular, if barely: any
            // answer, but a finite one.
            let noisy: Vec<[f64; 3]> = normals
                .iter()
                .map(|m| {
                    (Vector3::from(*m) + Vector3::from_fn(|_, _| rng.random_range(-1e-3..1e-3)))
                        .normalize()
                        .into()
                })
                .collect();
            let r = refine_point_to_plane(&source, &tree, &noisy, &init, &options, 1);
            assert!(is_finite(&r), "{r:?}");
        }

        // A zero kernel scale weighs nothing; an infinite one is plain least squares.
        let mut rng = StdRng::seed_from_u64(5);
        let (target, normals) = scene(1000, &mut rng);
        let tree = KdTree::new(&target);
        let source = source_of(&target, &mut rng);
        for kernel_scale in [0.0, f64::INFINITY] {
            let options = IcpOptions {
                kernel_scale,
                ..options
            };
            let r = refine_point_to_plane(&source, &tree, &normals, &init, &options, 1);
            assert!(
                is_finite(&r) && (kernel_scale > 0.0 || unmoved(&r)),
                "{r:?}"
            );
        }
    }

    #[test]
    fn outliers_do_not_spoil_the_answer() {
        let mut rng = StdRng::seed_from_u64(6);
        let (target, normals) = scene(3000, &mut rng);
        let mut source = source_of(&scene(3000, &mut rng).0, &mut rng);
        // Every fifth point thrown 0.5 to 1 m in a random direction.
        for p in source.iter_mut().step_by(5) {
            let direction = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize();
            let offset = direction * rng.random_range(0.5..1.0);
            *p = std::array::from_fn(|k| p[k] + offset[k]);
        }
        let tree = KdTree::new(&target);
        let options = IcpOptions::for_voxel(0.05);
        let refined = refine_point_to_plane(
            &source,
            &tree,
            &normals,
            &Isometry3::identity(),
            &options,
            1,
        );
        let (degrees, metres) = errors(&refined.transform);
        assert!(degrees < 0.2 && metres < 0.005, "{degrees}° {metres} m");
        // The outliers are counted out of the fitness, not the rotation or the translation.
        assert!(
            (0.75..0.9).contains(&refined.alignment.fitness),
            "{refined:?}"
        );
        // Most outliers land beyond the gate; plain least squares lets those within it (and
        // pairs made across an edge) pull, which the kernel stops.
        let plain = IcpOptions {
            kernel_scale: f64::INFINITY,
            ..options
        };
        let plain =
            refine_point_to_plane(&source, &tree, &normals, &Isometry3::identity(), &plain, 1);
        assert!(degrees < errors(&plain.transform).0, "{plain:?}");
    }
}
