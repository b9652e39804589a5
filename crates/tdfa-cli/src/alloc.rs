//! The allocator's one tuning: freed memory is handed back to the system
//! with a reset (Linux `MADV_FREE`: the pages stay mapped and are taken
//! back only under memory pressure) instead of a decommit (`MADV_DONTNEED`:
//! the next touch of each page faults and the kernel zeroes it).
//!
//! A training step allocates and frees the autograd graph's intermediates,
//! gigabytes of them; with decommits half of a `paper` step's time was the
//! kernel zeroing fresh pages (`perf`), and the step took 35.6 s against
//! 26.6 s with resets (`tdfa bench --preset paper --case training`,
//! docs/benchmarks.md). The resident size counts reset pages until the
//! kernel takes them, so the peak it reports is higher; the memory is
//! still the system's to reclaim.
//!
//! `MIMALLOC_PURGE_DECOMMITS` in the environment wins over this.

/// mimalloc v3's `mi_option_purge_decommits`: the sixth entry of
/// `mi_option_e` in `mimalloc.h` (libmimalloc-sys builds v3; its named
/// constants follow v2's numbering, where this option has another index).
const PURGE_DECOMMITS: libmimalloc_sys::mi_option_t = 5;

/// Sets purges to resets unless the environment says otherwise. Call it
/// first in `main`, before any thread starts.
// The option is set through mimalloc's C interface; `main` is the only
// caller, before rayon's pool or any other thread exists.
#[allow(unsafe_code)]
pub(crate) fn tune() {
    if std::env::var_os("MIMALLOC_PURGE_DECOMMITS").is_some() {
        return;
    }
    // SAFETY: `mi_option_set` takes an option index and a value by value
    // and touches only mimalloc's option table; mimalloc documents it as
    // not thread-safe, and it runs before any other thread of the process.
    unsafe { libmimalloc_sys::mi_option_set(PURGE_DECOMMITS, 0) }
}

#[cfg(test)]
mod tests {
    /// The option at the index has purge_decommits' default (1), and
    /// tuning sets it to 0. (That it is the option that matters shows in
    /// the page faults: docs/benchmarks.md.)
    #[test]
    #[allow(unsafe_code)]
    fn tuning_sets_purge_decommits_to_zero() {
        if std::env::var_os("MIMALLOC_PURGE_DECOMMITS").is_some() {
            eprintln!("skipped: MIMALLOC_PURGE_DECOMMITS is set");
            return;
        }
        // SAFETY: reads mimalloc's option table (tests may run in
        // parallel; reads of an int-sized value are benign here).
        let before = unsafe { libmimalloc_sys::mi_option_get(super::PURGE_DECOMMITS) };
        super::tune();
        // SAFETY: as above.
        let after = unsafe { libmimalloc_sys::mi_option_get(super::PURGE_DECOMMITS) };
        assert_eq!((before, after), (1, 0));
    }
}
