//! Progress bars for the facade's long runs (indicatif; drawn on stderr
//! only when it is a terminal, so logs and pipes stay clean).

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A [`tdfa::Progress`] that draws one bar per phase.
#[derive(Default)]
pub(crate) struct Bars {
    bar: Option<ProgressBar>,
    /// A prefix naming what runs (`TDFANet (tiny)`).
    label: String,
}

impl Bars {
    /// Bars labelled `label`.
    pub(crate) fn new(label: &str) -> Self {
        Self {
            bar: None,
            label: label.to_string(),
        }
    }
}

impl tdfa::Progress for Bars {
    fn start(&mut self, phase: &str, done: usize, total: usize) {
        self.finish();
        let bar = ProgressBar::with_draw_target(Some(total as u64), ProgressDrawTarget::stderr());
        let template = "{prefix} {msg:>24} [{bar:30}] {pos}/{len} {elapsed}<{eta}";
        if let Ok(style) = ProgressStyle::with_template(template) {
            bar.set_style(style.progress_chars("=> "));
        }
        bar.set_prefix(format!("{}: {phase}", self.label));
        bar.set_position(done as u64);
        bar.reset_eta();
        self.bar = Some(bar);
    }

    fn advance(&mut self, done: usize, message: &str) {
        if let Some(bar) = &self.bar {
            bar.set_position(done as u64);
            if !message.is_empty() {
                bar.set_message(message.to_string());
            }
        }
    }

    fn finish(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish_and_clear();
        }
    }
}

impl Drop for Bars {
    fn drop(&mut self) {
        tdfa::Progress::finish(self);
    }
}
