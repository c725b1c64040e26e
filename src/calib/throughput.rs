//! How fast labelling goes: steps per hour, time per step (median and a small histogram), steps
//! finished per day and an expected finish date, from when each annotator first saved each step
//! and how long it took them (opening the step to its first save).
//!
//! A **step** here is one annotator finishing one step (a label for each of its frontiers): a
//! step that needs two annotators is two steps of work. **Steps per hour** divide the steps by
//! the hours spent on them, where a step that was open longer than [`STEP_SECONDS_CAP`] (the
//! annotator was away) counts as that cap; the median and the histogram use the times as they
//! are. Days are UTC days. The **expected finish** divides the work left by the pace of the last
//! [`PACE_DAYS`] days (fewer when labelling began later).
//!
//! ```
//! use ptp_calib::calib::throughput::{WorkRecord, throughput};
//! let day = 86_400_000;
//! let w = |who: &str, at: i64, s: f64| WorkRecord {
//!     annotator: who.into(), step_id: at, first_saved_at_ms: at, seconds: Some(s) };
//! let work = vec![w("ana", 10 * day, 30.0), w("ana", 10 * day + 1, 90.0), w("ben", 11 * day, 60.0)];
//! let t = throughput(&work, 6, 11 * day + 5);
//! assert_eq!(t.annotators[0].steps, 2);
//! assert_eq!(t.annotators[0].steps_per_hour, Some(60.0)); // 2 steps in 2 minutes
//! assert_eq!(t.annotators[0].median_seconds, Some(60.0));
//! assert_eq!(t.days.len(), 2);
//! // 3 steps over the 2 days since labelling began: 1.5 a day; 6 left: 4 more days.
//! assert_eq!(t.forecast.per_day, Some(1.5));
//! assert_eq!(t.forecast.finish_day, Some(15));
//! ```

use std::collections::BTreeMap;

/// Longest time a step counts for in steps per hour, in seconds: 10 minutes.
pub const STEP_SECONDS_CAP: f64 = 600.0;

/// Days of recent work the expected finish is paced on.
pub const PACE_DAYS: i64 = 7;

/// Milliseconds in a day.
pub const DAY_MS: i64 = 86_400_000;

/// Upper edges of the time-per-step histogram's bins, in seconds (the last bin has none).
pub const BIN_EDGES: [f64; 7] = [5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0];

/// One annotator's finished step.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkRecord {
    /// The annotator's name.
    pub annotator: String,
    /// The step's database id.
    pub step_id: i64,
    /// When they first saved it (Unix ms).
    pub first_saved_at_ms: i64,
    /// Seconds from opening it to that save (`None`: not recorded, e.g. labels imported).
    pub seconds: Option<f64>,
}

/// The time-per-step histogram: counts per bin of [`BIN_EDGES`], one more for the open last bin.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Histogram {
    /// Steps per bin, `BIN_EDGES.len() + 1` of them.
    pub counts: Vec<u64>,
}

impl Histogram {
    fn of(seconds: &[f64]) -> Self {
        let mut counts = vec![0; BIN_EDGES.len() + 1];
        for s in seconds {
            counts[BIN_EDGES.iter().take_while(|e| *s >= **e).count()] += 1;
        }
        Histogram { counts }
    }

    /// The bins' labels, e.g. `<5 s`, `5–10 s`, `≥5 min`.
    pub fn labels() -> Vec<String> {
        let t = |s: f64| {
            if s >= 60.0 {
                format!("{} min", s / 60.0)
            } else {
                format!("{s} s")
            }
        };
        let mut out = vec![format!("<{}", t(BIN_EDGES[0]))];
        for w in BIN_EDGES.windows(2) {
            let (a, b) = (t(w[0]), t(w[1]));
            // `5–10 s`, `1–2 min`, `30 s–1 min`.
            let a = match (a.strip_suffix(" s"), b.ends_with(" s")) {
                (Some(n), true) => n.to_string(),
                _ => match (a.strip_suffix(" min"), b.ends_with(" min")) {
                    (Some(n), true) => n.to_string(),
                    _ => a,
                },
            };
            out.push(format!("{a}–{b}"));
        }
        out.push(format!("≥{}", t(BIN_EDGES[BIN_EDGES.len() - 1])));
        out
    }
}

/// One annotator's pace.
#[derive(Debug, Clone, PartialEq)]
pub struct AnnotatorPace {
    /// The annotator.
    pub annotator: String,
    /// Steps finished.
    pub steps: u64,
    /// Steps per hour of (capped) labelling time; `None` without a recorded time.
    pub steps_per_hour: Option<f64>,
    /// Median seconds per step; `None` without a recorded time.
    pub median_seconds: Option<f64>,
    /// Their time-per-step histogram.
    pub histogram: Histogram,
}

/// Steps finished on one UTC day.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DayCount {
    /// Days since 1970-01-01.
    pub day: i64,
    /// Steps finished that day, by everyone.
    pub steps: u64,
    /// The same per annotator, by name (only those with a step that day).
    pub by_annotator: BTreeMap<String, u64>,
}

/// When labelling will be done at the recent pace.
#[derive(Debug, Clone, PartialEq)]
pub struct Forecast {
    /// Steps of work left (annotators still needed, summed over steps).
    pub remaining: u64,
    /// Steps finished per day over the pace window (`None` before any step).
    pub per_day: Option<f64>,
    /// Days the pace window spans (at most [`PACE_DAYS`]).
    pub window_days: i64,
    /// Days still needed at that pace (`Some(0.0)` when nothing is left).
    pub days_left: Option<f64>,
    /// The UTC day it should be done on, in days since 1970-01-01.
    pub finish_day: Option<i64>,
}

/// Everything the progress page shows of the pace.
#[derive(Debug, Clone, PartialEq)]
pub struct Throughput {
    /// Per annotator, by name.
    pub annotators: Vec<AnnotatorPace>,
    /// Everyone's steps together (`annotator` is empty).
    pub overall: AnnotatorPace,
    /// Steps per day, oldest first (days without a step are left out).
    pub days: Vec<DayCount>,
    /// The expected finish.
    pub forecast: Forecast,
}

/// The median of unsorted values.
pub fn median(values: &[f64]) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => None,
        n if n % 2 == 1 => Some(v[n / 2]),
        n => Some((v[n / 2 - 1] + v[n / 2]) / 2.0),
    }
}

fn pace(annotator: &str, work: &[&WorkRecord]) -> AnnotatorPace {
    // A negative or non-finite time (a clock step back) is no time at all.
    let seconds: Vec<f64> = work
        .iter()
        .filter_map(|w| w.seconds)
        .filter(|s| s.is_finite())
        .map(|s| s.max(0.0))
        .collect();
    let capped: f64 = seconds.iter().map(|s| s.min(STEP_SECONDS_CAP)).sum();
    let timed = seconds.len() as f64;
    AnnotatorPace {
        annotator: annotator.to_string(),
        steps: work.len() as u64,
        steps_per_hour: (capped > 0.0).then(|| timed * 3600.0 / capped),
        median_seconds: median(&seconds),
        histogram: Histogram::of(&seconds),
    }
}

/// The pace of `work` with `remaining` steps of work left, as of `now_ms`.
pub fn throughput(work: &[WorkRecord], remaining: u64, now_ms: i64) -> Throughput {
    let mut by_name: BTreeMap<&str, Vec<&WorkRecord>> = BTreeMap::new();
    for w in work {
        by_name.entry(w.annotator.as_str()).or_default().push(w);
    }
    let annotators = by_name.iter().map(|(n, w)| pace(n, w)).collect();
    let all: Vec<&WorkRecord> = work.iter().collect();
    let mut days: BTreeMap<i64, DayCount> = BTreeMap::new();
    for w in work {
        let day = w.first_saved_at_ms.div_euclid(DAY_MS);
        let d = days.entry(day).or_insert_with(|| DayCount {
            day,
            steps: 0,
            by_annotator: BTreeMap::new(),
        });
        d.steps += 1;
        *d.by_annotator.entry(w.annotator.clone()).or_default() += 1;
    }
    let today = now_ms.div_euclid(DAY_MS);
    let forecast = match days.keys().next() {
        None => Forecast {
            remaining,
            per_day: None,
            window_days: 0,
            days_left: (remaining == 0).then_some(0.0),
            finish_day: (remaining == 0).then_some(today),
        },
        Some(&first) => {
            // The window: the last PACE_DAYS days up to today, not before the first step.
            let from = (today - PACE_DAYS + 1).max(first).min(today);
            let window_days = today - from + 1;
            let recent: u64 = days.range(from..=today).map(|(_, d)| d.steps).sum();
            let per_day = recent as f64 / window_days as f64;
            let days_left = if remaining == 0 {
                Some(0.0)
            } else {
                (per_day > 0.0).then(|| remaining as f64 / per_day)
            };
            Forecast {
                remaining,
                per_day: Some(per_day),
                window_days,
                days_left,
                // Finishing within today is today; 0.2 days past today is tomorrow.
                finish_day: days_left.map(|d| today + d.ceil() as i64),
            }
        }
    };
    Throughput {
        annotators,
        overall: pace("", &all),
        days: days.into_values().collect(),
        forecast,
    }
}

/// A day number as `YYYY-MM-DD`.
pub fn day_text(day: i64) -> String {
    // Days since 1970-01-01 to a civil date (Howard Hinnant's algorithm).
    let z = day + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn w(who: &str, at: i64, s: Option<f64>) -> WorkRecord {
        WorkRecord {
            annotator: who.into(),
            step_id: at,
            first_saved_at_ms: at,
            seconds: s,
        }
    }

    #[test]
    fn nothing_done_yet() {
        let t = throughput(&[], 10, 5 * DAY_MS);
        assert!(t.annotators.is_empty() && t.days.is_empty());
        assert_eq!(t.overall.steps, 0);
        assert_eq!(t.overall.steps_per_hour, None);
        assert_eq!(t.overall.median_seconds, None);
        assert_eq!(
            t.forecast,
            Forecast {
                remaining: 10,
                per_day: None,
                window_days: 0,
                days_left: None,
                finish_day: None
            }
        );
        // Nothing to do is done today.
        let t = throughput(&[], 0, 5 * DAY_MS);
        assert_eq!(
            (t.forecast.days_left, t.forecast.finish_day),
            (Some(0.0), Some(5))
        );
    }

    #[test]
    fn steps_per_hour_caps_an_abandoned_step_and_the_median_does_not() {
        let work = [
            w("ana", 1, Some(20.0)),
            w("ana", 2, Some(40.0)),
            // Left open overnight: counts as 10 minutes an hour, and sits in the last bin.
            w("ana", 3, Some(50_000.0)),
            // Imported labels: a step, without a time.
            w("ana", 4, None),
            // A clock stepped back: no time, not a negative one.
            w("ana", 5, Some(-3.0)),
        ];
        let t = throughput(&work, 0, 0);
        let a = &t.annotators[0];
        assert_eq!(a.steps, 5);
        // 4 timed steps in 20 + 40 + 600 + 0 seconds.
        assert_eq!(a.steps_per_hour, Some(4.0 * 3600.0 / 660.0));
        assert_eq!(a.median_seconds, Some(30.0));
        assert_eq!(a.histogram.counts, vec![1, 0, 0, 1, 1, 0, 0, 1]);
        assert_eq!(t.overall.steps, 5);
    }

    #[test]
    fn histogram_bins_and_their_labels() {
        let h = Histogram::of(&[
            0.0, 4.99, 5.0, 9.0, 10.0, 59.0, 60.0, 119.0, 299.0, 300.0, 1e9,
        ]);
        assert_eq!(h.counts, vec![2, 2, 1, 0, 1, 2, 1, 2]);
        assert_eq!(
            Histogram::labels(),
            [
                "<5 s",
                "5–10 s",
                "10–20 s",
                "20–30 s",
                "30 s–1 min",
                "1–2 min",
                "2–5 min",
                "≥5 min"
            ]
        );
        assert_eq!(Histogram::labels().len(), h.counts.len());
    }

    #[test]
    fn per_day_and_the_forecast_at_the_last_weeks_pace() {
        let d = DAY_MS;
        let mut work = Vec::new();
        // Day 0: 70 steps (long before the window); days 20..=26: 2 a day, ana and ben.
        for i in 0..70 {
            work.push(w("ana", i, Some(10.0)));
        }
        for day in 20..=26 {
            work.push(w("ana", day * d + 5, Some(10.0)));
            work.push(w("ben", day * d + 9, Some(10.0)));
        }
        let t = throughput(&work, 21, 26 * d + 100);
        assert_eq!(t.days.len(), 8);
        assert_eq!((t.days[0].day, t.days[0].steps), (0, 70));
        assert_eq!(t.days[7].by_annotator["ben"], 1);
        assert_eq!(t.forecast.window_days, 7);
        assert_eq!(t.forecast.per_day, Some(2.0));
        assert_eq!(t.forecast.days_left, Some(10.5));
        assert_eq!(t.forecast.finish_day, Some(37));
        // A quiet week: no pace, no date.
        let t = throughput(&work[..70], 21, 26 * d);
        assert_eq!(t.forecast.per_day, Some(0.0));
        assert_eq!((t.forecast.days_left, t.forecast.finish_day), (None, None));
        // Labelling began yesterday: the window is those two days.
        let t = throughput(&work[70..72], 3, 21 * d);
        assert_eq!(t.forecast.window_days, 2);
        assert_eq!(t.forecast.per_day, Some(1.0));
        assert_eq!(t.forecast.finish_day, Some(24));
    }

    #[test]
    fn day_numbers_as_dates() {
        assert_eq!(day_text(0), "1970-01-01");
        assert_eq!(day_text(59), "1970-03-01");
        assert_eq!(day_text(11_016), "2000-02-29");
        assert_eq!(day_text(19_782), "2024-02-29");
        assert_eq!(day_text(-1), "1969-12-31");
        assert_eq!(
            day_text(1_700_000_000_000 / DAY_MS),
            crate::provenance::rfc3339_seconds(1_700_000_000_000)[..10]
        );
    }
}
