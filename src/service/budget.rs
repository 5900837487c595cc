//! The body budget: room taken in whole KiB as a body's bytes arrive, given back when the
//! body is dropped.

use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::error::{Error, Result};

/// Room in the body budget taken as a body arrives (an HTTP body, a gRPC message), held while
/// it is read and decoded: each byte read is counted, in whole KiB, until it is dropped, so a
/// body holds only what it has sent, whatever it declares.
pub struct BodyMeter {
    budget: Arc<Semaphore>,
    bytes: usize,
    room: Option<OwnedSemaphorePermit>,
}

impl BodyMeter {
    /// A meter that has counted nothing yet, taking its room from `budget`.
    pub(super) fn new(budget: Arc<Semaphore>) -> Self {
        BodyMeter {
            budget,
            bytes: 0,
            room: None,
        }
    }

    /// Counts `n` more bytes of the body; `Overloaded` once the budget has no room for them
    /// (the body is then refused, and what it held is given back when it is dropped).
    pub fn count(&mut self, n: usize) -> Result<()> {
        self.bytes = self.bytes.saturating_add(n);
        let held = self.room.as_ref().map_or(0, |r| r.num_permits());
        let more = self.bytes.div_ceil(1024).saturating_sub(held);
        if more == 0 {
            return Ok(());
        }
        let room = u32::try_from(more)
            .ok()
            .and_then(|kib| self.budget.clone().try_acquire_many_owned(kib).ok())
            .ok_or(Error::Overloaded)?;
        match &mut self.room {
            Some(held) => held.merge(room),
            None => self.room = Some(room),
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_body_meter_takes_whole_kib_as_bytes_arrive_and_gives_them_back_when_dropped() {
        let budget = Arc::new(Semaphore::new(4));
        let meter = || BodyMeter {
            budget: budget.clone(),
            bytes: 0,
            room: None,
        };
        let mut first = meter();
        first.count(1).unwrap();
        first.count(1023).unwrap();
        assert_eq!(budget.available_permits(), 3);
        first.count(1).unwrap();
        assert_eq!(budget.available_permits(), 2);
        let mut second = meter();
        second.count(2048).unwrap();
        assert!(matches!(second.count(1), Err(Error::Overloaded)));
        assert!(matches!(meter().count(usize::MAX), Err(Error::Overloaded)));
        drop((first, second));
        assert_eq!(budget.available_permits(), 4);
    }
}
