//! A suite made up for the tests, to show that adding one is a folder and a registry line
//! (`registry()` below) and that the engine runs a three-level DAG: demos -> experts ->
//! students. Its cells do no learning: a data cell writes a small file, an expert reads its
//! demos and writes a "checkpoint" naming them, a student reads its experts' checkpoints
//! and its demos. Each records when it started and ended, so the tests can check the order.
//! The task `broken` has an expert that fails, and `nan` one whose metric is not a number.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use harness::core::archive::{ArchiveError, ColumnData, Columns, TrainedModel};
use harness::core::method::{Job, MethodName};
use harness::core::report::ReportFile;
use harness::core::settings::{Kind, Scope, SettingDef, Value};
use harness::core::spec::{Ctx, SpecError};
use harness::core::suite::{
    CellContext, CellError, CellOutput, DataKind, Metric, Registry, ReportView, Suite, TaskDef, TaskEntry,
};
use serde_saphyr::Spanned;

pub struct Fake;
pub static FAKE: Fake = Fake;

/// The real suites and the fake one: the one registry line a new suite needs.
pub fn registry() -> Registry {
    harness::suites::registry().with(&FAKE)
}

const TASKS: [&str; 5] = ["alpha", "beta", "broken", "nan", "panics"];

mod key {
    use harness::core::settings::Key;
    pub const DEMO_BYTES: Key<usize> = Key::new("demo_bytes");
    pub const DELAY_MS: Key<usize> = Key::new("delay_ms");
}

const SETTINGS: &[SettingDef] = &[
    SettingDef {
        name: "demo_bytes",
        kind: Kind::Count { min: 1 },
        scope: Scope::Data,
        smoke: Value::Int(8),
        default: Value::Int(16),
        doc: "fake: size of a demo file",
    },
    SettingDef {
        name: "delay_ms",
        kind: Kind::Count { min: 0 },
        scope: Scope::Shared,
        smoke: Value::Int(0),
        default: Value::Int(0),
        doc: "fake: how long each model cell takes",
    },
];

fn now_ns() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() as f64
}

fn metric(name: &str, value: f64) -> Metric {
    Metric { task: None, metric: name.into(), value, n: 1 }
}

impl Suite for Fake {
    fn name(&self) -> &'static str {
        "fake"
    }
    fn version(&self) -> &'static str {
        "fake-1"
    }
    fn settings(&self) -> &'static [SettingDef] {
        SETTINGS
    }
    fn methods(&self) -> &'static [MethodName] {
        &MethodName::ALL
    }
    fn default_tasks(&self) -> Vec<TaskDef> {
        TASKS.iter().map(|t| TaskDef { name: t.to_string(), definition: serde_json::json!({}) }).collect()
    }
    fn task(&self, entry: &Spanned<TaskEntry>, ctx: &Ctx<'_>) -> Result<TaskDef, SpecError> {
        match &entry.value {
            TaskEntry::Name(n) if TASKS.contains(&n.as_str()) => {
                Ok(TaskDef { name: n.clone(), definition: serde_json::json!({}) })
            }
            _ => Err(ctx.at(entry.referenced, format!("unknown task; expected one of {}", TASKS.join(", ")))),
        }
    }
    fn data(&self) -> Option<DataKind> {
        Some(DataKind { name: "demos" })
    }
    fn run_cell(&self, cx: &CellContext<'_>) -> Result<CellOutput, CellError> {
        let started = now_ns();
        let s = &cx.cell.full_settings;
        let delay = Duration::from_millis(s.get(key::DELAY_MS) as u64);
        let mut out = CellOutput::default();
        match &cx.cell.job {
            Job::Data { task, .. } => {
                let bytes = vec![task.as_bytes()[0]; s.get(key::DEMO_BYTES)];
                cx.dir.put("demos.bin", &bytes)?;
                out.tables.insert(
                    "fake_demos".into(),
                    Columns::default()
                        .with("task", ColumnData::Str(vec![Some(task.clone())]))
                        .with("bytes", ColumnData::U64(vec![Some(bytes.len() as u64)])),
                );
            }
            Job::Expert { task } => {
                std::thread::sleep(delay);
                let data = cx.deps.data_dirs();
                assert_eq!(data.len(), 1, "an expert depends on its task's demos");
                let demos =
                    std::fs::read(data[0].path("demos.bin")).map_err(|e| CellError::Other(e.to_string()))?;
                if task == "broken" {
                    return Err(CellError::Other("this expert always fails".into()));
                }
                if task == "panics" {
                    // On a worker of a rayon pool, as a cell's parallel work would.
                    rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap().install(|| {
                        rayon::join(|| (), || panic!("this expert panics"));
                    });
                }
                if task == "nan" {
                    out.metrics.push(metric("quality", f64::NAN));
                }
                let checkpoint = format!("expert of {task} on {} demo bytes", demos.len()).into_bytes();
                out.trained = Some(TrainedModel {
                    checkpoint,
                    curve: vec![(0, 1.0)],
                    val_curve: Vec::new(),
                    train_seconds: 0.0,
                    ..Default::default()
                });
            }
            _ => {
                std::thread::sleep(delay);
                let experts = cx.deps.checkpoints()?;
                for e in &experts {
                    let text = String::from_utf8_lossy(e);
                    assert!(
                        text.starts_with("expert of "),
                        "a student reads its experts' checkpoints: {text}"
                    );
                }
                out.metrics.push(metric("experts_read", experts.len() as f64));
                out.metrics.push(metric("demo_sets_read", cx.deps.data_dirs().len() as f64));
                out.trained = Some(TrainedModel {
                    checkpoint: b"student".to_vec(),
                    curve: vec![(0, 1.0)],
                    val_curve: Vec::new(),
                    train_seconds: 0.0,
                    ..Default::default()
                });
            }
        }
        out.metrics.push(metric("started_ns", started));
        out.metrics.push(metric("ended_ns", now_ns()));
        Ok(out)
    }
    fn tables(&self) -> &'static [&'static str] {
        &["fake_demos"]
    }
    fn report(&self, view: &ReportView<'_>) -> Result<Vec<ReportFile>, ArchiveError> {
        let text = format!("{} models\n", view.summary.models.len());
        Ok(vec![("fake.md".into(), text.into_bytes())])
    }
}
