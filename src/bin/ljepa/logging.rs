//! Logging set-up of the `ljepa` binary.

/// Logs to stderr through `tracing`, around the progress bar that is showing
/// (`progress::LogWriter`); `RUST_LOG` sets the filter (default `info`).
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(libero_jepa::progress::LogWriter)
        // colours for a terminal only: a log file or a CI capture gets plain text
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}
