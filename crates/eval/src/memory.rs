//! The process's peak resident memory, per engine run: Linux keeps the high-water mark in
//! `/proc/self/status` (`VmHWM`) and resets it when `5` is written to `/proc/self/clear_refs`.
//! Elsewhere (or in a sandbox that forbids the reset) the figures are absent or cumulative,
//! which [`peak_mib`] and the report say.

use std::sync::atomic::{AtomicBool, Ordering};

static RESET_WORKS: AtomicBool = AtomicBool::new(true);

/// Resets the peak to the current resident size, so the next [`peak_mib`] is the peak since.
pub fn reset_peak() {
    if std::fs::write("/proc/self/clear_refs", "5").is_err() {
        RESET_WORKS.store(false, Ordering::Relaxed);
    }
}

/// Whether every reset so far worked (otherwise the peaks are since the process started).
pub fn resets_work() -> bool {
    RESET_WORKS.load(Ordering::Relaxed)
}

/// The peak resident memory since the last reset, MiB; None where `/proc` has no `VmHWM`.
pub fn peak_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}
