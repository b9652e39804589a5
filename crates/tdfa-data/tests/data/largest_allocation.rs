//! The test binary's allocator: the system's, recording the largest single
//! request, so that the cut-and-flipped-input tests can assert that no
//! malformed header made a reader allocate what it claimed.

// A `GlobalAlloc` is unsafe by definition; this one only forwards to the
// system allocator and keeps a maximum.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Recording;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded unchanged to `System`.
unsafe impl GlobalAlloc for Recording {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: the caller upholds `alloc`'s contract, passed on as is.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        // SAFETY: as for `alloc`; `ptr` came from this allocator.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Recording = Recording;

/// The largest single allocation any test in this binary has asked for so
/// far (bytes). Tests run in parallel: the bound a test asserts must hold
/// for all of them (none of them legitimately allocates 64 MiB at once).
pub(crate) fn largest() -> usize {
    LARGEST.load(Ordering::Relaxed)
}

/// The bound the malformed-input tests assert: far above any real sample
/// here (the TI bag is 4 MB), far below what a hostile header could claim.
pub(crate) const BOUND: usize = 64 << 20;
