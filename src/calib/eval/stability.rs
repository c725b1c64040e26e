//! Stability of the planners' choices across consecutive steps, open loop: matching frontiers
//! from one step to the next and turning angles, as pure functions, and the rules of switches,
//! A → B → A oscillations and turns that [`super::judge`] fills into each
//! [`StepJudgement`](super::StepJudgement).
//!
//! - **Consecutive steps**: two judged steps of one episode adjacent in its logged order; an
//!   unjudged step between them (flagged, unlabelled, or skipped for an empty pool) breaks the
//!   pair ([`Prepared`](super::Prepared) links them).
//! - **Matching** ([`match_frontiers`]): by `key` when both steps key every frontier, otherwise
//!   by the same image, one to one, each frontier taking the first unmatched one in input order.
//! - **Switch** at t′ for the pair (t, t′): both choices non-null and t's choice has a match m at
//!   t′; a switch when t′'s choice ≠ m.
//! - **Oscillation** at t″ for the triple (t, t′, t″): all three choices non-null, t's choice c has
//!   a match m′ at t′ and m′ a match m″ at t″; an oscillation when c′ ≠ m′ and c″ = m″.
//! - **Turn** at t: t has a consecutive previous step whose agent cell differs from t's, and a
//!   choice whose cell differs from t's agent cell: the angle between the last move and the
//!   direction to the choice ([`angle_deg`]).
//! - **Path turn** at t (the logged path, no planner): t has consecutive steps on both sides and
//!   both logged moves into and out of t are non-zero: the angle between them.

/// Matches the frontiers of a step (`from`) to those of the next (`to`): `out[i]` is the
/// frontier of `to` that frontier `i` of `from` matches. By key when every frontier of both
/// steps has one, otherwise by image; one to one, each taking the first unmatched candidate in
/// input order. A frontier without the identity in use matches nothing. Keys and images come
/// one per frontier (equal lengths per step).
///
/// ```
/// use ptp_calib::calib::eval::stability::match_frontiers;
/// let mut out = Vec::new();
/// // Keys on both sides: 7 ↔ 7, 9 ↔ 9, 8 has no partner (images ignored).
/// match_frontiers(&[Some(7), Some(8), Some(9)], &[Some(1), Some(1), Some(1)],
///                 &[Some(9), Some(7)], &[Some(1), Some(2)], &mut out);
/// assert_eq!(out, vec![Some(1), None, Some(0)]);
/// // A key missing on one side: by image, one to one in input order.
/// match_frontiers(&[None, Some(8)], &[Some(5), Some(5)],
///                 &[Some(8), Some(8)], &[Some(5), Some(6)], &mut out);
/// assert_eq!(out, vec![Some(0), None]);
/// ```
pub fn match_frontiers<K: PartialEq, I: PartialEq>(
    from_keys: &[Option<K>],
    from_images: &[Option<I>],
    to_keys: &[Option<K>],
    to_images: &[Option<I>],
    out: &mut Vec<Option<usize>>,
) {
    debug_assert_eq!(from_keys.len(), from_images.len());
    debug_assert_eq!(to_keys.len(), to_images.len());
    let by_key = from_keys.iter().all(Option::is_some) && to_keys.iter().all(Option::is_some);
    let mut taken = vec![false; to_keys.len()];
    out.clear();
    for (key, image) in from_keys.iter().zip(from_images) {
        let m = if by_key {
            (0..taken.len()).find(|&j| !taken[j] && key.is_some() && *key == to_keys[j])
        } else {
            (0..taken.len()).find(|&j| !taken[j] && image.is_some() && *image == to_images[j])
        };
        if let Some(j) = m {
            taken[j] = true;
        }
        out.push(m);
    }
}

/// The angle in degrees, in [0, 180], between two grid vectors; `None` when either is zero.
/// Exact at 0°, 90° and 180° (integer dot and cross products).
///
/// ```
/// use ptp_calib::calib::eval::stability::angle_deg;
/// assert_eq!(angle_deg([0, 1], [1, 0]), Some(90.0));
/// assert_eq!(angle_deg([0, 2], [0, -5]), Some(180.0));
/// assert_eq!(angle_deg([3, 3], [1, 1]), Some(0.0));
/// assert!((angle_deg([0, 1], [1, 1]).unwrap() - 45.0).abs() < 1e-12);
/// assert_eq!(angle_deg([0, 0], [1, 1]), None);
/// ```
pub fn angle_deg(u: [i64; 2], v: [i64; 2]) -> Option<f64> {
    if u == [0, 0] || v == [0, 0] {
        return None;
    }
    let (u0, u1, v0, v1) = (u[0] as i128, u[1] as i128, v[0] as i128, v[1] as i128);
    let dot = u0 * v0 + u1 * v1;
    let cross = (u0 * v1 - u1 * v0).abs();
    Some(if cross == 0 {
        if dot > 0 { 0.0 } else { 180.0 }
    } else if dot == 0 {
        90.0
    } else {
        (cross as f64).atan2(dot as f64).to_degrees()
    })
}

/// The switch rule for a pair of consecutive steps with non-null choices: `m` is the frontier of
/// the second step that the first step's choice matches, `c2` the second step's choice. A switch
/// when `c2 ≠ m`; `None` (the pair does not count) when the first choice has no match.
///
/// ```
/// use ptp_calib::calib::eval::stability::switch;
/// assert_eq!(switch(Some(2), 2), Some(false));
/// assert_eq!(switch(Some(2), 0), Some(true));
/// assert_eq!(switch(None, 0), None);
/// ```
pub fn switch(m: Option<usize>, c2: usize) -> Option<bool> {
    m.map(|m| c2 != m)
}

/// The A → B → A rule for a triple of consecutive steps with non-null choices `c0`, `c1`, `c2`:
/// `next0(i)` is the frontier of the second step that frontier `i` of the first matches, `next1`
/// the same from the second step to the third. With m′ = next0(c0) and m″ = next1(m′) both
/// defined, an oscillation when `c1 ≠ m′` and `c2 = m″`; otherwise the triple does not count.
///
/// ```
/// use ptp_calib::calib::eval::stability::oscillation;
/// let same = |i: usize| Some(i); // every frontier matches the one at its own position
/// assert_eq!(oscillation(0, 1, 0, same, same), Some(true)); // A → B → A
/// assert_eq!(oscillation(0, 0, 0, same, same), Some(false)); // stayed
/// assert_eq!(oscillation(0, 1, 2, same, same), Some(false)); // A → B → C
/// assert_eq!(oscillation(0, 1, 0, |_| None, same), None); // A left the map
/// ```
pub fn oscillation(
    c0: usize,
    c1: usize,
    c2: usize,
    next0: impl Fn(usize) -> Option<usize>,
    next1: impl Fn(usize) -> Option<usize>,
) -> Option<bool> {
    let m1 = next0(c0)?;
    let m2 = next1(m1)?;
    Some(c1 != m1 && c2 == m2)
}
