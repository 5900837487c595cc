//! The panic guard around every registration an inference thread runs.

use std::panic::{AssertUnwindSafe, catch_unwind};

use crate::error::{Error, Result};

/// The text of a caught panic, for the log.
fn panic_message(payload: &(dyn std::any::Any + Send)) -> &str {
    payload
        .downcast_ref::<&str>()
        .copied()
        .or_else(|| payload.downcast_ref::<String>().map(String::as_str))
        .unwrap_or("non-string panic payload")
}

/// `work`, with a panic turned into `Error::Internal`: no input may take an inference thread
/// down. The sessions stay usable: onnxruntime reports its failures as errors, not panics, so
/// a panic can only come from the solver or the scans' preprocessing, which keep no state
/// between calls.
pub(super) fn guarded<T, E: Into<Error>>(
    model: &str,
    work: impl FnOnce() -> Result<T, E>,
) -> Result<T> {
    match catch_unwind(AssertUnwindSafe(work)) {
        Ok(answer) => answer.map_err(Into::into),
        Err(payload) => {
            let message = panic_message(payload.as_ref());
            tracing::error!(model, panic = message, "registration panicked");
            Err(Error::Internal)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::error::Error as CoreError;

    #[test]
    fn a_panic_becomes_the_calls_internal_error_and_the_thread_goes_on() {
        let answer = guarded::<u32, Error>("m", || panic!("index out of bounds"));
        assert!(matches!(answer, Err(Error::Internal)));
        let answer = guarded::<u32, Error>("m", || panic!("{}", String::from("formatted")));
        assert!(matches!(answer, Err(Error::Internal)));
        assert_eq!(guarded::<_, Error>("m", || Ok(7)).unwrap(), 7);
        // The core's own failure reaches the request as the same failure.
        let failed = guarded::<u32, _>("m", || Err(CoreError::Inference("run".into())));
        assert!(matches!(failed, Err(Error::Inference(m)) if m == "run"));
    }
}
