//! Milliseconds per stage of a request, in its answer and its `server-timing` header.

use std::time::Duration;

use serde::Serialize;

use super::pb;
use crate::core::clouds::CloudsResult;
use crate::service::Registered;

/// Milliseconds per stage, as in the response and the `server-timing` header.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TimingMs {
    pub decode: f64,
    pub queue: f64,
    /// Scans to correspondences: clouds answers only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preprocessing: Option<f64>,
    pub inference: f64,
    pub solve: f64,
    pub total: f64,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl TimingMs {
    pub fn new(registered: &Registered, decode: Duration, total: Duration) -> Self {
        TimingMs {
            decode: ms(decode),
            queue: ms(registered.queue_time),
            preprocessing: None,
            inference: ms(registered.inference_time),
            solve: ms(registered.result.solve_time),
            total: ms(total),
        }
    }

    /// A clouds answer's: the result's own stages, and the caller's `decode`, `queue` (zero
    /// where nothing queues, offline) and `total`.
    pub fn clouds(
        result: &CloudsResult,
        decode: Duration,
        queue: Duration,
        total: Duration,
    ) -> Self {
        TimingMs {
            decode: ms(decode),
            queue: ms(queue),
            preprocessing: Some(ms(result.preprocessing_time)),
            inference: ms(result.inference_time),
            solve: ms(result.pair.solve_time),
            total: ms(total),
        }
    }

    /// The `server-timing` header's value.
    pub fn server_timing(&self) -> String {
        let stages = [
            ("decode", Some(self.decode)),
            ("queue", Some(self.queue)),
            ("preprocessing", self.preprocessing),
            ("inference", Some(self.inference)),
            ("solve", Some(self.solve)),
            ("total", Some(self.total)),
        ];
        let timed = stages
            .iter()
            .filter_map(|(name, ms)| ms.map(|ms| format!("{name};dur={ms:.3}")));
        timed.collect::<Vec<_>>().join(", ")
    }

    pub(super) fn to_pb(self) -> pb::Timing {
        pb::Timing {
            decode: self.decode,
            queue: self.queue,
            preprocessing: self.preprocessing,
            inference: self.inference,
            solve: self.solve,
            total: self.total,
        }
    }
}
