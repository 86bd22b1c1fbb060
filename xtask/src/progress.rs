//! The progress bar every training command draws: one bar per phase (a pre-training stage, a fine-tune) with
//! its loss, learning rate and frames/s, and information lines printed above it.

use calico_train::{Observer, PhaseSummary, StepRecord};
use indicatif::{ProgressBar, ProgressStyle};

/// An [`Observer`] that draws the bar.
#[derive(Default)]
pub struct Bars {
    bar: Option<ProgressBar>,
}

impl Bars {
    /// Ends the current bar (it stays on screen).
    pub fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish();
        }
    }
}

impl<F> Observer<F> for Bars {
    fn phase_started(&mut self, phase: &str, start_step: u64, total_steps: u64) {
        self.finish();
        let bar = ProgressBar::new(total_steps);
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix:>12} {bar:30} {pos}/{len} [{elapsed_precise} < {eta}] {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_prefix(phase.to_string());
        bar.set_position(start_step);
        self.bar = Some(bar);
    }

    fn step(&mut self, r: &StepRecord<F>) {
        if let Some(b) = &self.bar {
            b.set_position(r.step);
            b.set_message(format!(
                "loss {:.4}  lr {:.2e}  {:.2} frames/s",
                r.loss, r.lr, r.frames_per_s
            ));
        }
    }

    fn phase_finished(&mut self, _summary: &PhaseSummary) {
        self.finish();
    }

    fn message(&mut self, text: &str) {
        match &self.bar {
            Some(b) => b.println(text),
            None => println!("{text}"),
        }
    }
}
