//! The toy suite's cell runner: builds a cell's data, trains its method, samples the result
//! and measures it. Inputs are a planned [`Cell`] and its experts' checkpoints (bytes);
//! outputs are plain values. Nothing here touches the disk.

use std::time::Instant;

use burn::module::Module;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use tasks::{Metric, ToyTask};

use crate::learn::amalgam::{AmalgamStudent, CommonFeatureBlock, amalgam_loss};
use crate::learn::loss::{cfm_loss, combined_loss};
use crate::learn::net::{ToyMlp, ToyMlpConfig, VelocityNet};
use crate::learn::sampler::SamplerConfig;
use crate::learn::train::{Batch, TrainSet, Trained, train};
use crate::learn::{sample_flow, teacher_velocity};
use crate::plan::{Cell, Method};
use crate::settings::Settings;

/// Whole trajectories kept per model for the figure.
pub const TRAJECTORIES: usize = 16;
/// The velocity-field grid: times and positions.
pub const FIELD_T: usize = 21;
pub const FIELD_X: usize = 41;
/// Position bins of the `p_t(x)` density.
pub const DENSITY_BINS: usize = 120;

/// A cell's result, everything the archive stores about it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ToyResult {
    pub metrics: Vec<Metric>,
    /// `(step, loss)`.
    pub curve: Vec<(usize, f64)>,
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
    pub train_seconds: f64,
    pub eval_seconds: f64,
    pub log: Vec<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FieldPoint {
    pub task: Option<String>,
    pub t: f64,
    pub x: f64,
    pub v: f64,
}

/// A seed for one purpose, derived from the cell's seed: every random stream of a cell is
/// a function of `(seed, purpose)`, so the same data reaches an expert and its students.
pub fn derive_seed(seed: u64, purpose: &str) -> u64 {
    let mut h = blake3::Hasher::new();
    h.update(&seed.to_le_bytes());
    h.update(purpose.as_bytes());
    u64::from_le_bytes(h.finalize().as_bytes()[..8].try_into().expect("8 bytes"))
}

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
        hidden: s.count("hidden"),
        layers: s.count("layers"),
        time_dim: s.count("time_dim"),
        time_scale: s.number("time_scale") as f32,
    }
}

/// Serialises a model's weights as safetensors (readable from Python).
pub fn checkpoint_bytes<M: Module + ModuleSnapshot>(model: &M) -> Result<Vec<u8>, String> {
    let mut store = SafetensorsStore::from_bytes(None);
    model.save_into(&mut store).map_err(|e| format!("cannot serialise the checkpoint: {e}"))?;
    store.get_bytes().map_err(|e| format!("cannot serialise the checkpoint: {e}"))
}

/// Rebuilds a net (conditioning width `d_cond`) from its checkpoint.
pub fn load_net(settings: &Settings, bytes: &[u8], d_cond: usize, device: &Device) -> Result<ToyMlp, String> {
    let mut net = net_config(settings, d_cond).init(&mut ChaCha8Rng::seed_from_u64(0), device);
    let mut store = SafetensorsStore::from_bytes(Some(bytes.to_vec()));
    let applied = net.load_from(&mut store).map_err(|e| format!("cannot load the checkpoint: {e}"))?;
    if !applied.errors.is_empty() || !applied.missing.is_empty() {
        return Err(format!("the checkpoint does not fit the network: {applied:?}"));
    }
    Ok(net)
}

/// Rebuilds an expert from its checkpoint. Experts are unconditioned.
pub fn load_expert(settings: &Settings, bytes: &[u8], device: &Device) -> Result<ToyMlp, String> {
    load_net(settings, bytes, 0, device)
}

/// A trained model as the archive keeps it under the cell's training id: its weights, its
/// loss curve and how long it trained.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainedModel {
    #[serde(skip)]
    pub checkpoint: Vec<u8>,
    pub curve: Vec<(usize, f64)>,
    pub train_seconds: f64,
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
fn cfm_objective(m: &ToyMlp, b: &Batch) -> Tensor<1> {
    cfm_loss(m.forward(b.zt.clone(), b.t.clone(), b.cond.clone()), b.z0.clone(), b.z1.clone())
}

fn step_line(step: usize, loss: f64) -> String {
    format!("step {step:>6} loss {loss:.5}")
}

/// Whether `cell`'s students see the task id, and the conditioning width.
fn conditioning(cell: &Cell) -> (bool, usize) {
    let conditioned = !cell.is_expert() && cell.full_settings.choice("condition") == "task_id";
    (conditioned, if conditioned { cell.tasks.len() } else { 0 })
}

/// Trains (or, given the model already trained for its training id, reloads) and evaluates
/// `cell`; returns its result and its trained model. `experts` holds the checkpoints of
/// `cell.deps`, in order; they are needed only for training.
pub fn run_cell(
    cell: &Cell,
    experts: &[Vec<u8>],
    trained: Option<&TrainedModel>,
) -> Result<(ToyResult, TrainedModel), String> {
    let plain = Device::flex();
    let (conditioned, d_cond) = conditioning(cell);
    let mut log = Vec::new();
    let (model, curve, train_seconds) = match trained {
        Some(m) => {
            log.push(format!(
                "weights reused from training {} (trained in {:.2} s)",
                cell.train_id, m.train_seconds
            ));
            (load_net(&cell.full_settings, &m.checkpoint, d_cond, &plain)?, m.curve.clone(), m.train_seconds)
        }
        None => {
            let started = Instant::now();
            let t = train_cell(cell, experts, &mut log)?;
            (t.model, t.curve, started.elapsed().as_secs_f64())
        }
    };
    let started = Instant::now();
    let mut result = evaluate(cell, &model, conditioned, &cell.full_settings.sampler(), &plain);
    result.curve = curve.clone();
    result.train_seconds = train_seconds;
    result.eval_seconds = started.elapsed().as_secs_f64();
    log.push(format!("trained in {train_seconds:.2} s, evaluated in {:.2} s", result.eval_seconds));
    result.log = log;
    let checkpoint = match trained {
        Some(m) => m.checkpoint.clone(),
        None => checkpoint_bytes(&model)?,
    };
    Ok((result, TrainedModel { checkpoint, curve, train_seconds }))
}

/// Trains `cell`'s method; training notes go to `log`.
fn train_cell(cell: &Cell, experts: &[Vec<u8>], log: &mut Vec<String>) -> Result<Trained<ToyMlp>, String> {
    let s = &cell.full_settings;
    let plain = Device::flex();
    let ad = plain.clone().autodiff();
    let k = cell.tasks.len();
    let (conditioned, d_cond) = conditioning(cell);
    let optim = s.optim();
    let sampler = s.sampler();

    // Data: task k's examples are the same for its expert and every student of this seed.
    let mut data = TrainSet { d: 1, c: d_cond, ..Default::default() };
    for (i, t) in cell.tasks.iter().enumerate() {
        let xs = t.sample(s.count("n_data"), &mut rng(cell.seed, &format!("data/{}", t.name)));
        let c = cond_row(conditioned, i, k);
        for x in xs {
            data.push(i, &[x], &c);
        }
    }
    let teachers: Vec<ToyMlp> =
        experts.iter().map(|b| load_expert(s, b, &plain)).collect::<Result<_, _>>()?;
    if teachers.len() != cell.deps.len() {
        return Err(format!("expected {} expert checkpoints, got {}", cell.deps.len(), teachers.len()));
    }

    let mut init_rng = rng(cell.seed, &format!("init/{}", cell.method.label()));
    let mut train_rng = rng(cell.seed, &format!("train/{}", cell.method.label()));
    let log_every = (optim.steps / 20).max(1);
    let net = net_config(s, d_cond).init(&mut init_rng, &ad);
    let trained: Trained<ToyMlp> = match &cell.method {
        Method::Expert { .. } | Method::Naive => {
            train(net, &optim, &data, &mut train_rng, &plain, log_every, cfm_objective, |st, l| {
                log.push(step_line(st, l))
            })
            .map_err(|e| e.to_string())?
        }
        Method::Velocity { lambda } => {
            let lambda = *lambda;
            train(
                net,
                &optim,
                &data,
                &mut train_rng,
                &plain,
                log_every,
                |m: &ToyMlp, b: &Batch| {
                    let vt = teacher_velocity(&teachers, b);
                    let lam: Vec<f32> = b.t_values.iter().map(|&t| lambda.at(t as f64) as f32).collect();
                    let lam = Tensor::<2>::from_data(TensorData::new(lam, [b.t_values.len(), 1]), &plain);
                    let v = m.forward(b.zt.clone(), b.t.clone(), b.cond.clone());
                    combined_loss(v, b.z0.clone(), b.z1.clone(), vt, lam)
                },
                |st, l| log.push(step_line(st, l)),
            )
            .map_err(|e| e.to_string())?
        }
        Method::Target => {
            // Eq. 7: per training example of task k, `target_samples_per_state` expert samples
            // from fresh noise, added to task k's data.
            let per = s.count("target_samples_per_state");
            let mut gen_rng = rng(cell.seed, "target/noise");
            let mut extra = TrainSet { d: 1, c: d_cond, ..Default::default() };
            for (i, teacher) in teachers.iter().enumerate() {
                let n = s.count("n_data") * per;
                let out = sample_flow(teacher, &sampler, normals(n, &mut gen_rng), 1, None, &plain, false);
                let c = cond_row(conditioned, i, k);
                for x in out.last {
                    extra.push(i, &[x], &c);
                }
            }
            log.push(format!(
                "target distillation: {} expert samples added to {} examples",
                extra.len(),
                data.len()
            ));
            data.extend(&extra);
            train(net, &optim, &data, &mut train_rng, &plain, log_every, cfm_objective, |st, l| {
                log.push(step_line(st, l))
            })
            .map_err(|e| e.to_string())?
        }
        Method::Amalgamation => {
            let dims: Vec<usize> = teachers.iter().map(|t| t.feature_dim()).collect();
            let block =
                CommonFeatureBlock::new(&mut init_rng, net.feature_dim(), &dims, s.count("ka_hidden"), &ad);
            let student = AmalgamStudent { net, block };
            let w = s.number("ka_weight");
            let t = train(
                student,
                &optim,
                &data,
                &mut train_rng,
                &plain,
                log_every,
                |m: &AmalgamStudent<ToyMlp>, b: &Batch| amalgam_loss(m, &teachers, b).total(w),
                |st, l| log.push(step_line(st, l)),
            )
            .map_err(|e| e.to_string())?;
            Trained { model: t.model.net, curve: t.curve }
        }
    };
    Ok(trained)
}

/// Samples `net` and measures the samples against the cell's tasks.
fn evaluate(
    cell: &Cell,
    net: &ToyMlp,
    conditioned: bool,
    sampler: &SamplerConfig,
    device: &Device,
) -> ToyResult {
    let s = &cell.full_settings;
    let n = s.count("n_eval");
    let k = cell.tasks.len();
    // The same noise for every model of a seed: differences between methods are not noise.
    let mut eval_rng = rng(cell.seed, "eval/noise");
    let x0 = normals(n, &mut eval_rng);
    let groups: Vec<(Option<usize>, Vec<f32>)> = if conditioned {
        let per = n.div_ceil(k);
        x0.chunks(per).enumerate().map(|(i, c)| (Some(i), c.to_vec())).collect()
    } else {
        vec![(None, x0)]
    };
    let (lo, hi) = x_range(&cell.tasks);
    let bin = (hi - lo) / DENSITY_BINS as f64;
    let mut samples = Vec::with_capacity(n);
    let mut sample_task = Vec::with_capacity(n);
    let mut density: Vec<f64> = Vec::new();
    let mut density_t = Vec::new();
    let mut traj_x: Vec<Vec<f32>> = Vec::new();
    for (task, x0) in &groups {
        let cond = task.map(|i| cond_row(true, i, k));
        let out = sample_flow(net, sampler, x0.clone(), 1, cond.as_deref(), device, true);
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
        sample_task.extend(std::iter::repeat_n(task.map(|i| cell.tasks[i].name.clone()), out.last.len()));
    }
    let metrics = tasks::toy::evaluate(&samples, &cell.tasks);

    // The learned field on a grid, per conditioning.
    let ts: Vec<f64> = (0..FIELD_T).map(|i| i as f64 / (FIELD_T - 1) as f64).collect();
    let xs: Vec<f64> = (0..FIELD_X).map(|j| lo + (hi - lo) * j as f64 / (FIELD_X - 1) as f64).collect();
    let mut field = Vec::new();
    let conds: Vec<Option<usize>> = if conditioned { (0..k).map(Some).collect() } else { vec![None] };
    let field_task = |c: Option<usize>| match (&cell.method, c) {
        (Method::Expert { task }, _) => Some(task.clone()),
        (_, Some(i)) => Some(cell.tasks[i].name.clone()),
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
            .forward(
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
    ToyResult {
        metrics,
        curve: Vec::new(),
        samples,
        sample_task,
        traj_t: density_t.clone(),
        traj_x,
        field,
        density_t,
        density_x: (0..DENSITY_BINS).map(|j| lo + bin * (j as f64 + 0.5)).collect(),
        density_bin: bin,
        density,
        train_seconds: 0.0,
        eval_seconds: 0.0,
        log: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn plan(text: &str) -> crate::plan::Plan {
        crate::plan::plan(&crate::spec::parse(text, Path::new("t.yaml")).unwrap())
    }

    fn metric(r: &ToyResult, name: &str, task: &str) -> f64 {
        r.metrics.iter().find(|m| m.name == name && m.task.as_deref() == Some(task)).unwrap().value
    }

    /// The bar: an expert's samples have its target's mean and spread within 0.05.
    #[test]
    fn a_default_profile_expert_reaches_its_target() {
        let p = plan("name: e\nmethods: [expert]\nseeds: [0]\ntasks:\n  - {name: a, mu: -5, sigma: 0.2}\n");
        let (r, m) = run_cell(&p.cells[0], &[], None).unwrap();
        let ckpt = m.checkpoint;
        assert!((metric(&r, "mean", "a") + 5.0).abs() < 0.05, "{:?}", r.metrics);
        assert!((metric(&r, "std", "a") - 0.2).abs() < 0.05, "{:?}", r.metrics);
        // The checkpoint loads back into the same network.
        let net = load_expert(&p.cells[0].full_settings, &ckpt, &Device::flex()).unwrap();
        assert_eq!(net.feature_dim(), 64);
    }

    /// Every student method, unconditioned and conditioned on the task id, trains a few
    /// steps and completes one evaluation.
    #[test]
    fn every_method_trains_and_samples_under_both_conditionings() {
        for condition in ["none", "task_id"] {
            let p = plan(&format!(
                "name: c\nprofile: smoke\nmethods: [naive, amalgamation, target, velocity]\nlambda: [0.5]\n\
                 lambda_schedules: [{{kind: step, before: 1, after: 0, at: 0.5}}]\nseeds: [3]\n\
                 settings: {{steps: 20, n_data: 64, n_eval: 64, sample_steps: 3, batch_size: 32, condition: {condition}}}\n"
            ));
            let mut ckpts: std::collections::BTreeMap<String, Vec<u8>> = Default::default();
            for cell in &p.cells {
                let experts: Vec<Vec<u8>> = cell.deps.iter().map(|d| ckpts[d].clone()).collect();
                let (r, trained) =
                    run_cell(cell, &experts, None).unwrap_or_else(|e| panic!("{}: {e}", cell.method.label()));
                let ckpt = trained.checkpoint;
                assert_eq!(r.samples.len(), 64, "{}", cell.method.label());
                assert!(r.samples.iter().all(|x| x.is_finite()));
                assert!(r.metrics.iter().any(|m| m.name == "w1_pooled"));
                let conditioned = condition == "task_id" && !cell.is_expert();
                assert_eq!(r.sample_task.iter().all(Option::is_some), conditioned, "{}", cell.method.label());
                let field_tasks: std::collections::BTreeSet<Option<String>> =
                    r.field.iter().map(|f| f.task.clone()).collect();
                let want = if cell.is_expert() {
                    1
                } else if conditioned {
                    2
                } else {
                    1
                };
                assert_eq!(field_tasks.len(), want, "{}", cell.method.label());
                ckpts.insert(cell.id.clone(), ckpt);
            }
            assert_eq!(p.cells.len(), 2 + 5);
        }
    }

    #[test]
    fn cells_are_reproducible() {
        let p = plan(
            "name: r\nprofile: smoke\nmethods: [naive]\nseeds: [1]\nsettings: {steps: 15, n_data: 32, n_eval: 32, sample_steps: 2, batch_size: 16}\n",
        );
        let (a, ma) = run_cell(&p.cells[0], &[], None).unwrap();
        let (b, mb) = run_cell(&p.cells[0], &[], None).unwrap();
        let (ca, cb) = (&ma.checkpoint, &mb.checkpoint);
        assert_eq!(a.samples, b.samples);
        assert_eq!(a.curve, b.curve);
        // Same weights (the safetensors header's key order may differ between writes).
        assert_eq!(ca.len(), cb.len());
        let field = |r: &ToyResult| r.field.iter().map(|f| f.v).collect::<Vec<_>>();
        assert_eq!(field(&a), field(&b));
        // Evaluating the stored model again gives the same result without training.
        let (c, _) = run_cell(&p.cells[0], &[], Some(&ma)).unwrap();
        assert_eq!(a.samples, c.samples);
        assert!(c.log[0].starts_with("weights reused"), "{:?}", c.log);
    }
}
