//! Pictures of episodes: a recorded state trajectory ([`StepState`]s, as evaluation keeps them
//! in `panda_traces`) drawn by the suite's snapshot renderer, the scene reset from the
//! episode's seed and put into each recorded state: the point cloud the cameras see there
//! (the arm included), the tcp marked with the gripper's state. A **strip** is a PNG of a few
//! evenly spaced frames per episode, one row per episode (the report's `strips/`); an
//! **animation** is a GIF of every `every`-th step (`flowdistill render`).
//!
//! `render` draws with MuJoCo's own renderer where it runs headless (an offscreen EGL
//! context: Debian's `libegl1` with Mesa, or a GPU driver's), else, and always in reports,
//! with the snapshot renderer: the observation clouds, which need only MuJoCo's ray casts and
//! so give the same bytes on every machine (an OpenGL rasteriser's need not).

use plotters::prelude::*;
use tasks::sim::{CameraRig, CloudConfig};
use tasks::suite::eval::StepState;
use tasks::suite::{Episode, Task};

use std::collections::BTreeMap;

use super::files::FilesError;
use crate::core::archive::ArchiveError;
use crate::core::report::frame::{self, ModelKey};
use crate::core::report::{ReportFile, display_name};
use crate::core::suite::ReportView;

/// One episode to draw.
pub struct Drawn<'a> {
    /// Its evaluation seed (the scene is reset from it).
    pub seed: u64,
    /// Its index in the evaluation, for the row's label.
    pub index: u64,
    pub success: bool,
    /// The state at reset and after each control step.
    pub states: &'a [StepState],
}

fn e<E: std::fmt::Display>(err: E) -> FilesError {
    FilesError::Draw(err.to_string())
}

/// `n` steps of an episode of `len` states, evenly spaced, the first and the last included.
pub fn frame_steps(len: usize, n: usize) -> Vec<usize> {
    match (len, n) {
        (0, _) | (_, 0) => Vec::new(),
        (1, _) | (_, 1) => vec![len - 1],
        _ => {
            let n = n.min(len);
            let mut v: Vec<usize> = (0..n).map(|i| (i * (len - 1) + (n - 1) / 2) / (n - 1)).collect();
            v.dedup();
            v
        }
    }
}

/// Draws state `step` of `ep` into `area`: the cloud seen there, the tcp, a caption.
fn draw_frame<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    ep: &mut Episode,
    d: &Drawn<'_>,
    step: usize,
    cfg: &CloudConfig,
) -> Result<(), FilesError>
where
    DB::ErrorType: 'static,
{
    let st = &d.states[step];
    if !ep.sim.set_qpos(&st.qpos) {
        return Err(FilesError::Draw(format!(
            "a recorded state has {} coordinates, the scene of seed {} has {}",
            st.qpos.len(),
            d.seed,
            ep.sim.data.qpos().len()
        )));
    }
    // The cloud's down-sampling seed: the evaluation's for that episode and step.
    let pts =
        CameraRig::default().cloud(&mut ep.sim, cfg, tasks::suite::obs::cloud_seed(d.seed, step)).points;
    area.fill(&WHITE).map_err(e)?;
    let gripper = if st.gripper > tasks::sim::env::GRIPPER_OPEN_AMOUNT { "open" } else { "closed" };
    let caption = caption(d, step);
    let (lo, hi) = (cfg.crop_min, cfg.crop_max);
    let zmax = pts.iter().map(|p| p[2] as f64).fold(0.05, f64::max).max(st.tcp[2] + 0.02);
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 12))
        .margin(2)
        .build_cartesian_3d(lo[0]..hi[0], 0.0..zmax, lo[1]..hi[1])
        .map_err(e)?;
    chart.with_projection(|mut p| {
        p.pitch = 0.55;
        p.yaw = 0.9;
        p.scale = 0.95;
        p.into_matrix()
    });
    chart
        .configure_axes()
        .x_labels(0)
        .y_labels(0)
        .z_labels(0)
        .light_grid_style(BLACK.mix(0.0))
        .bold_grid_style(BLACK.mix(0.08))
        .max_light_lines(0)
        .draw()
        .map_err(e)?;
    chart
        .draw_series(pts.iter().map(|p| {
            // Twelve height bands: the same picture in a smaller PNG than a continuous map.
            let z = p[2] as f64;
            let band = ((z / zmax) * 12.0).floor().clamp(0.0, 11.0) / 11.0;
            let color = ViridisRGB::get_color_normalized(band, 0.0, 1.0);
            Circle::new((p[0] as f64, z, p[1] as f64), 1, color.filled())
        }))
        .map_err(e)?;
    // The tcp: a ring when the gripper is open, a dot when closed.
    let tcp = (st.tcp[0], st.tcp[2], st.tcp[1]);
    let red = RGBColor(220, 30, 30);
    let style = if gripper == "open" { red.stroke_width(2) } else { red.filled() };
    chart.draw_series(std::iter::once(Circle::new(tcp, 4, style))).map_err(e)?;
    Ok(())
}

/// A strip: for each episode a row of `n` frames ([`frame_steps`]) of `frame` pixels each,
/// labelled on the left with the episode and its outcome; PNG bytes.
pub fn strip_png(
    task: &'static dyn Task,
    title: &str,
    episodes: &[Drawn<'_>],
    n: usize,
    cfg: &CloudConfig,
    frame: (u32, u32),
) -> Result<Vec<u8>, FilesError> {
    let (fw, fh) = frame;
    let (label_w, title_h) = (88u32, 22u32);
    let (w, h) = (label_w + fw * n as u32, title_h + fh * episodes.len().max(1) as u32);
    let mut raw = vec![0u8; (w * h * 3) as usize];
    {
        crate::core::report::register_font();
        let root = BitMapBackend::with_buffer(&mut raw, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        root.draw_text(title, &("sans-serif", 15).into_font().color(&BLACK), (6, 4)).map_err(e)?;
        for (row, d) in episodes.iter().enumerate() {
            let y = (title_h + fh * row as u32) as i32;
            let mut ep = Episode::reset(task, d.seed)?;
            let label = ("sans-serif", 12).into_font().color(&BLACK);
            let outcome = if d.success { "success" } else { "failure" };
            root.draw_text(&format!("episode {}", d.index), &label, (6, y + fh as i32 / 2 - 14))
                .map_err(e)?;
            root.draw_text(outcome, &label, (6, y + fh as i32 / 2 + 2)).map_err(e)?;
            for (col, step) in frame_steps(d.states.len(), n).into_iter().enumerate() {
                let x = (label_w + fw * col as u32) as i32;
                let area = root.clone().shrink((x, y), (fw, fh));
                draw_frame(&area, &mut ep, d, step, cfg)?;
            }
        }
        root.present().map_err(e)?;
    }
    crate::core::report::png_bytes_small(&raw, w, h).map_err(FilesError::Draw)
}

/// MuJoCo's renderer on an offscreen EGL context, looking at the robot and the task's scene
/// from the front left.
pub struct Camera {
    renderer: mujoco_rs::renderer::MjRenderer,
}

impl Camera {
    /// `Err` (why) where no offscreen context opens: no libEGL, no device.
    pub fn new(ep: &Episode, size: (u32, u32)) -> Result<Camera, String> {
        use mujoco_rs::prelude::*;
        let mut cam = MjvCamera::new_free(&ep.sim.model);
        cam.lookat = [0.5, 0.0, 0.3];
        cam.distance = 1.5;
        cam.azimuth = 150.0;
        cam.elevation = -25.0;
        let renderer = mujoco_rs::renderer::MjRenderer::builder()
            .width(size.0)
            .height(size.1)
            .camera(cam)
            .build(&ep.sim.model)
            .map_err(|e| e.to_string())?;
        Ok(Camera { renderer })
    }

    /// The RGB pixels of `ep` in state `st`.
    fn rgb(&mut self, ep: &mut Episode, st: &StepState) -> Result<Vec<u8>, String> {
        if !ep.sim.set_qpos(&st.qpos) {
            return Err("a recorded state is not of this scene".into());
        }
        self.renderer.sync_data(&mut ep.sim.data).map_err(|e| e.to_string())?;
        self.renderer.render().map_err(|e| e.to_string())?;
        self.renderer.rgb_flat().map(<[u8]>::to_vec).ok_or_else(|| "the renderer gave no RGB image".into())
    }
}

/// Writes `text` (the step, the gripper, the outcome) over a rendered frame.
fn caption_over(rgb: &mut [u8], size: (u32, u32), text: &str) -> Result<(), FilesError> {
    let root = BitMapBackend::with_buffer(rgb, size).into_drawing_area();
    root.fill(&TRANSPARENT).map_err(e)?;
    root.draw(&Rectangle::new([(0, 0), (size.0 as i32, 22)], WHITE.mix(0.8).filled())).map_err(e)?;
    root.draw_text(text, &("sans-serif", 15).into_font().color(&BLACK), (6, 4)).map_err(e)?;
    root.present().map_err(e)
}

/// The caption of a state of an episode.
fn caption(d: &Drawn<'_>, step: usize) -> String {
    let st = &d.states[step];
    let gripper = if st.gripper > tasks::sim::env::GRIPPER_OPEN_AMOUNT { "open" } else { "closed" };
    match (step + 1 == d.states.len(), d.success) {
        (false, _) => format!("step {step} · gripper {gripper}"),
        (true, true) => format!("step {step} · {gripper} · success"),
        (true, false) => format!("step {step} · {gripper} · failure"),
    }
}

/// An animated GIF of the episode: every `every`-th state and the last, `size` pixels, each
/// frame shown `delay_cs` hundredths of a second (the last one a second longer); drawn by
/// `camera` when given, else by the snapshot renderer.
pub fn animation_gif(
    task: &'static dyn Task,
    d: &Drawn<'_>,
    every: usize,
    cfg: &CloudConfig,
    size: (u32, u32),
    delay_cs: u16,
    mut camera: Option<&mut Camera>,
) -> Result<Vec<u8>, FilesError> {
    let (w, h) = size;
    let mut steps: Vec<usize> = (0..d.states.len()).step_by(every.max(1)).collect();
    if let Some(last) = d.states.len().checked_sub(1)
        && steps.last() != Some(&last)
    {
        steps.push(last);
    }
    let mut out = Vec::new();
    {
        let mut enc = gif::Encoder::new(&mut out, w as u16, h as u16, &[]).map_err(e)?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(e)?;
        let mut ep = Episode::reset(task, d.seed)?;
        crate::core::report::register_font();
        for (i, &step) in steps.iter().enumerate() {
            let raw = match camera.as_deref_mut() {
                Some(c) => {
                    let mut rgb = c.rgb(&mut ep, &d.states[step]).map_err(FilesError::Draw)?;
                    caption_over(&mut rgb, size, &caption(d, step))?;
                    rgb
                }
                None => {
                    let mut raw = vec![0u8; (w * h * 3) as usize];
                    {
                        let root = BitMapBackend::with_buffer(&mut raw, (w, h)).into_drawing_area();
                        draw_frame(&root, &mut ep, d, step, cfg)?;
                        root.present().map_err(e)?;
                    }
                    raw
                }
            };
            let mut f = gif::Frame::from_rgb_speed(w as u16, h as u16, &raw, 10);
            f.delay = if i + 1 == steps.len() { delay_cs + 100 } else { delay_cs };
            enc.write_frame(&f).map_err(e)?;
        }
    }
    Ok(out)
}

/// What `render` writes, by the output file's extension: `.gif` an animation of every
/// `every`-th step, `.png` a strip of `frames` frames.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Picture {
    Animation { every: usize },
    Strip { frames: usize },
}

impl Picture {
    pub fn for_path(path: &std::path::Path, every: usize, frames: usize) -> Result<Picture, String> {
        match path.extension().and_then(|x| x.to_str()).map(str::to_ascii_lowercase).as_deref() {
            Some("gif") if every >= 1 => Ok(Picture::Animation { every }),
            Some("png") if frames >= 1 => Ok(Picture::Strip { frames }),
            Some("gif") => Err("--every must be at least 1".into()),
            Some("png") => Err("--frames must be at least 1".into()),
            _ => Err(format!(
                "{}: the output must end in .gif (an animation) or .png (a strip)",
                path.display()
            )),
        }
    }
}

/// One episode as `picture`: GIF or PNG bytes, by MuJoCo's renderer where an offscreen
/// context opens (`mujoco`), else by the snapshot renderer (and `Err` says why in `fallback`).
pub fn draw(
    task: &'static dyn Task,
    title: &str,
    d: &Drawn<'_>,
    picture: Picture,
    cfg: &CloudConfig,
    mujoco: bool,
) -> Result<(Vec<u8>, Option<String>), FilesError> {
    let size = match picture {
        Picture::Animation { .. } => (480, 380),
        Picture::Strip { .. } => (240, 190),
    };
    let mut camera = None;
    let mut fallback = None;
    if mujoco {
        match Camera::new(&Episode::reset(task, d.seed)?, size) {
            Ok(c) => camera = Some(c),
            Err(why) => fallback = Some(why),
        }
    }
    let bytes = match (picture, camera.as_mut()) {
        (Picture::Animation { every }, c) => animation_gif(task, d, every, cfg, size, 15, c)?,
        (Picture::Strip { frames }, None) => {
            strip_png(task, title, std::slice::from_ref(d), frames, cfg, size)?
        }
        (Picture::Strip { frames }, Some(c)) => rendered_strip(task, title, d, frames, c, size)?,
    };
    Ok((bytes, fallback))
}

/// A strip of `n` frames of one episode drawn by MuJoCo's renderer.
fn rendered_strip(
    task: &'static dyn Task,
    title: &str,
    d: &Drawn<'_>,
    n: usize,
    camera: &mut Camera,
    frame: (u32, u32),
) -> Result<Vec<u8>, FilesError> {
    let (fw, fh) = frame;
    let steps = frame_steps(d.states.len(), n);
    let title_h = 22u32;
    let (w, h) = (fw * steps.len().max(1) as u32, title_h + fh);
    let mut raw = vec![255u8; (w * h * 3) as usize];
    {
        crate::core::report::register_font();
        let root = BitMapBackend::with_buffer(&mut raw, (w, h)).into_drawing_area();
        root.draw_text(title, &("sans-serif", 15).into_font().color(&BLACK), (6, 4)).map_err(e)?;
        root.present().map_err(e)?;
    }
    let mut ep = Episode::reset(task, d.seed)?;
    for (col, &step) in steps.iter().enumerate() {
        let mut rgb = camera.rgb(&mut ep, &d.states[step]).map_err(FilesError::Draw)?;
        caption_over(&mut rgb, frame, &caption(d, step))?;
        for y in 0..fh as usize {
            let dst = (((title_h as usize + y) * w as usize) + col * fw as usize) * 3;
            raw[dst..dst + fw as usize * 3]
                .copy_from_slice(&rgb[y * fw as usize * 3..(y + 1) * fw as usize * 3]);
        }
    }
    crate::core::report::png_bytes(&raw, w, h).map_err(FilesError::Draw)
}

/// The scripted expert's episode of `task` from `seed`, simulated with its states kept.
pub fn scripted_episode(
    task: &'static dyn Task,
    seed: u64,
) -> Result<tasks::suite::eval::EpisodeRun, FilesError> {
    let mut policy = tasks::suite::policy::Expert::default();
    let cfg = tasks::suite::eval::EvalConfig { states: true, ..Default::default() };
    Ok(tasks::suite::eval::evaluate(task, &[(0, seed)], &mut policy, &cfg)?.remove(0))
}

/// What the cell's own `episodes` rows recorded of episode `index` of `task` (read after
/// its record was checked, so this works while the run that wrote it goes on): (success,
/// control steps); none when it has no such row.
pub fn recorded(
    archive: &crate::core::archive::Archive,
    cell: &str,
    task: &str,
    index: u64,
) -> Result<Option<(bool, u64)>, ArchiveError> {
    let Some(df) = archive.cell_rows(cell, "episodes")? else { return Ok(None) };
    let path = archive.cell(cell).path(&crate::core::archive::rows_file("episodes"));
    let polars = |source| ArchiveError::Polars { path: path.clone(), source };
    let tasks = frame::strs(&df, "task").map_err(polars)?;
    let episode = frame::uints(&df, "episode").map_err(polars)?;
    let steps = frame::uints(&df, "control_steps").map_err(polars)?;
    let success: Vec<Option<bool>> =
        df.column("success").and_then(|c| Ok(c.bool()?.iter().collect())).map_err(polars)?;
    Ok((0..df.height())
        .find(|&i| tasks[i].as_deref() == Some(task) && episode[i] == Some(index))
        .map(|i| (success[i] == Some(true), steps[i].unwrap_or_default())))
}

/// Frames per episode in a report's strip, and their size in pixels.
pub const STRIP_FRAMES: usize = 5;
pub const STRIP_FRAME: (u32, u32) = (150, 120);

/// The report's `strips/`: per model cell and task a PNG ([`strip_png`]) of its first
/// successful and first failed evaluation episode, drawn from `panda_traces` alone (so a
/// light archive gives the same bytes), and `strips.md`, which shows them. Nothing when the
/// archive has no traces (archives written before they were kept).
pub fn strips(view: &ReportView<'_>) -> Result<Vec<ReportFile>, ArchiveError> {
    const T: &str = "panda_traces";
    if !view.manifest.tables.contains_key(T) {
        return Ok(Vec::new());
    }
    let t = frame::table(view.archive, view.manifest, T)?;
    if t.cell.is_empty() {
        return Ok(Vec::new());
    }
    let polars = |source| ArchiveError::Polars { path: view.archive.table_path(T), source };
    let [episode, seed, step] = ["episode", "episode_seed", "step"].map(|c| frame::uints(&t.df, c));
    let (episode, seed, step) = (episode.map_err(polars)?, seed.map_err(polars)?, step.map_err(polars)?);
    let variable = frame::strs(&t.df, "variable").map_err(polars)?;
    let value = frame::floats(&t.df, "value").map_err(polars)?;
    let success: Vec<Option<bool>> =
        t.df.column("success").and_then(|c| Ok(c.bool()?.iter().collect())).map_err(polars)?;
    // (cell, task) -> episode -> (seed, success, step -> values in the row order).
    type Ep = (u64, bool, BTreeMap<u64, Vec<(String, f64)>>);
    let mut order: Vec<(String, String)> = Vec::new();
    let mut by: BTreeMap<(String, String), (ModelKey, u64, BTreeMap<u64, Ep>)> = BTreeMap::new();
    for i in 0..t.cell.len() {
        let key = (t.cell[i].clone(), t.task[i].clone().unwrap_or_default());
        let entry = by.entry(key.clone()).or_insert_with(|| {
            order.push(key);
            (t.model[i].clone(), t.seed[i], BTreeMap::new())
        });
        let ep = entry
            .2
            .entry(episode[i].unwrap_or_default())
            .or_insert_with(|| (seed[i].unwrap_or_default(), success[i] == Some(true), BTreeMap::new()));
        ep.2.entry(step[i].unwrap_or_default())
            .or_default()
            .push((variable[i].clone().unwrap_or_default(), value[i].unwrap_or(f64::NAN)));
    }
    let mut md = format!(
        "# {}: rollouts\n\nOf each model and task, the first successful and the first failed of its \
         evaluation episodes, {STRIP_FRAMES} frames spread from reset to the last control step: \
         the observation cloud the cameras see in the recorded state (coloured by height), the \
         tcp in red (a ring: gripper open; a dot: closed). `flowdistill render` draws any \
         episode of a full archive, every step.\n\n",
        view.manifest.spec_name
    );
    let mut files = Vec::new();
    for key in &order {
        let (model, train_seed, eps) = &by[key];
        let (cell, task_name) = key;
        let task = tasks::suite::find(task_name).map_err(|m| invalid(view, m))?;
        let settings = super::training::plan_settings(view, cell)
            .ok_or_else(|| invalid(view, format!("cell {cell} is not in the manifest's plan")))?;
        let cfg = super::cloud_config(&settings);
        let states: Vec<(u64, u64, bool, Vec<StepState>)> = eps
            .iter()
            .map(|(&index, (seed, ok, steps))| {
                Ok((index, *seed, *ok, to_states(steps).map_err(|m| invalid(view, m))?))
            })
            .collect::<Result<_, ArchiveError>>()?;
        let drawn: Vec<Drawn<'_>> = states
            .iter()
            .map(|(index, seed, success, st)| Drawn {
                seed: *seed,
                index: *index,
                success: *success,
                states: st,
            })
            .collect();
        let name = display_name(model);
        let title = format!("{name}, seed {train_seed}: {task_name}");
        let png = strip_png(task, &title, &drawn, STRIP_FRAMES, &cfg, STRIP_FRAME)
            .map_err(|err| invalid(view, format!("{cell} {task_name}: {err}")))?;
        let file = format!("strips/{cell}-{task_name}.png");
        md.push_str(&format!(
            "## {name}, seed {train_seed}: {task_name}\n\n![{name} on {task_name}]({file})\n\n"
        ));
        files.push((file, png));
    }
    files.push(("strips.md".to_string(), md.into_bytes()));
    Ok(files)
}

fn invalid(view: &ReportView<'_>, message: impl Into<String>) -> ArchiveError {
    ArchiveError::Invalid { path: view.archive.table_path("panda_traces"), message: message.into() }
}

/// A trace's rows (step -> (variable, value)) as states, by the names of
/// [`super::model::trace_variables`].
fn to_states(steps: &BTreeMap<u64, Vec<(String, f64)>>) -> Result<Vec<StepState>, String> {
    let mut out = Vec::with_capacity(steps.len());
    for (i, (&step, vars)) in steps.iter().enumerate() {
        if step != i as u64 {
            return Err(format!("a trace misses step {i}"));
        }
        let get = |n: &str| vars.iter().find(|(k, _)| k == n).map(|(_, v)| *v);
        let mut tcp = [0.0; 9];
        for (j, n) in super::model::trace_variables(0).iter().take(9).enumerate() {
            tcp[j] = get(n).ok_or_else(|| format!("step {step} has no {n}"))?;
        }
        let mut qpos: Vec<(usize, f64)> = vars
            .iter()
            .filter_map(|(k, v)| Some((k.strip_prefix("qpos_")?.parse::<usize>().ok()?, *v)))
            .collect();
        qpos.sort_by_key(|q| q.0);
        if qpos.iter().enumerate().any(|(j, q)| q.0 != j) {
            return Err(format!("step {step}'s qpos has a gap"));
        }
        out.push(StepState {
            tcp,
            gripper: get("gripper").ok_or_else(|| format!("step {step} has no gripper"))?,
            command: get("command").ok_or_else(|| format!("step {step} has no command"))?,
            qpos: qpos.into_iter().map(|q| q.1).collect(),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_steps_spread_over_the_episode_with_both_ends() {
        assert_eq!(frame_steps(0, 5), Vec::<usize>::new());
        assert_eq!(frame_steps(1, 5), vec![0]);
        assert_eq!(frame_steps(10, 1), vec![9]);
        assert_eq!(frame_steps(3, 5), vec![0, 1, 2]);
        assert_eq!(frame_steps(201, 5), vec![0, 50, 100, 150, 200]);
        let v = frame_steps(37, 6);
        assert_eq!((v.len(), v[0], v[5]), (6, 0, 36));
    }
}
