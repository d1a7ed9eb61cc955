//! The Panda suite's figures (PNG and SVG, the shipped font), from the archive alone:
//!
//! - `success_bars`: per task set, each method's success per task and its average, with
//!   95% intervals (Wilson per task, stratified bootstrap for the average).
//! - `lambda`: the task average against lambda with its interval band, the experts'
//!   average as a dashed line, the paper's values in grey (when the task set is its own).
//! - `scalability` (task sets of two or more sizes K): the task average against K per
//!   method with bands, the experts' average dashed, students of a wider variant (the
//!   paper's larger student) as stars.
//! - `loss_curves`: training and validation loss per model (its first seed).

use std::collections::BTreeMap;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::paper;
use super::report::{self, Average, Group, Model};
use crate::core::archive::ArchiveError;
use crate::core::method::MethodName;
use crate::core::report::frame;
use crate::core::report::{Figure, ReportFile, display_name, render};
use crate::core::stats;
use crate::core::suite::ReportView;

fn e<E: std::fmt::Display>(err: E) -> String {
    err.to_string()
}

/// A fixed colour per method (velocity students by their rank among lambdas).
fn colour(method: &str, rank: usize) -> RGBColor {
    match method {
        "expert" => RGBColor(90, 90, 90),
        "naive" => RGBColor(214, 39, 40),
        "amalgamation" => RGBColor(148, 103, 189),
        "target" => RGBColor(44, 160, 44),
        _ => [
            RGBColor(31, 119, 180),
            RGBColor(255, 127, 14),
            RGBColor(23, 190, 207),
            RGBColor(188, 189, 34),
            RGBColor(227, 119, 194),
            RGBColor(140, 86, 75),
        ][rank % 6],
    }
}

const FONT: &str = "sans-serif";

type Chart<'a, DB, Y> = ChartContext<'a, DB, Cartesian2d<plotters::coord::types::RangedCoordf64, Y>>;

/// A pixel rectangle of something a figure drew (corners in either order).
type Ink = [(i32, i32); 2];

/// The series legend every figure here uses: boxed, `size` px text for `labels` (the
/// series' labels, in order), in the first corner (upper right, upper left, lower right,
/// lower left) whose box covers none of `ink`; where every corner covers some, the one
/// that covers the fewest.
fn legend<'a, DB: DrawingBackend + 'a, Y: Ranged>(
    c: &mut Chart<'a, DB, Y>,
    size: u32,
    labels: &[&str],
    ink: &[Ink],
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let area = c.plotting_area();
    let (ax, ay) = area.get_base_pixel();
    let (aw, ah) = area.dim_in_pixel();
    let style = TextStyle::from((FONT, size).into_font());
    let (mut tw, mut th) = (0u32, size);
    for l in labels {
        let (w, h) = area.estimate_text_size(l, &style).map_err(e)?;
        (tw, th) = (tw.max(w), th.max(h));
    }
    // plotters' own layout: 30 px of swatch, a 10 px margin all round, lines 1.25 high.
    let w = tw as i32 + 30 + 20;
    let h = ((labels.len().max(1) - 1) as f64 * 1.25 * th as f64) as i32 + th as i32 + 20;
    let position = match corner((ax, ay), (aw as i32, ah as i32), (w, h), ink) {
        Corner::UpperRight => SeriesLabelPosition::UpperRight,
        Corner::UpperLeft => SeriesLabelPosition::UpperLeft,
        Corner::LowerRight => SeriesLabelPosition::LowerRight,
        Corner::LowerLeft => SeriesLabelPosition::LowerLeft,
    };
    c.configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FONT, size))
        .draw()
        .map_err(e)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Corner {
    UpperRight,
    UpperLeft,
    LowerRight,
    LowerLeft,
}

/// Where a `size` box goes in the plotting area at `base` of `dim` pixels (5 px in from
/// its edges, as plotters places it): the first corner, in `Corner`'s order, whose box
/// (with 3 px to spare) covers the fewest `ink` rectangles.
fn corner(base: (i32, i32), dim: (i32, i32), size: (i32, i32), ink: &[Ink]) -> Corner {
    let (right, bottom) = (dim.0 - size.0 - 5, dim.1 - size.1 - 5);
    let covered = |(x, y): (i32, i32)| {
        let (x0, y0) = (base.0 + x - 3, base.1 + y - 3);
        let (x1, y1) = (x0 + size.0 + 6, y0 + size.1 + 6);
        ink.iter()
            .filter(|[a, b]| {
                a.0.min(b.0) <= x1 && a.0.max(b.0) >= x0 && a.1.min(b.1) <= y1 && a.1.max(b.1) >= y0
            })
            .count()
    };
    let corners = [
        (Corner::UpperRight, (right, 5)),
        (Corner::UpperLeft, (5, 5)),
        (Corner::LowerRight, (right, bottom)),
        (Corner::LowerLeft, (5, bottom)),
    ];
    // min_by_key keeps the first of equal counts.
    corners.into_iter().min_by_key(|(_, at)| covered(*at)).map_or(Corner::UpperRight, |(c, _)| c)
}

/// The ink of a line figure's series: each point's marker and interval and, along every
/// segment of a drawn line (not between stars or published marks), the band from its
/// lower to its upper bound, sampled.
fn line_ink<DB: DrawingBackend>(
    c: &Chart<'_, DB, plotters::coord::types::RangedCoordf64>,
    l: &Line,
) -> Vec<Ink> {
    let px = |x: f64, y: f64| c.backend_coord(&(x, y));
    let r = if l.stars { 11 } else { 6 };
    let mut ink: Vec<Ink> = l
        .points
        .iter()
        .map(|p| {
            let (a, b) = (px(p.0, p.1.min(p.2)), px(p.0, p.1.max(p.3)));
            [(a.0 - r, a.1 + r), (b.0 + r, b.1 - r)]
        })
        .collect();
    if !l.stars && !l.published {
        for s in l.points.windows(2) {
            for i in 0..=32 {
                let f = i as f64 / 32.0;
                let mix = |a: f64, b: f64| a + f * (b - a);
                let x = mix(s[0].0, s[1].0);
                ink.push([px(x, mix(s[0].2, s[1].2)), px(x, mix(s[0].3, s[1].3))]);
            }
        }
    }
    ink
}

/// A vertical interval bar at `x` from `lo` to `hi`.
fn interval<'a, DB: DrawingBackend + 'a>(
    c: &mut Chart<'a, DB, plotters::coord::types::RangedCoordf64>,
    x: f64,
    lo: f64,
    hi: f64,
    col: RGBColor,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    c.draw_series(std::iter::once(PathElement::new(vec![(x, lo), (x, hi)], col.stroke_width(1))))
        .map(|_| ())
        .map_err(e)
}

/// Grouped bars: categories on x, one bar per series, each with its interval.
struct Bars {
    title: String,
    categories: Vec<String>,
    /// `(name, colour, per category (rate, lo, hi))`.
    series: Vec<(String, RGBColor, Vec<Option<(f64, f64, f64)>>)>,
}

impl Figure for Bars {
    fn size(&self) -> (u32, u32) {
        // Wide enough that the longest task name (14 px font, ~8 px a character) fits its slot.
        let longest = self.categories.iter().map(|c| c.chars().count()).max().unwrap_or(0) as u32;
        ((self.categories.len() as u32 * (8 * longest + 24) + 100).max(1800), 640)
    }
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE).map_err(e)?;
        let n = self.categories.len();
        let mut c = ChartBuilder::on(&root)
            .caption(&self.title, (FONT, 22))
            .margin(16)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..n as f64, 0.0..100.0f64)
            .map_err(e)?;
        let cats = self.categories.clone();
        c.configure_mesh()
            .disable_x_mesh()
            .x_labels(n * 2 + 1)
            .x_label_formatter(&|x| {
                let i = (x - 0.5).round();
                if (x - 0.5 - i).abs() < 1e-6 && i >= 0.0 {
                    cats.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .light_line_style(WHITE.mix(0.0))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .y_desc("success (%)")
            .label_style((FONT, 14))
            .axis_desc_style((FONT, 16))
            .draw()
            .map_err(e)?;
        let k = self.series.len().max(1) as f64;
        let w = 0.8 / k;
        let mut ink = Vec::new();
        for (s, (name, col, vals)) in self.series.iter().enumerate() {
            let x0 = |i: usize| i as f64 + 0.1 + s as f64 * w;
            c.draw_series(vals.iter().enumerate().filter_map(|(i, v)| {
                let (p, _, _) = (*v)?;
                Some(Rectangle::new([(x0(i), 0.0), (x0(i) + w * 0.9, 100.0 * p)], col.filled()))
            }))
            .map_err(e)?
            .label(name.as_str())
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], col.filled()));
            // A rate of 0 has no height: an outlined sliver on the axis shows it is there.
            c.draw_series(vals.iter().enumerate().filter_map(|(i, v)| {
                let (p, _, _) = (*v)?;
                (p == 0.0)
                    .then(|| Rectangle::new([(x0(i), 0.0), (x0(i) + w * 0.9, 1.2)], col.stroke_width(2)))
            }))
            .map_err(e)?;
            for (i, v) in vals.iter().enumerate() {
                let Some((p, lo, hi)) = *v else { continue };
                interval(&mut c, x0(i) + w * 0.45, 100.0 * lo, 100.0 * hi, BLACK)?;
                let top = 100.0 * p.max(hi);
                ink.push([c.backend_coord(&(x0(i), 0.0)), c.backend_coord(&(x0(i) + w * 0.9, top))]);
            }
        }
        let labels: Vec<&str> = self.series.iter().map(|s| s.0.as_str()).collect();
        legend(&mut c, 14, &labels, &ink)?;
        root.present().map_err(e)
    }
}

/// A series of a line figure: points `(x, mean, lo, hi)` in percent.
struct Line {
    name: String,
    colour: RGBColor,
    points: Vec<(f64, f64, f64, f64)>,
    /// Stars instead of a line (the larger student).
    stars: bool,
    /// A dashed reference (the experts' average) instead of a solid line.
    dashed: bool,
    /// Grey hollow markers, no band (the paper's values).
    published: bool,
}

struct Lines {
    title: String,
    x_desc: String,
    x_range: (f64, f64),
    /// Tick positions and their labels.
    ticks: Vec<(f64, String)>,
    lines: Vec<Line>,
}

fn star(r: f64) -> Vec<(i32, i32)> {
    (0..10)
        .map(|i| {
            let a = std::f64::consts::PI * (i as f64 / 5.0) - std::f64::consts::FRAC_PI_2;
            let rr = if i % 2 == 0 { r } else { r * 0.45 };
            ((rr * a.cos()).round() as i32, (rr * a.sin()).round() as i32)
        })
        .collect()
}

impl Figure for Lines {
    fn size(&self) -> (u32, u32) {
        // Wide enough for the title (22 px font, about 12 px a character, and the margins):
        // a budget panel's names its tasks.
        let title = self.title.chars().count() as u32;
        ((12 * title + 60).max(1000), 620)
    }
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE).map_err(e)?;
        let mut c = ChartBuilder::on(&root)
            .caption(&self.title, (FONT, 22))
            .margin(16)
            .x_label_area_size(50)
            .y_label_area_size(60)
            .build_cartesian_2d(self.x_range.0..self.x_range.1, 0.0..100.0f64)
            .map_err(e)?;
        // Ticks sit at whole numbers (callers place their x values so), and plotters' own
        // choice of whole-number labels is kept only where a tick is.
        let ticks = self.ticks.clone();
        c.configure_mesh()
            .x_labels((self.x_range.1 - self.x_range.0).ceil() as usize + 1)
            .x_label_formatter(&|x| {
                ticks.iter().find(|(t, _)| (t - x).abs() < 1e-6).map(|t| t.1.clone()).unwrap_or_default()
            })
            .light_line_style(WHITE.mix(0.0))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .y_desc("average success over tasks (%)")
            .x_desc(&self.x_desc)
            .label_style((FONT, 14))
            .axis_desc_style((FONT, 16))
            .draw()
            .map_err(e)?;
        for l in &self.lines {
            let col = l.colour;
            if !l.published && !l.stars && l.points.len() > 1 {
                let mut band: Vec<(f64, f64)> = l.points.iter().map(|p| (p.0, p.3)).collect();
                band.extend(l.points.iter().rev().map(|p| (p.0, p.2)));
                c.draw_series(std::iter::once(Polygon::new(band, col.mix(0.15).filled()))).map_err(e)?;
            }
            let pts: Vec<(f64, f64)> = l.points.iter().map(|p| (p.0, p.1)).collect();
            let anno = if l.stars {
                c.draw_series(
                    pts.iter().map(|&p| EmptyElement::at(p) + Polygon::new(star(11.0), col.filled())),
                )
                .map_err(e)?
            } else if l.dashed {
                c.draw_series(DashedLineSeries::new(pts.clone(), 8, 6, col.stroke_width(2))).map_err(e)?
            } else if l.published {
                c.draw_series(pts.iter().map(|&p| Circle::new(p, 6, col.stroke_width(2)))).map_err(e)?
            } else {
                c.draw_series(LineSeries::new(pts.clone(), col.stroke_width(2))).map_err(e)?
            };
            // Each legend swatch is drawn as its series is: a star, a hollow circle (the
            // published values), two dashes or a solid line. Every arm is one element type
            // (a filled polygon and a stroked path, either possibly empty).
            let (published, stars, dashed) = (l.published, l.stars, l.dashed);
            anno.label(l.name.as_str()).legend(move |(x, y)| {
                let bar = |a: i32, b: i32| vec![(a, -2), (b, -2), (b, 2), (a, 2)];
                let (at, fill, path): (_, _, Vec<(i32, i32)>) = if stars {
                    ((x + 8, y), star(7.0), vec![])
                } else if published {
                    let ring = (0..=16).map(|i| {
                        let a = std::f64::consts::TAU * i as f64 / 16.0;
                        ((5.0 * a.cos()).round() as i32, (5.0 * a.sin()).round() as i32)
                    });
                    ((x + 8, y), vec![], ring.collect())
                } else if dashed {
                    ((x, y), bar(0, 7), vec![(11, 0), (18, 0)])
                } else {
                    ((x, y), bar(0, 18), vec![])
                };
                EmptyElement::at(at)
                    + Polygon::new(fill, col.filled())
                    + PathElement::new(path, col.stroke_width(if dashed { 4 } else { 2 }))
            });
            if !l.stars && !l.published && !l.dashed {
                c.draw_series(pts.iter().map(|&p| Circle::new(p, 4, col.filled()))).map_err(e)?;
            }
            if l.stars || l.dashed {
                for p in &l.points {
                    interval(&mut c, p.0, p.2, p.3, col)?;
                }
            }
        }
        let ink: Vec<Ink> = self.lines.iter().flat_map(|l| line_ink(&c, l)).collect();
        let labels: Vec<&str> = self.lines.iter().map(|l| l.name.as_str()).collect();
        legend(&mut c, 14, &labels, &ink)?;
        root.present().map_err(e)
    }
}

/// Loss curves: one panel per model, training and validation loss against the step.
struct Curves {
    title: String,
    /// `(panel title, train (step, loss), validation (step, loss))`.
    panels: Vec<(String, Vec<(f64, f64)>, Vec<(f64, f64)>)>,
}

const COLS: usize = 3;

impl Figure for Curves {
    fn size(&self) -> (u32, u32) {
        (1500, 50 + 360 * self.panels.len().div_ceil(COLS).max(1) as u32)
    }
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE).map_err(e)?;
        let (top, body) = root.split_vertically(50);
        top.titled(&self.title, (FONT, 22)).map_err(e)?;
        let rows = self.panels.len().div_ceil(COLS).max(1);
        for (area, (name, train, val)) in body.split_evenly((rows, COLS)).iter().zip(&self.panels) {
            let all = train.iter().chain(val);
            let xmax = all.clone().map(|p| p.0).fold(1.0, f64::max);
            let ys: Vec<f64> = all.map(|p| p.1).filter(|y| y.is_finite() && *y > 0.0).collect();
            let lo = ys.iter().copied().fold(f64::INFINITY, f64::min).min(1.0) * 0.8;
            let hi = ys.iter().copied().fold(0.0, f64::max).max(lo * 10.0) * 1.25;
            let mut c = ChartBuilder::on(area)
                .caption(name, (FONT, 15))
                .margin(10)
                .x_label_area_size(34)
                .y_label_area_size(56)
                .build_cartesian_2d(0.0..xmax, (lo..hi).log_scale())
                .map_err(e)?;
            c.configure_mesh()
                .x_labels(5)
                .y_labels(5)
                .light_line_style(WHITE.mix(0.0))
                .x_desc("step")
                .y_desc("loss")
                .label_style((FONT, 12))
                .axis_desc_style((FONT, 13))
                .x_label_formatter(&|x| format!("{x:.0}"))
                .y_label_formatter(&|y| if *y >= 1.0 { format!("{y:.0}") } else { format!("{y:.2}") })
                .draw()
                .map_err(e)?;
            let blue = RGBColor(31, 119, 180);
            let orange = RGBColor(255, 127, 14);
            c.draw_series(LineSeries::new(train.iter().copied().filter(|p| p.1 > 0.0), blue.stroke_width(1)))
                .map_err(e)?
                .label("training")
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], blue.stroke_width(2)));
            c.draw_series(LineSeries::new(val.iter().copied().filter(|p| p.1 > 0.0), orange.stroke_width(2)))
                .map_err(e)?
                .label("validation")
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], orange.stroke_width(2)));
            let ink: Vec<Ink> = train
                .iter()
                .chain(val.iter())
                .filter(|p| p.1 > 0.0)
                .map(|p| {
                    let q = c.backend_coord(p);
                    [(q.0 - 2, q.1 - 2), (q.0 + 2, q.1 + 2)]
                })
                .collect();
            legend(&mut c, 12, &["training", "validation"], &ink)?;
        }
        root.present().map_err(e)
    }
}

fn slug(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).collect()
}

/// A group's figure name: `success_bars-k8`, `success_bars-k8-student_scale_2` (groups are
/// the first K tasks of a spec's list, so K and the variant name one).
fn stem(base: &str, g: &Group<'_>, many: bool) -> String {
    if !many {
        return base.to_string();
    }
    let mut s = format!("{base}-k{}", g.tasks.len());
    if !g.variant.is_empty() {
        s.push_str(&format!("-{}", slug(&g.variant)));
    }
    s
}

fn bars(g: &Group<'_>) -> Bars {
    let mut categories: Vec<String> = g.tasks.iter().map(|t| t.replace('_', " ")).collect();
    categories.push("Avg.".into());
    let mut vel = 0;
    let series = g
        .rows
        .iter()
        .map(|r| {
            let rank = if r.method == "velocity" {
                vel += 1;
                vel - 1
            } else {
                0
            };
            let mut vals: Vec<Option<(f64, f64, f64)>> = g
                .tasks
                .iter()
                .zip(&r.per_task)
                .map(|(t, m)| {
                    let (k, n) = m.as_ref()?.pooled(t)?;
                    let (lo, hi) = stats::wilson(k, n, 0.95);
                    Some((k as f64 / n.max(1) as f64, lo, hi))
                })
                .collect();
            vals.push(
                report::average(&r.runs(&g.tasks)).filter(|_| r.complete()).map(|a| (a.mean, a.ci.0, a.ci.1)),
            );
            (r.name.clone(), colour(r.method, rank), vals)
        })
        .collect();
    let mut title = format!("Success per task, K = {}", g.tasks.len());
    if !g.variant.is_empty() {
        title.push_str(&format!(" ({})", g.variant));
    }
    Bars { title, categories, series }
}

fn pts(a: &Average, x: f64) -> (f64, f64, f64, f64) {
    (x, 100.0 * a.mean, 100.0 * a.ci.0, 100.0 * a.ci.1)
}

fn lambda_figure(g: &Group<'_>) -> Option<Lines> {
    let (cols, experts) = report::lambda_series(g);
    let constant: Vec<(f64, Average)> = cols.iter().filter_map(|(_, l, a)| Some(((*l)?, *a))).collect();
    if constant.len() < 2 {
        return None;
    }
    let mut lines = vec![Line {
        name: "velocity distillation (λ = 0: naive)".into(),
        colour: colour("velocity", 0),
        points: constant.iter().map(|(l, a)| pts(a, 4.0 * l)).collect(),
        stars: false,
        dashed: false,
        published: false,
    }];
    // A schedule λ(t) has no place on the λ axis: each is a mark with its interval at its own
    // place right of it (two levels across the axis hid each other when they were close).
    let schedules: Vec<&(String, Option<f64>, Average)> = cols.iter().filter(|c| c.1.is_none()).collect();
    for (i, (name, _, a)) in schedules.iter().enumerate() {
        lines.push(Line {
            name: format!("velocity, λ(t) = {name}"),
            colour: colour("velocity", i + 1),
            points: vec![pts(a, 5.0 + i as f64)],
            stars: true,
            dashed: false,
            published: false,
        });
    }
    let right = if schedules.is_empty() { 4.2 } else { 4.5 + schedules.len() as f64 };
    if let Some(x) = experts {
        lines.push(Line {
            name: "single-task experts' average".into(),
            colour: colour("expert", 0),
            points: vec![pts(&x, -0.2), pts(&x, right)],
            stars: false,
            dashed: true,
            published: false,
        });
    }
    if g.paper {
        let published = paper::published();
        if let Some(v) = paper::lookup(&published, "expert", None, "average") {
            lines.push(Line {
                name: "paper: experts' average (RLBench)".into(),
                colour: RGBColor(170, 170, 170),
                points: vec![(-0.2, v, v, v), (right, v, v, v)],
                stars: false,
                dashed: true,
                published: false,
            });
        }
        let p: Vec<(f64, f64, f64, f64)> = constant
            .iter()
            .filter_map(|(l, _)| {
                let v = paper::lookup(&published, "velocity", Some(*l), "average")?;
                Some((4.0 * l, v, v, v))
            })
            .collect();
        lines.push(Line {
            name: "paper (RLBench)".into(),
            colour: RGBColor(120, 120, 120),
            points: p,
            stars: false,
            dashed: false,
            published: true,
        });
    }
    // λ on whole-number positions (4λ): 0, 0.25, ..., 1 at 0, 1, ..., 4; the schedules after.
    let mut ticks: Vec<(f64, String)> =
        [0.0, 0.25, 0.5, 0.75, 1.0].iter().map(|&x| (4.0 * x, format!("{x}"))).collect();
    ticks.extend(schedules.iter().enumerate().map(|(i, c)| (5.0 + i as f64, format!("λ(t) {}", c.0))));
    Some(Lines {
        title: format!("Sensitivity to λ, K = {}", g.tasks.len()),
        x_desc: "distillation weight λ (then each λ(t) schedule)".into(),
        x_range: (-0.2, right),
        ticks,
        lines,
    })
}

fn scalability_figure(groups: &[Group<'_>]) -> Option<Lines> {
    let mut ks: Vec<usize> = groups.iter().map(|g| g.tasks.len()).collect();
    ks.sort();
    ks.dedup();
    if ks.len() < 2 {
        return None;
    }
    let x = |k: usize| (k as f64).log2();
    let series = report::scalability(groups);
    let mut lines = Vec::new();
    let mut vel = 0;
    // The widest variant's students (the larger student) are stars.
    let stars = |name: &str| name.contains("student_scale=") && !name.contains("student_scale=1)");
    for (name, by_k) in &series {
        let method = if name.starts_with("Expert") {
            "expert"
        } else if name.starts_with("Naive") {
            "naive"
        } else if name.starts_with("Amalgamation") {
            "amalgamation"
        } else if name.starts_with("Target") {
            "target"
        } else {
            vel += 1;
            "velocity"
        };
        lines.push(Line {
            name: if method == "expert" { "single-task experts' average".into() } else { name.clone() },
            colour: colour(method, vel.max(1) - 1),
            points: by_k.iter().map(|(k, a)| pts(a, x(*k))).collect(),
            stars: stars(name),
            dashed: method == "expert",
            published: false,
        });
    }
    // The paper's stated values, one ring per method in the method's colour (at K = 8 the
    // experts' and velocity's would otherwise be two grey rings).
    let published = paper::published();
    let mut methods: Vec<&str> = Vec::new();
    for p in published.iter().filter(|p| p.table == "figure3" && ks.contains(&p.k)) {
        if !methods.contains(&p.method.as_str()) {
            methods.push(&p.method);
        }
    }
    for m in methods {
        let p: Vec<(f64, f64, f64, f64)> = published
            .iter()
            .filter(|p| p.table == "figure3" && ks.contains(&p.k) && p.method == m)
            .map(|p| (x(p.k), p.success, p.success, p.success))
            .collect();
        let who = if m == "expert" { "experts' average".to_string() } else { m.to_string() };
        lines.push(Line {
            name: format!("paper: {who} (RLBench, as stated)"),
            colour: colour(m, 0),
            points: p,
            stars: false,
            dashed: false,
            published: true,
        });
    }
    let lo = x(ks[0]) - 0.3;
    let hi = x(*ks.last().expect("two or more")) + 0.3;
    Some(Lines {
        title: "Scalability: average success against the number of tasks".into(),
        x_desc: "number of tasks K".into(),
        x_range: (lo, hi),
        ticks: ks.iter().map(|&k| (x(k), k.to_string())).collect(),
        lines,
    })
}

/// Success against the student's budget (a fraction of the matched one, on a log axis),
/// one line with its band per student method, the experts' average dashed.
fn budget_figure(p: &report::BudgetPanel<'_>) -> Lines {
    let mut budgets: Vec<f64> = p.methods.iter().flat_map(|m| m.2.iter().map(|x| x.0)).collect();
    budgets.sort_by(f64::total_cmp);
    budgets.dedup();
    let x = |b: f64| b.log2();
    let (lo, hi) = (x(budgets[0]) - 0.3, x(*budgets.last().expect("two or more")) + 0.3);
    let mut lines = Vec::new();
    let mut vel = 0;
    for (name, method, at) in &p.methods {
        if *method == "velocity" {
            vel += 1;
        }
        lines.push(Line {
            name: name.clone(),
            colour: colour(method, vel.max(1) - 1),
            points: at
                .iter()
                .filter_map(|(b, g, r)| report::average(&r.runs(&g.tasks)).map(|a| pts(&a, x(*b))))
                .collect(),
            stars: false,
            dashed: false,
            published: false,
        });
    }
    if let Some(a) = p.experts {
        lines.push(Line {
            name: "single-task experts' average".into(),
            colour: colour("expert", 0),
            points: vec![pts(&a, x(budgets[0])), pts(&a, x(*budgets.last().expect("two or more")))],
            stars: false,
            dashed: true,
            published: false,
        });
    }
    Lines {
        title: format!("Budget study, {}: average success against the student's budget", p.title),
        x_desc: "student's budget, as a fraction of the matched budget (its experts' steps summed)".into(),
        x_range: (lo, hi),
        ticks: budgets.iter().map(|&b| (x(b), report::fraction(b))).collect(),
        lines,
    }
}

fn curves(view: &ReportView<'_>, models: &[Model]) -> Result<Option<Curves>, ArchiveError> {
    if !view.manifest.tables.contains_key("panda_curves") {
        return Ok(None);
    }
    let t = frame::table(view.archive, view.manifest, "panda_curves")?;
    let split = frame::table_strs(view.archive, &t, "panda_curves", "split")?;
    let step = frame::table_floats(view.archive, &t, "panda_curves", "step")?;
    let loss = frame::table_floats(view.archive, &t, "panda_curves", "loss")?;
    type Curve = (Vec<(f64, f64)>, Vec<(f64, f64)>);
    let mut by: BTreeMap<(frame::ModelKey, u64), Curve> = BTreeMap::new();
    for i in 0..t.cell.len() {
        let c = by.entry((t.model[i].clone(), t.seed[i])).or_default();
        let side = if split[i].as_deref() == Some("validation") { &mut c.1 } else { &mut c.0 };
        side.push((step[i], loss[i]));
    }
    let mut panels = Vec::new();
    for m in models {
        let Some(seed) = m.seeds().first().copied() else { continue };
        if let Some((train, val)) = by.remove(&(m.key.clone(), seed)) {
            let mut name = format!("{} (seed {seed})", display_name(&m.key));
            if !m.is(MethodName::Expert) {
                name.push_str(&format!(", K = {}", m.key.task_set.split(',').count()));
                // A swept student's panels tell apart by its variant (`budget=0.25`).
                if !m.key.variant.is_empty() {
                    name.push_str(&format!(", {}", m.key.variant));
                }
            }
            panels.push((name, train, val));
        }
    }
    Ok((!panels.is_empty()).then(|| Curves {
        title: format!("{}: training and validation loss", view.manifest.spec_name),
        panels,
    }))
}

/// Every figure of a Panda archive with evaluated models.
pub fn figures(view: &ReportView<'_>, models: &[Model]) -> Result<Vec<ReportFile>, ArchiveError> {
    let fail = |message: String| ArchiveError::Invalid { path: view.archive.root.clone(), message };
    let groups = report::groups(models);
    let mut out = Vec::new();
    let many = groups.len() > 1;
    // Two task sets of one size and variant (explicit `task_sets`) are numbered.
    let mut used: std::collections::BTreeSet<String> = Default::default();
    let mut unique = |s: String| {
        let mut name = s.clone();
        let mut i = 2;
        while !used.insert(name.clone()) {
            name = format!("{s}-{i}");
            i += 1;
        }
        name
    };
    for g in &groups {
        out.extend(render(&unique(stem("success_bars", g, many)), &bars(g)).map_err(fail)?);
    }
    let lam = report::lambda_groups(&groups);
    for g in &lam {
        if let Some(f) = lambda_figure(g) {
            out.extend(render(&unique(stem("lambda", g, lam.len() > 1)), &f).map_err(fail)?);
        }
    }
    if let Some(f) = scalability_figure(&groups) {
        out.extend(render("scalability", &f).map_err(fail)?);
    }
    let panels = report::budget_panels(&groups);
    for p in &panels {
        let k = p.methods.first().and_then(|m| m.2.first()).map_or(0, |x| x.1.tasks.len());
        out.extend(render(&unique(format!("budget_k{k}")), &budget_figure(p)).map_err(fail)?);
    }
    if let Some(f) = curves(view, models)? {
        out.extend(render("loss_curves", &f).map_err(fail)?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn legend_goes_to_the_first_free_corner() {
        // A 1000 x 500 area at (60, 40) and a 200 x 100 legend.
        let (base, dim, size) = ((60, 40), (1000, 500), (200, 100));
        assert_eq!(corner(base, dim, size, &[]), Corner::UpperRight);
        // A mark in the upper right (the paper's value at K = 8) moves it left.
        let upper_right = [(60 + 950, 40 + 50), (60 + 955, 40 + 55)];
        assert_eq!(corner(base, dim, size, &[upper_right]), Corner::UpperLeft);
        // Both upper corners taken: the lower right.
        let upper_left = [(60 + 20, 40 + 20), (60 + 30, 40 + 30)];
        assert_eq!(corner(base, dim, size, &[upper_right, upper_left]), Corner::LowerRight);
        // A bar that rises through the whole right side counts in both right corners.
        let bar = [(60 + 900, 40 + 500), (60 + 920, 40 + 10)];
        assert_eq!(corner(base, dim, size, &[bar, upper_left]), Corner::LowerLeft);
        // Ink just outside a box's 3 px margin does not count.
        let near = [(60 + 1000 - 200 - 5 - 4, 40 + 50), (60 + 1000 - 200 - 5 - 4, 40 + 50)];
        assert_eq!(corner(base, dim, size, &[near]), Corner::UpperRight);
        // Every corner covered: the one covering the fewest, the first of a tie. Here the
        // upper right covers 3 (two marks and the bar), the upper left 1, the lower
        // right 1 (the bar) and the lower left 2.
        let lower_left = [(70, 520), (80, 530)];
        let ink = [upper_right, upper_right, upper_left, bar, lower_left, lower_left];
        assert_eq!(corner(base, dim, size, &ink), Corner::UpperLeft);
        assert_eq!(corner(base, dim, size, &ink[1..]), Corner::UpperLeft);
        assert_eq!(
            corner(base, dim, size, &[upper_right, bar, lower_left, upper_left, upper_left]),
            Corner::LowerRight
        );
    }
}
