//! [`Progress`]: how long runs (training, describing a dataset) tell a
//! caller how far they are, so that a command line can draw progress bars
//! and a library user can log or ignore it.

/// Receives the progress of a long run. Every method has a do-nothing
/// default.
pub trait Progress {
    /// A phase (`"training"`, `"describing"`) of `total` units begins;
    /// `done` of them are complete already (a resumed run).
    fn start(&mut self, _phase: &str, _done: usize, _total: usize) {}
    /// `done` units of the current phase are complete; `message` is a
    /// short status (the last loss).
    fn advance(&mut self, _done: usize, _message: &str) {}
    /// The current phase is over.
    fn finish(&mut self) {}
}

/// Progress that goes nowhere.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;

impl Progress for NoProgress {}
