//! Judging each step at one α with its fold ECDF ([`Replay`]), the four planners' choices at
//! every judged step with their stability across consecutive steps (the rules are
//! [`super::stability`]'s), and the sweep over αs.

use super::figures::EvalFigures;
use super::folds::{FoldPools, Prepared};
use super::judgement::{
    EcdfMode, ErrorKind, EvalError, PlannerStep, PoolId, Settings, StepJudgement,
};
use super::metrics::Summary;
use super::stability::{angle_deg, oscillation, switch};
use super::trace::CellPos;
use crate::calib::holm::{Alpha, OnEmpty};
use crate::calib::prune::{StepOutcome, prune_step_into};
use crate::calib::score::Signal;
use rayon::prelude::*;

/// A step that could not be judged because its pool is empty.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Skipped {
    /// Index of the step in the input slice.
    pub step: usize,
    /// The empty pool.
    pub pool: PoolId,
}

/// A replay at one α: per-step records, skipped steps, summaries and the stability, planner and
/// validity figures
/// (index 0 is `all`, then one per category in [`Prepared::categories`] order).
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    /// The pruning settings.
    pub settings: Settings,
    /// Which ECDFs judged.
    pub mode: EcdfMode,
    /// The pool size over every episode behind each summary row (the whole pool, or with
    /// [`EcdfMode::ByCategory`] the category's pool; `all` is their sum).
    pub pool_n: Vec<usize>,
    /// One record per judged step, in input order.
    pub records: Vec<StepJudgement>,
    /// Steps skipped because their pool was empty, in input order.
    pub skipped: Vec<Skipped>,
    /// `all`, then each category.
    pub summaries: Vec<Summary>,
    /// The stability, planner and validity figures: `all`, then each category.
    pub figures: Vec<EvalFigures>,
}

impl Prepared {
    /// Judges every step with `pools` against the clean labels, calling `each` with the step's
    /// position, its judgement (`Err` with the empty pool when skipped) and the pruning outcome.
    pub(super) fn judge_each(
        &self,
        pools: &FoldPools,
        settings: Settings,
        out: &mut StepOutcome,
        mut each: impl FnMut(usize, Result<StepJudgement, Skipped>, &StepOutcome),
    ) -> Result<(), EvalError> {
        for (pos, js) in self.steps.iter().enumerate() {
            let pool = match pools.mode {
                EcdfMode::Fixed => PoolId {
                    fold: 0,
                    category: None,
                },
                mode => PoolId {
                    fold: js.fold,
                    category: (mode == EcdfMode::ByCategory).then_some(js.category),
                },
            };
            let Some(ecdf) = pools.ecdf(pool) else {
                each(
                    pos,
                    Err(Skipped {
                        step: js.source,
                        pool,
                    }),
                    out,
                );
                continue;
            };
            let range = js.start..js.start + js.len;
            let scores = &self.scores[range.clone()];
            let dist = &self.dist[range.clone()];
            prune_step_into(
                ecdf,
                Signal::Confidences(scores),
                dist,
                settings.alpha,
                settings.on_empty,
                out,
            )?;
            let clean = &self.clean[range];
            let (mut bad_n, mut bad_pruned, mut good_n, mut good_kept) = (0usize, 0, 0usize, 0);
            let mut kept = 0;
            for i in 0..js.len {
                let k = out.kept[i];
                kept += k as usize;
                match clean[i] {
                    Some(true) if scores[i] < 1.0 => {
                        bad_n += 1;
                        bad_pruned += !k as usize;
                    }
                    Some(false) => {
                        good_n += 1;
                        good_kept += k as usize;
                    }
                    _ => {}
                }
            }
            let share = |a: usize, n: usize| (n > 0).then(|| a as f64 / n as f64);
            let planner = |choice: Option<usize>| PlannerStep {
                choice,
                chosen_bad: choice.and_then(|c| clean[c]),
                distance_m: choice.and_then(|c| dist[c]),
                ..Default::default()
            };
            let planners = [
                planner(out.chosen),
                planner(js.closest),
                planner(js.argmax),
                planner(js.logged.flatten()),
            ];
            each(
                pos,
                Ok(StepJudgement {
                    step: js.source,
                    position: pos,
                    episode: js.episode,
                    category: js.category,
                    pool,
                    k: js.len,
                    kept,
                    fallback: out.fallback,
                    chosen: out.chosen,
                    closest: js.closest,
                    argmax: js.argmax,
                    logged: js.logged,
                    chosen_bad: out.chosen.and_then(|c| clean[c]),
                    bad_pruned: share(bad_pruned, bad_n),
                    good_kept: share(good_kept, good_n),
                    false_keep: bad_pruned < bad_n,
                    largest_confidence: js.largest_confidence,
                    planners,
                    path_turn_deg: None,
                }),
                out,
            );
        }
        Ok(())
    }

    /// Judges every step with the given pools (clean labels), keeping per-step records, and
    /// computes the stability, planner and validity figures.
    pub fn judge(&self, pools: &FoldPools, settings: Settings) -> Result<Replay, EvalError> {
        let rows = self.categories.len() + 1;
        let mut summaries = vec![Summary::default(); rows];
        let mut figures = vec![EvalFigures::default(); rows];
        let (mut records, mut skipped) = (Vec::new(), Vec::new());
        let mut rec_of_pos = vec![None; self.steps.len()];
        let mut out = StepOutcome::default();
        self.judge_each(pools, settings, &mut out, |pos, r, out| {
            let js = &self.steps[pos];
            let cat = js.category + 1;
            match r {
                Ok(j) => {
                    summaries[0].add(&j, None);
                    summaries[cat].add(&j, None);
                    for i in 0..js.len {
                        let f = js.start + i;
                        let (score, label) = (self.scores[f], self.clean[f]);
                        for row in [0, cat] {
                            figures[row].add_frontier(score, label, out.p_values[i]);
                        }
                    }
                    rec_of_pos[pos] = Some(records.len());
                    records.push(j);
                }
                Err(s) => {
                    summaries[0].skipped += 1;
                    summaries[cat].skipped += 1;
                    skipped.push(s);
                }
            }
        })?;
        fill_stability(self, &mut records, &rec_of_pos);
        for j in &records {
            figures[0].add_step(j);
            figures[j.category + 1].add_step(j);
        }
        for f in &mut figures {
            f.finish(settings.alpha);
        }
        Ok(Replay {
            settings,
            mode: pools.mode,
            pool_n: self.pool_sizes(pools),
            records,
            skipped,
            summaries,
            figures,
        })
    }

    /// The clean replay at one α with the fold pools of the given ECDF mode (a fixed ECDF
    /// judges through [`Prepared::judge`] with [`FoldPools::fixed`]; [`EcdfMode::Fixed`] here
    /// is an error).
    pub fn replay(&self, settings: Settings, mode: EcdfMode) -> Result<Replay, EvalError> {
        if mode == EcdfMode::Fixed {
            return Err(EvalError::of(ErrorKind::FixedWithoutEcdf));
        }
        self.judge(&self.fold_pools(None, mode), settings)
    }

    /// The pooled replay at each α (in parallel, results in `alphas` order); `progress` is
    /// called once per α finished.
    pub fn sweep(
        &self,
        alphas: &[Alpha],
        on_empty: OnEmpty,
        progress: &(dyn Fn() + Sync),
    ) -> Result<Vec<Replay>, EvalError> {
        self.sweep_with(
            &self.fold_pools(None, EcdfMode::Pooled),
            alphas,
            on_empty,
            progress,
        )
    }

    /// [`Prepared::sweep`] with the given pools (e.g. [`FoldPools::fixed`]).
    pub fn sweep_with(
        &self,
        pools: &FoldPools,
        alphas: &[Alpha],
        on_empty: OnEmpty,
        progress: &(dyn Fn() + Sync),
    ) -> Result<Vec<Replay>, EvalError> {
        alphas
            .par_iter()
            .map(|&alpha| {
                let r = self.judge(pools, Settings { alpha, on_empty });
                progress();
                r
            })
            .collect()
    }
}

fn minus(a: CellPos, b: CellPos) -> [i64; 2] {
    // Logged cells are bounded by any real grid; saturate rather than overflow on junk.
    [a[0].saturating_sub(b[0]), a[1].saturating_sub(b[1])]
}

/// Fills each record's switches, oscillations and turns by the rules of [`super::stability`]
/// (`rec_of_pos[pos]`: the record of the judged step at position `pos`, `None` when that step
/// was skipped in this replay).
fn fill_stability(p: &Prepared, records: &mut [StepJudgement], rec_of_pos: &[Option<usize>]) {
    let linked = |pos: Option<usize>| pos.and_then(|q| rec_of_pos[q]);
    // The frontier of the next step that frontier `c` of the step at `rec` matches.
    let next_of = |records: &[StepJudgement], rec: usize, c: usize| {
        p.next_match[p.steps[records[rec].position].start + c]
    };
    for r in 0..records.len() {
        let pos = records[r].position;
        let js = &p.steps[pos];
        let prev = linked(js.prev);
        let prev2 = prev.and_then(|q| linked(p.steps[records[q].position].prev));
        let next = linked(js.next);
        let agent = js.agent;
        let moved = match (prev.and_then(|q| p.steps[records[q].position].agent), agent) {
            (Some(a), Some(b)) if a != b => Some(minus(b, a)),
            _ => None,
        };
        let mut planners = records[r].planners;
        for (k, ps) in planners.iter_mut().enumerate() {
            let c2 = ps.choice;
            if let (Some(q), Some(c2)) = (prev, c2) {
                if let Some(c1) = records[q].planners[k].choice {
                    ps.switch = switch(next_of(records, q, c1), c2);
                }
            }
            if let (Some(q1), Some(q0), Some(c2)) = (prev, prev2, c2) {
                let (c0, c1) = (
                    records[q0].planners[k].choice,
                    records[q1].planners[k].choice,
                );
                if let (Some(c0), Some(c1)) = (c0, c1) {
                    ps.oscillation = oscillation(
                        c0,
                        c1,
                        c2,
                        |c| next_of(records, q0, c),
                        |m| next_of(records, q1, m),
                    );
                }
            }
            if let (Some(d), Some(a), Some(c2)) = (moved, agent, c2) {
                if let Some(cell) = p.cell[js.start + c2].filter(|cell| *cell != a) {
                    ps.turn_deg = angle_deg(d, minus(cell, a));
                }
            }
        }
        records[r].planners = planners;
        let out = match (next.and_then(|q| p.steps[records[q].position].agent), agent) {
            (Some(n), Some(a)) => Some(minus(n, a)),
            _ => None,
        };
        records[r].path_turn_deg = match (moved, out) {
            (Some(u), Some(v)) => angle_deg(u, v),
            _ => None,
        };
    }
}

#[cfg(test)]
mod tests {
    use super::super::Metric;
    use super::super::testing::{fr, settings, st};
    use super::*;
    use crate::calib::policy::Label::{Bad, NotBad};
    use crate::calib::policy::Policy;

    /// Three episodes, one step each: e1 and e2 in category c, e3 in d (B unreachable, C
    /// unlabelled).
    fn three_steps() -> Vec<crate::calib::labelled::StepRecord> {
        vec![
            st(
                "e1",
                0,
                Some("c"),
                vec![
                    fr("A", 1.0, Some(5.0), Some(NotBad)),
                    fr("B", 0.3, Some(1.0), Some(NotBad)),
                    fr("C", 0.05, Some(0.5), Some(Bad)),
                ],
            ),
            st(
                "e2",
                0,
                Some("c"),
                vec![
                    fr("A", 1.0, Some(2.0), Some(Bad)),
                    fr("B", 0.1, Some(1.0), Some(Bad)),
                ],
            ),
            st(
                "e3",
                0,
                Some("d"),
                vec![
                    fr("A", 1.0, Some(3.0), Some(NotBad)),
                    fr("B", 0.2, None, Some(Bad)),
                    fr("C", 0.9, Some(4.0), None),
                ],
            ),
        ]
    }

    #[test]
    fn hand_built_replay() {
        // Three episodes, three folds (one episode each), α = 0.5, K = 3.
        // Pool of fold(e1) = bad s<1 from e2, e3 = {0.1, 0.2}; etc.
        let steps = three_steps();
        let p = Prepared::new(&steps, Policy::Both, 3, 0).unwrap();
        assert_eq!(p.counts().labelled, 7);
        assert_eq!(p.counts().bad, 4);
        assert_eq!(p.counts().excluded_argmax, 1);
        assert_eq!(p.counts().pool_n, 3);
        let r = p.replay(settings(0.5), EcdfMode::Pooled).unwrap();
        assert_eq!(r.records.len(), 3);
        // e1: pool {0.1, 0.2}, N = 2. p(1.0) = 1/3, p(0.3) = 1/3, p(0.05) = 1.
        // Holm α = 0.5: sorted 1/3 ≤ 0.5/3? no → m = 0 → fallback keep all → closest C (0.5 m).
        let j = &r.records[0];
        assert_eq!((j.k, j.kept, j.fallback), (3, 3, true));
        assert_eq!(j.chosen, Some(2));
        assert_eq!(j.chosen_bad, Some(true));
        assert_eq!(j.bad_pruned, Some(0.0));
        assert_eq!(j.good_kept, Some(1.0));
        assert_eq!((j.closest, j.argmax), (Some(2), Some(0)));
        // e2: pool {0.05, 0.2}. p(1) = 1/3, p(0.1) = 2/3. thresholds 0.25, 0.5 → 1/3 > 0.25:
        // fallback, keep all, closest B (1 m), bad.
        let j = &r.records[1];
        assert_eq!((j.kept, j.fallback, j.chosen), (2, true, Some(1)));
        assert_eq!(j.chosen_bad, Some(true));
        assert_eq!(j.bad_pruned, Some(0.0));
        assert_eq!(j.good_kept, None);
        // e3: pool {0.05, 0.1}. p(1) = 1/3, p(0.2) = 1/3, p(0.9) = 1/3: all ≤ 0.5/3? no.
        // fallback; reachable A (3) and C (4): closest A, not bad.
        let j = &r.records[2];
        assert_eq!((j.kept, j.chosen, j.chosen_bad), (3, Some(0), Some(false)));
        assert_eq!(j.argmax, Some(0));
        let all = &r.summaries[0];
        assert_eq!(all.steps, 3);
        let close = |m: Metric, want: f64| {
            let got = all.mean(m).unwrap();
            assert!((got - want).abs() < 1e-12, "{m:?}: {got} vs {want}");
        };
        close(Metric::KeptMean, 8.0 / 3.0);
        close(Metric::ChosenBadRate, 2.0 / 3.0);
        close(Metric::SameAsClosestRate, 1.0);
        close(Metric::SameAsArgmaxRate, 1.0 / 3.0);
        assert_eq!(all.stat(Metric::GoodKeptRate).n(), 2);
        // Category rows: c = e1, e2; d = e3.
        assert_eq!(p.categories(), &["c".to_string(), "d".to_string()]);
        assert_eq!(r.summaries[1].steps, 2);
        assert_eq!(r.summaries[2].mean(Metric::ChosenBadRate), Some(0.0));

        // α = 1: e1 thresholds 1/3, 1/2, 1 → p sorted 1/3, 1/3, 1 → all kept, no fallback.
        let r = p.replay(settings(1.0), EcdfMode::Pooled).unwrap();
        assert!(!r.records[0].fallback);
        // e3 with the pooled ECDF vs by category: d's pool from other folds is empty → skipped.
        let rc = p.replay(settings(0.5), EcdfMode::ByCategory).unwrap();
        assert_eq!(rc.skipped.len(), 1);
        assert_eq!(rc.skipped[0].step, 2);
        assert_eq!(rc.summaries[0].skipped, 1);
        assert_eq!(rc.summaries[2].skipped, 1);
        // e1 judged with category c's other-fold pool = {0.1} (e2 only).
        assert_eq!(
            rc.records[0].pool,
            PoolId {
                fold: p.fold_of_episode(0),
                category: Some(0)
            }
        );
        assert_eq!(rc.pool_n, vec![3, 2, 1]);
    }

    #[test]
    fn a_fixed_ecdf_judges_every_step_whatever_its_episode() {
        // The steps of hand_built_replay, judged with one outside pool {0.5, 0.6, 0.7, 0.8}
        // (N = 4, unlike their own pool's 3): p(1.0) = p(0.9) = 1/5, every other score p = 1.
        // At α = 0.9 Holm's thresholds are 0.3, 0.45, 0.9 for K = 3 and 0.45, 0.9 for K = 2.
        let steps = three_steps();
        let p = Prepared::new(&steps, Policy::Both, 3, 0).unwrap();
        let fixed = crate::calib::ecdf::Ecdf::from_scores(vec![0.6, 0.5, 0.8, 0.7]).unwrap();
        let pools = FoldPools::fixed(fixed);
        let r = p.judge(&pools, settings(0.9)).unwrap();
        assert_eq!(r.mode, EcdfMode::Fixed);
        // No fold, no skip: even e3's category, empty by category, is judged.
        assert!(r.skipped.is_empty());
        assert_eq!(p.counts().pool_n, 3);
        assert_eq!(r.pool_n, vec![4, 4, 4]);
        for j in &r.records {
            assert_eq!(
                j.pool,
                PoolId {
                    fold: 0,
                    category: None
                }
            );
        }
        // e1: A rejected (1/5 ≤ 0.3), B stops (1 > 0.45): A alone kept and chosen.
        let j = &r.records[0];
        assert_eq!((j.kept, j.fallback, j.chosen), (1, false, Some(0)));
        assert_eq!(
            (j.chosen_bad, j.bad_pruned, j.good_kept),
            (Some(false), Some(1.0), Some(0.5))
        );
        // e2: A rejected (1/5 ≤ 0.45), B stops: A kept, chosen, labelled bad.
        let j = &r.records[1];
        assert_eq!((j.kept, j.chosen, j.chosen_bad), (1, Some(0), Some(true)));
        assert_eq!((j.bad_pruned, j.good_kept), (Some(1.0), None));
        // e3: A and C rejected (1/5 ≤ 0.3, 1/5 ≤ 0.45): both kept, A the closer.
        let j = &r.records[2];
        assert_eq!((j.kept, j.chosen, j.chosen_bad), (2, Some(0), Some(false)));
        assert_eq!((j.bad_pruned, j.good_kept), (Some(1.0), Some(1.0)));
        let all = &r.summaries[0];
        assert_eq!(all.mean(Metric::KeptMean), Some(4.0 / 3.0));
        assert_eq!(all.mean(Metric::ChosenBadRate), Some(1.0 / 3.0));
        // The bad p-values (s < 1) are against the fixed pool: 1 for all three.
        assert_eq!(r.figures[0].bad_p_values(), &[1.0, 1.0, 1.0]);
        // A sweep with the same pools gives the same replay at the same α.
        let sw = p.sweep_with(
            &pools,
            &[Alpha::new(0.9).unwrap()],
            OnEmpty::KeepAll,
            &|| {},
        );
        assert_eq!(sw.unwrap()[0], r);
        // The mode alone cannot judge: there is no ECDF in it.
        let err = p.replay(settings(0.9), EcdfMode::Fixed).unwrap_err();
        assert!(err.to_string().contains("FoldPools::fixed"), "{err}");
    }
}
