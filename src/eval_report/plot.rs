//! SVG plots of the evaluations with plotters' SVG backend. Without the `ttf` feature plotters
//! lays text out with a crude width estimate and emits plain SVG `<text>` elements, which any
//! viewer renders with its own sans-serif font (checked by the tests: titles, axis labels and
//! legends appear as `<text>`).

use super::{ABLATE_METRICS, TABLE_METRICS, metric_pos};
use crate::calib::eval::{Ablation, Prepared, Replay};
use plotters::prelude::*;

const W: u32 = 1200;
const PANEL_H: u32 = 300;
const FONT: &str = "sans-serif";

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

fn line_panels(
    title: &str,
    x_desc: &str,
    xs: &[f64],
    panels: &[Panel],
    legend: &[(String, RGBColor)],
) -> anyhow::Result<String> {
    let cols = 2;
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
            head.draw(&PathElement::new(
                vec![(x, y), (x + 24, y)],
                c.stroke_width(3),
            ))
            .map_err(err)?;
            head.draw(&Text::new(
                name.clone(),
                (x + 30, y - 8),
                (FONT, 14).into_font(),
            ))
            .map_err(err)?;
            x += w;
        }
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
    let panels: Vec<Panel> = TABLE_METRICS
        .iter()
        .map(|m| Panel {
            title: m.label().to_string(),
            series: (0..names.len())
                .map(|c| Series {
                    color: color(c),
                    width: if c == 0 { 3 } else { 1 },
                    points: replays
                        .iter()
                        .map(|r| r.summaries[c].mean(*m).map(|v| (v, v, v)))
                        .collect(),
                    band: false,
                })
                .collect(),
        })
        .collect();
    let legend: Vec<(String, RGBColor)> = names
        .iter()
        .enumerate()
        .map(|(c, n)| (n.to_string(), color(c)))
        .collect();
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

/// Each metric per category: the mean with its 95 % interval, one marker per ECDF mode.
pub fn replay_svg(p: &Prepared, replays: &[Replay]) -> anyhow::Result<String> {
    let names = p.row_names();
    let n = names.len();
    let cols = 2;
    let rows = TABLE_METRICS.len().div_ceil(cols);
    let legend: Vec<(String, RGBColor)> = replays
        .iter()
        .enumerate()
        .map(|(i, r)| (format!("{} ECDF", r.mode.as_str()), PALETTE[i]))
        .collect();
    let head_h = legend_height(&legend);
    let panel_h = (90 + 26 * n as u32).max(200);
    let h = head_h + rows as u32 * panel_h;
    let mut buf = String::new();
    {
        let root = SVGBackend::with_string(&mut buf, (W, h)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (head, body) = root.split_vertically(head_h);
        let title = format!(
            "Replay at α = {} by category (mean and 95 % interval)",
            replays[0].settings.alpha.get()
        );
        head.draw(&Text::new(title, (20, 10), (FONT, 20).into_font()))
            .map_err(err)?;
        let mut x = 20;
        for (name, c) in &legend {
            head.draw(&Circle::new((x + 10, 48), 4, c.filled()))
                .map_err(err)?;
            head.draw(&Text::new(
                name.clone(),
                (x + 24, 40),
                (FONT, 14).into_font(),
            ))
            .map_err(err)?;
            x += 60 + 8 * name.chars().count() as i32;
        }
        let areas = body.split_evenly((rows, cols));
        let offset = |i: usize| (i as f64 - (replays.len() as f64 - 1.0) / 2.0) * 0.25;
        for (m, area) in TABLE_METRICS.iter().zip(areas.iter()) {
            let (xlo, xhi) = range(replays.iter().flat_map(|r| {
                r.summaries.iter().flat_map(|s| {
                    let iv = s.interval95(*m);
                    s.mean(*m)
                        .into_iter()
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
                .caption(m.label(), (FONT, 16))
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
            for (i, r) in replays.iter().enumerate() {
                let c = PALETTE[i];
                for (row, s) in r.summaries.iter().enumerate() {
                    let y = (n - 1 - row) as f64 + offset(i);
                    let Some(mean) = s.mean(*m) else { continue };
                    if let Some((lo, hi)) = s.interval95(*m) {
                        chart
                            .draw_series(std::iter::once(PathElement::new(
                                vec![(lo, y), (hi, y)],
                                c.stroke_width(2),
                            )))
                            .map_err(err)?;
                    }
                    chart
                        .draw_series(std::iter::once(Circle::new((mean, y), 4, c.filled())))
                        .map_err(err)?;
                }
            }
        }
        root.present().map_err(err)?;
    }
    Ok(buf)
}
