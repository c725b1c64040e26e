//! `ptp-calib agreement [--json]`: inter-annotator agreement (docs: agreement JSON).

use super::{Ctx, open_existing};
use crate::calib::agreement::{Agreement, AgreementOptions, agreement};
use clap::Args;
use std::fmt::Write;

/// `agreement`.
#[derive(Debug, Args)]
pub struct AgreementArgs {
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Seed of the bootstrap.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Bootstrap resamples.
    #[arg(long, default_value_t = 1000)]
    pub bootstrap: u32,
}

/// Runs the command: JSON on stdout with `--json`, else a table.
pub async fn run(args: &AgreementArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let store = open_existing(ctx).await?;
    let steps = store.load_dataset().await?;
    let report = agreement(
        &steps,
        &AgreementOptions {
            seed: args.seed,
            bootstrap: args.bootstrap,
        },
    );
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", table(&report));
    }
    Ok(())
}

fn num(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "—".into())
}

/// The human-readable report.
pub fn table(r: &Agreement) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "annotators      {}", r.annotators.join(" × "));
    if r.all_annotators.len() > 2 {
        let _ = writeln!(s, "all annotators  {}", r.all_annotators.join(", "));
    }
    let _ = writeln!(
        s,
        "shared items    {} frontiers in {} steps ({} flagged steps left out, {} set aside)",
        r.items, r.steps, r.flagged_steps, r.set_aside_steps
    );
    let _ = writeln!(s, "agreement       {}", num(r.percent_agreement));
    let _ = writeln!(s, "prevalence bad  {}", num(r.prevalence_bad));
    match (r.cohen_kappa, r.cohen_kappa_ci95) {
        (Some(k), Some([lo, hi])) => {
            let _ = writeln!(
                s,
                "Cohen's kappa   {k:.3}  (95% CI {lo:.3} – {hi:.3}, bootstrap over steps, {} resamples, seed {})",
                r.bootstrap.resamples, r.bootstrap.seed
            );
        }
        (Some(k), None) => {
            let _ = writeln!(s, "Cohen's kappa   {k:.3}");
        }
        (None, _) => {
            let _ = writeln!(
                s,
                "Cohen's kappa   undefined: {}",
                r.cohen_kappa_reason.unwrap_or("")
            );
        }
    }
    match r.krippendorff_alpha {
        Some(a) => {
            let _ = writeln!(
                s,
                "Krippendorff α  {a:.3}  (nominal, all annotators, {} frontiers)",
                r.krippendorff_units
            );
        }
        None => {
            let _ = writeln!(
                s,
                "Krippendorff α  undefined: {}",
                r.krippendorff_alpha_reason.unwrap_or("")
            );
        }
    }
    if r.annotators.len() == 2 {
        let (a, b) = (&r.annotators[0], &r.annotators[1]);
        let c = &r.confusion;
        let w = a.len().max(b.len()).max(8);
        let _ = writeln!(s, "\nconfusion (rows {a}, columns {b})");
        let _ = writeln!(s, "  {:w$}  {:>9}  {:>9}", "", "bad", "not_bad");
        let _ = writeln!(s, "  {:w$}  {:>9}  {:>9}", "bad", c.bad_bad, c.bad_not_bad);
        let _ = writeln!(
            s,
            "  {:w$}  {:>9}  {:>9}",
            "not_bad", c.not_bad_bad, c.not_bad_not_bad
        );
    }
    if r.pairs.len() > 1 {
        let _ = writeln!(s, "\npairs");
        for p in &r.pairs {
            let _ = writeln!(
                s,
                "  {} × {}: {} items, agreement {}, kappa {}",
                p.a,
                p.b,
                p.figures.items,
                num(p.figures.percent_agreement),
                num(p.figures.cohen_kappa)
            );
        }
    }
    if !r.by_category.is_empty() {
        let _ = writeln!(s, "\nby category");
        let w = r.by_category.keys().map(|k| k.len()).max().unwrap_or(0);
        for (cat, c) in &r.by_category {
            let _ = writeln!(
                s,
                "  {cat:w$}  {:>6} items  agreement {}  kappa {}  prevalence bad {}",
                c.items,
                num(c.percent_agreement),
                num(c.cohen_kappa),
                num(c.prevalence_bad)
            );
        }
    }
    s
}
