//! Progress bars and log lines on one terminal.
//!
//! A bar redraws its line in place; a log line written to stderr meanwhile lands in the middle
//! of it and the next redraw leaves half a bar above the log. So every `tracing` line goes
//! through [`LogWriter`], which hides the bar that is showing (if any) for the one write and
//! draws it again after. Only one write is ever made under the bar's lock, and nothing logs
//! inside it, so a log from any thread (a rayon worker in the middle of an evaluation) waits
//! for at most one other line, never for work that is itself waiting on the log.

use std::io::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// The bar log lines go around: the last one made visible by [`Shown::new`] (with its guard's
/// number), until its guard is dropped.
static SHOWN: Mutex<Option<(u64, ProgressBar)>> = Mutex::new(None);
static NEXT_GUARD: AtomicU64 = AtomicU64::new(0);

/// A bar of `len` steps drawn to stderr in `template` (indicatif's syntax), or a hidden one
/// when `visible` is false (`--no-progress`, tests), shown until the guard is dropped. Where
/// stderr is not a terminal (a batch job writing a log file) indicatif draws nothing, so a
/// visible bar logs its position instead, once a minute (`log_position_every`).
pub fn bar(len: u64, template: &str, visible: bool) -> (ProgressBar, Shown) {
    let bar = if visible {
        ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr())
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    if visible && !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        log_position_every(&bar, log_interval());
    }
    let shown = Shown::new(&bar);
    (bar, shown)
}

/// How often a bar that cannot be drawn logs its position: `LJEPA_PROGRESS_EVERY` seconds
/// (tests use a fraction), else 60; read once per process.
fn log_interval() -> std::time::Duration {
    static EVERY: std::sync::OnceLock<std::time::Duration> = std::sync::OnceLock::new();
    *EVERY.get_or_init(|| {
        let secs = std::env::var("LJEPA_PROGRESS_EVERY")
            .ok()
            .and_then(|v| v.parse::<f64>().ok())
            .filter(|s| s.is_finite() && *s > 0.0)
            .unwrap_or(60.0);
        std::time::Duration::from_secs_f64(secs)
    })
}

/// Logs `progress: pos/len (percent) message` for `bar` every `every` from a thread of its own,
/// until the bar finishes or is dropped (the thread holds only a weak reference).
pub(crate) fn log_position_every(bar: &ProgressBar, every: std::time::Duration) {
    let weak = bar.downgrade();
    let started = std::time::Instant::now();
    std::thread::spawn(move || loop {
        std::thread::sleep(every);
        let Some(b) = weak.upgrade() else { return };
        if b.is_finished() {
            return;
        }
        let (pos, len) = (b.position(), b.length().unwrap_or(0));
        let percent = if len > 0 {
            100.0 * pos as f64 / len as f64
        } else {
            0.0
        };
        tracing::info!(
            "progress: {pos}/{len} ({percent:.0} %) after {:.0} s {}",
            started.elapsed().as_secs_f64(),
            b.message()
        );
    });
}

/// While alive, log lines are written around `bar`; dropping it (or the bar finishing)
/// restores plain writes.
pub struct Shown(u64);

impl Shown {
    /// Routes log lines around `bar` until this guard is dropped.
    pub fn new(bar: &ProgressBar) -> Self {
        let id = NEXT_GUARD.fetch_add(1, Ordering::Relaxed);
        *SHOWN.lock().unwrap_or_else(|e| e.into_inner()) = Some((id, bar.clone()));
        Self(id)
    }
}

impl Drop for Shown {
    fn drop(&mut self) {
        let mut shown = SHOWN.lock().unwrap_or_else(|e| e.into_inner());
        // a later bar may have replaced this one: leave that in place
        if shown.as_ref().is_some_and(|(id, _)| *id == self.0) {
            *shown = None;
        }
    }
}

/// `tracing_subscriber`'s writer for stderr: each event is collected whole, then written in
/// one call, around the bar that is showing.
#[derive(Clone, Copy, Default)]
pub struct LogWriter;

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for LogWriter {
    type Writer = LogLine;

    fn make_writer(&'a self) -> Self::Writer {
        LogLine(Vec::with_capacity(256))
    }
}

/// One event's text, written to stderr when dropped.
pub struct LogLine(Vec<u8>);

impl Write for LogLine {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for LogLine {
    fn drop(&mut self) {
        if self.0.is_empty() {
            return;
        }
        // the bar is cloned out so that SHOWN is not held while the bar's own lock is taken
        let bar = SHOWN
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .as_ref()
            .map(|(_, b)| b.clone());
        let write = || {
            let _ = std::io::stderr().lock().write_all(&self.0);
        };
        match bar {
            Some(bar) if !bar.is_finished() && !bar.is_hidden() => bar.suspend(write),
            _ => write(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Log lines from several threads while the bar advances, and from a rayon worker while
    /// the main thread waits for it (an evaluation between training steps): all return.
    #[test]
    fn logs_from_other_threads_while_a_bar_shows_do_not_block() {
        let (bar, shown) = bar(1000, "{bar:20} {pos}/{len}", true);
        std::thread::scope(|s| {
            for t in 0..4 {
                s.spawn(move || {
                    for i in 0..25 {
                        let mut line = LogLine(Vec::new());
                        writeln!(line, "progress test: thread {t} line {i}").unwrap();
                    }
                });
            }
            for _ in 0..1000 {
                bar.inc(1);
            }
        });
        let from_worker = rayon::join(
            || {
                let mut line = LogLine(Vec::new());
                writeln!(line, "progress test: from a worker").unwrap();
                1
            },
            || 2,
        );
        assert_eq!(from_worker, (1, 2));
        assert!(SHOWN
            .lock()
            .unwrap()
            .as_ref()
            .is_some_and(|(id, _)| *id == shown.0));
        drop(shown);
        assert!(SHOWN.lock().unwrap().is_none());
        bar.finish_and_clear();
    }
}
