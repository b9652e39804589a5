//! End-to-end tests across the tdfa crates live in `tests/tests/`; this
//! library is empty. The first of them checks the workspace's layering
//! rules (docs/ARCHITECTURE.md) against every crate's manifest.
