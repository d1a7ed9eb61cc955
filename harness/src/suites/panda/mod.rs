//! The MuJoCo Franka Panda suite (`suite: panda`): 16 RLBench-like tasks on
//! [`tasks::suite`]. Its data cells collect a task's expert demos (one cell per task and
//! demo settings, shared by every model of the task); its model cells train PointFlowMatch
//! policies on them by every method and evaluate them in the suite ([`model`]).
//!
//! A demo cell's folder holds the demo files of [`files::write_demos`] (`demos.json`,
//! `episodes.parquet`, `steps.parquet`); its own table, `panda_demos`, has one row per cell.
//! A model cell adds rows to `episodes` (one per evaluation episode), `panda_curves`
//! (training and validation loss) and `panda_traces` (the states of one successful and one
//! failed episode per task, which the report's strips are drawn from), and a
//! `success_rate` metric per task.

pub mod cli;
pub mod figure;
pub mod files;
pub mod model;
pub mod paper;
pub mod report;
pub mod rollout;
pub mod training;

use serde_saphyr::Spanned;
use tasks::sim::CloudConfig;
use tasks::suite::demos::DemoConfig;
use tasks::suite::{self, Task};

use crate::core::archive::{ArchiveError, ColumnData, Columns};
use crate::core::learning::{PerTask, Rules};
use crate::core::method::{Job, MethodName};
use crate::core::report::frame::{floats, strs, uints};
use crate::core::report::{ReportFile, csv_field};
use crate::core::settings::{Kind, Profile, Scope, SettingDef, Settings, Value};
use crate::core::spec::{Ctx, SpecError};
use crate::core::suite::{
    CellContext, CellError, CellOutput, DataKind, ReportView, SettingsConflict, Suite, TaskDef, TaskEntry,
};

/// The Panda suite.
pub struct Panda;
pub static PANDA: Panda = Panda;

/// Bumped when demo collection changes what it records.
pub const VERSION: &str = "panda-demos-3";

/// The keys of the Panda suite's rows, and of the learning rows ([`crate::core::settings::key`]).
pub mod key {
    use crate::core::settings::Key;
    pub use crate::core::settings::key::*;
    pub const DEMOS: Key<usize> = Key::new("demos");
    pub const VALIDATION_DEMOS: Key<usize> = Key::new("validation_demos");
    pub const DEMO_SEED: Key<usize> = Key::new("demo_seed");
    pub const CLOUD_POINTS: Key<usize> = Key::new("cloud_points");
    pub const CAMERA_RESOLUTION: Key<usize> = Key::new("camera_resolution");
    pub const CROP_FLOOR: Key<f64> = Key::new("crop_floor");
    pub const POINTNET_WIDTH: Key<usize> = Key::new("pointnet_width");
    pub const POINTNET_OUT: Key<usize> = Key::new("pointnet_out");
    pub const FEATURE_DIM: Key<usize> = Key::new("feature_dim");
    pub const UNET_WIDTH: Key<usize> = Key::new("unet_width");
    pub const TIME_DIM: Key<usize> = Key::new("time_dim");
    pub const GROUPS: Key<usize> = Key::new("groups");
    pub const OBS_STEPS: Key<usize> = Key::new("obs_steps");
    pub const HORIZON: Key<usize> = Key::new("horizon");
    pub const STRIDE: Key<usize> = Key::new("stride");
    pub const EPOCHS: Key<usize> = Key::new("epochs");
    pub const XYZ_SCALE: Key<f64> = Key::new("xyz_scale");
    pub const STUDENT_SCALE: Key<usize> = Key::new("student_scale");
    pub const EVAL_EPISODES: Key<usize> = Key::new("eval_episodes");
    pub const EVAL_SEED: Key<usize> = Key::new("eval_seed");
    pub const EVAL_MAX_STEPS: Key<usize> = Key::new("eval_max_steps");
    pub const ACTION_HORIZON: Key<usize> = Key::new("action_horizon");
}

use Value::{Float as F, Int as I};
const EVAL: Scope = Scope::Eval { trains: &[] };
const STUDENTS: Scope =
    Scope::Methods(&[MethodName::Naive, MethodName::Amalgamation, MethodName::Target, MethodName::Velocity]);
const fn count(min: i64, max: i64) -> Kind {
    Kind::CountIn { min, max }
}
#[rustfmt::skip] // a table: one setting a line
const SETTINGS: &[SettingDef] = &[
    SettingDef { name: "demos", kind: Kind::CountIn { min: 1, max: 100_000 }, scope: Scope::Data, smoke: I(4), default: I(100), doc: "panda: training demos kept per task (paper: 100)" },
    SettingDef { name: "validation_demos", kind: Kind::CountIn { min: 0, max: 100_000 }, scope: Scope::Data, smoke: I(1), default: I(10), doc: "panda: validation demos kept per task after the training ones (PFP: 10)" },
    SettingDef { name: "demo_seed", kind: Kind::Count { min: 0 }, scope: Scope::Data, smoke: I(0), default: I(0), doc: "panda: seed of the demo episodes (attempt i is episode_seed(seed, i))" },
    SettingDef { name: "cloud_points", kind: Kind::CountIn { min: 1, max: 65_536 }, scope: Scope::Data, smoke: I(512), default: I(4096), doc: "panda: points per observation cloud (PFP: 4096)" },
    SettingDef { name: "camera_resolution", kind: Kind::CountIn { min: 8, max: 1024 }, scope: Scope::Data, smoke: I(48), default: I(128), doc: "panda: pixels per side of each of the five cameras (PFP: 128)" },
    SettingDef { name: "crop_floor", kind: Kind::Number { min: -0.05, max: 0.5, min_open: false, max_open: false }, scope: Scope::Data, smoke: F(0.005), default: F(-0.05), doc: "panda: lowest z (m) of the cloud's workspace box, the table top at 0 (PFP: -0.05, the table top kept; above 0 the table is cropped out)" },
    SettingDef { name: "pointnet_width", kind: count(1, 4096), scope: Scope::Shared, smoke: I(8), default: I(64), doc: "panda: PointNet's first 1x1 conv width c (its convs: c, 2c, pointnet_out; PFP: 64)" },
    SettingDef { name: "pointnet_out", kind: count(1, 8192), scope: Scope::Shared, smoke: I(32), default: I(1024), doc: "panda: PointNet's last conv width, max-pooled (PFP: 1024)" },
    SettingDef { name: "feature_dim", kind: count(1, 8192), scope: Scope::Shared, smoke: I(16), default: I(256), doc: "panda: cloud feature F after Mish-Linear 2F, Mish-Linear F (PFP: 256)" },
    SettingDef { name: "unet_width", kind: count(1, 8192), scope: Scope::Shared, smoke: I(16), default: I(256), doc: "panda: U-Net down dims [w, 2w, 4w] (PFP: 256)" },
    SettingDef { name: "time_dim", kind: Kind::Count { min: 4 }, scope: Scope::Shared, smoke: I(16), default: I(256), doc: "panda: sinusoidal time embedding width d, MLP d -> 4d -> d (PFP: 256)" },
    SettingDef { name: "groups", kind: count(1, 1024), scope: Scope::Shared, smoke: I(8), default: I(8), doc: "panda: GroupNorm groups of the U-Net (PFP: 8)" },
    SettingDef { name: "obs_steps", kind: count(1, 16), scope: Scope::Shared, smoke: I(2), default: I(2), doc: "panda: observations per query (PFP: 2)" },
    SettingDef { name: "horizon", kind: count(4, 256), scope: Scope::Shared, smoke: I(32), default: I(32), doc: "panda: predicted poses, a multiple of 4 (PFP: 32)" },
    SettingDef { name: "stride", kind: count(1, 32), scope: Scope::Shared, smoke: I(3), default: I(3), doc: "panda: demo steps between observations and between poses; each pose is reached in this many control steps (PFP: 3)" },
    SettingDef { name: "epochs", kind: Kind::Count { min: 0 }, scope: Scope::Shared, smoke: I(0), default: I(0), doc: "panda: when > 0, an expert trains epochs x its windows / batch_size steps, a student the sum over its tasks (PFP: 1500)" },
    SettingDef { name: "xyz_scale", kind: Kind::Number { min: 0.01, max: 100.0, min_open: false, max_open: false }, scope: Scope::Shared, smoke: F(4.0), default: F(1.0), doc: "panda: xyz of clouds, proprioception and poses, centred, are multiplied by this before the net (PFP: 1)" },
    SettingDef { name: "student_scale", kind: count(1, 16), scope: STUDENTS, smoke: I(1), default: I(1), doc: "panda: students' U-Net is this many times wider (the paper's larger student at K = 16)" },
    SettingDef { name: "eval_episodes", kind: count(1, 100_000), scope: EVAL, smoke: I(2), default: I(100), doc: "panda: evaluation episodes per model and task (paper: 100)" },
    SettingDef { name: "eval_seed", kind: Kind::Count { min: 0 }, scope: EVAL, smoke: I(0), default: I(0), doc: "panda: evaluation seed stream (episode i is eval_seed(seed, i))" },
    SettingDef { name: "eval_max_steps", kind: Kind::Count { min: 0 }, scope: EVAL, smoke: I(0), default: I(0), doc: "panda: when > 0, evaluation episodes end after at most this many control steps (a cap for test-sized runs; 0: the task's limit)" },
    SettingDef { name: "action_horizon", kind: count(1, 256), scope: EVAL, smoke: I(1), default: I(1), doc: "panda: poses executed per query (PFP: 1, replanning every pose)" },
];

/// The Panda suite's profiles: the paper's values (`paper`, the default), a size that runs
/// Table I on a 2-core CPU in the time the README gives (`cpu`), and `smoke` for tests.
#[rustfmt::skip]
const PROFILES: &[Profile] = &[
    Profile { name: "paper", smoke: false, doc: "PointFlowMatch's values: 4096 points, 128 px, PointNet 64-128-1024, U-Net [256, 512, 1024], batch 128, lr 3e-5, 5000 warm-up steps, 1500 epochs, 50 Euler steps (a GPU's work)", set: &[
        ("epochs", I(1500)), ("batch_size", I(128)), ("lr", F(3e-5)), ("beta1", F(0.95)), ("warmup_steps", I(5000)),
        ("ema_decay", F(0.9999)), ("ema_power", F(0.75)), ("sample_steps", I(50)),
        ("checkpoint_every", I(2000)),
    ]},
    Profile { name: "cpu", smoke: false, doc: "sized for a 2-core CPU: 256 points above the table top, 48 px, PointNet 32-64-128, feature 64, U-Net [32, 64, 128], 5000 steps per expert (a student of K tasks: K x 5000), batch 32, lr 1e-3, xyz scaled by 4", set: &[
        ("cloud_points", I(256)), ("camera_resolution", I(48)), ("crop_floor", F(0.005)), ("xyz_scale", F(4.0)),
        ("pointnet_width", I(32)), ("pointnet_out", I(128)), ("feature_dim", I(64)), ("unet_width", I(32)), ("time_dim", I(64)),
        ("steps", I(5000)), ("batch_size", I(32)), ("lr", F(1e-3)), ("beta1", F(0.95)), ("warmup_steps", I(200)),
        ("ema_decay", F(0.999)), ("ema_power", F(0.75)), ("sample_steps", I(4)), ("ka_hidden", I(64)),
        ("checkpoint_every", I(500)),
    ]},
    Profile { name: "smoke", smoke: true, doc: "the whole chain in seconds: 5 demos, 512 points from 48 px, a tiny net, 30 steps, 2 episodes", set: &[
        ("steps", I(30)), ("batch_size", I(8)), ("lr", F(1e-3)), ("warmup_steps", I(5)), ("sample_steps", I(2)), ("ka_hidden", I(8)),
    ]},
];

/// Each task's budget: `epochs` of its training windows when > 0, else `steps`.
fn per_task(s: &Settings) -> PerTask {
    match s.get(key::EPOCHS) {
        0 => PerTask::of(s),
        epochs => PerTask::Epochs(epochs),
    }
}

/// The demo settings of a cell.
pub fn demo_config(s: &Settings) -> DemoConfig {
    DemoConfig {
        n: s.get(key::DEMOS),
        validation: s.get(key::VALIDATION_DEMOS),
        seed: s.get(key::DEMO_SEED) as u64,
        cloud: cloud_config(s),
    }
}

/// The observation clouds of a cell's settings (demos and evaluation alike): points,
/// camera resolution and the workspace floor; PFP's crop and voxel otherwise.
pub fn cloud_config(s: &Settings) -> CloudConfig {
    let mut c = CloudConfig {
        points: s.get(key::CLOUD_POINTS),
        resolution: s.get(key::CAMERA_RESOLUTION),
        ..Default::default()
    };
    c.crop_min[2] = s.get(key::CROP_FLOOR);
    c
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
    /// The PointFlowMatch net's own constraints, so that a spec the net cannot be built from
    /// is refused at its line instead of failing cell by cell inside burn.
    fn check(&self, s: &Settings) -> Result<(), SettingsConflict> {
        let no = |names: &[&'static str], message: String| {
            Err(SettingsConflict { names: names.to_vec(), message })
        };
        let horizon = s.get(key::HORIZON);
        if horizon % 4 != 0 {
            return no(
                &["horizon"],
                format!("`horizon` must be a multiple of 4 (the U-Net halves it twice), got {horizon}"),
            );
        }
        let t = s.get(key::TIME_DIM);
        if t % 2 != 0 {
            return no(
                &["time_dim"],
                format!("`time_dim` must be even (its sines and cosines take half each), got {t}"),
            );
        }
        // (A wider student's widths are multiples of these.)
        let (g, w) = (s.get(key::GROUPS), s.get(key::UNET_WIDTH));
        if let Some(bad) = [w, 2 * w, 4 * w].into_iter().find(|c| c % g != 0) {
            return no(
                &["groups", "unet_width"],
                format!(
                    "`groups` ({g}) must divide every U-Net width (`unet_width` {w} times 1, 2, 4); {bad} is not a multiple of it"
                ),
            );
        }
        Ok(())
    }
    fn version(&self) -> &'static str {
        VERSION
    }
    fn settings(&self) -> &'static [SettingDef] {
        SETTINGS
    }
    fn profiles(&self) -> &'static [Profile] {
        PROFILES
    }
    fn methods(&self) -> &'static [MethodName] {
        &MethodName::ALL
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
    /// Budgets by `epochs` of each task's training windows when set (PFP's recipe: the
    /// steps follow the demos), else by `steps`; the amalgamation block on the condition.
    fn rules(&self) -> Rules {
        Rules { per_task, site: crate::learn::amalgam::FeatureSite::Condition }
    }
    fn run_cell(&self, cx: &CellContext<'_>) -> Result<CellOutput, CellError> {
        let Job::Data { task, .. } = &cx.cell.job else {
            return model::run_model(cx);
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
            .with("demos_seed", ColumnData::U64(vec![Some(config.seed)]))
            .with("kept", ColumnData::U64(vec![Some(kept as u64)]))
            .with("failed_attempts", ColumnData::U64(vec![Some(set.failed.len() as u64)]))
            .with("control_steps", ColumnData::U64(vec![Some(steps as u64)]))
            .with("mean_control_steps", ColumnData::F64(vec![Some(steps as f64 / kept.max(1) as f64)]))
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
        &["panda_demos", "episodes", "panda_curves", "panda_traces"]
    }
    fn report(&self, view: &ReportView<'_>) -> Result<Vec<ReportFile>, ArchiveError> {
        let mut out = success_report(view)?;
        let models = report::models(view)?;
        let trained = training::trained(view, &models)?;
        out.extend(report::tables(view, &models, &trained));
        out.extend(training::files(view, &trained));
        out.extend(figure::figures(view, &models)?);
        out.extend(rollout::strips(view)?);
        out.extend(demos_report(view)?);
        Ok(out)
    }
}

/// `success.md` and `success.csv`: per model and task the success rate over its
/// evaluation episodes with a 95% Wilson interval (nothing when no model was evaluated).
fn success_report(view: &ReportView<'_>) -> Result<Vec<ReportFile>, ArchiveError> {
    if !view.manifest.tables.contains_key("episodes") {
        return Ok(Vec::new());
    }
    let df = view.archive.read_table("episodes")?;
    let polars = |source| ArchiveError::Polars { path: view.archive.table_path("episodes"), source };
    let [label, set, task, variant] =
        ["label", "task_set", "task", "variant"].map(|c| strs(&df, c).unwrap_or_default());
    let seed = uints(&df, "seed").map_err(polars)?;
    let success: Vec<Option<bool>> =
        df.column("success").and_then(|c| Ok(c.bool()?.iter().collect())).map_err(polars)?;
    // (label, task set, variant, seed, task) -> (successes, episodes), in first-seen order.
    type Key = (String, String, String, u64, String);
    let mut order: Vec<Key> = Vec::new();
    let mut counts: std::collections::HashMap<Key, (usize, usize)> = Default::default();
    let get = |v: &[Option<String>], i: usize| v.get(i).cloned().flatten().unwrap_or_default();
    for i in 0..df.height() {
        let key =
            (get(&label, i), get(&set, i), get(&variant, i), seed[i].unwrap_or_default(), get(&task, i));
        let c = counts.entry(key.clone()).or_insert_with(|| {
            order.push(key);
            (0, 0)
        });
        c.0 += usize::from(success[i] == Some(true));
        c.1 += 1;
    }
    let mut md = String::from(
        "| model | task set | seed | task | success | 95% interval | episodes |\n|---|---|---|---|---|---|---|\n",
    );
    let mut csv = String::from("model,task_set,variant,seed,task,successes,episodes,rate,lo95,hi95\n");
    for key in &order {
        let (label, set, variant, seed, task) = key;
        let (k, n) = counts[key];
        let (lo, hi) = crate::core::report::wilson(k, n, 0.95);
        let rate = k as f64 / n.max(1) as f64;
        let model = if variant.is_empty() { label.clone() } else { format!("{label} ({variant})") };
        md += &format!(
            "| {model} | {set} | {seed} | {task} | {:.0}% | {:.0}-{:.0}% | {n} |\n",
            100.0 * rate,
            100.0 * lo,
            100.0 * hi
        );
        csv += &format!(
            "{},{},{},{seed},{},{k},{n},{rate:.4},{lo:.4},{hi:.4}\n",
            csv_field(label),
            csv_field(set),
            csv_field(variant),
            csv_field(task)
        );
    }
    Ok(vec![("success.md".into(), md.into_bytes()), ("success.csv".into(), csv.into_bytes())])
}

/// `demos.md` and `demos.csv`: one row per demo cell.
fn demos_report(view: &ReportView<'_>) -> Result<Vec<ReportFile>, ArchiveError> {
    if !view.manifest.tables.contains_key("panda_demos") {
        return Ok(Vec::new());
    }
    let df = view.archive.read_table("panda_demos")?;
    let polars = |source| ArchiveError::Polars { path: view.archive.table_path("panda_demos"), source };
    let task = strs(&df, "task").map_err(polars)?;
    let id = strs(&df, "cell").map_err(polars)?;
    let [n, val, seed, kept, failed, steps] =
        ["n", "validation", "demos_seed", "kept", "failed_attempts", "control_steps"]
            .map(|c| uints(&df, c).unwrap_or_default());
    // Wall-clock seconds stay in the archive (`panda_demos.seconds`): a report is a function
    // of what was computed, so it regenerates to the same bytes.
    let mean = floats(&df, "mean_control_steps").unwrap_or_default();
    let mut md = String::from(
        "| task | train + validation demos | failed attempts | steps | mean steps |\n|---|---|---|---|---|\n",
    );
    let mut csv = String::from("task,cell,n,validation,demo_seed,kept,failed_attempts,steps,mean_steps\n");
    let u = |v: &[Option<u64>], i: usize| v.get(i).copied().flatten().unwrap_or_default();
    let f = |v: &[Option<f64>], i: usize| v.get(i).copied().flatten().unwrap_or_default();
    for i in 0..df.height() {
        let name = task[i].clone().unwrap_or_default();
        md += &format!(
            "| {name} | {} + {} | {} | {} | {:.1} |\n",
            u(&n, i),
            u(&val, i),
            u(&failed, i),
            u(&steps, i),
            f(&mean, i),
        );
        csv += &format!(
            "{},{},{},{},{},{},{},{},{:.3}\n",
            csv_field(&name),
            id[i].clone().unwrap_or_default(),
            u(&n, i),
            u(&val, i),
            u(&seed, i),
            u(&kept, i),
            u(&failed, i),
            u(&steps, i),
            f(&mean, i),
        );
    }
    Ok(vec![("demos.md".into(), md.into_bytes()), ("demos.csv".into(), csv.into_bytes())])
}
