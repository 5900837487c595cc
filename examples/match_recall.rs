//! Bounded FPFH matching against exact matching on one scan pair with a reference pose
//! (BENCHMARKS.md#scans-matching): per budget of checks, the time of both directions on one
//! thread against the exact search's, the share of exact nearest neighbours found, and the
//! inliers (within THR metres under the pose) among the forward and the mutual matches.
//!
//!     cargo run --release --example match_recall -- SRC TGT VOXEL THR POSE.txt 128,256,512
use detarnet::core::scan::kdtree::{KdTree, Walk};
use detarnet::core::scan::{Cloud, FPFH_BINS, Preprocessing, Scan, formats, never_abandoned};
use std::time::Instant;

fn load(path: &str) -> Cloud {
    let bytes = std::fs::read(path).unwrap();
    let f = formats::Format::from_name(path);
    Cloud::new("c", formats::read_points(&bytes, f, 10_000_000).unwrap()).unwrap()
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (src, tgt, voxel) = (&a[1], &a[2], a[3].parse::<f64>().unwrap());
    let thr: f64 = a[4].parse().unwrap();
    let gt: Vec<f64> = std::fs::read_to_string(&a[5])
        .unwrap()
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    let checks: Vec<usize> = a[6].split(',').map(|v| v.parse().unwrap()).collect();
    let p = Preprocessing::for_voxel(voxel);
    let t0 = Instant::now();
    let s = Scan::new(&load(src), [0.0; 3], &p, 1, &never_abandoned).unwrap();
    let t = Scan::new(&load(tgt), [0.0; 3], &p, 1, &never_abandoned).unwrap();
    let prep = t0.elapsed().as_secs_f64();
    let (ts, tt) = (KdTree::new(s.fpfh()), KdTree::new(t.fpfh()));
    let (sq, tq) = (s.fpfh(), t.fpfh());
    let inl = |i: usize, j: usize| {
        let x = s.points()[i];
        let y = t.points()[j];
        let mut d2 = 0.0;
        for r in 0..3 {
            let v = gt[4 * r] * x[0] + gt[4 * r + 1] * x[1] + gt[4 * r + 2] * x[2] + gt[4 * r + 3]
                - y[r];
            d2 += v * v;
        }
        d2 < thr * thr
    };
    // Every query's match in `tree`: exact for 0 checks, else within `c`.
    let lookups =
        |queries: &[[f64; FPFH_BINS]], tree: &KdTree<FPFH_BINS>, c: usize| -> Vec<(usize, f64)> {
            let mut walk = Walk::default();
            queries
                .iter()
                .map(|q| {
                    let n = if c == 0 {
                        tree.nearest(q, f64::INFINITY)
                    } else {
                        tree.nearest_within_checks(q, c, &mut walk)
                    }
                    .unwrap();
                    (n.index, n.distance2)
                })
                .collect()
        };
    let run = |c: usize| {
        let t0 = Instant::now();
        let (f, b) = (lookups(sq, &tt, c), lookups(tq, &ts, c));
        (f, b, t0.elapsed().as_secs_f64())
    };
    let (ef, eb, et) = run(0);
    let stats = |f: &[(usize, f64)], b: &[(usize, f64)]| {
        let fin = f.iter().enumerate().filter(|(i, n)| inl(*i, n.0)).count();
        let bin = b.iter().enumerate().filter(|(j, n)| inl(n.0, *j)).count();
        let mutual: Vec<usize> = f
            .iter()
            .enumerate()
            .filter(|(i, n)| b[n.0].0 == *i)
            .map(|(i, _)| i)
            .collect();
        let min = mutual.iter().filter(|&&i| inl(i, f[i].0)).count();
        (fin, bin, mutual.len(), min)
    };
    let (fi, bi, m, mi) = stats(&ef, &eb);
    println!(
        "voxels {} {} prep {:.2}s | exact {:.3}s fwd_inl {} bwd_inl {} mutual {} mutual_inl {}",
        s.len(),
        t.len(),
        prep,
        et,
        fi,
        bi,
        m,
        mi
    );
    for &c in &checks {
        let (f, b, dt) = run(c);
        let same = f.iter().zip(&ef).filter(|(x, y)| x.0 == y.0).count()
            + b.iter().zip(&eb).filter(|(x, y)| x.0 == y.0).count();
        let (fi, bi, m, mi) = stats(&f, &b);
        println!(
            "checks {c:5} {:.3}s ({:.1}x) nn_recall {:.3} fwd_inl {} bwd_inl {} mutual {} mutual_inl {}",
            dt,
            et / dt,
            same as f64 / (ef.len() + eb.len()) as f64,
            fi,
            bi,
            m,
            mi
        );
    }
}
