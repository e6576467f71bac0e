//! Fault injection for the resume tests: the named points where a resumable job makes its
//! progress durable. Compiled only into test builds (the cargo feature `crash-points`).

#[cfg(feature = "crash-points")]
use std::collections::HashMap;
#[cfg(feature = "crash-points")]
use std::path::PathBuf;
#[cfg(feature = "crash-points")]
use std::{fs, io::Write};

/// The armed crash points (`LJEPA_CRASH_AT`, `LJEPA_CRASH_LOG`), read once; None when neither
/// variable is set.
#[cfg(feature = "crash-points")]
struct CrashPoints {
    at: Option<(String, usize)>,
    log: Option<PathBuf>,
    seen: std::sync::Mutex<HashMap<String, usize>>,
}

#[cfg(feature = "crash-points")]
fn crash_points() -> Option<&'static CrashPoints> {
    static ARMED: std::sync::OnceLock<Option<CrashPoints>> = std::sync::OnceLock::new();
    ARMED
        .get_or_init(|| {
            let at = std::env::var("LJEPA_CRASH_AT").ok().and_then(|v| {
                let (n, k) = v.rsplit_once('#')?;
                Some((n.to_string(), k.parse().ok()?))
            });
            let log = std::env::var_os("LJEPA_CRASH_LOG").map(PathBuf::from);
            (at.is_some() || log.is_some()).then(|| CrashPoints {
                at,
                log,
                seen: std::sync::Mutex::new(HashMap::new()),
            })
        })
        .as_ref()
}

/// Fault injection for the resume tests (tests/finetune_resume.rs, tests/libero_extract.rs,
/// tests/task_match.rs, tests/plan_cli.rs), compiled only with the `crash-points` feature, which
/// only test builds turn on (Cargo.toml: the package's dev-dependency on itself); the product's
/// `cargo build --release` has none and reads neither variable. Every place where a resumable
/// job makes progress durable calls this with a stable name (`write:<file>` before a temporary
/// is renamed into place, `renamed:<file>` after, …). With `LJEPA_CRASH_AT=<name>#<n>` the
/// process aborts the n-th time it reaches `<name>` — no destructors, no flushing, as under
/// `kill -9`; with `LJEPA_CRASH_LOG=<file>` every point reached is appended to that file, so a
/// test can enumerate them and crash at each. Without either variable it costs one cached
/// environment lookup.
#[cfg(feature = "crash-points")]
pub(crate) fn crash_point(name: &str) {
    let Some(a) = crash_points() else { return };
    let Ok(mut seen) = a.seen.lock() else { return };
    let n = seen.entry(name.to_string()).or_insert(0);
    *n += 1;
    if let Some(log) = &a.log {
        if let Ok(mut f) = fs::OpenOptions::new().create(true).append(true).open(log) {
            let _ = writeln!(f, "{name}#{n}");
        }
    }
    if a.at.as_ref().is_some_and(|(at, k)| at == name && k == n) {
        std::process::abort();
    }
}

/// Without the `crash-points` feature (the product's build): nothing.
#[cfg(not(feature = "crash-points"))]
#[inline(always)]
pub(crate) fn crash_point(_name: &str) {}

/// Whether a crash point is armed: writers that could leave a torn record split their write in
/// two only then.
#[cfg(feature = "crash-points")]
pub(crate) fn crash_points_armed() -> bool {
    crash_points().is_some()
}

/// Without the `crash-points` feature: never.
#[cfg(not(feature = "crash-points"))]
#[inline(always)]
pub(crate) fn crash_points_armed() -> bool {
    false
}
