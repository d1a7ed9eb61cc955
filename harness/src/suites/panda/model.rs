//! The Panda suite's model cells: PointFlowMatch policies trained on demo cells by every
//! method of [`crate::learn::methods`], and evaluated in the suite's lock-step evaluator.
//!
//! Data (PFP's `RobotDatasetPcd` with `subs_factor` = `stride`): at every step `c` of a demo
//! but its last, a window of `obs_steps` observations at `c - (S - 1 - j) stride` (clamped
//! at the start: PFP's padding repeats the first frame) and `horizon` target poses at
//! `c + (i + 1) stride` (clamped at the end: the last frame repeated). A target pose is the
//! action the expert commanded at that step (PFP predicts its robot state; here the
//! commanded pose, which the evaluator's execution rule then replays step for step). xyz of
//! clouds, proprioception and poses are centred on [`CENTER`], multiplied by `xyz_scale`
//! (PFP: 1, not scaled), and the gripper shifted by -0.5 ([`Frame`]).

use std::collections::BTreeMap;
use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tasks::sim::Action;
use tasks::suite::eval::{EvalConfig, evaluate};
use tasks::suite::obs::Observation;
use tasks::suite::policy::{Policy, Query, proprio_pose};
use tasks::suite::{self, Episode};

use super::files::{DemoRows, read_demos};
use super::key;
use crate::core::archive::{CellDir, ColumnData, Columns, TrainedModel};
use crate::core::learning::{Learning, PerTask, expert_optim};
use crate::core::method::Job;
use crate::core::plan::Cell;
use crate::core::settings::Settings;
use crate::core::suite::{CellContext, CellError, CellOutput, Metric};
use crate::learn::methods::{Run, train_method, validation_batches};
use crate::learn::net::NetError;
use crate::learn::pfp::{PfpConfig, PfpNet, checkpoint_bytes, load_checkpoint, pfp_weights};
use crate::learn::sampler::SamplerConfig;
use crate::learn::train::{TrainSet, Trained};
use crate::learn::{sample_flow, seeded};

/// The point every xyz is centred on (PFP: `norm_pcd_center`, [0.4, 0, 1.4] in RLBench's
/// frame; here the middle of the workspace in front of the robot, the table top at z = 0).
pub const CENTER: [f32; 3] = [0.5, 0.0, 0.2];

/// Validation batches whose mean CFM loss is logged beside the training loss.
pub const VALIDATION_BATCHES: usize = 4;

/// A Panda action has PFP's 10 dimensions.
const A: usize = 10;

/// The network of a model cell: the profile's widths (a student's U-Net `student_scale`
/// times wider), the demo clouds' points, and `extra_cond` (a student's task id).
pub fn net_config(s: &Settings, student: bool, extra_cond: usize) -> PfpConfig {
    let scale = if student { s.get(key::STUDENT_SCALE) } else { 1 };
    let w = s.get(key::UNET_WIDTH) * scale;
    let c1 = s.get(key::POINTNET_WIDTH);
    let f = s.get(key::FEATURE_DIM);
    PfpConfig {
        points: s.get(key::CLOUD_POINTS),
        obs_steps: s.get(key::OBS_STEPS),
        proprio_dim: 10,
        horizon: s.get(key::HORIZON),
        action_dim: A,
        pointnet: [c1, 2 * c1, s.get(key::POINTNET_OUT)],
        head: [2 * f, f],
        down_dims: vec![w, 2 * w, 4 * w],
        kernel: 5,
        groups: s.get(key::GROUPS),
        time_dim: s.get(key::TIME_DIM),
        time_scale: s.get(key::TIME_SCALE) as f32,
        extra_cond,
    }
}

/// How world coordinates become the net's: xyz centred on [`CENTER`] and multiplied by
/// `xyz_scale` (clouds, proprioception and poses alike; PFP: 1), the gripper shifted by -0.5.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    pub xyz_scale: f32,
}

impl Default for Frame {
    /// PFP's: centred, not scaled.
    fn default() -> Self {
        Frame { xyz_scale: 1.0 }
    }
}

impl Frame {
    pub fn of(s: &Settings) -> Self {
        Frame { xyz_scale: s.get(key::XYZ_SCALE) as f32 }
    }

    fn xyz(&self, v: &mut [f32]) {
        for p in v.chunks_exact_mut(3) {
            for (x, c) in p.iter_mut().zip(CENTER) {
                *x = (*x - c) * self.xyz_scale;
            }
        }
    }

    /// A proprioception or pose vector, normalised.
    pub fn pose(&self, p: &[f32; 10]) -> [f32; 10] {
        let mut v = *p;
        self.xyz(&mut v[..3]);
        v[9] -= 0.5;
        v
    }

    /// A normalised pose back in the world frame.
    pub fn world(&self, p: &[f32]) -> Vec<f64> {
        let mut v: Vec<f64> = p.iter().map(|&x| x as f64).collect();
        for (x, c) in v.iter_mut().zip(CENTER) {
            *x = *x / self.xyz_scale as f64 + c as f64;
        }
        v[9] += 0.5;
        v
    }

    /// One observation row: per step the normalised cloud, then the normalised
    /// proprioception.
    pub fn obs_row<'a>(&self, steps: impl Iterator<Item = (&'a [f32], &'a [f32; 10])>) -> Vec<f32> {
        let mut row = Vec::new();
        for (cloud, proprio) in steps {
            let start = row.len();
            row.extend_from_slice(cloud);
            self.xyz(&mut row[start..]);
            row.extend_from_slice(&self.pose(proprio));
        }
        row
    }
}

/// The shape of a window.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowShape {
    pub obs_steps: usize,
    pub horizon: usize,
    pub stride: usize,
}

impl WindowShape {
    pub fn of(s: &Settings) -> Self {
        WindowShape {
            obs_steps: s.get(key::OBS_STEPS),
            horizon: s.get(key::HORIZON),
            stride: s.get(key::STRIDE),
        }
    }
    /// The frames a window at current step `c` of an `len`-step demo observes and predicts.
    pub fn frames(&self, c: usize, len: usize) -> (Vec<usize>, Vec<usize>) {
        let obs =
            (0..self.obs_steps).map(|j| c.saturating_sub((self.obs_steps - 1 - j) * self.stride)).collect();
        let pred = (0..self.horizon).map(|i| (c + (i + 1) * self.stride).min(len - 1)).collect();
        (obs, pred)
    }
}

/// Adds every window of `demo` to `set` as task `task` with `task_id`.
pub fn add_windows(
    set: &mut TrainSet,
    task: usize,
    demo: &DemoRows,
    shape: WindowShape,
    frame: Frame,
    task_id: &[f32],
) {
    let len = demo.action.len();
    for c in 0..len.saturating_sub(1) {
        let (obs, pred) = shape.frames(c, len);
        let row = frame.obs_row(obs.iter().map(|&f| (demo.cloud[f].as_slice(), &demo.proprio[f])));
        let target: Vec<f32> = pred.iter().flat_map(|&f| frame.pose(&demo.action[f])).collect();
        let r = set.add_obs(&row);
        set.push_ref(task, &target, r, task_id);
    }
}

/// One-hot row of task `k` of `n`, or empty when the model is not given the task id.
fn task_row(given: bool, k: usize, n: usize) -> Vec<f32> {
    if !given {
        return Vec::new();
    }
    let mut r = vec![0.0; n];
    r[k] = 1.0;
    r
}

/// How the model cell learns (resolved when it was planned).
fn learning(cell: &Cell) -> Result<&Learning, CellError> {
    cell.learning.as_ref().ok_or_else(|| CellError::Other("a data cell trains no model".into()))
}

/// Whether the cell's model is given the task id, and its width.
fn conditioning(cell: &Cell) -> Result<(bool, usize), CellError> {
    let l = learning(cell)?;
    Ok((l.task_id, l.task_id_width()))
}

/// A learned PFP policy in the evaluator: each query's history becomes an observation row;
/// the rows of a batch are encoded and integrated at once. The noise of a query is drawn
/// from its episode's seed and step, so an episode's trajectory does not depend on the
/// batch it ran in.
pub struct Learned<'a> {
    pub net: &'a PfpNet,
    pub sampler: SamplerConfig,
    /// The task id appended to the encoding (students given it), one-hot.
    pub task_id: Vec<f32>,
    pub device: Device,
    pub name: String,
    /// The coordinates the net was trained in (PFP's by default; [`Learned::in_frame`]).
    pub frame: Frame,
    seeds: Vec<u64>,
}

impl<'a> Learned<'a> {
    pub fn new(
        net: &'a PfpNet,
        sampler: SamplerConfig,
        task_id: Vec<f32>,
        device: Device,
        name: String,
    ) -> Self {
        Learned { net, sampler, task_id, device, name, frame: Frame::default(), seeds: Vec::new() }
    }

    /// The same policy for a net trained in `frame`.
    pub fn in_frame(self, frame: Frame) -> Self {
        Learned { frame, ..self }
    }
}

impl Learned<'_> {
    /// The episode in `slot` has seed `seed` (what `reset` records).
    pub fn seed_slot(&mut self, slot: usize, seed: u64) {
        if self.seeds.len() <= slot {
            self.seeds.resize(slot + 1, 0);
        }
        self.seeds[slot] = seed;
    }
}

/// The noise stream of a query: a function of the episode's seed and step alone.
pub fn query_rng(episode_seed: u64, step: usize) -> ChaCha8Rng {
    seeded(episode_seed, &format!("policy/noise/{step}"))
}

impl Policy for Learned<'_> {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn reset(&mut self, slot: usize, episode: &Episode) -> Result<(), tasks::sim::SimError> {
        // The seed only (for the noise); a learned policy reads nothing else of the state.
        self.seed_slot(slot, episode.seed);
        Ok(())
    }
    fn act(&mut self, queries: &[Query<'_>]) -> Vec<Vec<Action>> {
        let cfg = self.net.config();
        let (n, d) = (queries.len(), cfg.flow_width());
        let mut rows = Vec::with_capacity(n * cfg.obs_width());
        let mut x0 = Vec::with_capacity(n * d);
        for q in queries {
            let h: &[Observation] = q.history;
            let start = h.len().saturating_sub(cfg.obs_steps);
            let steps = &h[start..];
            rows.extend(self.frame.obs_row(steps.iter().map(|o| (flatten(&o.cloud), &o.proprio))));
            let mut rng = query_rng(self.seeds[q.slot], q.step);
            x0.extend((0..d).map(|_| rng.sample::<f32, _>(StandardNormal)));
        }
        let obs = Tensor::<2>::from_data(TensorData::new(rows, [n, cfg.obs_width()]), &self.device);
        let mut cond = self.net.encode_obs(obs);
        if !self.task_id.is_empty() {
            let ids: Vec<f32> = (0..n).flat_map(|_| self.task_id.iter().copied()).collect();
            let ids = Tensor::<2>::from_data(TensorData::new(ids, [n, self.task_id.len()]), &self.device);
            cond = Tensor::cat(vec![cond, ids], 1);
        }
        let out = sample_flow(self.net, &self.sampler, x0, d, Some(cond), &self.device, false);
        queries
            .iter()
            .enumerate()
            .map(|(i, q)| {
                let here = proprio_pose(&q.history[q.history.len() - 1].proprio);
                out.last[i * d..(i + 1) * d]
                    .chunks_exact(A)
                    .map(|p| Action::from_slice(&self.frame.world(p), &here))
                    .collect()
            })
            .collect()
    }
}

fn flatten(cloud: &[[f32; 3]]) -> &[f32] {
    cloud.as_flattened()
}

/// The evaluator's settings for a PFP policy of these settings: `obs_steps` observations a
/// query, the first pose of each answer executed (PFP), each in `stride` control steps.
pub fn eval_config(s: &Settings) -> EvalConfig {
    EvalConfig {
        obs_horizon: s.get(key::OBS_STEPS),
        action_horizon: s.get(key::ACTION_HORIZON),
        pose_steps: s.get(key::STRIDE),
        cloud: super::cloud_config(s),
        record: false,
        states: true,
        max_steps: s.get(key::EVAL_MAX_STEPS),
    }
}

/// One model on one task: `eval_episodes` episodes from the evaluation seed stream
/// `eval_seed`, in one lock-step batch; with each episode's states ([`tasks::suite::eval::StepState`]).
pub fn evaluate_on(
    net: &PfpNet,
    cell: &Cell,
    task: &'static dyn suite::Task,
    task_id: Vec<f32>,
    device: &Device,
) -> Result<Vec<suite::eval::EpisodeRun>, CellError> {
    let s = &cell.full_settings;
    let seed = s.get(key::EVAL_SEED) as u64;
    let episodes: Vec<(u64, u64)> =
        (0..s.get(key::EVAL_EPISODES) as u64).map(|i| (i, suite::eval_seed(seed, i))).collect();
    let sampler = learning(cell)?.sampler;
    let mut policy =
        Learned::new(net, sampler, task_id, device.clone(), cell.job.label()).in_frame(Frame::of(s));
    evaluate(task, &episodes, &mut policy, &eval_config(s)).map_err(|e| CellError::Other(e.to_string()))
}

/// Episode `index` of `task` under the model cell `cell` with the trained weights
/// `checkpoint`, simulated again with its states kept: the task's whole evaluation batch
/// runs again, as the cell ran it, and that episode is picked. (Alone, an episode can take
/// other steps: the net answers a batch of queries at once, and its matrix products round
/// differently at another batch size; measured on a cpu-profile expert, 3 of 8 episodes
/// alone ended a step or eight away from their recorded length.) On the backend the cell
/// ran on it is the recorded episode, to the bit.
pub fn rerun_episode(
    cell: &Cell,
    checkpoint: &[u8],
    task: &str,
    index: u64,
    compute: &crate::learn::Compute,
) -> Result<suite::eval::EpisodeRun, CellError> {
    let s = &cell.full_settings;
    let k = cell.tasks.iter().position(|t| t.name == task).ok_or_else(|| {
        let names: Vec<&str> = cell.tasks.iter().map(|t| t.name.as_str()).collect();
        CellError::Other(format!("the cell has no task {task}; its tasks: {}", names.join(", ")))
    })?;
    let (given, k_id) = conditioning(cell)?;
    let cfg = net_config(s, !cell.is_expert(), k_id);
    let net = load_checkpoint(&cfg, checkpoint, compute.plain())?;
    let t = suite::find(task).map_err(CellError::Other)?;
    let runs = evaluate_on(&net, cell, t, task_row(given, k, cell.tasks.len()), compute.plain())?;
    runs.into_iter()
        .find(|r| r.record.index == index)
        .ok_or_else(|| CellError::Other(format!("the cell evaluated no episode {index} of {task}")))
}

/// The finished folders of the cell's dependencies that `pick` names a task for, one per
/// task of the cell, in its task order (`what` names them in the error).
fn dirs_by_task<'a>(
    cx: &'a CellContext<'_>,
    what: &str,
    pick: impl Fn(&Job) -> Option<&str>,
) -> Result<Vec<&'a CellDir>, CellError> {
    let by_task: BTreeMap<&str, &CellDir> =
        cx.deps.cells.iter().zip(&cx.deps.dirs).filter_map(|(c, d)| Some((pick(&c.job)?, d))).collect();
    cx.cell
        .tasks
        .iter()
        .map(|t| {
            by_task
                .get(t.name.as_str())
                .copied()
                .ok_or_else(|| CellError::Other(format!("no {what} for task {}", t.name)))
        })
        .collect()
}

/// The demos of each of the cell's tasks, from its data dependencies, in task order.
fn demos_of(cx: &CellContext<'_>) -> Result<Vec<Vec<DemoRows>>, CellError> {
    let dirs = dirs_by_task(cx, "demo cell", |j| match j {
        Job::Data { task, .. } => Some(task),
        _ => None,
    })?;
    dirs.into_iter().map(|d| Ok(read_demos(&d.0)?)).collect()
}

/// The experts of a student, in the order of its tasks (none for experts and naive
/// students, which train on data alone).
fn experts_of(cx: &CellContext<'_>, cfg: &PfpConfig, device: &Device) -> Result<Vec<PfpNet>, CellError> {
    if !cx.deps.cells.iter().any(|c| c.is_expert()) {
        return Ok(Vec::new());
    }
    let dirs = dirs_by_task(cx, "expert", |j| match j {
        Job::Expert { task } => Some(task),
        _ => None,
    })?;
    dirs.into_iter().map(|d| Ok(load_checkpoint(cfg, &d.read_checkpoint()?, device)?)).collect()
}

/// Loss curves as rows of `panda_curves`.
fn curve_rows(curve: &[(usize, f64)], val: &[(usize, f64)]) -> Columns {
    let rows: Vec<(&str, usize, f64)> = curve
        .iter()
        .map(|&(s, l)| ("train", s, l))
        .chain(val.iter().map(|&(s, l)| ("validation", s, l)))
        .collect();
    Columns::default()
        .with("split", ColumnData::Str(rows.iter().map(|r| Some(r.0.to_string())).collect()))
        .with("step", ColumnData::U64(rows.iter().map(|r| Some(r.1 as u64)).collect()))
        .with("loss", ColumnData::F64(rows.iter().map(|r| Some(r.2)).collect()))
}

/// Runs one model cell: trains it (or reloads the weights trained for its training id) and
/// evaluates it on each of its tasks.
pub fn run_model(cx: &CellContext<'_>) -> Result<CellOutput, CellError> {
    let cell = cx.cell;
    let s = &cell.full_settings;
    let plain = cx.compute.plain();
    let (given, k_id) = conditioning(cell)?;
    let cfg = net_config(s, !cell.is_expert(), k_id);
    let mut log = Vec::new();
    let (net, trained) = match &cx.reuse {
        Some(m) => {
            log.push(format!(
                "weights reused from training {} (trained in {:.1} s)",
                cell.train_id, m.train_seconds
            ));
            let net = load_checkpoint(&cfg, &m.checkpoint, plain)?;
            let episodes = s.get(key::EVAL_EPISODES);
            let need = cfg.inference_peak_bytes(net.num_params(), episodes);
            let what = format!("evaluation of {episodes} episodes at once");
            crate::core::memory::check_cell(cx.compute.on_gpu(), &what, need).map_err(CellError::Other)?;
            (net, m.clone())
        }
        None => {
            let started = Instant::now();
            let t = train_model(cx, &cfg, given, &mut log)?;
            let checkpoint = checkpoint_bytes(&t.model)?;
            let seconds = started.elapsed().as_secs_f64();
            log.push(format!("trained in {seconds:.1} s"));
            let trained = TrainedModel {
                checkpoint,
                curve: t.curve,
                val_curve: t.val_curve,
                train_seconds: seconds,
                ..Default::default()
            };
            (t.model, trained)
        }
    };
    let started = Instant::now();
    let mut metrics = Vec::new();
    let mut ep = Episodes::default();
    let mut traces = Traces::default();
    for (k, t) in cell.tasks.iter().enumerate() {
        let task = suite::find(&t.name).map_err(CellError::Other)?;
        let runs = evaluate_on(&net, cell, task, task_row(given, k, cell.tasks.len()), plain)?;
        traces.add(&runs);
        let records: Vec<_> = runs.into_iter().map(|r| r.record).collect();
        let wins = records.iter().filter(|r| r.success).count();
        log.push(format!("{}: {wins}/{} episodes succeeded", t.name, records.len()));
        metrics.push(Metric {
            task: Some(t.name.clone()),
            metric: "success_rate".into(),
            value: wins as f64 / records.len().max(1) as f64,
            n: records.len() as u64,
        });
        ep.add(&records);
    }
    let eval_seconds = started.elapsed().as_secs_f64();
    log.push(format!("evaluated in {eval_seconds:.1} s"));
    let mut tables = BTreeMap::new();
    tables.insert("episodes".to_string(), ep.columns());
    tables.insert("panda_curves".to_string(), curve_rows(&trained.curve, &trained.val_curve));
    tables.insert("panda_traces".to_string(), traces.columns());
    Ok(CellOutput {
        metrics,
        tables,
        train_seconds: trained.train_seconds,
        trained: Some(trained),
        eval_seconds,
        log,
    })
}

/// Per-episode rows of `episodes`.
#[derive(Default)]
struct Episodes {
    task: Vec<Option<String>>,
    episode: Vec<Option<u64>>,
    seed: Vec<Option<u64>>,
    success: Vec<Option<bool>>,
    steps: Vec<Option<u64>>,
    seconds: Vec<Option<f64>>,
}

impl Episodes {
    fn add(&mut self, records: &[suite::eval::EpisodeRecord]) {
        for r in records {
            self.task.push(Some(r.task.clone()));
            self.episode.push(Some(r.index));
            self.seed.push(Some(r.seed));
            self.success.push(Some(r.success));
            self.steps.push(Some(r.steps as u64));
            self.seconds.push(Some(r.seconds));
        }
    }
    fn columns(self) -> Columns {
        Columns::default()
            .with("task", ColumnData::Str(self.task))
            .with("episode", ColumnData::U64(self.episode))
            .with("episode_seed", ColumnData::U64(self.seed))
            .with("success", ColumnData::Bool(self.success))
            .with("control_steps", ColumnData::U64(self.steps))
            .with("seconds", ColumnData::F64(self.seconds))
    }
}

/// Rows of `panda_traces`: of each task, the first successful and the first failed episode
/// (by index), one row per (step, variable): the tcp pose, the gripper and every joint of
/// the scene, from reset (step 0) to the episode's last control step. The strips of the
/// report are drawn from these.
#[derive(Default)]
struct Traces {
    task: Vec<Option<String>>,
    episode: Vec<Option<u64>>,
    seed: Vec<Option<u64>>,
    success: Vec<Option<bool>>,
    step: Vec<Option<u64>>,
    variable: Vec<Option<String>>,
    value: Vec<Option<f64>>,
}

/// The names of [`tasks::suite::eval::StepState`]'s numbers in `panda_traces`, in order, for a scene of `nq`
/// coordinates.
pub fn trace_variables(nq: usize) -> Vec<String> {
    let fixed = ["tcp_x", "tcp_y", "tcp_z", "tcp_r0", "tcp_r1", "tcp_r2", "tcp_r3", "tcp_r4", "tcp_r5"];
    let mut v: Vec<String> = fixed.iter().map(|s| s.to_string()).collect();
    v.extend(["gripper".to_string(), "command".to_string()]);
    v.extend((0..nq).map(|i| format!("qpos_{i}")));
    v
}

impl Traces {
    fn add(&mut self, runs: &[suite::eval::EpisodeRun]) {
        for outcome in [true, false] {
            let Some(r) = runs.iter().filter(|r| r.record.success == outcome).min_by_key(|r| r.record.index)
            else {
                continue;
            };
            let names = trace_variables(r.states.first().map_or(0, |s| s.qpos.len()));
            for (step, st) in r.states.iter().enumerate() {
                let values =
                    st.tcp.iter().copied().chain([st.gripper, st.command]).chain(st.qpos.iter().copied());
                for (name, v) in names.iter().zip(values) {
                    self.task.push(Some(r.record.task.clone()));
                    self.episode.push(Some(r.record.index));
                    self.seed.push(Some(r.record.seed));
                    self.success.push(Some(outcome));
                    self.step.push(Some(step as u64));
                    self.variable.push(Some(name.clone()));
                    self.value.push(Some(v));
                }
            }
        }
    }
    fn columns(self) -> Columns {
        Columns::default()
            .with("task", ColumnData::Str(self.task))
            .with("episode", ColumnData::U64(self.episode))
            .with("episode_seed", ColumnData::U64(self.seed))
            .with("success", ColumnData::Bool(self.success))
            .with("step", ColumnData::U64(self.step))
            .with("variable", ColumnData::Str(self.variable))
            .with("value", ColumnData::F64(self.value))
    }
}

/// Trains the cell's method on its demos.
fn train_model(
    cx: &CellContext<'_>,
    cfg: &PfpConfig,
    given: bool,
    log: &mut Vec<String>,
) -> Result<Trained<PfpNet>, CellError> {
    let cell = cx.cell;
    let s = &cell.full_settings;
    let plain = cx.compute.plain();
    let ad = cx.compute.autodiff();
    let seed = cell.seed.ok_or_else(|| CellError::Other("a panda model needs a training seed".into()))?;
    let shape = WindowShape::of(s);
    let frame = Frame::of(s);
    let demos = demos_of(cx)?;
    let k = cell.tasks.len();
    let (mut data, mut val) = (
        TrainSet::new(cfg.flow_width(), cfg.obs_width(), cfg.extra_cond),
        TrainSet::new(cfg.flow_width(), cfg.obs_width(), cfg.extra_cond),
    );
    for (i, task_demos) in demos.iter().enumerate() {
        let id = task_row(given, i, k);
        for d in task_demos {
            if d.cloud.first().is_some_and(|c| c.len() != 3 * cfg.points) {
                return Err(CellError::Other(format!(
                    "{}: demo clouds have {} points, the net expects {}",
                    cell.tasks[i].name,
                    d.cloud[0].len() / 3,
                    cfg.points
                )));
            }
            add_windows(if d.validation { &mut val } else { &mut data }, i, d, shape, frame, &id);
        }
    }
    log.push(format!("{} training windows, {} validation windows", data.len(), val.len()));
    let expert_cfg = PfpConfig { extra_cond: 0, ..net_config(s, false, 0) };
    let teachers = experts_of(cx, &expert_cfg, plain)?;
    let learning = learning(cell)?;
    let method = cell.job.method().ok_or_else(|| CellError::Other("a data cell trains no model".into()))?;
    // Each task's training windows: the `epochs` rule's steps follow them.
    let examples: Vec<usize> = (0..k).map(|t| data.task.iter().filter(|&&x| x == t).count()).collect();
    let optim = learning.budget.optim(&examples);
    if let PerTask::Epochs(epochs) = learning.budget.per_task {
        log.push(format!(
            "{epochs} epochs of {} windows at batch {}: {} steps (per task: {:?})",
            data.len(),
            optim.batch_size,
            optim.steps,
            learning.budget.per_task_steps(&examples)
        ));
    }
    let weights = pfp_weights(cfg.horizon);
    let label = cell.job.label();
    let mut init = seeded(seed, &format!("init/{label}"));
    let mut train = seeded(seed, &format!("train/{label}"));
    let mut generate = seeded(seed, "target/noise");
    let net = cfg.init(&mut init, &ad);
    let frozen: usize = teachers.iter().map(|t| t.num_params()).sum();
    let need = cfg
        .training_peak_bytes(net.num_params(), frozen, optim.batch_size)
        .max(cfg.inference_peak_bytes(net.num_params(), s.get(key::EVAL_EPISODES)));
    let what = format!("training at batch {}", optim.batch_size);
    crate::core::memory::check_cell(cx.compute.on_gpu(), &what, need).map_err(CellError::Other)?;
    let validation = validation_batches(
        &val,
        VALIDATION_BATCHES,
        optim.batch_size,
        &mut seeded(seed, "validation"),
        plain,
    );
    let run = Run {
        teachers: &teachers,
        optim: &optim,
        sampler: &learning.sampler,
        weights: &weights,
        log_every: (optim.steps / 50).max(1),
        plain,
        autodiff: &ad,
        validation: &validation,
        checkpoints: None,
    };
    let trained = cx.checkpoints.with(|checkpoints| {
        let run = Run { checkpoints, ..run };
        train_method(method, net, data, &run, &mut init, &mut train, &mut generate, log)
    });
    Ok(trained?)
}

/// Validation examples per task [`task_losses`] draws by default: 16 batches of 256.
pub const TASK_LOSS_BATCHES: usize = 16;
const TASK_LOSS_BATCH: usize = 256;

/// The mean CFM loss (Eq. 4, PFP's weights) of the model cell `cell`, with the trained
/// weights `checkpoint`, on each of its tasks' validation windows (`demos`: each task's
/// demos, in task order; their validation split): `batches` batches of 256 windows with their
/// noise and times, drawn from a stream named by the task alone, so that every model of a
/// task (its expert, each student) is scored on the same examples, paired. A student's loss on
/// a task against the task's expert's shows what sharing one net costs that task (issue 34:
/// interference between tasks).
pub fn task_losses(
    cell: &Cell,
    checkpoint: &[u8],
    demos: &[&[DemoRows]],
    batches: usize,
    device: &Device,
) -> Result<Vec<f64>, CellError> {
    let s = &cell.full_settings;
    let (given, k_id) = conditioning(cell)?;
    let cfg = net_config(s, !cell.is_expert(), k_id);
    let net = load_checkpoint(&cfg, checkpoint, device)?;
    let (shape, frame, w) = (WindowShape::of(s), Frame::of(s), pfp_weights(cfg.horizon));
    let k = cell.tasks.len();
    if demos.len() != k {
        return Err(CellError::Other(format!("{} tasks but demos of {}", k, demos.len())));
    }
    demos
        .iter()
        .enumerate()
        .map(|(i, task_demos)| {
            let name = &cell.tasks[i].name;
            let mut val = TrainSet::new(cfg.flow_width(), cfg.obs_width(), cfg.extra_cond);
            let id = task_row(given, i, k);
            for d in task_demos.iter().filter(|d| d.validation) {
                add_windows(&mut val, i, d, shape, frame, &id);
            }
            if val.is_empty() {
                return Err(CellError::Other(format!("{name}: its demos have no validation split")));
            }
            let mut rng = seeded(0, &format!("task loss/{name}"));
            let bs = validation_batches(&val, batches.max(1), TASK_LOSS_BATCH, &mut rng, device);
            let total: f64 = bs
                .iter()
                .map(|b| crate::learn::methods::cfm_objective(&net, b, &w).into_scalar::<f32>() as f64)
                .sum();
            Ok(total / bs.len() as f64)
        })
        .collect()
}

/// Rebuilds a net from a checkpoint for these settings (an expert's: no task id).
pub fn load_expert(s: &Settings, bytes: &[u8], device: &Device) -> Result<PfpNet, NetError> {
    load_checkpoint(&net_config(s, false, 0), bytes, device)
}

/// What one training step of the Panda policy costs (`flowdistill step-cost`).
#[derive(Debug, serde::Serialize)]
pub struct StepCost {
    pub profile: String,
    pub backend: &'static str,
    pub threads: usize,
    pub parameters: usize,
    pub points: usize,
    pub batch: usize,
    pub steps_timed: usize,
    /// The timed steps' mean.
    pub seconds_per_step: f64,
    /// The process's peak resident memory (Linux `VmHWM`), GiB; none elsewhere.
    pub peak_rss_gib: Option<f64>,
    /// What a cell checks before it trains at this batch ([`PfpConfig::training_peak_bytes`],
    /// beyond the data), GiB: an upper bound of `peak_rss_gib` less the process's own.
    pub estimated_peak_gib: f64,
}

/// A Panda profile's settings, by name (the error lists the names).
pub fn profile_settings(name: &str) -> Result<Settings, String> {
    use crate::core::settings::Table;
    use crate::core::suite::Suite;
    let suite = &super::PANDA;
    let Some(p) = suite.profiles().iter().find(|p| p.name == name) else {
        let names: Vec<&str> = suite.profiles().iter().map(|p| p.name).collect();
        return Err(format!("no panda profile {name:?} (profiles: {})", names.join(", ")));
    };
    Ok(Settings::of_profile(Table { learning: true, suite: suite.settings() }, p))
}

/// `n` random training windows of `cfg`'s shapes, all of one task (for timing a step).
pub fn random_windows(cfg: &PfpConfig, n: usize, rng: &mut ChaCha8Rng) -> TrainSet {
    let mut data = TrainSet::new(cfg.flow_width(), cfg.obs_width(), 0);
    for _ in 0..n {
        let obs: Vec<f32> = (0..cfg.obs_width()).map(|_| rng.random_range(-0.5..0.5)).collect();
        let act: Vec<f32> = (0..cfg.flow_width()).map(|_| rng.random_range(-0.5..0.5)).collect();
        data.push(0, &act, &obs, &[]);
    }
    data
}

/// `steps` training steps (`optim`'s AdamW and EMA, PFP's loss) of a freshly initialised net
/// on `data`, on `compute`; the time of the steps alone (the initialisation not counted).
pub fn time_steps(
    cfg: &PfpConfig,
    optim: &crate::learn::train::OptimConfig,
    data: &TrainSet,
    compute: &crate::learn::Compute,
    steps: usize,
) -> std::time::Duration {
    let net = cfg.init(&mut seeded(0, "timing init"), &compute.autodiff());
    let w = pfp_weights(cfg.horizon);
    let o = crate::learn::train::OptimConfig { steps, ..optim.clone() };
    let start = Instant::now();
    let t = crate::learn::train::train(
        net,
        &o,
        data,
        &mut seeded(0, "timing batches"),
        compute.plain(),
        steps,
        |m, b| crate::learn::methods::cfm_objective(m, b, &w),
        |_, _| {},
    );
    let d = start.elapsed();
    drop(t);
    d
}

/// Times `steps` training steps (after one untimed) of an expert's net at `profile`'s size
/// (its widths, points and optimiser; `batch` overrides its batch) on random data, on
/// `compute` with its threads.
pub fn step_cost(
    profile: &str,
    batch: Option<usize>,
    steps: usize,
    compute: &crate::learn::Compute,
) -> Result<StepCost, String> {
    let s = profile_settings(profile)?;
    let cfg = net_config(&s, false, 0);
    let batch = batch.unwrap_or(s.get(key::BATCH_SIZE)).max(1);
    let data = random_windows(&cfg, batch, &mut seeded(0, "step cost data"));
    let optim = crate::learn::train::OptimConfig { batch_size: batch, ..expert_optim(&s) };
    let threads = compute.threads();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().map_err(|e| e.to_string())?;
    let seconds_per_step = pool.install(|| {
        compute.bind_thread();
        time_steps(&cfg, &optim, &data, compute, 1);
        time_steps(&cfg, &optim, &data, compute, steps).as_secs_f64() / steps as f64
    });
    let parameters = cfg.init(&mut seeded(0, "timing init"), compute.plain()).num_params();
    let peak_rss_gib = std::fs::read_to_string("/proc/self/status").ok().and_then(|st| {
        st.lines()
            .find_map(|l| l.strip_prefix("VmHWM:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
            .map(|kb| kb / (1024.0 * 1024.0))
    });
    Ok(StepCost {
        profile: profile.into(),
        backend: compute.name(),
        threads,
        parameters,
        points: cfg.points,
        batch,
        steps_timed: steps,
        seconds_per_step,
        peak_rss_gib,
        estimated_peak_gib: crate::core::memory::gib(cfg.training_peak_bytes(parameters, 0, batch)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::pfp::tests::tiny;
    use crate::learn::sampler::{Solver, TimeGrid};
    use rand::SeedableRng;
    use tasks::sim::CloudConfig;

    #[test]
    fn windows_follow_pfp_padding() {
        let w = WindowShape { obs_steps: 2, horizon: 4, stride: 3 };
        // First step: the first frame repeated; predictions 3 steps apart.
        assert_eq!(w.frames(0, 20), (vec![0, 0], vec![3, 6, 9, 12]));
        assert_eq!(w.frames(4, 20), (vec![1, 4], vec![7, 10, 13, 16]));
        // Near the end the last frame repeats.
        assert_eq!(w.frames(15, 20), (vec![12, 15], vec![18, 19, 19, 19]));
        // Every step but the last is a window's current step.
        let demo = DemoRows {
            seed: 1,
            validation: false,
            proprio: vec![[0.5; 10]; 6],
            action: (0..6).map(|i| [i as f32; 10]).collect(),
            cloud: vec![vec![0.5, 0.0, 0.2]; 6],
        };
        let mut set = TrainSet::new(40, 2 * (3 + 10), 0);
        add_windows(&mut set, 0, &demo, w, Frame::default(), &[]);
        assert_eq!(set.len(), 5);
        // Centred: the cloud's point at CENTER is 0; the gripper shifted by -0.5.
        assert!(set.obs_row(0)[..3].iter().all(|&x| x.abs() < 1e-6));
        assert_eq!(set.obs_row(0)[12], 0.0);
        // The target of the first window starts at frame 3's action, centred.
        assert!((set.action[0] - (3.0 - CENTER[0])).abs() < 1e-6);
        assert!((set.action[9] - 2.5).abs() < 1e-6);
    }

    #[test]
    fn frame_scales_every_xyz_alike_and_inverts() {
        let f = Frame { xyz_scale: 4.0 };
        let pose = [0.6, -0.1, 0.3, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0];
        let n = f.pose(&pose);
        assert!((n[0] - 0.4).abs() < 1e-6 && (n[1] + 0.4).abs() < 1e-6 && (n[2] - 0.4).abs() < 1e-6);
        assert_eq!(&n[3..9], &pose[3..9], "rotation columns are not scaled");
        assert_eq!(n[9], 0.5);
        let back = f.world(&n);
        for (b, p) in back.iter().zip(pose) {
            assert!((b - p as f64).abs() < 1e-6, "{back:?} vs {pose:?}");
        }
        // A cloud point at the pose's position lands where the pose does.
        let cloud = [0.6f32, -0.1, 0.3];
        let row = f.obs_row(std::iter::once((&cloud[..], &pose)));
        assert_eq!(&row[..3], &n[..3]);
        assert_eq!(&row[3..], &n[..]);
    }

    #[test]
    fn demos_and_evaluation_see_the_same_clouds() {
        for p in ["cpu", "paper", "smoke"] {
            let s = profile_settings(p).unwrap();
            assert_eq!(eval_config(&s).cloud, super::super::demo_config(&s).cloud, "profile {p}");
            assert_eq!(eval_config(&s).cloud.crop_min[2], s.get(key::CROP_FLOOR));
        }
    }

    /// The learned policy gives the same trajectories in one lock-step batch as one episode at
    /// a time: each query's noise is its episode's, and the net's rows do not mix.
    #[test]
    fn learned_policy_lock_step_equals_one_at_a_time() {
        let dev = Device::flex();
        let cfg = PfpConfig { points: 64, ..tiny() };
        let net = cfg.init(&mut ChaCha8Rng::seed_from_u64(3), &dev);
        let sampler = SamplerConfig { solver: Solver::Euler, grid: TimeGrid::Exp, steps: 2 };
        let task = suite::find("open_box").unwrap();
        let ecfg = EvalConfig {
            obs_horizon: 2,
            action_horizon: 1,
            pose_steps: 3,
            cloud: CloudConfig { points: 64, resolution: 24, ..Default::default() },
            record: true,
            states: true,
            max_steps: 0,
        };
        let eps: Vec<(u64, u64)> = (0..3).map(|i| (i, suite::eval_seed(5, i))).collect();
        let mut p = Learned::new(&net, sampler, Vec::new(), dev.clone(), "t".into());
        let together = evaluate(task, &eps, &mut p, &ecfg).unwrap();
        for (i, e) in eps.iter().enumerate() {
            let mut p = Learned::new(&net, sampler, Vec::new(), dev.clone(), "t".into());
            let alone = evaluate(task, &[*e], &mut p, &ecfg).unwrap().remove(0);
            assert_eq!(alone.record.steps, together[i].record.steps);
            assert_eq!(alone.record.success, together[i].record.success);
            // The states too: an episode re-simulated alone (`render`) is the one evaluated.
            assert_eq!(alone.states, together[i].states);
            assert_eq!(alone.states.len(), alone.record.steps + 1);
            let acts =
                |r: &suite::eval::EpisodeRun| r.trace.iter().map(|(_, a)| a.to_array()).collect::<Vec<_>>();
            assert_eq!(acts(&alone), acts(&together[i]), "episode {i}");
            assert!(alone.trace.len() > 10);
        }
        // The policy moves the arm (an untrained net's poses are not the start pose).
        let a = &together[0].trace;
        assert_ne!(a[0].1.to_array(), a[a.len() - 1].1.to_array());
    }

    /// A student given the task id reads it: the same observations under another id give
    /// other poses.
    #[test]
    fn a_conditioned_student_reads_its_task_id() {
        let dev = Device::flex();
        let cfg = PfpConfig { points: 16, extra_cond: 2, ..tiny() };
        let net = cfg.init(&mut ChaCha8Rng::seed_from_u64(3), &dev);
        let sampler = SamplerConfig { solver: Solver::Euler, grid: TimeGrid::Exp, steps: 2 };
        let obs: Vec<Observation> = (0..2)
            .map(|i| Observation {
                cloud: vec![[0.5, 0.1 * i as f32, 0.2]; 16],
                proprio: [0.5, 0.0, 0.4, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0],
            })
            .collect();
        let act = |id: Vec<f32>| {
            let mut p = Learned::new(&net, sampler, id, dev.clone(), "s".into());
            p.seed_slot(0, 7);
            p.act(&[Query { slot: 0, step: 3, history: &obs }]).remove(0)
        };
        let (a, b) = (act(vec![1.0, 0.0]), act(vec![0.0, 1.0]));
        assert_eq!(a.len(), cfg.horizon);
        assert_ne!(a[0].to_array(), b[0].to_array());
        assert_eq!(a[0].to_array(), act(vec![1.0, 0.0])[0].to_array(), "and the same id, the same poses");
    }
}
