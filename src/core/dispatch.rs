//! Where the heavy loops run (the consensus, the scans' preprocessing): the x86-64-v3 copy
//! where the CPU has AVX2, and the split of a loop over scoped helper threads.

/// Runs `work` compiled for x86-64-v3 (AVX2, POPCNT, BMI1: every x86 server CPU since 2013)
/// where the CPU has it, else as built for the baseline target: 4-wide f64 and 8-wide f32
/// vectors for the residual and compatibility loops, one instruction per popcount for
/// second-order compatibility. `work` and the helpers it calls are `#[inline(always)]` so that
/// they compile into the AVX2 copy. Only instruction selection differs: the hot loops are
/// independent IEEE operations in a fixed order, and Rust never fuses a multiply and an add on
/// its own, so both give the same bits (`consensus_is_the_same_on_every_cpu`).
#[inline(always)]
#[allow(unsafe_code)]
pub(crate) fn with_fastest_instructions<T>(work: impl FnOnce() -> T) -> T {
    #[cfg(target_arch = "x86_64")]
    if avx2_available() {
        // SAFETY: `with_avx2` needs the features `avx2_available` has just checked.
        return unsafe { with_avx2(work) };
    }
    work()
}

#[cfg(target_arch = "x86_64")]
pub(crate) fn avx2_available() -> bool {
    std::is_x86_feature_detected!("avx2")
        && std::is_x86_feature_detected!("popcnt")
        && std::is_x86_feature_detected!("bmi1")
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,popcnt,bmi1")]
pub(crate) fn with_avx2<T>(work: impl FnOnce() -> T) -> T {
    work()
}

/// `work(part)` for each of `parts` parts, in part order, through [`in_threads`]. Each part
/// runs through `with_fastest_instructions` again, since a closure that `std::thread` calls is
/// compiled on its own, outside the caller's AVX2 copy.
#[inline(always)]
pub(crate) fn in_parts<T: Send>(parts: usize, work: impl Fn(usize) -> T + Sync) -> Vec<T> {
    if parts <= 1 {
        return vec![work(0)];
    }
    in_threads(parts, |part| {
        with_fastest_instructions(
            #[inline(always)]
            || work(part),
        )
    })
}

/// `work(part)` for each of `parts` parts, in part order: part 0 on this thread, the others on
/// scoped helper threads, as built for the baseline target.
pub(crate) fn in_threads<T: Send>(parts: usize, work: impl Fn(usize) -> T + Sync) -> Vec<T> {
    if parts <= 1 {
        return vec![work(0)];
    }
    std::thread::scope(|scope| {
        let work = &work;
        let helpers: Vec<_> = (1..parts)
            .map(|part| scope.spawn(move || work(part)))
            .collect();
        let mut results = vec![work(0)];
        results.extend(helpers.into_iter().map(|helper| {
            helper
                .join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
        }));
        results
    })
}
