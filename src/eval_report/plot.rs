//! SVG plots of the evaluations with plotters' SVG backend. Without the `ttf` feature plotters
//! lays text out with a crude width estimate and emits plain SVG `<text>` elements, which any
//! viewer renders with its own sans-serif font (checked by the tests: titles, axis labels and
//! legends appear as `<text>`).

use super::{ABLATE_METRICS, TABLE_METRICS, metric_pos};
use crate::calib::closed_loop::{Comparison, CoverageUnit};
use crate::calib::eval::{Ablation, Figure, Planner, PlannerMetric, Prepared, Replay};
use plotters::prelude::*;

const W: u32 = 1200;
const PANEL_H: u32 = 300;
const FONT: &str = "sans-serif";
/// Reference lines: the closest and argmax planners, and y = α.
const REF_CLOSEST: RGBColor = RGBColor(120, 120, 120);
const REF_ARGMAX: RGBColor = RGBColor(170, 0, 90);
const REF_ALPHA: RGBColor = RGBColor(60, 60, 200);

/// Colours of the series: black for `all`, then a ten-colour qualitative palette.
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

fn color(row: usize) -> RGBColor {
    if row == 0 {
        BLACK
    } else {
        PALETTE[(row - 1) % PALETTE.len()]
    }
}

fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("cannot draw the plot: {e:?}")
}

/// One line of a panel: `(mean, lo, hi)` per x, `None` where undefined.
struct Series {
    color: RGBColor,
    width: u32,
    points: Vec<Option<(f64, f64, f64)>>,
    band: bool,
    /// A reference line: dashed, no markers.
    dashed: bool,
}

struct Panel {
    title: String,
    series: Vec<Series>,
}

fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(0.01);
    (lo - pad, hi + pad)
}

fn legend_height(legend: &[(String, RGBColor)]) -> u32 {
    let mut rows = 1;
    let mut x = 20;
    for (name, _) in legend {
        let w = 50 + 8 * name.chars().count() as i32;
        if x + w > W as i32 - 20 {
            rows += 1;
            x = 20;
        }
        x += w;
    }
    50 + 22 * rows
}

/// The title and the legend (wrapped to the width), each entry with a line or (`dots`) a dot
/// of its colour.
fn draw_head(
    head: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    title: &str,
    legend: &[(String, RGBColor)],
    dots: bool,
) -> anyhow::Result<()> {
    head.draw(&Text::new(
        title.to_string(),
        (20, 10),
        (FONT, 20).into_font(),
    ))
    .map_err(err)?;
    let (mut x, mut y) = (20, 48);
    for (name, c) in legend {
        let w = 50 + 8 * name.chars().count() as i32;
        if x + w > W as i32 - 20 {
            x = 20;
            y += 22;
        }
        if dots {
            head.draw(&Circle::new((x + 10, y), 4, c.filled()))
                .map_err(err)?;
        } else {
            head.draw(&PathElement::new(
                vec![(x, y), (x + 24, y)],
                c.stroke_width(3),
            ))
            .map_err(err)?;
        }
        head.draw(&Text::new(
            name.clone(),
            (x + 30, y - 8),
            (FONT, 14).into_font(),
        ))
        .map_err(err)?;
        x += w;
    }
    Ok(())
}

fn line_panels(
    title: &str,
    x_desc: &str,
    xs: &[f64],
    panels: &[Panel],
    legend: &[(String, RGBColor)],
) -> anyhow::Result<String> {
    // One panel takes the whole width; more go two to a row.
    let cols = panels.len().clamp(1, 2);
    let rows = panels.len().div_ceil(cols);
    let head_h = legend_height(legend);
    let h = head_h + rows as u32 * PANEL_H;
    let (mut xlo, mut xhi) = range(xs.iter().copied());
    if xs.len() > 1 {
        let span = xs[xs.len() - 1] - xs[0];
        xlo = xs[0] - span * 0.03;
        xhi = xs[xs.len() - 1] + span * 0.03;
    }
    let mut buf = String::new();
    {
        let root = SVGBackend::with_string(&mut buf, (W, h)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (head, body) = root.split_vertically(head_h);
        draw_head(&head, title, legend, false)?;
        let areas = body.split_evenly((rows, cols));
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let (ylo, yhi) = range(panel.series.iter().flat_map(|s| {
                s.points
                    .iter()
                    .flatten()
                    .flat_map(|(m, lo, hi)| [*m, *lo, *hi])
            }));
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, (FONT, 16))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(60)
                .build_cartesian_2d(xlo..xhi, ylo..yhi)
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc(x_desc)
                .x_labels(xs.len().clamp(2, 12))
                .y_labels(6)
                .light_line_style(RGBColor(235, 235, 235))
                .label_style((FONT, 12))
                .draw()
                .map_err(err)?;
            for s in &panel.series {
                let pts: Vec<(f64, (f64, f64, f64))> = xs
                    .iter()
                    .zip(&s.points)
                    .filter_map(|(x, p)| p.map(|p| (*x, p)))
                    .collect();
                if s.band && pts.len() > 1 {
                    let mut poly: Vec<(f64, f64)> = pts.iter().map(|(x, p)| (*x, p.2)).collect();
                    poly.extend(pts.iter().rev().map(|(x, p)| (*x, p.1)));
                    chart
                        .draw_series(std::iter::once(Polygon::new(
                            poly,
                            s.color.mix(0.18).filled(),
                        )))
                        .map_err(err)?;
                }
                if s.dashed {
                    chart
                        .draw_series(DashedLineSeries::new(
                            pts.iter().map(|(x, p)| (*x, p.0)),
                            6,
                            5,
                            s.color.stroke_width(s.width),
                        ))
                        .map_err(err)?;
                    continue;
                }
                chart
                    .draw_series(LineSeries::new(
                        pts.iter().map(|(x, p)| (*x, p.0)),
                        s.color.stroke_width(s.width),
                    ))
                    .map_err(err)?;
                chart
                    .draw_series(
                        pts.iter()
                            .map(|(x, p)| Circle::new((*x, p.0), 3, s.color.filled())),
                    )
                    .map_err(err)?;
            }
        }
        root.present().map_err(err)?;
    }
    Ok(buf)
}

/// Each metric against α, one line per category (`all` in black).
pub fn sweep_svg(p: &Prepared, replays: &[Replay]) -> anyhow::Result<String> {
    let xs: Vec<f64> = replays.iter().map(|r| r.settings.alpha.get()).collect();
    let names = p.row_names();
    // One line per category of a value read off each α's replay.
    let per_category = |value: &dyn Fn(&Replay, usize) -> Option<f64>| -> Vec<Series> {
        (0..names.len())
            .map(|c| Series {
                color: color(c),
                width: if c == 0 { 3 } else { 1 },
                points: replays
                    .iter()
                    .map(|r| value(r, c).map(|v| (v, v, v)))
                    .collect(),
                band: false,
                dashed: false,
            })
            .collect()
    };
    let figure = |f: Figure| per_category(&|r: &Replay, c| r.figures[c].value(f));
    let mut panels: Vec<Panel> = TABLE_METRICS
        .iter()
        .map(|m| Panel {
            title: m.label().to_string(),
            series: per_category(&|r: &Replay, c| r.summaries[c].mean(*m)),
        })
        .collect();
    let mut legend: Vec<(String, RGBColor)> = names
        .iter()
        .enumerate()
        .map(|(c, n)| (n.to_string(), color(c)))
        .collect();
    // Section 12 against α: ptp's stability per category with the closest and argmax planners'
    // overall levels (independent of α) as dashed references; the validity figures, with the
    // line y = α that valid p-values follow.
    let reference = |c: RGBColor, v: Option<f64>| Series {
        color: c,
        width: 2,
        points: xs.iter().map(|_| v.map(|v| (v, v, v))).collect(),
        band: false,
        dashed: true,
    };
    for m in [PlannerMetric::SwitchRate, PlannerMetric::OscillationRate] {
        let mut series = figure(Figure::Planner(Planner::Ptp, m));
        for (pl, c) in [
            (Planner::Closest, REF_CLOSEST),
            (Planner::Argmax, REF_ARGMAX),
        ] {
            series.push(reference(
                c,
                replays[0].figures[0].value(Figure::Planner(pl, m)),
            ));
        }
        panels.push(Panel {
            title: format!("ptp {}", m.label()),
            series,
        });
    }
    let mut series = figure(Figure::BadPLeAlpha);
    series.push(Series {
        color: REF_ALPHA,
        width: 2,
        points: xs.iter().map(|a| Some((*a, *a, *a))).collect(),
        band: false,
        dashed: true,
    });
    panels.push(Panel {
        title: "bad p ≤ α (valid: on the line y = α)".into(),
        series,
    });
    panels.push(Panel {
        title: Figure::FalseKeepRate.label(),
        series: figure(Figure::FalseKeepRate),
    });
    legend.extend([
        ("closest (all, dashed)".to_string(), REF_CLOSEST),
        ("argmax (all, dashed)".to_string(), REF_ARGMAX),
        ("y = α (dashed)".to_string(), REF_ALPHA),
    ]);
    line_panels(
        "Replay metrics against α (offline tuning)",
        "α",
        &xs,
        &panels,
        &legend,
    )
}

/// Each metric against the noise level: the mean over repetitions with its interval band
/// (overall), plus the noisy pool size and its KS distance to the clean pool.
pub fn ablate_svg(a: &Ablation) -> anyhow::Result<String> {
    let xs: Vec<f64> = a.levels.iter().map(|l| l.level).collect();
    let band = |points: Vec<Option<(f64, f64, f64)>>| Series {
        color: color(0),
        width: 2,
        points,
        band: true,
        dashed: false,
    };
    let mut panels = vec![
        Panel {
            title: "pool N (all episodes)".into(),
            series: vec![band(
                a.levels
                    .iter()
                    .map(|l| Some((l.pool_n.mean, l.pool_n.lo, l.pool_n.hi)))
                    .collect(),
            )],
        },
        Panel {
            title: "KS distance to the clean pool".into(),
            series: vec![band(
                a.levels
                    .iter()
                    .map(|l| l.ks.map(|s| (s.mean, s.lo, s.hi)))
                    .collect(),
            )],
        },
    ];
    for m in ABLATE_METRICS.iter().take(7) {
        panels.push(Panel {
            title: m.label().to_string(),
            series: vec![band(
                a.levels
                    .iter()
                    .map(|l| l.rows[0].metrics[metric_pos(*m)].map(|s| (s.mean, s.lo, s.hi)))
                    .collect(),
            )],
        });
    }
    panels.truncate(8);
    line_panels(
        "Label-noise ablation: mean over repetitions with the central 95 % band",
        "share of labels inverted",
        &xs,
        &panels,
        &[("all categories".to_string(), color(0))],
    )
}

/// `compare-runs`' coverage figure: each run's mean coverage c(t) against the step t, one panel
/// per coverage unit in use (m² seen, or the fraction of `scene_area_m2`), the first run (the
/// baseline) in black.
pub fn coverage_svg(c: &Comparison) -> anyhow::Result<String> {
    let xs: Vec<f64> = (0..c.budget).map(|t| t as f64).collect();
    let mut panels = Vec::new();
    for unit in [CoverageUnit::SquareMetres, CoverageUnit::Fraction] {
        let series: Vec<Series> = c
            .runs
            .iter()
            .enumerate()
            .filter(|(_, r)| r.unit == unit)
            .map(|(i, r)| Series {
                color: color(i),
                width: 2,
                points: r.mean_curve.iter().map(|v| Some((*v, *v, *v))).collect(),
                band: false,
                dashed: false,
            })
            .collect();
        if !series.is_empty() {
            panels.push(Panel {
                title: format!("mean coverage ({})", unit.label()),
                series,
            });
        }
    }
    let legend: Vec<(String, RGBColor)> = c
        .runs
        .iter()
        .enumerate()
        .map(|(i, r)| (r.name.clone(), color(i)))
        .collect();
    line_panels(
        &format!(
            "Scene coverage against steps, mean over episodes (budget {} steps)",
            c.budget
        ),
        "step t (position in the episode)",
        &xs,
        &panels,
        &legend,
    )
}

/// A value with its interval, if any.
type Dot = (f64, Option<(f64, f64)>);

/// One marker series of a dot panel: per summary row, the value and its interval.
struct DotSeries {
    color: RGBColor,
    rows: Vec<Option<Dot>>,
}

struct DotPanel {
    title: String,
    series: Vec<DotSeries>,
}

/// Panels of markers, one row per category (`names`), one marker (with its interval) per
/// series, side by side.
fn dot_panels(
    title: &str,
    names: &[&str],
    legend: &[(String, RGBColor)],
    panels: &[DotPanel],
) -> anyhow::Result<String> {
    let n = names.len();
    let cols = 2;
    let rows = panels.len().div_ceil(cols);
    let head_h = legend_height(legend);
    let panel_h = (90 + 26 * n as u32).max(200);
    let h = head_h + rows as u32 * panel_h;
    let mut buf = String::new();
    {
        let root = SVGBackend::with_string(&mut buf, (W, h)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (head, body) = root.split_vertically(head_h);
        draw_head(&head, title, legend, true)?;
        let areas = body.split_evenly((rows, cols));
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let k = panel.series.len() as f64;
            let offset = |i: usize| (i as f64 - (k - 1.0) / 2.0) * (0.6 / k.max(1.0));
            let (xlo, xhi) = range(panel.series.iter().flat_map(|s| {
                s.rows.iter().flatten().flat_map(|(v, iv)| {
                    std::iter::once(*v)
                        .chain(iv.map(|x| x.0))
                        .chain(iv.map(|x| x.1))
                })
            }));
            let label = |v: &f64| {
                let r = v.round();
                if (v - r).abs() < 1e-6 && r >= 0.0 && (r as usize) < n {
                    names[n - 1 - r as usize].to_string()
                } else {
                    String::new()
                }
            };
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, (FONT, 16))
                .margin(12)
                .x_label_area_size(30)
                .y_label_area_size(180)
                .build_cartesian_2d(xlo..xhi, -0.6..(n as f64 - 0.4))
                .map_err(err)?;
            chart
                .configure_mesh()
                .y_labels(2 * n + 1)
                .y_label_formatter(&label)
                .x_labels(6)
                .disable_y_mesh()
                .light_line_style(RGBColor(235, 235, 235))
                .label_style((FONT, 12))
                .draw()
                .map_err(err)?;
            for (i, s) in panel.series.iter().enumerate() {
                for (row, v) in s.rows.iter().enumerate() {
                    let y = (n - 1 - row) as f64 + offset(i);
                    let Some((mean, iv)) = *v else { continue };
                    if let Some((lo, hi)) = iv {
                        chart
                            .draw_series(std::iter::once(PathElement::new(
                                vec![(lo, y), (hi, y)],
                                s.color.stroke_width(2),
                            )))
                            .map_err(err)?;
                    }
                    chart
                        .draw_series(std::iter::once(Circle::new((mean, y), 4, s.color.filled())))
                        .map_err(err)?;
                }
            }
        }
        root.present().map_err(err)?;
    }
    Ok(buf)
}

/// Each metric per category: the mean with its 95 % interval, one marker per ECDF mode.
pub fn replay_svg(p: &Prepared, replays: &[Replay]) -> anyhow::Result<String> {
    let names = p.row_names();
    let legend: Vec<(String, RGBColor)> = replays
        .iter()
        .enumerate()
        .map(|(i, r)| (format!("{} ECDF", r.mode.as_str()), PALETTE[i]))
        .collect();
    let panels: Vec<DotPanel> = TABLE_METRICS
        .iter()
        .map(|m| DotPanel {
            title: m.label().to_string(),
            series: replays
                .iter()
                .enumerate()
                .map(|(i, r)| DotSeries {
                    color: PALETTE[i],
                    rows: r
                        .summaries
                        .iter()
                        .map(|s| s.mean(*m).map(|v| (v, s.interval95(*m))))
                        .collect(),
                })
                .collect(),
        })
        .collect();
    let title = format!(
        "Replay at α = {} by category (mean and 95 % interval)",
        replays[0].settings.alpha.get()
    );
    dot_panels(&title, &names, &legend, &panels)
}

/// The four planners side by side per metric and category (ptp once per ECDF mode), each with
/// its 95 % interval.
pub fn planners_svg(p: &Prepared, replays: &[Replay]) -> anyhow::Result<String> {
    let names = p.row_names();
    // (label, replay, planner)
    let mut who: Vec<(String, usize, Planner)> = replays
        .iter()
        .enumerate()
        .map(|(i, r)| (format!("ptp ({} ECDF)", r.mode.as_str()), i, Planner::Ptp))
        .collect();
    for pl in &Planner::ALL[1..] {
        who.push((pl.name().to_string(), 0, *pl));
    }
    let colors = [PALETTE[0], PALETTE[9], REF_CLOSEST, REF_ARGMAX, PALETTE[2]];
    let color_of = |i: usize, pl: Planner| match pl {
        Planner::Ptp => colors[i.min(1)],
        Planner::Closest => colors[2],
        Planner::Argmax => colors[3],
        Planner::Logged => colors[4],
    };
    let legend: Vec<(String, RGBColor)> = who
        .iter()
        .map(|(name, i, pl)| (name.clone(), color_of(*i, *pl)))
        .collect();
    let panels: Vec<DotPanel> = PlannerMetric::ALL
        .iter()
        .map(|m| DotPanel {
            title: m.label().to_string(),
            series: who
                .iter()
                .map(|(_, i, pl)| DotSeries {
                    color: color_of(*i, *pl),
                    rows: replays[*i]
                        .figures
                        .iter()
                        .map(|f| {
                            let e = f.get(Figure::Planner(*pl, *m));
                            e.value.map(|v| (v, e.interval))
                        })
                        .collect(),
                })
                .collect(),
        })
        .collect();
    let title = format!(
        "Planners at α = {} by category, open loop (value and 95 % interval)",
        replays[0].settings.alpha.get()
    );
    dot_panels(&title, &names, &legend, &panels)
}

/// The PP plot of the held-out bad p-values (all categories) against Uniform(0, 1): their
/// ECDF, the diagonal with the 95 % DKW band of their count, and α marked (with the share at
/// or below it). One panel per replay of `replay`; for a sweep (the p-values do not depend on
/// α) one panel with every α marked.
pub fn validity_svg(replays: &[Replay], sweep: bool) -> anyhow::Result<String> {
    let shown: Vec<&Replay> = if sweep {
        vec![&replays[0]]
    } else {
        replays.iter().collect()
    };
    let alphas: Vec<(f64, Option<f64>)> = if sweep {
        replays
            .iter()
            .map(|r| {
                (
                    r.settings.alpha.get(),
                    r.figures[0].value(Figure::BadPLeAlpha),
                )
            })
            .collect()
    } else {
        Vec::new()
    };
    let side = 540u32;
    let head_h = 70u32;
    let w = (side * shown.len() as u32).max(W / 2) + 40;
    let mut buf = String::new();
    {
        let root = SVGBackend::with_string(&mut buf, (w, head_h + side)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (head, body) = root.split_vertically(head_h);
        head.draw(&Text::new(
            "Validity: held-out bad p-values against Uniform(0, 1)".to_string(),
            (20, 10),
            (FONT, 20).into_font(),
        ))
        .map_err(err)?;
        head.draw(&Text::new(
            "ECDF of the p-values (black), diagonal with the 95 % DKW band (grey), α (blue)"
                .to_string(),
            (20, 40),
            (FONT, 14).into_font(),
        ))
        .map_err(err)?;
        let areas = body.split_evenly((1, shown.len()));
        for (r, area) in shown.iter().zip(areas.iter()) {
            let f = &r.figures[0];
            let p = f.bad_p_values();
            let caption = match (f.value(Figure::BadPKs), f.bad_p_dkw95()) {
                (Some(ks), Some(e)) => format!(
                    "{} ECDF: n = {}, KS = {ks:.3}, DKW ε = {e:.3}",
                    r.mode.as_str(),
                    p.len()
                ),
                _ => format!("{} ECDF: no bad p-values", r.mode.as_str()),
            };
            let mut chart = ChartBuilder::on(area)
                .caption(caption, (FONT, 15))
                .margin(16)
                .x_label_area_size(40)
                .y_label_area_size(50)
                .build_cartesian_2d(0.0..1.0, 0.0..1.0)
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc("p-value")
                .y_desc("share of bad p-values ≤ p")
                .x_labels(6)
                .y_labels(6)
                .light_line_style(RGBColor(235, 235, 235))
                .label_style((FONT, 12))
                .draw()
                .map_err(err)?;
            if let Some(e) = f.bad_p_dkw95() {
                let upper = [(0.0, e.min(1.0)), ((1.0 - e).max(0.0), 1.0), (1.0, 1.0)];
                let lower = [(1.0, 1.0 - e.min(1.0)), (e.min(1.0), 0.0), (0.0, 0.0)];
                let poly: Vec<(f64, f64)> = upper.iter().chain(lower.iter()).copied().collect();
                chart
                    .draw_series(std::iter::once(Polygon::new(
                        poly,
                        RGBColor(150, 150, 150).mix(0.25).filled(),
                    )))
                    .map_err(err)?;
            }
            chart
                .draw_series(LineSeries::new(
                    [(0.0, 0.0), (1.0, 1.0)],
                    RGBColor(120, 120, 120).stroke_width(1),
                ))
                .map_err(err)?;
            let marks: Vec<(f64, Option<f64>)> = if sweep {
                alphas.clone()
            } else {
                vec![(r.settings.alpha.get(), f.value(Figure::BadPLeAlpha))]
            };
            for (a, share) in marks {
                chart
                    .draw_series(DashedLineSeries::new(
                        [(a, 0.0), (a, 1.0)],
                        4,
                        4,
                        REF_ALPHA.stroke_width(1),
                    ))
                    .map_err(err)?;
                if let Some(s) = share {
                    chart
                        .draw_series(std::iter::once(Circle::new((a, s), 4, REF_ALPHA.filled())))
                        .map_err(err)?;
                }
            }
            if !p.is_empty() {
                // The ECDF as a step function, one rise per distinct p-value (the p-values take
                // few distinct values: (1 + count) / (1 + N) per fold pool).
                let n = p.len() as f64;
                let mut pts = vec![(0.0, 0.0)];
                let mut i = 0;
                while i < p.len() {
                    let j = p.partition_point(|x| *x <= p[i]);
                    pts.push((p[i], i as f64 / n));
                    pts.push((p[i], j as f64 / n));
                    i = j;
                }
                pts.push((1.0, 1.0));
                chart
                    .draw_series(LineSeries::new(pts, BLACK.stroke_width(2)))
                    .map_err(err)?;
            }
            let alpha_label = if sweep {
                "α marked at each swept value".to_string()
            } else {
                format!("α = {}", r.settings.alpha.get())
            };
            chart
                .draw_series(std::iter::once(Text::new(
                    alpha_label,
                    (0.55, 0.08),
                    (FONT, 13).into_font().color(&REF_ALPHA),
                )))
                .map_err(err)?;
        }
        root.present().map_err(err)?;
    }
    Ok(buf)
}
