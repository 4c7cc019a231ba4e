//! Training progress: a bar with losses and ETA on a terminal, a log line every `log_every`
//! steps otherwise.

use super::trainer::StepLosses;
use std::io::IsTerminal;

/// A progress bar on a terminal, periodic log lines otherwise.
pub(crate) struct Progress {
    bar: Option<indicatif::ProgressBar>,
    lines: bool,
}

impl Progress {
    pub(crate) fn new(total: u64, start: u64, quiet: bool) -> Self {
        let tty = std::io::stderr().is_terminal();
        let bar = (!quiet && tty).then(|| {
            let b = indicatif::ProgressBar::new(total);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
                )
                .expect("valid template"),
            );
            b.set_position(start);
            b
        });
        Self {
            bar,
            lines: !quiet && !tty,
        }
    }

    pub(crate) fn tick(&self, step: u64, l: &StepLosses) {
        if let Some(b) = &self.bar {
            b.set_position(step);
            if step.is_multiple_of(10) {
                b.set_message(format!(
                    "diff {:.4} commit {:.4} inv {:.4} codes {}",
                    l.diffusion, l.commitment, l.inverse, l.codes_used
                ));
            }
        }
    }

    pub(crate) fn log(&self, step: u64, l: &StepLosses) {
        if self.lines {
            eprintln!(
                "step {step}: diff {:.4} commit {:.4} inv {:.4} codes {}",
                l.diffusion, l.commitment, l.inverse, l.codes_used
            );
        }
    }

    pub(crate) fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
    }
}
