//! Provenance: the tool's name and version, the clock, and the one way this crate writes a
//! time.
//!
//! Every artifact names the tool that wrote it ([`tool_name`]) and when ([`Clock`]). Code whose
//! output must be reproducible takes a [`Clock`] (or the time it produces) from its caller, so
//! tests and reruns can fix it with [`Clock::Fixed`]; everything else asks [`Clock::System`].
//! Times are Unix milliseconds, the unit of every `*_ms` column, and are written in RFC 3339
//! UTC (or a form of it made for one place: [`utc_display`], [`compact_utc`]).
//!
//! ```
//! use ptp_calib::provenance::{Clock, compact_utc, rfc3339_millis, utc_display};
//! let clock = Clock::Fixed(1_700_000_000_123);
//! assert_eq!(clock.now_ms(), 1_700_000_000_123);
//! assert_eq!(clock.rfc3339(), "2023-11-14T22:13:20Z");
//! assert_eq!(rfc3339_millis(clock.now_ms()), "2023-11-14T22:13:20.123Z");
//! assert_eq!(utc_display(clock.now_ms()), "2023-11-14 22:13:20 UTC");
//! assert_eq!(compact_utc(clock.now_ms()), "20231114T221320");
//! ```

use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// `ptp-calib <version>`: the `tool` of every artifact this crate writes.
///
/// ```
/// assert!(ptp_calib::provenance::tool_name().starts_with("ptp-calib "));
/// ```
pub fn tool_name() -> String {
    format!("ptp-calib {}", env!("CARGO_PKG_VERSION"))
}

/// Where "now" comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Clock {
    /// The system's wall clock.
    #[default]
    System,
    /// Always this Unix time in milliseconds (tests, reproducible outputs).
    Fixed(i64),
}

impl Clock {
    /// Now, as Unix milliseconds (0 for a system clock set before 1970).
    pub fn now_ms(&self) -> i64 {
        match self {
            Clock::System => SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map(|d| d.as_millis() as i64)
                .unwrap_or(0),
            Clock::Fixed(ms) => *ms,
        }
    }

    /// Now in RFC 3339 UTC with seconds precision (`2023-11-14T22:13:20Z`).
    pub fn rfc3339(&self) -> String {
        rfc3339_seconds(self.now_ms())
    }
}

/// The system clock's now as Unix milliseconds.
pub fn now_ms() -> i64 {
    Clock::System.now_ms()
}

/// The system clock's now in RFC 3339 UTC, seconds precision: the `created_at` of artifacts.
pub fn now_rfc3339() -> String {
    Clock::System.rfc3339()
}

/// Unix milliseconds as a `SystemTime` (times before 1970 are taken as 1970).
fn system_time(ms: i64) -> SystemTime {
    UNIX_EPOCH + Duration::from_millis(ms.max(0) as u64)
}

/// RFC 3339 UTC with seconds precision (`2023-11-14T22:13:20Z`).
pub fn rfc3339_seconds(ms: i64) -> String {
    humantime::format_rfc3339_seconds(system_time(ms)).to_string()
}

/// RFC 3339 UTC with milliseconds (`2023-11-14T22:13:20.123Z`).
pub fn rfc3339_millis(ms: i64) -> String {
    humantime::format_rfc3339_millis(system_time(ms)).to_string()
}

/// `2023-11-14 22:13:20 UTC`, for people reading a page or a table.
pub fn utc_display(ms: i64) -> String {
    let s = rfc3339_seconds(ms);
    s.replace('T', " ").replace('Z', " UTC")
}

/// `20231114T221320`, for names of files and folders.
pub fn compact_utc(ms: i64) -> String {
    rfc3339_seconds(ms)
        .chars()
        .filter(|c| c.is_ascii_digit() || *c == 'T')
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_before_1970_are_the_epoch() {
        assert_eq!(rfc3339_seconds(-5), "1970-01-01T00:00:00Z");
        assert_eq!(rfc3339_millis(0), "1970-01-01T00:00:00.000Z");
    }

    #[test]
    fn the_system_clock_moves_and_a_fixed_one_does_not() {
        let a = Clock::System.now_ms();
        assert!(a > 1_600_000_000_000, "{a}");
        assert_eq!(Clock::Fixed(7).now_ms(), 7);
        assert_eq!(Clock::Fixed(7).rfc3339(), "1970-01-01T00:00:00Z");
    }
}
