//! The toy figure, after the paper's "Toy 1D example": a panel per model with the learned
//! probability path `p_t(x)` as a heatmap over `(t, x)`, the velocity field as arrows, a few
//! integrated trajectories, `p0` on the left, `p1` on the right (samples and target), and a
//! strip of final samples underneath. PNG and SVG, with the font shipped in `assets/`.

use std::collections::BTreeMap;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;

use crate::core::archive::{Archive, ArchiveError, Manifest};
use crate::core::report::frame::{self, ModelKey};
use crate::core::report::{Summary, display_name, png_bytes, register_font};

/// Everything one panel shows.
#[derive(Debug, Clone, Default)]
pub struct Panel {
    pub title: String,
    pub times: Vec<f64>,
    pub xs: Vec<f64>,
    pub bin: f64,
    /// `density[i][j]` at `times[i]`, `xs[j]`.
    pub density: Vec<Vec<f64>>,
    /// `(t, x, v)`.
    pub field: Vec<(f64, f64, f64)>,
    pub trajectories: Vec<Vec<(f64, f64)>>,
    pub finals: Vec<f64>,
    /// `(mu, sigma)` of the tasks the model targets.
    pub targets: Vec<(f64, f64)>,
    /// The x range drawn (shared by the panels of one figure).
    pub range: (f64, f64),
}

const PANEL_W: u32 = 620;
const PANEL_H: u32 = 520;
const COLS: usize = 3;

fn normal_pdf(x: f64, mu: f64, sigma: f64) -> f64 {
    (-(x - mu).powi(2) / (2.0 * sigma * sigma)).exp() / (sigma * (2.0 * std::f64::consts::PI).sqrt())
}

fn e<E: std::fmt::Display>(err: E) -> String {
    err.to_string()
}

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, p: &Panel) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let (w, h) = area.dim_in_pixel();
    let (title, rest) = area.split_vertically(30);
    title.titled(&p.title, ("sans-serif", 17)).map_err(e)?;
    let (main, strip) = rest.split_vertically(h - 30 - 70);
    let (left, mr) = main.split_horizontally((w as f64 * 0.13) as u32);
    let (center, right) = mr.split_horizontally((w as f64 * 0.62) as u32);
    let (lo, hi) = p.range;

    // p0 on the left.
    let mut c = ChartBuilder::on(&left)
        .margin_top(5)
        .x_label_area_size(30)
        .y_label_area_size(38)
        .build_cartesian_2d(0.0..0.45f64, lo..hi)
        .map_err(e)?;
    c.configure_mesh()
        .disable_mesh()
        .x_labels(2)
        .y_labels(7)
        .x_desc("p0")
        .y_desc("x")
        .label_style(("sans-serif", 11))
        .draw()
        .map_err(e)?;
    let n = 200;
    let curve: Vec<(f64, f64)> =
        (0..=n).map(|i| lo + (hi - lo) * i as f64 / n as f64).map(|x| (normal_pdf(x, 0.0, 1.0), x)).collect();
    c.draw_series(LineSeries::new(curve, BLUE.stroke_width(2))).map_err(e)?;

    // The heatmap, field and trajectories.
    let mut c = ChartBuilder::on(&center)
        .margin_top(5)
        .margin_left(4)
        .x_label_area_size(30)
        .build_cartesian_2d(0.0..1.0f64, lo..hi)
        .map_err(e)?;
    c.configure_mesh()
        .disable_mesh()
        .x_labels(6)
        .y_labels(0)
        .x_desc("t")
        .label_style(("sans-serif", 11))
        .draw()
        .map_err(e)?;
    let max = p.density.iter().flatten().cloned().fold(0.0, f64::max).max(1e-12);
    let background = ViridisRGB::get_color(0.0f64);
    c.draw_series(std::iter::once(Rectangle::new([(0.0, lo), (1.0, hi)], background.filled()))).map_err(e)?;
    let mut rects = Vec::new();
    for i in 0..p.times.len().saturating_sub(1) {
        for (j, &x) in p.xs.iter().enumerate() {
            let v = (p.density[i][j] / max).sqrt();
            if v < 0.03 {
                continue;
            }
            rects.push(Rectangle::new(
                [(p.times[i], x - p.bin / 2.0), (p.times[i + 1], x + p.bin / 2.0)],
                ViridisRGB::get_color(v.min(1.0)).filled(),
            ));
        }
    }
    c.draw_series(rects).map_err(e)?;
    // Arrows of unit pixel length along (1, v).
    let (pw, ph) = center.dim_in_pixel();
    let (sx, sy) = (pw as f64, ph as f64 / (hi - lo));
    let arrow = RGBAColor(255, 255, 255, 0.55);
    for &(t, x, v) in &p.field {
        let (dx, dy) = (sx, sy * v);
        let len = (dx * dx + dy * dy).sqrt().max(1e-9);
        let l = 11.0;
        let (ux, uy) = (dx / len, dy / len);
        let tip = (t + l * ux / sx, x + l * uy / sy);
        let back = |ang: f64| {
            let (c, s) = (ang.cos(), ang.sin());
            let (bx, by) = (-(ux * c - uy * s) * 4.0, -(ux * s + uy * c) * 4.0);
            (tip.0 + bx / sx, tip.1 + by / sy)
        };
        c.draw_series(std::iter::once(PathElement::new(vec![(t, x), tip], arrow.stroke_width(1))))
            .map_err(e)?;
        c.draw_series(std::iter::once(PathElement::new(
            vec![back(0.5), tip, back(-0.5)],
            arrow.stroke_width(1),
        )))
        .map_err(e)?;
    }
    for traj in &p.trajectories {
        c.draw_series(LineSeries::new(traj.iter().copied(), RGBColor(255, 140, 0).stroke_width(1)))
            .map_err(e)?;
    }

    // p1 on the right: the samples' histogram and the target density.
    let xmax = p
        .targets
        .iter()
        .map(|&(_, s)| 1.0 / (s * (2.0 * std::f64::consts::PI).sqrt() * p.targets.len() as f64))
        .fold(0.4, f64::max)
        * 1.15;
    let mut c = ChartBuilder::on(&right)
        .margin_top(5)
        .margin_right(10)
        .x_label_area_size(30)
        .build_cartesian_2d(0.0..xmax, lo..hi)
        .map_err(e)?;
    c.configure_mesh()
        .disable_mesh()
        .x_labels(3)
        .y_labels(0)
        // Its 0 would sit on the t axis's 1.0, at the same pixel.
        .x_label_formatter(&|x| if *x == 0.0 { String::new() } else { format!("{x:.1}") })
        .x_desc("p1")
        .label_style(("sans-serif", 11))
        .draw()
        .map_err(e)?;
    let nf = p.finals.len().max(1) as f64;
    let mut hist = vec![0.0; p.xs.len()];
    let base = p.xs.first().map(|x| x - p.bin / 2.0).unwrap_or(lo);
    for &x in &p.finals {
        let j = ((x - base) / p.bin).floor();
        if j >= 0.0 && (j as usize) < hist.len() {
            hist[j as usize] += 1.0 / (nf * p.bin);
        }
    }
    c.draw_series(p.xs.iter().zip(&hist).filter(|(_, v)| **v > 0.0).map(|(&x, &v)| {
        Rectangle::new(
            [(0.0, x - p.bin / 2.0), (v.min(xmax), x + p.bin / 2.0)],
            RGBColor(90, 90, 200).mix(0.6).filled(),
        )
    }))
    .map_err(e)?;
    let k = p.targets.len().max(1) as f64;
    let n = 600;
    let target: Vec<(f64, f64)> = (0..=n)
        .map(|i| lo + (hi - lo) * i as f64 / n as f64)
        .map(|x| (p.targets.iter().map(|&(m, s)| normal_pdf(x, m, s)).sum::<f64>() / k, x))
        .collect();
    c.draw_series(LineSeries::new(target, RED.stroke_width(2))).map_err(e)?;

    // Final samples, a strip under the panel (position left to right).
    let (_, strip) = strip.split_horizontally((w as f64 * 0.13) as u32);
    let mut c = ChartBuilder::on(&strip)
        .margin_right(10)
        .margin_bottom(4)
        .x_label_area_size(22)
        .build_cartesian_2d(lo..hi, 0.0..1.0f64)
        .map_err(e)?;
    c.configure_mesh()
        .disable_mesh()
        .x_labels(7)
        .y_labels(0)
        .x_desc("final samples x")
        .label_style(("sans-serif", 10))
        .draw()
        .map_err(e)?;
    let step = (p.finals.len() / 1500).max(1);
    c.draw_series(p.finals.iter().enumerate().step_by(step).filter(|(_, x)| **x > lo && **x < hi).map(
        |(i, &x)| {
            let jitter = ((i as u64).wrapping_mul(2654435761) % 1000) as f64 / 1000.0;
            Circle::new((x, 0.1 + 0.8 * jitter), 1, RGBColor(40, 40, 160).mix(0.5).filled())
        },
    ))
    .map_err(e)?;
    for &(m, _) in &p.targets {
        c.draw_series(std::iter::once(PathElement::new(vec![(m, 0.0), (m, 1.0)], RED.stroke_width(1))))
            .map_err(e)?;
    }
    Ok(())
}

/// Draws `panels` in a grid onto `root`.
pub fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    caption: &str,
    panels: &[Panel],
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    register_font();
    root.fill(&WHITE).map_err(e)?;
    let (top, body) = root.split_vertically(40);
    top.titled(caption, ("sans-serif", 22)).map_err(e)?;
    let rows = panels.len().div_ceil(COLS).max(1);
    let areas = body.split_evenly((rows, COLS));
    for (area, p) in areas.iter().zip(panels) {
        draw_panel(area, p)?;
    }
    root.present().map_err(e)?;
    Ok(())
}

/// Size in pixels of a figure with `n` panels (at least 1600 px wide).
pub fn size(n: usize) -> (u32, u32) {
    let rows = n.div_ceil(COLS).max(1) as u32;
    (PANEL_W * COLS as u32, 40 + PANEL_H * rows)
}

/// Renders `panels` as PNG bytes and SVG text.
pub fn render(caption: &str, panels: &[Panel]) -> Result<(Vec<u8>, Vec<u8>), String> {
    let (w, h) = size(panels.len());
    let mut svg = String::new();
    draw(SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area(), caption, panels)?;
    let mut raw = vec![0u8; (w * h * 3) as usize];
    draw(BitMapBackend::with_buffer(&mut raw, (w, h)).into_drawing_area(), caption, panels)?;
    let img = png_bytes(&raw, w, h)?;
    Ok((img, svg.into_bytes()))
}

fn targets_by_cell(manifest: &Manifest) -> BTreeMap<String, Vec<(f64, f64)>> {
    let mut out = BTreeMap::new();
    for c in manifest.plan.get("cells").and_then(|c| c.as_array()).into_iter().flatten() {
        let id = c.get("id").and_then(|v| v.as_str()).unwrap_or_default().to_string();
        let ts = c
            .get("tasks")
            .and_then(|t| t.as_array())
            .into_iter()
            .flatten()
            .filter_map(|t| {
                let d = t.get("definition")?;
                Some((d.get("mu")?.as_f64()?, d.get("sigma")?.as_f64()?))
            })
            .collect();
        out.insert(id, ts);
    }
    out
}

/// The figures of an archive: one per (task set, variant), each model's first seed.
/// Returns `(file name, bytes)`.
pub fn toy_figures(
    archive: &Archive,
    manifest: &Manifest,
    summary: &Summary,
) -> Result<Vec<(String, Vec<u8>)>, ArchiveError> {
    let targets = targets_by_cell(manifest);
    let dens = frame::table(archive, manifest, "toy_density")?;
    let d_t = frame::table_floats(archive, &dens, "toy_density", "t")?;
    let d_x = frame::table_floats(archive, &dens, "toy_density", "x")?;
    let d_v = frame::table_floats(archive, &dens, "toy_density", "density")?;
    let field = frame::table(archive, manifest, "toy_field")?;
    let f_t = frame::table_floats(archive, &field, "toy_field", "t")?;
    let f_x = frame::table_floats(archive, &field, "toy_field", "x")?;
    let f_v = frame::table_floats(archive, &field, "toy_field", "v")?;
    let samples = frame::table(archive, manifest, "toy_samples")?;
    let s_kind = frame::table_strs(archive, &samples, "toy_samples", "kind")?;
    let s_traj = frame::table_floats(archive, &samples, "toy_samples", "trajectory")?;
    let s_t = frame::table_floats(archive, &samples, "toy_samples", "t")?;
    let s_x = frame::table_floats(archive, &samples, "toy_samples", "x")?;

    // Each model's first seed and its cell.
    let mut first: BTreeMap<ModelKey, (u64, String)> = BTreeMap::new();
    for (i, m) in dens.model.iter().enumerate() {
        let e = first.entry(m.clone()).or_insert((dens.seed[i], dens.cell[i].clone()));
        if dens.seed[i] < e.0 {
            *e = (dens.seed[i], dens.cell[i].clone());
        }
    }
    let mut panels: BTreeMap<String, Panel> = BTreeMap::new();
    for (m, (seed, cell)) in &first {
        let w1 = summary.values.get(&(m.clone(), "w1_pooled".into(), None)).and_then(|v| v.first());
        let title = match w1 {
            Some(w) => format!("{} (seed {seed}, W1 {w:.3})", display_name(m)),
            None => format!("{} (seed {seed})", display_name(m)),
        };
        panels.insert(
            cell.clone(),
            Panel { title, targets: targets.get(cell).cloned().unwrap_or_default(), ..Default::default() },
        );
    }
    // Density grid.
    // Per cell: times, positions and the density at (t, x) (keyed by their bits).
    type Grid = (Vec<f64>, Vec<f64>, BTreeMap<(u64, u64), f64>);
    let mut grid: BTreeMap<String, Grid> = BTreeMap::new();
    for i in 0..dens.cell.len() {
        if !panels.contains_key(&dens.cell[i]) {
            continue;
        }
        let g = grid.entry(dens.cell[i].clone()).or_default();
        g.2.insert((d_t[i].to_bits(), d_x[i].to_bits()), d_v[i]);
        if g.0.last() != Some(&d_t[i]) && !g.0.contains(&d_t[i]) {
            g.0.push(d_t[i]);
        }
        if !g.1.contains(&d_x[i]) {
            g.1.push(d_x[i]);
        }
    }
    for (cell, (mut ts, mut xs, vals)) in grid {
        ts.sort_by(f64::total_cmp);
        xs.sort_by(f64::total_cmp);
        let p = panels.get_mut(&cell).expect("panel exists");
        p.bin = if xs.len() > 1 { xs[1] - xs[0] } else { 1.0 };
        p.density = ts
            .iter()
            .map(|t| xs.iter().map(|x| *vals.get(&(t.to_bits(), x.to_bits())).unwrap_or(&0.0)).collect())
            .collect();
        p.times = ts;
        p.xs = xs;
    }
    // Field: every other time and position of each cell's grid (rows are t-major); for a
    // task-conditioned student, the first task's field only.
    let mut seen: BTreeMap<String, (Option<String>, usize)> = BTreeMap::new();
    for i in 0..field.cell.len() {
        let Some(p) = panels.get_mut(&field.cell[i]) else { continue };
        let (task, row) = seen.entry(field.cell[i].clone()).or_insert_with(|| (field.task[i].clone(), 0));
        if *task != field.task[i] {
            continue;
        }
        let (ti, xi) = (*row / super::run::FIELD_X, *row % super::run::FIELD_X);
        *row += 1;
        if ti % 2 == 0 && xi % 2 == 0 && f_t[i] < 1.0 {
            p.field.push((f_t[i], f_x[i], f_v[i]));
        }
    }
    // Samples and trajectories.
    let mut trajs: BTreeMap<(String, u64), Vec<(f64, f64)>> = BTreeMap::new();
    for i in 0..samples.cell.len() {
        let Some(p) = panels.get_mut(&samples.cell[i]) else { continue };
        match s_kind[i].as_deref() {
            Some("final") => p.finals.push(s_x[i]),
            Some("trajectory") => {
                trajs.entry((samples.cell[i].clone(), s_traj[i] as u64)).or_default().push((s_t[i], s_x[i]))
            }
            _ => {}
        }
    }
    for ((cell, _), path) in trajs {
        if let Some(p) = panels.get_mut(&cell) {
            p.trajectories.push(path);
        }
    }
    // One figure per (task set, variant), panels in table order.
    let mut out = Vec::new();
    let groups = summary.groups();
    let n_groups = groups.len();
    for (set, variant) in groups {
        let mut list: Vec<Panel> = summary
            .group_models(&set, &variant)
            .into_iter()
            .filter_map(|m| first.get(m).and_then(|(_, cell)| panels.get(cell)).cloned())
            .collect();
        let lo =
            list.iter().filter_map(|p| p.xs.first().map(|x| x - p.bin / 2.0)).fold(f64::INFINITY, f64::min);
        let hi = list
            .iter()
            .filter_map(|p| p.xs.last().map(|x| x + p.bin / 2.0))
            .fold(f64::NEG_INFINITY, f64::max);
        for p in &mut list {
            p.range = if lo < hi { (lo, hi) } else { (-6.0, 6.0) };
        }
        if list.is_empty() {
            continue;
        }
        let mut caption = format!("Toy 1D: tasks {set}");
        if !variant.is_empty() {
            caption.push_str(&format!(", {variant}"));
        }
        let (png, svg) = render(&caption, &list)
            .map_err(|message| ArchiveError::Invalid { path: archive.root.clone(), message })?;
        let stem = if n_groups == 1 {
            "toy_figure".to_string()
        } else {
            let slug: String = format!("{set}-{variant}")
                .chars()
                .map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' })
                .collect();
            format!("toy_figure-{}", slug.trim_end_matches('-'))
        };
        out.push((format!("{stem}.png"), png));
        out.push((format!("{stem}.svg"), svg));
    }
    Ok(out)
}
