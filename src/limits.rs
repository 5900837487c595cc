//! What the service accepts: the request limits (`/info`'s `limits`), and the checks the wire
//! decoders make against them as they decode, before anything reaches the scheduler.

use std::time::Duration;

use serde::Serialize;

use crate::core::pair::Correspondences;
use crate::core::scan::Cloud;
use crate::error::{Error, Result, StartError};

/// Request limits, advertised by `/info`.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Limits {
    /// Most correspondences in one pair.
    pub max_correspondences: usize,
    /// Most pairs in one `RegisterBatch` call.
    pub max_pairs: usize,
    /// Most bytes in one request body or gRPC message, but for clouds requests.
    pub max_body_bytes: usize,
    /// Most points in one cloud of a clouds request, as read (a file's non-finite points are
    /// dropped before it is counted); a file may declare no more than this, dropped points
    /// included, which bounds what its reader allocates before reading a point.
    pub max_cloud_points: usize,
    /// Most correspondences two scans yield with matching `both`: the network's sampled
    /// `NETWORK_N` first (so never fewer), then the other matches. Each is scored by the
    /// network, in runs of its N, and weighed by the consensus, so it bounds a clouds
    /// request's inference and solve as `max_correspondences` bounds a pair's.
    pub max_candidates: usize,
    /// Most bytes in one `/register/clouds` body or `RegisterClouds` message. Scans weigh far
    /// more than correspondences: a point takes 12 bytes in a float32 PLY, PCD or NPY file or
    /// in the protobuf message, 24 in a float64 file and about 30 as JSON text, so one
    /// million-point scan is 12 to 30 MB where a whole pair of `max_correspondences` is 1.5 MB
    /// of JSON. Raising `max_body_bytes` for them would let every `/register` body grow as
    /// large, so clouds have a limit of their own. Its default, 32 MiB, holds two scans of
    /// `max_cloud_points` as float32 files or protobuf (and about a million points in all as
    /// JSON or float64 files), and is half the default body budget, so that one such upload
    /// leaves room for others.
    pub max_cloud_body_bytes: usize,
    /// Most pairs admitted at once, queued or running; beyond it requests are shed. It bounds
    /// an admitted request's wait, so its latency under overload. A batch above it is admitted
    /// alone.
    pub max_in_flight: usize,
    /// Longest a request may take once its body is in, queueing included.
    pub request_timeout_ms: u64,
    /// Longest the whole request body may take to arrive (HTTP).
    pub body_timeout_ms: u64,
    /// Most bytes of request bodies held at once, over all requests of both transports: a
    /// body takes room as its bytes arrive (`BodyMeter`), whatever length it declares, and a
    /// request that finds no room is shed. Stalled uploads can hold no more than this, and
    /// each only what it has sent.
    pub body_budget_bytes: usize,
    /// Most connections open at once, HTTP and gRPC together; one more is closed as soon as
    /// it is accepted.
    pub max_connections: usize,
    /// Longest the request headers may take to arrive on an HTTP connection, from its opening
    /// or from the previous response on it; a slower (or idle) client is disconnected. A gRPC
    /// connection's HTTP/2 preface has as long.
    pub header_timeout_ms: u64,
    /// HTTP connections kept beyond `max_connections` for `/health` and `/ready`, one request
    /// each (`connections::PROBE_RESERVE`; not a flag).
    pub probe_connections: usize,
    /// Most parts in a `/register/clouds` form (`api::MAX_FORM_PARTS`; not a flag): more are
    /// refused at the first one beyond.
    pub max_form_parts: usize,
    /// How far into a `binary_compressed` PCD point its x, y and z must end
    /// (`formats::PCD_COORDINATES_WITHIN_BYTES`; not a flag): what comes after them is never
    /// decompressed, so a file's cost is bounded by its point count.
    pub pcd_coordinates_within_bytes: usize,
    /// The most memory a decoded request holds, per byte of its body (`api::REQUEST_MEMORY`;
    /// not a flag).
    pub request_memory: RequestMemory,
}

/// What a request holds from its first byte until its registration begins, the body and
/// everything decoded from it, counted as if no buffer were freed or reused on the way: at
/// most `*_per_body_byte` times its body, and for each `binary_compressed` PCD file part
/// `compressed_pcd_per_point_bytes` per point its header declares besides (LZF packs up to
/// 88 bytes in 3, so those points are bounded by `max_cloud_points`, not by the body).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RequestMemory {
    /// `POST /register`, gRPC `Register` and `RegisterBatch`.
    pub register_per_body_byte: usize,
    /// `POST /register/clouds` and gRPC `RegisterClouds`.
    pub clouds_per_body_byte: usize,
    pub compressed_pcd_per_point_bytes: usize,
}

impl Limits {
    pub fn request_timeout(&self) -> Duration {
        Duration::from_millis(self.request_timeout_ms)
    }

    pub fn header_timeout(&self) -> Duration {
        Duration::from_millis(self.header_timeout_ms)
    }

    pub fn body_timeout(&self) -> Duration {
        Duration::from_millis(self.body_timeout_ms)
    }

    /// Checks a decoded pair against the limits.
    pub fn check_pair(&self, values: Vec<f32>) -> Result<Correspondences> {
        self.check_pair_rows(values.len() / 6)?;
        Ok(Correspondences::new(values)?)
    }

    /// As `check_pair`, for the numbers a JSON body spells (`Correspondences::from_f64`).
    pub fn check_pair_f64(&self, values: &[f64]) -> Result<Correspondences> {
        self.check_pair_rows(values.len() / 6)?;
        Ok(Correspondences::from_f64(values)?)
    }

    /// A pair of `rows` correspondences; checked before they are kept where the format says
    /// how many there are.
    pub fn check_pair_rows(&self, rows: usize) -> Result<()> {
        let limit = self.max_correspondences;
        if rows > limit {
            return Err(Error::TooLarge {
                what: "number of correspondences".into(),
                got: rows,
                limit,
            });
        }
        Ok(())
    }

    /// Checks a decoded cloud against the limits; `what` names it ("source", "target").
    pub fn check_cloud(&self, what: &str, points: Vec<[f64; 3]>) -> Result<Cloud> {
        self.check_cloud_size(what, points.len())?;
        Ok(Cloud::new(what, points)?)
    }

    /// A cloud of `points` points; checked before they are made where the format says how
    /// many there are.
    pub fn check_cloud_size(&self, what: &str, points: usize) -> Result<()> {
        let limit = self.max_cloud_points;
        if points > limit {
            return Err(Error::TooLarge {
                what: format!("number of points in the {what} cloud"),
                got: points,
                limit,
            });
        }
        Ok(())
    }

    /// Settings that could never be met: a body the budget cannot hold would be shed forever.
    pub fn check(&self) -> Result<(), StartError> {
        for (flag, bytes) in [
            ("--max-body-bytes", self.max_body_bytes),
            ("--max-cloud-body-bytes", self.max_cloud_body_bytes),
        ] {
            if self.body_budget_bytes < bytes {
                return Err(StartError::Config(format!(
                    "--body-budget-bytes {} is below {flag} {bytes}: a body that large could never be read",
                    self.body_budget_bytes
                )));
            }
        }
        Ok(())
    }
}
