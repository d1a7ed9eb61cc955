//! The Panda suite's files and pictures: scene export, point-cloud snapshots, demo files,
//! and the success table of `tasks check`.
//!
//! Demo folder format (read with pandas/pyarrow/polars; documented in `results/README.md`):
//! - `demos.json` (format `flowdistill-demos-2`): task, config (n, validation, seed, cloud
//!   settings), kept attempts, failed attempts, rows, the blake3 of each parquet file, and the
//!   versions that made it.
//! - `episodes.parquet`: one row per kept demo: `episode` (0..n + validation), `attempt`,
//!   `seed`, `steps`, `first_row` (into steps.parquet), `split` (`train` for the first n,
//!   then `validation`), `base_x`, `base_y`, `base_yaw`.
//! - `steps.parquet`: one row per control step: `episode`, `step`, `proprio` (10 float32:
//!   tcp xyz, rotation columns 1-2, binary gripper-open), `action` (10 float32: target tcp
//!   xyz, rot6d, gripper command: 1 open, 0 closed), `cloud` (3 N float32: x0 y0 z0 x1 ...,
//!   world frame).

use std::io::Cursor;
use std::path::Path;

use plotters::prelude::*;
use polars::prelude::*;
use serde::Serialize;

use crate::core::archive::{ArchiveError, atomic_write};
use tasks::sim::{CameraRig, CloudConfig, SimError};
use tasks::suite::demos::DemoSet;
use tasks::suite::{CheckResult, Episode, Task};

/// Why a scene or a picture could not be made.
#[derive(Debug, thiserror::Error)]
pub enum FilesError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("the scene has no </mujoco>")]
    NoEnd,
    #[error("cannot draw the snapshot: {0}")]
    Draw(String),
}

/// The reset scene of `task` at `seed` as standalone MJCF, with its reset state (door
/// angles, settled objects, the arm at home) as the keyframe `reset`.
pub fn scene_xml(task: &'static dyn Task, seed: u64) -> Result<String, FilesError> {
    let ep = Episode::reset(task, seed)?;
    let fmt = |v: &[f64]| v.iter().map(|x| format!("{x:.6}")).collect::<Vec<_>>().join(" ");
    let key = format!(
        "  <keyframe>\n    <key name=\"reset\" qpos=\"{}\" ctrl=\"{}\"/>\n  </keyframe>\n</mujoco>",
        fmt(ep.sim.data.qpos()),
        fmt(ep.sim.data.ctrl())
    );
    let xml = &ep.sim.xml;
    let at = xml.rfind("</mujoco>").ok_or(FilesError::NoEnd)?;
    let header = format!(
        "<!-- flowdistill task {} seed {seed}: base x {:.4} y {:.4} yaw {:.4} -->\n",
        task.name(),
        ep.base.x,
        ep.base.y,
        ep.base.yaw
    );
    Ok(format!("{header}{}{key}\n", &xml[..at]))
}

/// An axis label in metres, one decimal, with no "-0.0".
fn tick(v: &f64) -> String {
    format!("{:.1}", (v * 10.0).round() / 10.0 + 0.0)
}

fn e<E: std::fmt::Display>(err: E) -> FilesError {
    FilesError::Draw(err.to_string())
}

/// The observation cloud of `task` at reset, drawn in 3-D and coloured by height (PNG).
pub fn snapshot_png(
    task: &'static dyn Task,
    seed: u64,
    cloud: &CloudConfig,
    size: (u32, u32),
) -> Result<Vec<u8>, FilesError> {
    let mut ep = Episode::reset(task, seed)?;
    let c = CameraRig::default().cloud(&mut ep.sim, cloud, seed);
    let title = format!("{} (seed {seed}, {} points)", task.name(), c.points.len());
    let (w, h) = size;
    let mut raw = vec![0u8; (w * h * 3) as usize];
    {
        crate::core::report::register_font();
        let root = BitMapBackend::with_buffer(&mut raw, (w, h)).into_drawing_area();
        draw_cloud(&root, &title, &c.points, cloud)?;
        root.present().map_err(e)?;
    }
    crate::core::report::png_bytes_small(&raw, w, h).map_err(FilesError::Draw)
}

fn draw_cloud<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    pts: &[[f32; 3]],
    cfg: &CloudConfig,
) -> Result<(), FilesError>
where
    DB::ErrorType: 'static,
{
    area.fill(&WHITE).map_err(e)?;
    let (lo, hi) = (cfg.crop_min, cfg.crop_max);
    let zmax = pts.iter().map(|p| p[2] as f64).fold(0.05, f64::max);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(8)
        .margin_bottom(22)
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
        .x_formatter(&tick)
        .y_formatter(&tick)
        .z_formatter(&tick)
        .x_labels(4)
        .z_labels(5)
        .light_grid_style(BLACK.mix(0.08))
        .max_light_lines(3)
        .label_style(("sans-serif", 11))
        .draw()
        .map_err(e)?;
    chart
        .draw_series(pts.iter().map(|p| {
            let z = p[2] as f64;
            let color = ViridisRGB::get_color_normalized(z, 0.0, zmax);
            Circle::new((p[0] as f64, z, p[1] as f64), 1, color.filled())
        }))
        .map_err(e)?;
    Ok(())
}

/// `tasks check`'s table: one line per task and policy, the rate with its 95% Wilson interval.
pub fn check_table(rows: &[CheckResult]) -> String {
    let mut s = format!(
        "{:<38} {:<7} {:>9} {:>8} {:>15} {:>10}\n",
        "task", "policy", "successes", "rate", "95% interval", "mean steps"
    );
    for r in rows {
        let rate = if r.episodes > 0 { 100.0 * r.successes as f64 / r.episodes as f64 } else { 0.0 };
        let (lo, hi) = crate::core::report::wilson(r.successes, r.episodes, 0.95);
        s += &format!(
            "{:<38} {:<7} {:>9} {:>7.1}% {:>15} {:>10.1}\n",
            r.task,
            r.policy,
            format!("{}/{}", r.successes, r.episodes),
            rate,
            format!("[{:.1}, {:.1}]", 100.0 * lo, 100.0 * hi),
            r.mean_steps
        );
    }
    s
}

#[derive(Serialize)]
struct DemoIndex<'a> {
    format: &'static str,
    task: &'a str,
    config: &'a tasks::suite::demos::DemoConfig,
    kept: usize,
    failed_attempts: &'a [u64],
    rows: usize,
    files: std::collections::BTreeMap<&'static str, String>,
    flowdistill: &'static str,
    mujoco: &'static str,
}

fn frames(set: &DemoSet) -> PolarsResult<(DataFrame, DataFrame)> {
    let mut ep_i = Vec::new();
    let mut attempt = Vec::new();
    let mut seed = Vec::new();
    let mut steps_n = Vec::new();
    let mut first = Vec::new();
    let mut split = Vec::new();
    let (mut bx, mut by, mut byaw) = (Vec::new(), Vec::new(), Vec::new());
    let mut s_ep = Vec::new();
    let mut s_step = Vec::new();
    let mut proprio = Vec::new();
    let mut action = Vec::new();
    let mut cloud = Vec::new();
    let mut row = 0u64;
    for (i, ep) in set.episodes.iter().enumerate() {
        ep_i.push(i as u32);
        attempt.push(ep.attempt);
        seed.push(ep.seed);
        steps_n.push(ep.steps.len() as u32);
        first.push(row);
        split.push(if ep.validation { "validation" } else { "train" });
        bx.push(ep.base.x);
        by.push(ep.base.y);
        byaw.push(ep.base.yaw);
        for (k, st) in ep.steps.iter().enumerate() {
            s_ep.push(i as u32);
            s_step.push(k as u32);
            proprio.push(Series::new("".into(), st.proprio.as_slice()));
            action.push(Series::new("".into(), st.action.as_slice()));
            let flat: Vec<f32> = st.cloud.iter().flatten().copied().collect();
            cloud.push(Series::new("".into(), flat));
            row += 1;
        }
    }
    let episodes = DataFrame::new_infer_height(vec![
        Column::new("episode".into(), ep_i),
        Column::new("attempt".into(), attempt),
        Column::new("seed".into(), seed),
        Column::new("steps".into(), steps_n),
        Column::new("first_row".into(), first),
        Column::new("split".into(), split),
        Column::new("base_x".into(), bx),
        Column::new("base_y".into(), by),
        Column::new("base_yaw".into(), byaw),
    ])?;
    let steps = DataFrame::new_infer_height(vec![
        Column::new("episode".into(), s_ep),
        Column::new("step".into(), s_step),
        Column::new("proprio".into(), proprio),
        Column::new("action".into(), action),
        Column::new("cloud".into(), cloud),
    ])?;
    Ok((episodes, steps))
}

/// Writes a demo set into `dir` (created; files replaced atomically, the index last, so a
/// folder with `demos.json` is complete).
pub fn write_demos(dir: &Path, set: &DemoSet) -> Result<(), ArchiveError> {
    let polars = |source| ArchiveError::Polars { path: dir.to_path_buf(), source };
    let (mut episodes, mut steps) = frames(set).map_err(polars)?;
    let mut files = std::collections::BTreeMap::new();
    for (name, df) in [("episodes.parquet", &mut episodes), ("steps.parquet", &mut steps)] {
        let mut buf = Cursor::new(Vec::new());
        ParquetWriter::new(&mut buf).finish(df).map_err(polars)?;
        let bytes = buf.into_inner();
        atomic_write(&dir.join(name), &bytes)?;
        files.insert(name, blake3::hash(&bytes).to_hex().to_string());
    }
    let index = DemoIndex {
        format: "flowdistill-demos-2",
        task: &set.task,
        config: &set.config,
        kept: set.episodes.len(),
        failed_attempts: &set.failed,
        rows: steps.height(),
        files,
        flowdistill: env!("CARGO_PKG_VERSION"),
        mujoco: "3.17.0",
    };
    let mut bytes = serde_json::to_vec_pretty(&index).expect("the index serialises");
    bytes.push(b'\n');
    atomic_write(&dir.join("demos.json"), &bytes)
}

/// One demo read back from a demo folder: its split and, per control step, the
/// proprioception, the action and the cloud (flat `x0 y0 z0 x1 ...`).
#[derive(Debug, Clone, PartialEq)]
pub struct DemoRows {
    pub seed: u64,
    pub validation: bool,
    pub proprio: Vec<[f32; 10]>,
    pub action: Vec<[f32; 10]>,
    pub cloud: Vec<Vec<f32>>,
}

fn read_parquet(path: &Path) -> Result<DataFrame, ArchiveError> {
    let f =
        std::fs::File::open(path).map_err(|e| ArchiveError::Io { path: path.to_path_buf(), source: e })?;
    ParquetReader::new(f).finish().map_err(|source| ArchiveError::Polars { path: path.to_path_buf(), source })
}

fn f32_lists(df: &DataFrame, name: &str) -> PolarsResult<Vec<Vec<f32>>> {
    let list = df.column(name)?.list()?;
    (0..list.len())
        .map(|i| {
            let s = list.get_as_series(i).ok_or_else(|| polars_err!(ComputeError: "null in {name}"))?;
            s.f32()?
                .iter()
                .map(|x| x.ok_or_else(|| polars_err!(ComputeError: "null value in {name}")))
                .collect()
        })
        .collect()
}

fn ten(v: &[f32], name: &str) -> PolarsResult<[f32; 10]> {
    v.try_into().map_err(|_| polars_err!(ComputeError: "{name} has {} values, not 10", v.len()))
}

/// Reads the demos of a folder written by [`write_demos`], in episode order.
pub fn read_demos(dir: &Path) -> Result<Vec<DemoRows>, ArchiveError> {
    let episodes = read_parquet(&dir.join("episodes.parquet"))?;
    let steps = read_parquet(&dir.join("steps.parquet"))?;
    let polars = |source| ArchiveError::Polars { path: dir.to_path_buf(), source };
    let read = || -> PolarsResult<Vec<DemoRows>> {
        let seeds: Vec<u64> = episodes.column("seed")?.u64()?.iter().map(Option::unwrap_or_default).collect();
        let split: Vec<bool> =
            episodes.column("split")?.str()?.iter().map(|s| s == Some("validation")).collect();
        let mut out: Vec<DemoRows> = seeds
            .iter()
            .zip(&split)
            .map(|(&seed, &validation)| DemoRows {
                seed,
                validation,
                proprio: Vec::new(),
                action: Vec::new(),
                cloud: Vec::new(),
            })
            .collect();
        let ep: Vec<u32> = steps.column("episode")?.u32()?.iter().map(Option::unwrap_or_default).collect();
        let step: Vec<u32> = steps.column("step")?.u32()?.iter().map(Option::unwrap_or_default).collect();
        let proprio = f32_lists(&steps, "proprio")?;
        let action = f32_lists(&steps, "action")?;
        let mut cloud = f32_lists(&steps, "cloud")?;
        for i in 0..ep.len() {
            let e = out.get_mut(ep[i] as usize).ok_or_else(
                || polars_err!(ComputeError: "step row {i} names episode {} of {}", ep[i], seeds.len()),
            )?;
            if step[i] as usize != e.action.len() {
                return Err(polars_err!(ComputeError: "episode {}: step {} out of order", ep[i], step[i]));
            }
            e.proprio.push(ten(&proprio[i], "proprio")?);
            e.action.push(ten(&action[i], "action")?);
            e.cloud.push(std::mem::take(&mut cloud[i]));
        }
        Ok(out)
    };
    read().map_err(polars)
}
