//! Small helpers shared by the layers: clocks, ids, hashes and locks.

use sha2::{Digest, Sha256};
use std::sync::{Mutex, MutexGuard};
use std::time::{SystemTime, UNIX_EPOCH};

/// Lock `m`, also when a thread panicked while holding it.
///
/// For the in-memory state of the metrics, the progress hub and the adjustment sessions:
/// every change to it is one step that leaves it whole (a counter incremented, an event
/// appended), so a panic elsewhere in the holder's code cannot leave it half-changed, and
/// refusing the lock for ever after (`lock().unwrap()` on a poisoned mutex) would only turn
/// one failed request into a dead `/metrics` and dead event streams.
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Milliseconds since the Unix epoch (the store's time unit).
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// RFC 3339 text (UTC, millisecond precision) of a store timestamp.
pub fn rfc3339(ms: i64) -> String {
    let t = time::OffsetDateTime::from_unix_timestamp_nanos(ms as i128 * 1_000_000)
        .unwrap_or(time::OffsetDateTime::UNIX_EPOCH);
    let t = t
        .replace_nanosecond((ms.rem_euclid(1000) as u32) * 1_000_000)
        .unwrap_or(t);
    t.format(&time::format_description::well_known::Rfc3339)
        .unwrap_or_default()
}

/// Lower-case hex SHA-256 of some bytes.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// A fresh, unguessable resource id (UUID v4, simple form, with a type prefix so ids of
/// different resources are never confused in logs or support tickets).
pub fn new_id(prefix: &str) -> String {
    format!("{prefix}_{}", uuid::Uuid::new_v4().simple())
}

/// Whether `id` is of the form [`new_id`] gives: `<prefix>_` and 32 lowercase hex digits.
pub fn is_id(id: &str, prefix: &str) -> bool {
    id.strip_prefix(prefix)
        .and_then(|rest| rest.strip_prefix('_'))
        .is_some_and(|hex| {
            hex.len() == 32 && hex.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
        })
}

#[cfg(test)]
mod tests {
    use super::lock;
    use std::sync::Mutex;

    /// A panic while the lock is held does not make the state unreachable.
    #[test]
    fn a_poisoned_lock_is_still_taken() {
        let m = Mutex::new(1);
        let r = std::panic::catch_unwind(|| {
            let _g = m.lock().unwrap();
            panic!("a handler panicked while holding the lock");
        });
        assert!(r.is_err() && m.is_poisoned());
        *lock(&m) += 1;
        assert_eq!(*lock(&m), 2);
    }

    #[test]
    fn rfc3339_has_millis_and_utc() {
        assert_eq!(
            super::rfc3339(1_700_000_000_123),
            "2023-11-14T22:13:20.123Z"
        );
    }
}
