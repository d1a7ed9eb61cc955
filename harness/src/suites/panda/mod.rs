//! The MuJoCo Franka Panda suite (`suite: panda`): 16 RLBench-like tasks on
//! [`tasks::suite`]. Its data cells collect a task's expert demos (one cell per task and
//! demo settings, shared by every model of the task); training policies on them is later
//! work, so it offers no method yet and a spec of it plans its demo cells only.
//!
//! A demo cell's folder holds the demo files of [`files::write_demos`] (`demos.json`,
//! `episodes.parquet`, `steps.parquet`); its own table, `panda_demos`, has one row per cell.

pub mod files;

use serde_saphyr::Spanned;
use tasks::sim::CloudConfig;
use tasks::suite::demos::DemoConfig;
use tasks::suite::{self, Task};

use crate::core::archive::{ArchiveError, ColumnData, Columns};
use crate::core::plan::{Job, MethodName};
use crate::core::report::frame::{floats, strs, uints};
use crate::core::report::{ReportFile, csv_field};
use crate::core::settings::{Kind, Scope, SettingDef, Settings, Value};
use crate::core::spec::{Ctx, SpecError};
use crate::core::suite::{
    CellContext, CellError, CellOutput, DataKind, ReportView, Suite, TaskDef, TaskEntry,
};

/// The Panda suite.
pub struct Panda;
pub static PANDA: Panda = Panda;

/// Bumped when demo collection changes what it records.
pub const VERSION: &str = "panda-demos-3";

use Value::Int as I;
#[rustfmt::skip] // a table: one setting a line
const SETTINGS: &[SettingDef] = &[
    SettingDef { name: "demos", kind: Kind::CountIn { min: 1, max: 100_000 }, scope: Scope::Data, smoke: I(4), default: I(100), doc: "panda: training demos kept per task (paper: 100)" },
    SettingDef { name: "validation_demos", kind: Kind::CountIn { min: 0, max: 100_000 }, scope: Scope::Data, smoke: I(1), default: I(10), doc: "panda: validation demos kept per task after the training ones (PFP: 10)" },
    SettingDef { name: "demo_seed", kind: Kind::Count { min: 0 }, scope: Scope::Data, smoke: I(0), default: I(0), doc: "panda: seed of the demo episodes (attempt i is episode_seed(seed, i))" },
    SettingDef { name: "cloud_points", kind: Kind::CountIn { min: 1, max: 65_536 }, scope: Scope::Data, smoke: I(512), default: I(4096), doc: "panda: points per observation cloud (PFP: 4096)" },
    SettingDef { name: "camera_resolution", kind: Kind::CountIn { min: 8, max: 1024 }, scope: Scope::Data, smoke: I(48), default: I(128), doc: "panda: pixels per side of each of the five cameras (PFP: 128)" },
];

/// The demo settings of a cell.
pub fn demo_config(s: &Settings) -> DemoConfig {
    DemoConfig {
        n: s.count("demos"),
        validation: s.count("validation_demos"),
        seed: s.count("demo_seed") as u64,
        cloud: CloudConfig {
            points: s.count("cloud_points"),
            resolution: s.count("camera_resolution"),
            ..Default::default()
        },
    }
}

/// A digest of what a task is: its scene at a fixed base pose (geometry, joints), its
/// success condition and its step limit.
fn definition(t: &'static dyn Task) -> TaskDef {
    let base = tasks::sim::Pose2 { x: 0.5, y: 0.0, yaw: 0.0 };
    let xml = tasks::sim::scene::compose(&t.scene(&base));
    let mut h = blake3::Hasher::new();
    h.update(xml.as_bytes());
    h.update(t.success_condition().as_bytes());
    h.update(&t.max_steps().to_le_bytes());
    TaskDef {
        name: t.name().to_string(),
        definition: serde_json::json!({ "scene": h.finalize().to_hex().to_string() }),
    }
}

impl Suite for Panda {
    fn name(&self) -> &'static str {
        "panda"
    }
    fn version(&self) -> &'static str {
        VERSION
    }
    fn settings(&self) -> &'static [SettingDef] {
        SETTINGS
    }
    fn methods(&self) -> &'static [MethodName] {
        &[]
    }
    fn default_tasks(&self) -> Vec<TaskDef> {
        suite::TASKS.iter().map(|t| definition(*t)).collect()
    }
    fn task(&self, entry: &Spanned<TaskEntry>, ctx: &Ctx<'_>) -> Result<TaskDef, SpecError> {
        match &entry.value {
            TaskEntry::Name(n) => suite::find(n).map(definition).map_err(|m| ctx.at(entry.referenced, m)),
            TaskEntry::Fields(_) => Err(ctx.at(
                entry.referenced,
                "a panda task is named, not defined; expected a task name (see `flowdistill tasks list`)",
            )),
        }
    }
    fn data(&self) -> Option<DataKind> {
        Some(DataKind { name: "demos" })
    }
    fn run_cell(&self, cx: &CellContext<'_>) -> Result<CellOutput, CellError> {
        let Job::Data { task, .. } = &cx.cell.job else {
            return Err(CellError::Other("the panda suite trains no method yet".into()));
        };
        let t = suite::find(task).map_err(CellError::Other)?;
        let config = demo_config(&cx.cell.full_settings);
        let t0 = std::time::Instant::now();
        let set =
            tasks::suite::demos::collect(t, &config, &|_| {}).map_err(|e| CellError::Other(e.to_string()))?;
        files::write_demos(&cx.dir.0, &set)?;
        let seconds = t0.elapsed().as_secs_f64();
        let steps: usize = set.episodes.iter().map(|e| e.steps.len()).sum();
        let kept = set.episodes.len();
        let row = Columns::default()
            .with("task", ColumnData::Str(vec![Some(task.clone())]))
            .with("n", ColumnData::U64(vec![Some(config.n as u64)]))
            .with("validation", ColumnData::U64(vec![Some(config.validation as u64)]))
            .with("demo_seed", ColumnData::U64(vec![Some(config.seed)]))
            .with("kept", ColumnData::U64(vec![Some(kept as u64)]))
            .with("failed_attempts", ColumnData::U64(vec![Some(set.failed.len() as u64)]))
            .with("steps", ColumnData::U64(vec![Some(steps as u64)]))
            .with("mean_steps", ColumnData::F64(vec![Some(steps as f64 / kept.max(1) as f64)]))
            .with("seconds", ColumnData::F64(vec![Some(seconds)]));
        Ok(CellOutput {
            tables: [("panda_demos".to_string(), row)].into_iter().collect(),
            train_seconds: seconds,
            log: vec![format!(
                "{task}: kept {kept} demos ({steps} steps), {} failed attempts, {seconds:.1} s",
                set.failed.len()
            )],
            ..Default::default()
        })
    }
    fn tables(&self) -> &'static [&'static str] {
        &["panda_demos"]
    }
    fn report(&self, view: &ReportView<'_>) -> Result<Vec<ReportFile>, ArchiveError> {
        if !view.manifest.tables.contains_key("panda_demos") {
            return Ok(Vec::new());
        }
        let df = view.archive.read_table("panda_demos")?;
        let polars = |source| ArchiveError::Polars { path: view.archive.table_path("panda_demos"), source };
        let task = strs(&df, "task").map_err(polars)?;
        let id = strs(&df, "cell").map_err(polars)?;
        let [n, val, seed, kept, failed, steps] =
            ["n", "validation", "demo_seed", "kept", "failed_attempts", "steps"]
                .map(|c| uints(&df, c).unwrap_or_default());
        let [mean, secs] = ["mean_steps", "seconds"].map(|c| floats(&df, c).unwrap_or_default());
        let mut md = String::from(
            "| task | train + validation demos | failed attempts | steps | mean steps | seconds |\n|---|---|---|---|---|---|\n",
        );
        let mut csv =
            String::from("task,cell,n,validation,demo_seed,kept,failed_attempts,steps,mean_steps,seconds\n");
        let u = |v: &[Option<u64>], i: usize| v.get(i).copied().flatten().unwrap_or_default();
        let f = |v: &[Option<f64>], i: usize| v.get(i).copied().flatten().unwrap_or_default();
        for i in 0..df.height() {
            let name = task[i].clone().unwrap_or_default();
            md += &format!(
                "| {name} | {} + {} | {} | {} | {:.1} | {:.1} |\n",
                u(&n, i),
                u(&val, i),
                u(&failed, i),
                u(&steps, i),
                f(&mean, i),
                f(&secs, i)
            );
            csv += &format!(
                "{},{},{},{},{},{},{},{},{:.3},{:.3}\n",
                csv_field(&name),
                id[i].clone().unwrap_or_default(),
                u(&n, i),
                u(&val, i),
                u(&seed, i),
                u(&kept, i),
                u(&failed, i),
                u(&steps, i),
                f(&mean, i),
                f(&secs, i)
            );
        }
        Ok(vec![("demos.md".into(), md.into_bytes()), ("demos.csv".into(), csv.into_bytes())])
    }
}
