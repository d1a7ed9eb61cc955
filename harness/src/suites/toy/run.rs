//! The toy suite's cell runner: builds a cell's data, trains its method, samples the result
//! and measures it. Inputs are a planned [`Cell`] and its experts' checkpoints (bytes);
//! outputs are plain values (the engine writes them).

use std::collections::BTreeMap;
use std::time::Instant;

use burn::module::Module;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use tasks::ToyTask;

use super::key;
use crate::core::archive::{ColumnData, Columns, TrainedModel};
use crate::core::learning::Learning;
use crate::core::method::Job;
use crate::core::plan::Cell;
use crate::core::settings::Settings;
use crate::core::suite::{CellContext, CellError, CellOutput, Metric};
#[cfg(test)]
use crate::learn::lambda::LambdaSchedule;
use crate::learn::loss::DimWeights;
#[cfg(test)]
use crate::learn::methods;
use crate::learn::methods::{Run, train_method};
use crate::learn::net::{NetError, ToyMlp, ToyMlpConfig, VelocityNet};
use crate::learn::sampler::SamplerConfig;
#[cfg(test)]
use crate::learn::train::Batch;
use crate::learn::train::{Checkpoints, TrainSet, Trained};
use crate::learn::{Compute, sample_flow};

/// The toy's own tables.
pub const TABLES: [&str; 3] = ["toy_field", "toy_samples", "toy_density"];

/// The toy's actions are 1-D; every dimension weighs the same.
const WEIGHTS: DimWeights = DimWeights::Uniform;

/// Whole trajectories kept per model for the figure.
pub const TRAJECTORIES: usize = 16;
/// The velocity-field grid: times and positions.
pub const FIELD_T: usize = 21;
pub const FIELD_X: usize = 41;
/// Position bins of the `p_t(x)` density.
pub const DENSITY_BINS: usize = 120;

/// What one toy model's evaluation measured.
#[derive(Debug, Clone)]
pub struct ToyResult {
    pub metrics: Vec<tasks::Metric>,
    /// Final samples; `sample_task[i]` is the task sample `i` was conditioned on (students
    /// conditioned on the task id), else `None`.
    pub samples: Vec<f32>,
    pub sample_task: Vec<Option<String>>,
    /// `TRAJECTORIES` whole paths: `traj_x[j][i]` at `traj_t[i]`.
    pub traj_t: Vec<f64>,
    pub traj_x: Vec<Vec<f32>>,
    /// The learned velocity on a `(t, x)` grid, per conditioning task (`None`: unconditioned).
    pub field: Vec<FieldPoint>,
    /// `p_t(x)`: histogram of all evaluation samples at each sampler time, as a density.
    pub density_t: Vec<f64>,
    pub density_x: Vec<f64>,
    pub density_bin: f64,
    /// `density[i * DENSITY_BINS + j]` at `density_t[i]`, `density_x[j]`.
    pub density: Vec<f64>,
    /// The model's loss curve, `(step, loss)`.
    pub curve: Vec<(usize, f64)>,
    pub eval_seconds: f64,
}

#[derive(Debug, Clone)]
pub struct FieldPoint {
    pub task: Option<String>,
    pub t: f64,
    pub x: f64,
    pub v: f64,
}

pub use crate::learn::derive_seed;

fn rng(seed: u64, purpose: &str) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(derive_seed(seed, purpose))
}

fn normals(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..n).map(|_| StandardNormal.sample(rng)).collect()
}

/// The x range of the figure and the field grid for these tasks.
pub fn x_range(tasks: &[ToyTask]) -> (f64, f64) {
    let lo = tasks.iter().map(|t| t.mu - 4.0 * t.sigma).fold(-3.0, f64::min) - 0.5;
    let hi = tasks.iter().map(|t| t.mu + 4.0 * t.sigma).fold(3.0, f64::max) + 0.5;
    (lo, hi)
}

fn net_config(s: &Settings, d_cond: usize) -> ToyMlpConfig {
    ToyMlpConfig {
        d_action: 1,
        d_cond,
        hidden: s.get(key::HIDDEN),
        layers: s.get(key::LAYERS),
        time_dim: s.get(key::TIME_DIM),
        time_scale: s.get(key::TIME_SCALE) as f32,
    }
}

/// Serialises a model's weights as safetensors (readable from Python).
pub fn checkpoint_bytes<M: Module + ModuleSnapshot>(model: &M) -> Result<Vec<u8>, NetError> {
    let mut store = crate::learn::net::checkpoint_store();
    model.save_into(&mut store).map_err(|e| NetError::Save(e.to_string()))?;
    store.get_bytes().map_err(|e| NetError::Save(e.to_string()))
}

/// Rebuilds a net (condition width `d_cond`) from its checkpoint.
pub fn load_net(
    settings: &Settings,
    bytes: &[u8],
    d_cond: usize,
    device: &Device,
) -> Result<ToyMlp, NetError> {
    let mut net = net_config(settings, d_cond).init(&mut ChaCha8Rng::seed_from_u64(0), device);
    let mut store = SafetensorsStore::from_bytes(Some(bytes.to_vec()));
    let applied = net.load_from(&mut store).map_err(|e| NetError::Load(e.to_string()))?;
    if !applied.errors.is_empty() || !applied.missing.is_empty() {
        return Err(NetError::Mismatch(format!("{applied:?}")));
    }
    Ok(net)
}

/// Rebuilds an expert from its checkpoint. The toy has no observation, so an expert's
/// condition is empty.
pub fn load_expert(settings: &Settings, bytes: &[u8], device: &Device) -> Result<ToyMlp, NetError> {
    load_net(settings, bytes, 0, device)
}

/// The conditioning row for task `k` of `n` (one-hot), or empty when unconditioned.
fn cond_row(conditioned: bool, k: usize, n: usize) -> Vec<f32> {
    if !conditioned {
        return Vec::new();
    }
    let mut r = vec![0.0; n];
    r[k] = 1.0;
    r
}

/// Eq. 4 on a batch: what experts, naive and target distillation minimise.
#[cfg(test)]
fn cfm_objective(m: &ToyMlp, b: &Batch) -> Tensor<1> {
    methods::cfm_objective(m, b, &WEIGHTS)
}

/// Eq. 6 on a batch, what velocity distillation minimises (the toy's weights).
#[cfg(test)]
pub fn velocity_objective(
    m: &ToyMlp,
    teachers: &[ToyMlp],
    b: &Batch,
    lambda: &LambdaSchedule,
    plain: &Device,
) -> Tensor<1> {
    methods::velocity_objective(m, teachers, b, lambda, plain, &WEIGHTS)
}

/// How the model cell learns (resolved when it was planned).
fn learning(cell: &Cell) -> Result<&Learning, CellError> {
    cell.learning.as_ref().ok_or_else(|| CellError::Other("the toy has no data cells".into()))
}

/// Whether `cell`'s students see the task id, and the conditioning width.
fn conditioning(cell: &Cell) -> Result<(bool, usize), CellError> {
    let l = learning(cell)?;
    Ok((l.task_id, l.task_id_width()))
}

/// The toy tasks of a cell.
fn cell_tasks(cell: &Cell) -> Result<Vec<ToyTask>, CellError> {
    cell.tasks.iter().map(super::toy_task).collect()
}

/// Runs one toy cell for the engine: trains (or reloads the model trained for its training
/// id), evaluates, and returns its metrics and table rows.
pub fn run_cell(cx: &CellContext<'_>) -> Result<CellOutput, CellError> {
    let experts = if cx.reuse.is_some() { Vec::new() } else { cx.deps.checkpoints()? };
    let (result, trained, log) =
        cx.checkpoints.with(|ck| evaluate_cell(cx.cell, &experts, cx.reuse.as_ref(), cx.compute, ck))?;
    let n = cx.cell.full_settings.get(key::N_EVAL) as u64;
    let metrics = result
        .metrics
        .iter()
        .map(|m| Metric { task: m.task.clone(), metric: m.name.clone(), value: m.value, n })
        .collect();
    let train_seconds = trained.train_seconds;
    Ok(CellOutput {
        metrics,
        tables: tables(&result),
        trained: Some(trained),
        train_seconds,
        eval_seconds: result.eval_seconds,
        log,
    })
}

/// The rows of the toy's tables for one model.
fn tables(r: &ToyResult) -> BTreeMap<String, Columns> {
    let mut out = BTreeMap::new();
    let s = |v: Vec<Option<String>>| ColumnData::Str(v);
    let f = |v: Vec<f64>| ColumnData::F64(v.into_iter().map(Some).collect());
    out.insert(
        "toy_field".to_string(),
        Columns::default()
            .with("task", s(r.field.iter().map(|p| p.task.clone()).collect()))
            .with("t", f(r.field.iter().map(|p| p.t).collect()))
            .with("x", f(r.field.iter().map(|p| p.x).collect()))
            .with("v", f(r.field.iter().map(|p| p.v).collect())),
    );
    let (mut kind, mut traj, mut t, mut x, mut task) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (xv, tk) in r.samples.iter().zip(&r.sample_task) {
        kind.push(Some("final".to_string()));
        traj.push(None);
        t.push(1.0);
        x.push(*xv as f64);
        task.push(tk.clone());
    }
    for (j, path) in r.traj_x.iter().enumerate() {
        for (xv, tv) in path.iter().zip(&r.traj_t) {
            kind.push(Some("trajectory".to_string()));
            traj.push(Some(j as u64));
            t.push(*tv);
            x.push(*xv as f64);
            task.push(None);
        }
    }
    out.insert(
        "toy_samples".to_string(),
        Columns::default()
            .with("kind", s(kind))
            .with("trajectory", ColumnData::U64(traj))
            .with("t", f(t))
            .with("x", f(x))
            .with("task", s(task)),
    );
    let nx = r.density_x.len();
    out.insert(
        "toy_density".to_string(),
        Columns::default()
            .with("t", f((0..r.density.len()).map(|i| r.density_t[i / nx]).collect()))
            .with("x", f((0..r.density.len()).map(|i| r.density_x[i % nx]).collect()))
            .with("density", f(r.density.clone())),
    );
    out
}

/// Trains (or, given the model already trained for its training id, reloads) and evaluates
/// `cell`; returns its result, its trained model and its log. `experts` holds the
/// checkpoints of the cell's expert dependencies, in order; they are needed only for
/// training. Training saves and resumes from `checkpoints` when given.
pub fn evaluate_cell(
    cell: &Cell,
    experts: &[Vec<u8>],
    trained: Option<&TrainedModel>,
    compute: &Compute,
    checkpoints: Option<&Checkpoints<'_>>,
) -> Result<(ToyResult, TrainedModel, Vec<String>), CellError> {
    let plain = compute.plain();
    let (conditioned, d_cond) = conditioning(cell)?;
    let mut log = Vec::new();
    let (model, curve, train_seconds) = match trained {
        Some(m) => {
            log.push(format!(
                "weights reused from training {} (trained in {:.2} s)",
                cell.train_id, m.train_seconds
            ));
            (load_net(&cell.full_settings, &m.checkpoint, d_cond, plain)?, m.curve.clone(), m.train_seconds)
        }
        None => {
            let started = Instant::now();
            let t = train_cell(cell, experts, &mut log, compute, checkpoints)?;
            (t.model, t.curve, started.elapsed().as_secs_f64())
        }
    };
    let started = Instant::now();
    let result = evaluate(cell, &model, conditioned, &learning(cell)?.sampler, plain)?;
    let eval_seconds = started.elapsed().as_secs_f64();
    log.push(format!("trained in {train_seconds:.2} s, evaluated in {eval_seconds:.2} s"));
    let checkpoint = match trained {
        Some(m) => m.checkpoint.clone(),
        None => checkpoint_bytes(&model)?,
    };
    let result = ToyResult { curve: curve.clone(), eval_seconds, ..result };
    Ok((result, TrainedModel { checkpoint, curve, train_seconds, ..Default::default() }, log))
}

/// Trains `cell`'s method; training notes go to `log`.
fn train_cell(
    cell: &Cell,
    experts: &[Vec<u8>],
    log: &mut Vec<String>,
    compute: &Compute,
    checkpoints: Option<&Checkpoints<'_>>,
) -> Result<Trained<ToyMlp>, CellError> {
    let s = &cell.full_settings;
    let plain = compute.plain();
    let ad = compute.autodiff();
    let tasks = cell_tasks(cell)?;
    let k = tasks.len();
    let (conditioned, d_cond) = conditioning(cell)?;
    let learning = learning(cell)?;
    let method = cell.job.method().ok_or_else(|| CellError::Other("the toy has no data cells".into()))?;
    let optim = learning.budget.optim(&[]);

    // Data: task k's examples are the same for its expert and every student of this seed.
    let seed = cell.seed.ok_or_else(|| CellError::Other("a toy model needs a training seed".into()))?;
    let mut data = TrainSet::new(1, 0, d_cond);
    for (i, t) in tasks.iter().enumerate() {
        let xs = t.sample(s.get(key::N_DATA), &mut rng(seed, &format!("data/{}", t.name)));
        let c = cond_row(conditioned, i, k);
        for x in xs {
            data.push(i, &[x], &[], &c);
        }
    }
    let teachers: Vec<ToyMlp> = experts.iter().map(|b| load_expert(s, b, plain)).collect::<Result<_, _>>()?;
    if teachers.len() != cell.dependencies.len() {
        return Err(CellError::Other(format!(
            "expected {} expert checkpoints, got {}",
            cell.dependencies.len(),
            teachers.len()
        )));
    }

    let mut init_rng = rng(seed, &format!("init/{}", cell.job.label()));
    let mut train_rng = rng(seed, &format!("train/{}", cell.job.label()));
    let mut gen_rng = rng(seed, "target/noise");
    let cfg = net_config(s, d_cond);
    let net = cfg.init(&mut init_rng, &ad);
    let frozen: usize = teachers.iter().map(|t| t.num_params()).sum();
    let need = cfg.training_peak_bytes(net.num_params(), frozen, optim.batch_size);
    let what = format!("training at batch {}", optim.batch_size);
    crate::core::memory::check_cell(compute.on_gpu(), &what, need).map_err(CellError::Other)?;
    let run = Run {
        teachers: &teachers,
        optim: &optim,
        sampler: &learning.sampler,
        weights: &WEIGHTS,
        log_every: (optim.steps / 20).max(1),
        plain,
        autodiff: &ad,
        validation: &[],
        checkpoints,
    };
    let trained = train_method(method, net, data, &run, &mut init_rng, &mut train_rng, &mut gen_rng, log)?;
    Ok(trained)
}

/// Samples `net` and measures the samples against the cell's tasks.
fn evaluate(
    cell: &Cell,
    net: &ToyMlp,
    conditioned: bool,
    sampler: &SamplerConfig,
    device: &Device,
) -> Result<ToyResult, CellError> {
    let s = &cell.full_settings;
    let tasks = cell_tasks(cell)?;
    let n = s.get(key::N_EVAL);
    let k = tasks.len();
    let seed = cell.seed.unwrap_or_default();
    // The same noise for every model of a seed: differences between methods are not noise.
    let mut eval_rng = rng(seed, "eval/noise");
    let x0 = normals(n, &mut eval_rng);
    let groups: Vec<(Option<usize>, Vec<f32>)> = if conditioned {
        let per = n.div_ceil(k);
        x0.chunks(per).enumerate().map(|(i, c)| (Some(i), c.to_vec())).collect()
    } else {
        vec![(None, x0)]
    };
    let (lo, hi) = x_range(&tasks);
    let bin = (hi - lo) / DENSITY_BINS as f64;
    let mut samples = Vec::with_capacity(n);
    let mut sample_task = Vec::with_capacity(n);
    let mut density: Vec<f64> = Vec::new();
    let mut density_t = Vec::new();
    let mut traj_x: Vec<Vec<f32>> = Vec::new();
    for (task, x0) in &groups {
        // One condition row per sample, on the device (the toy's condition is the task id).
        let cond = task.map(|i| {
            let rows: Vec<f32> = (0..x0.len()).flat_map(|_| cond_row(true, i, k)).collect();
            Tensor::<2>::from_data(TensorData::new(rows, [x0.len(), k]), device)
        });
        let out = sample_flow(net, sampler, x0.clone(), 1, cond, device, true);
        if density.is_empty() {
            density = vec![0.0; out.states.len() * DENSITY_BINS];
            density_t = out.times.clone();
        }
        for (i, state) in out.states.iter().enumerate() {
            for &x in state {
                let j = ((x as f64 - lo) / bin).floor();
                if j >= 0.0 && (j as usize) < DENSITY_BINS {
                    density[i * DENSITY_BINS + j as usize] += 1.0 / (n as f64 * bin);
                }
            }
        }
        let take = TRAJECTORIES.div_ceil(groups.len()).min(x0.len());
        for j in 0..take {
            traj_x.push(out.states.iter().map(|st| st[j]).collect());
        }
        samples.extend_from_slice(&out.last);
        sample_task.extend(std::iter::repeat_n(task.map(|i| tasks[i].name.clone()), out.last.len()));
    }
    let metrics = tasks::toy::evaluate(&samples, &tasks);

    // The learned field on a grid, per conditioning.
    let ts: Vec<f64> = (0..FIELD_T).map(|i| i as f64 / (FIELD_T - 1) as f64).collect();
    let xs: Vec<f64> = (0..FIELD_X).map(|j| lo + (hi - lo) * j as f64 / (FIELD_X - 1) as f64).collect();
    let mut field = Vec::new();
    let conds: Vec<Option<usize>> = if conditioned { (0..k).map(Some).collect() } else { vec![None] };
    let field_task = |c: Option<usize>| match (&cell.job, c) {
        (Job::Expert { task }, _) => Some(task.clone()),
        (_, Some(i)) => Some(tasks[i].name.clone()),
        (_, None) => None,
    };
    for c in conds {
        let m = ts.len() * xs.len();
        let z: Vec<f32> = ts.iter().flat_map(|_| xs.iter().map(|&x| x as f32)).collect();
        let t: Vec<f32> = ts.iter().flat_map(|&t| std::iter::repeat_n(t as f32, xs.len())).collect();
        let cond = c.map(|i| {
            let rows: Vec<f32> = (0..m).flat_map(|_| cond_row(true, i, k)).collect();
            Tensor::<2>::from_data(TensorData::new(rows, [m, k]), device)
        });
        let v = net
            .velocity(
                Tensor::from_data(TensorData::new(z, [m, 1]), device),
                Tensor::from_data(TensorData::new(t, [m, 1]), device),
                cond,
            )
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32 velocities");
        for (i, &tt) in ts.iter().enumerate() {
            for (j, &xx) in xs.iter().enumerate() {
                field.push(FieldPoint { task: field_task(c), t: tt, x: xx, v: v[i * xs.len() + j] as f64 });
            }
        }
    }
    Ok(ToyResult {
        metrics,
        samples,
        sample_task,
        traj_t: density_t.clone(),
        traj_x,
        field,
        density_t,
        density_x: (0..DENSITY_BINS).map(|j| lo + bin * (j as f64 + 0.5)).collect(),
        density_bin: bin,
        density,
        curve: Vec::new(),
        eval_seconds: 0.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::plan::Plan;
    use crate::core::specfile;
    use crate::learn::methods::Method;
    use crate::learn::train::{Batcher, OptimConfig};
    use crate::suites::registry;
    use burn::module::{ModuleVisitor, Param};
    use std::path::Path;

    fn plan_of(text: &str) -> Plan {
        registry().plan(&specfile::parse(text, Path::new("t.yaml"), &registry()).unwrap())
    }

    fn metric(r: &ToyResult, name: &str, task: &str) -> f64 {
        r.metrics.iter().find(|m| m.name == name && m.task.as_deref() == Some(task)).unwrap().value
    }

    fn run(cell: &Cell, experts: &[Vec<u8>]) -> (ToyResult, TrainedModel, Vec<String>) {
        evaluate_cell(cell, experts, None, &Compute::default(), None)
            .unwrap_or_else(|e| panic!("{}: {e}", cell.job.label()))
    }

    /// Every parameter of a net, flattened in visiting order.
    fn weights(net: &ToyMlp) -> Vec<f32> {
        struct All(Vec<f32>);
        impl ModuleVisitor for All {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.0.extend(p.val().into_data().try_to_vec::<f32>().unwrap());
            }
        }
        let mut all = All(Vec::new());
        net.visit(&mut all);
        all.0
    }

    /// The bar: an expert's samples have its target's mean and spread within 0.05.
    #[test]
    fn a_default_profile_expert_reaches_its_target() {
        let p =
            plan_of("name: e\nmethods: [expert]\nseeds: [0]\ntasks:\n  - {name: a, mu: -5, sigma: 0.2}\n");
        let (r, m, _) = run(&p.cells[0], &[]);
        assert!((metric(&r, "mean", "a") + 5.0).abs() < 0.05, "{:?}", r.metrics);
        assert!((metric(&r, "std", "a") - 0.2).abs() < 0.05, "{:?}", r.metrics);
        // The checkpoint loads back into the same network.
        let net = load_expert(&p.cells[0].full_settings, &m.checkpoint, &Device::flex()).unwrap();
        assert_eq!(net.feature_dim(), 64);
    }

    /// Every student method, unconditioned and conditioned on the task id, trains and
    /// completes one evaluation; its loss falls while it trains, and the samples of a
    /// student given the task id are each task's.
    #[test]
    fn every_method_trains_and_samples_under_both_conditionings() {
        for condition in ["none", "task_id"] {
            let p = plan_of(&format!(
                "name: c\nprofile: smoke\nmethods: [naive, amalgamation, target, velocity]\nlambda: [0.5]\n\
                 lambda_schedules: [{{kind: step, before: 1, after: 0, at: 0.5}}]\nseeds: [3]\n\
                 settings: {{steps: 60, n_data: 64, n_eval: 64, sample_steps: 3, batch_size: 32, condition: {condition}}}\n"
            ));
            let mut ckpts: BTreeMap<String, Vec<u8>> = Default::default();
            for cell in &p.cells {
                let experts: Vec<Vec<u8>> = cell.deps().iter().map(|d| ckpts[*d].clone()).collect();
                let (r, trained, _) = run(cell, &experts);
                let name = cell.job.label();
                assert_eq!(r.samples.len(), 64, "{name}");
                assert!(r.samples.iter().all(|x| x.is_finite()), "{name}");
                let (first, last) = (r.curve[0].1, r.curve.last().unwrap().1);
                assert!(last < first, "{name} ({condition}): loss {first} -> {last} did not fall");
                let conditioned = condition == "task_id" && !cell.is_expert();
                assert_eq!(r.sample_task.iter().all(Option::is_some), conditioned, "{name}");
                if conditioned {
                    // Half the samples were asked for task a (mu -5), half for b (mu 5).
                    let mean = |task: &str| {
                        let xs: Vec<f64> = r
                            .samples
                            .iter()
                            .zip(&r.sample_task)
                            .filter(|(_, t)| t.as_deref() == Some(task))
                            .map(|(x, _)| *x as f64)
                            .collect();
                        xs.iter().sum::<f64>() / xs.len() as f64
                    };
                    assert!(mean("a") < mean("b"), "{name}: the task id does not steer the samples");
                }
                let field_tasks: std::collections::BTreeSet<Option<String>> =
                    r.field.iter().map(|f| f.task.clone()).collect();
                assert_eq!(field_tasks.len(), if conditioned { 2 } else { 1 }, "{name}");
                ckpts.insert(cell.id.clone(), trained.checkpoint);
            }
            assert_eq!(p.cells.len(), 2 + 5);
        }
    }

    /// Eq. 6 as training computes it: with lambda = 1 a student equal to its experts has no
    /// loss at all, whatever the data; with lambda = 0 it pays the CFM error. Swapping the
    /// weights of the two terms fails here.
    #[test]
    fn velocity_objective_weighs_distillation_by_lambda() {
        let p = plan_of(
            "name: v\nprofile: smoke\nmethods: [velocity]\nlambda: [1]\nseeds: [0]\nsettings: {n_data: 32}\n",
        );
        let cell = p.cells.iter().find(|c| matches!(c.job, Job::Student(Method::Velocity { .. }))).unwrap();
        let s = &cell.full_settings;
        let dev = Device::flex();
        let net = net_config(s, 0).init(&mut ChaCha8Rng::seed_from_u64(9), &dev);
        let teachers = vec![net.clone(), net.clone()];
        let mut data = TrainSet::new(1, 0, 0);
        for i in 0..32 {
            data.push(i % 2, &[if i % 2 == 0 { -5.0 } else { 5.0 }], &[], &[]);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let batch = Batcher::new(&data, 32).next(&mut rng, &dev);
        let at = |lambda: f64| {
            velocity_objective(&net, &teachers, &batch, &LambdaSchedule::Constant { value: lambda }, &dev)
                .into_scalar::<f32>()
        };
        let cfm = cfm_objective(&net, &batch).into_scalar::<f32>();
        assert!(at(1.0).abs() < 1e-9, "lambda = 1 is the distillation term alone: {}", at(1.0));
        assert!((at(0.0) - cfm).abs() < 1e-4 * cfm, "lambda = 0 is Eq. 4: {} vs {cfm}", at(0.0));
        assert!(
            (at(0.25) - 0.75 * cfm).abs() < 1e-4 * cfm,
            "(1 - lambda) weighs the CFM term: {} vs {}",
            at(0.25),
            0.75 * cfm
        );
        let _ = OptimConfig::lr_at;
    }

    #[test]
    fn cells_are_reproducible() {
        let p = plan_of(
            "name: r\nprofile: smoke\nmethods: [naive]\nseeds: [1]\nsettings: {steps: 15, n_data: 32, n_eval: 32, sample_steps: 2, batch_size: 16}\n",
        );
        let cell = &p.cells[0];
        let (a, ma, _) = run(cell, &[]);
        let (b, mb, _) = run(cell, &[]);
        assert_eq!(a.samples, b.samples);
        assert_eq!(a.curve, b.curve);
        // The same weights, parameter by parameter, and not the initial ones.
        let dev = Device::flex();
        let wa = weights(&load_net(&cell.full_settings, &ma.checkpoint, 0, &dev).unwrap());
        let wb = weights(&load_net(&cell.full_settings, &mb.checkpoint, 0, &dev).unwrap());
        assert_eq!(wa, wb);
        let init = weights(&net_config(&cell.full_settings, 0).init(&mut rng(1, "init/naive"), &dev));
        assert_eq!(wa.len(), init.len());
        assert_ne!(wa, init, "training changed nothing");
        let field = |r: &ToyResult| r.field.iter().map(|f| f.v).collect::<Vec<_>>();
        assert_eq!(field(&a), field(&b));
        // Evaluating the stored model again gives the same result without training.
        let (c, _, log) = evaluate_cell(cell, &[], Some(&ma), &Compute::default(), None).unwrap();
        assert_eq!(a.samples, c.samples);
        assert!(log[0].starts_with("weights reused"), "{log:?}");
    }
}
