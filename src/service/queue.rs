//! The hand-off between async request handlers and the inference threads.
//!
//! Its length is bounded by admission ([`crate::service::Engine::try_admit`]), before any
//! decoding, so that shedding stays cheap. Batching lives here because only the queue sees
//! which waiting jobs share a model and an `N` and can therefore run as one tensor.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crate::error::{Error, Result};

/// Jobs that may share one batch have equal keys; a job without a key runs alone, in a batch
/// of its own, as soon as a worker takes it.
pub trait Batchable {
    type Key: PartialEq;
    fn key(&self) -> Option<Self::Key>;
    fn enqueued(&self) -> Instant;
}

/// How a worker forms a batch: up to `max_size` jobs of one key, waiting at most `window`
/// after the oldest job arrived for others to join. `max_size = 1` is a plain session pool.
#[derive(Debug, Clone, Copy)]
pub struct Batching {
    pub max_size: usize,
    pub window: Duration,
}

pub struct JobQueue<J> {
    state: Mutex<State<J>>,
    arrived: Condvar,
}

struct State<J> {
    jobs: VecDeque<J>,
    closed: bool,
}

impl<J: Batchable> Default for JobQueue<J> {
    fn default() -> Self {
        Self::new()
    }
}

impl<J: Batchable> JobQueue<J> {
    pub fn new() -> Self {
        JobQueue {
            state: Mutex::new(State {
                jobs: VecDeque::new(),
                closed: false,
            }),
            arrived: Condvar::new(),
        }
    }

    fn lock(&self) -> MutexGuard<'_, State<J>> {
        // A worker that panicked mid-operation leaves the deque itself consistent.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Enqueues `jobs` together; returns the queue depth after the push.
    pub fn push_all(&self, jobs: Vec<J>) -> Result<usize> {
        let mut state = self.lock();
        if state.closed {
            return Err(Error::ShuttingDown);
        }
        state.jobs.extend(jobs);
        let depth = state.jobs.len();
        drop(state);
        self.arrived.notify_all();
        Ok(depth)
    }

    pub fn depth(&self) -> usize {
        self.lock().jobs.len()
    }

    /// Stops admitting jobs; workers drain what is queued, then [`JobQueue::next_batch`] ends.
    pub fn close(&self) {
        self.lock().closed = true;
        self.arrived.notify_all();
    }

    /// Blocks for the next batch; `None` once the queue is closed and empty.
    pub fn next_batch(&self, batching: Batching) -> Option<Vec<J>> {
        let mut state = self.lock();
        let first = loop {
            if let Some(job) = state.jobs.pop_front() {
                break job;
            }
            if state.closed {
                return None;
            }
            state = self.arrived.wait(state).unwrap_or_else(|p| p.into_inner());
        };
        let Some(key) = first.key() else {
            return Some(vec![first]);
        };
        let until = first.enqueued() + batching.window;
        let mut batch = vec![first];
        loop {
            let mut i = 0;
            while i < state.jobs.len() && batch.len() < batching.max_size {
                if state.jobs[i].key().as_ref() == Some(&key) {
                    batch.extend(state.jobs.remove(i));
                } else {
                    i += 1;
                }
            }
            let now = Instant::now();
            if batch.len() >= batching.max_size || now >= until || state.closed {
                return Some(batch);
            }
            state = self
                .arrived
                .wait_timeout(state, until - now)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    /// A job of key `.0`; key 0 stands for none.
    #[derive(Debug, PartialEq)]
    struct J(u32, Instant);

    impl Batchable for J {
        type Key = u32;
        fn key(&self) -> Option<u32> {
            (self.0 != 0).then_some(self.0)
        }
        fn enqueued(&self) -> Instant {
            self.1
        }
    }

    fn keys(batch: &[J]) -> Vec<u32> {
        batch.iter().map(|j| j.0).collect()
    }

    #[test]
    fn a_closed_queue_refuses_jobs_but_drains_queued_ones() {
        let q = JobQueue::new();
        let now = Instant::now();
        assert_eq!(q.push_all(vec![J(1, now), J(1, now)]).unwrap(), 2);
        q.close();
        assert!(matches!(
            q.push_all(vec![J(1, now)]),
            Err(Error::ShuttingDown)
        ));
        let batching = Batching {
            max_size: 1,
            window: Duration::ZERO,
        };
        assert_eq!(q.depth(), 2);
        assert!(q.next_batch(batching).is_some());
        assert!(q.next_batch(batching).is_some());
        assert!(q.next_batch(batching).is_none());
    }

    #[test]
    fn batches_only_equal_keys_up_to_max_size() {
        let q = JobQueue::new();
        let now = Instant::now();
        q.push_all([1, 2, 1, 1, 2, 1].map(|k| J(k, now)).into())
            .unwrap();
        let batching = Batching {
            max_size: 3,
            window: Duration::ZERO,
        };
        assert_eq!(keys(&q.next_batch(batching).unwrap()), [1, 1, 1]);
        assert_eq!(keys(&q.next_batch(batching).unwrap()), [2, 2]);
        assert_eq!(keys(&q.next_batch(batching).unwrap()), [1]);
        q.close();
        assert!(q.next_batch(batching).is_none());
    }

    #[test]
    fn a_job_without_a_key_runs_alone_at_once() {
        let q = JobQueue::new();
        let now = Instant::now();
        q.push_all([0, 1, 0, 1, 0].map(|k| J(k, now)).into())
            .unwrap();
        let batching = Batching {
            max_size: 4,
            window: Duration::from_secs(30),
        };
        // Neither waits out the window nor takes another job along, keyless or not.
        assert_eq!(keys(&q.next_batch(batching).unwrap()), [0]);
        q.close();
        assert_eq!(keys(&q.next_batch(batching).unwrap()), [1, 1]);
        assert_eq!(keys(&q.next_batch(batching).unwrap()), [0]);
        assert_eq!(keys(&q.next_batch(batching).unwrap()), [0]);
        assert!(q.next_batch(batching).is_none());
    }

    #[test]
    fn window_lets_a_later_job_join() {
        let q = Arc::new(JobQueue::new());
        q.push_all(vec![J(7, Instant::now())]).unwrap();
        let pusher = {
            let q = q.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(20));
                q.push_all(vec![J(7, Instant::now())]).unwrap();
            })
        };
        let batching = Batching {
            max_size: 2,
            window: Duration::from_secs(30),
        };
        // Returns as soon as the batch is full, long before the window ends.
        assert_eq!(keys(&q.next_batch(batching).unwrap()), [7, 7]);
        pusher.join().unwrap();
    }
}
