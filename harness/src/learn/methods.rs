//! The methods of the paper as training runs, the same code for every suite and network:
//! a CFM model (an expert on one task's data, the naive student on the pooled data), target
//! distillation (Eq. 7: each expert's samples at its task's states added to the data),
//! velocity distillation (Eq. 6 with lambda or lambda(t), each row's teacher its own task's
//! expert) and knowledge amalgamation (common feature learning on the net's hidden features
//! or its condition vector).

use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::amalgam::{AmalgamStudent, CommonFeatureBlock, FeatureSite, amalgam_loss};
use super::lambda::LambdaSchedule;
use super::loss::{DimWeights, cfm_loss, combined_loss};
use super::net::VelocityNet;
use super::sampler::SamplerConfig;
use super::train::{
    Batch, Batcher, Checkpoints, OptimConfig, TrainError, TrainSet, Trained, train_validated,
};
use super::{sample_flow, teacher_velocity};

/// What a model is trained by.
#[derive(Debug, Clone, PartialEq)]
pub enum Method {
    /// Eq. 4 on the data as given (experts, naive multi-task).
    Cfm,
    /// Eq. 7: `per_state` expert samples per training example added to its task's data,
    /// then Eq. 4.
    Target { per_state: usize },
    /// Eq. 6 with `lambda(t)`.
    Velocity { lambda: LambdaSchedule },
    /// Common feature learning: output distillation + `weight` (MMD + reconstruction), the
    /// block `hidden` wide on `site`.
    Amalgamation { weight: f64, hidden: usize, site: FeatureSite },
}

/// Eq. 4 on a batch (the net's condition: its encoding of the batch's observation, then the
/// task id when given).
pub fn cfm_objective<N: VelocityNet>(m: &N, b: &Batch, w: &DimWeights) -> Tensor<1> {
    cfm_loss(m.velocity(b.zt.clone(), b.t.clone(), b.condition(m)), b.z0.clone(), b.z1.clone(), w)
}

/// Eq. 6 on a batch: `(1 - lambda(t))` times the CFM error plus `lambda(t)` times the error
/// to each row's expert.
pub fn velocity_objective<N: VelocityNet>(
    m: &N,
    teachers: &[N],
    b: &Batch,
    lambda: &LambdaSchedule,
    plain: &Device,
    w: &DimWeights,
) -> Tensor<1> {
    let vt = teacher_velocity(teachers, b);
    let lam: Vec<f32> = b.t_values.iter().map(|&t| lambda.at(t as f64) as f32).collect();
    let lam = Tensor::<2>::from_data(TensorData::new(lam, [b.t_values.len(), 1]), plain);
    let v = m.velocity(b.zt.clone(), b.t.clone(), b.condition(m));
    combined_loss(v, b.z0.clone(), b.z1.clone(), vt, lam, w)
}

/// Rows of `x0` sampled per call of the flow when the data has observations (the
/// conditions of a chunk are encoded at once).
pub const TARGET_CHUNK: usize = 256;

/// Eq. 7's extra examples: for every example of task `k`, `per_state` samples of expert
/// `k` from fresh noise, at the example's observation (the experts see the observation,
/// never the task id) and with its task id. Noise is drawn from `rng` in example order.
/// The examples' `obs_of` index `data`'s observation rows.
pub fn target_examples<N: VelocityNet>(
    teachers: &[N],
    data: &TrainSet,
    per_state: usize,
    sampler: &SamplerConfig,
    rng: &mut ChaCha8Rng,
    plain: &Device,
) -> TrainSet {
    let d = data.d;
    // Its examples reference `data`'s observation rows (it holds none of its own).
    let mut extra = TrainSet::new(d, data.o, data.c);
    for (k, teacher) in teachers.iter().enumerate() {
        // Every example of task k, `per_state` times each.
        let rows: Vec<usize> = (0..data.len())
            .filter(|&i| data.task[i] == k)
            .flat_map(|i| std::iter::repeat_n(i, per_state))
            .collect();
        let chunk = if data.o == 0 { rows.len().max(1) } else { TARGET_CHUNK };
        for part in rows.chunks(chunk) {
            let x0: Vec<f32> = (0..part.len() * d).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
            let obs = (data.o > 0).then(|| {
                let flat: Vec<f32> =
                    part.iter().flat_map(|&i| data.obs_row(data.obs_of[i]).to_vec()).collect();
                Tensor::<2>::from_data(TensorData::new(flat, [part.len(), data.o]), plain)
            });
            let out = sample_flow(teacher, sampler, x0, d, teacher.encode(obs), plain, false);
            for (j, &i) in part.iter().enumerate() {
                let task_id = &data.task_id[i * data.c..(i + 1) * data.c];
                extra.push_ref(k, &out.last[j * d..(j + 1) * d], data.obs_of[i], task_id);
            }
        }
    }
    extra
}

/// Everything a method's training run reads besides the data and the net.
pub struct Run<'a, N> {
    /// The task set's experts in task order (students), on the plain device.
    pub teachers: &'a [N],
    pub optim: &'a OptimConfig,
    pub sampler: &'a SamplerConfig,
    pub weights: &'a DimWeights,
    pub log_every: usize,
    pub plain: &'a Device,
    /// The device the net was built on (autodiff).
    pub autodiff: &'a Device,
    /// Fixed validation batches: their mean CFM loss is logged with the training loss.
    pub validation: &'a [Batch],
    /// Training checkpoints to save and resume from (none: the training runs in one go).
    pub checkpoints: Option<&'a Checkpoints<'a>>,
}

/// Fixed validation batches: `n` batches of `batch_size` drawn from `data` with `rng`.
pub fn validation_batches(
    data: &TrainSet,
    n: usize,
    batch_size: usize,
    rng: &mut ChaCha8Rng,
    plain: &Device,
) -> Vec<Batch> {
    if data.is_empty() {
        return Vec::new();
    }
    let mut b = Batcher::new(data, batch_size.min(data.len()));
    (0..n).map(|_| b.next(rng, plain)).collect()
}

fn mean_cfm<N: VelocityNet>(m: &N, batches: &[Batch], w: &DimWeights) -> Option<f64> {
    if batches.is_empty() {
        return None;
    }
    let total: f64 = batches.iter().map(|b| cfm_objective(m, b, w).into_scalar::<f32>() as f64).sum();
    Some(total / batches.len() as f64)
}

/// Trains `net` (built on `run.autodiff` from the cell's init stream) by `method` on
/// `data`. `init` continues the init stream (amalgamation's block), `train` draws the
/// batches, `generate` the target samples. Training notes and the loss curve go to `log`.
#[allow(clippy::too_many_arguments)] // the three seeded streams are distinct by design
pub fn train_method<N: VelocityNet>(
    method: &Method,
    net: N,
    mut data: TrainSet,
    run: &Run<'_, N>,
    init: &mut ChaCha8Rng,
    train: &mut ChaCha8Rng,
    generate: &mut ChaCha8Rng,
    log: &mut Vec<String>,
) -> Result<Trained<N>, TrainError> {
    let (w, plain) = (run.weights, run.plain);
    let line = |step: usize, loss: f64| format!("step {step:>6} loss {loss:.5}");
    let val = |m: &N| mean_cfm(m, run.validation, w);
    match method {
        Method::Amalgamation { weight, hidden, site } => {
            let dims: Vec<usize> = run
                .teachers
                .iter()
                .map(|t| match site {
                    FeatureSite::Hidden => t.feature_dim(),
                    FeatureSite::Condition => condition_width(t, &data, plain) - data.c,
                })
                .collect();
            let student_dim = match site {
                FeatureSite::Hidden => net.feature_dim(),
                FeatureSite::Condition => condition_width(&net.valid(), &data, plain),
            };
            let block = CommonFeatureBlock::new(init, student_dim, &dims, *hidden, run.autodiff);
            let t = train_validated(
                AmalgamStudent { net, block },
                run.optim,
                &data,
                train,
                plain,
                run.log_every,
                |m: &AmalgamStudent<N>, b: &Batch| amalgam_loss(m, run.teachers, b, *site, w).total(*weight),
                |s, l| log.push(line(s, l)),
                |m: &AmalgamStudent<N>| val(&m.net),
                run.checkpoints,
            )?;
            return Ok(Trained { model: t.model.net, curve: t.curve, val_curve: t.val_curve });
        }
        Method::Target { per_state } => {
            let extra = target_examples(run.teachers, &data, *per_state, run.sampler, generate, plain);
            log.push(format!(
                "target distillation: {} expert samples added to {} examples",
                extra.len(),
                data.len()
            ));
            // The extra examples sit at the data's own observation rows.
            let (d, c) = (extra.d, extra.c);
            for i in 0..extra.len() {
                data.push_ref(
                    extra.task[i],
                    &extra.action[i * d..(i + 1) * d],
                    extra.obs_of[i],
                    &extra.task_id[i * c..(i + 1) * c],
                );
            }
        }
        Method::Cfm | Method::Velocity { .. } => {}
    }
    // Eq. 4 on the data (target's included), or Eq. 6.
    let objective = |m: &N, b: &Batch| match method {
        Method::Velocity { lambda } => velocity_objective(m, run.teachers, b, lambda, plain, w),
        _ => cfm_objective(m, b, w),
    };
    train_validated(
        net,
        run.optim,
        &data,
        train,
        plain,
        run.log_every,
        objective,
        |s, l| log.push(line(s, l)),
        val,
        run.checkpoints,
    )
}

/// The width of `net`'s condition vector on `data` (its encoding of one observation, then
/// the task id), from a plain-device copy; `device` is the copy's.
fn condition_width<N: VelocityNet>(net: &N, data: &TrainSet, device: &Device) -> usize {
    let obs = (data.o > 0 && !data.is_empty()).then(|| {
        Tensor::<2>::from_data(TensorData::new(data.obs_row(data.obs_of[0]).to_vec(), [1, data.o]), device)
    });
    let enc = net.encode(obs).map_or(0, |e| e.dims()[1]);
    enc + data.c
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::pfp::PfpNet;
    use crate::learn::pfp::tests::tiny;
    use crate::learn::sampler::{Solver, TimeGrid};
    use rand::SeedableRng;

    fn values(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// Two tasks' examples with PFP-shaped observations; rows of task 1 have other clouds.
    fn data(c: usize) -> TrainSet {
        let cfg = tiny();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut set = TrainSet::new(cfg.flow_width(), cfg.obs_width(), c);
        for i in 0..10 {
            let k = i % 2;
            let obs: Vec<f32> =
                (0..cfg.obs_width()).map(|_| rng.random_range(-1.0..1.0) + k as f32).collect();
            let act: Vec<f32> = (0..cfg.flow_width()).map(|_| rng.random_range(-1.0..1.0)).collect();
            let id: Vec<f32> = (0..c).map(|j| (j == k) as u8 as f32).collect();
            set.push(k, &act, &obs, &id);
        }
        set
    }

    fn net(seed: u64, extra: usize) -> PfpNet {
        crate::learn::pfp::PfpConfig { extra_cond: extra, ..tiny() }
            .init(&mut ChaCha8Rng::seed_from_u64(seed), &Device::flex())
    }

    fn batch(set: &TrainSet) -> Batch {
        Batcher::new(set, set.len()).next(&mut ChaCha8Rng::seed_from_u64(3), &Device::flex())
    }

    /// Eq. 6 by its ends on the PFP net: with lambda = 1 a student equal to both experts pays
    /// nothing; with lambda = 0 it is Eq. 4; each row's teacher is its own task's expert.
    #[test]
    fn velocity_distillation_routes_each_row_to_its_expert() {
        let dev = Device::flex();
        let set = data(0);
        let b = batch(&set);
        let w = DimWeights::Uniform;
        let student = net(1, 0);
        let same = [student.clone(), student.clone()];
        let at = |teachers: &[PfpNet], l: f64| {
            velocity_objective(&student, teachers, &b, &LambdaSchedule::Constant { value: l }, &dev, &w)
                .into_scalar::<f32>()
        };
        assert!(at(&same, 1.0).abs() < 1e-9);
        let cfm = cfm_objective(&student, &b, &w).into_scalar::<f32>();
        assert!((at(&same, 0.0) - cfm).abs() < 1e-5 * cfm);
        // Two different experts: the distillation term is the error to each row's own.
        let experts = [net(2, 0), net(3, 0)];
        let v = values(student.velocity(b.zt.clone(), b.t.clone(), b.condition(&student)));
        let mut want = 0.0f64;
        for &(k, start, len) in &b.segments {
            let obs = Batch::rows(b.obs.as_ref().unwrap(), start, len);
            let e = &experts[k];
            let vt = values(e.velocity(
                Batch::rows(&b.zt, start, len),
                Batch::rows(&b.t, start, len),
                e.encode(Some(obs)),
            ));
            let d = set.d;
            for (r, row) in vt.chunks(d).enumerate() {
                let s = &v[(start + r) * d..(start + r + 1) * d];
                want += row.iter().zip(s).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>() / d as f64;
            }
        }
        want /= b.segments.iter().map(|s| s.2).sum::<usize>() as f64;
        let got = at(&experts, 1.0) as f64;
        assert!((got - want).abs() < 1e-4 * want, "{got} vs {want}");
        let swapped = [experts[1].clone(), experts[0].clone()];
        assert!((at(&swapped, 1.0) as f64 - want).abs() > 1e-3 * want, "routing ignored the task");
    }

    /// Eq. 7 on the PFP net: each example gets `per_state` samples of its own task's expert at
    /// its own observation (and task id), sharing the observation row.
    #[test]
    fn target_samples_come_from_each_examples_expert() {
        let dev = Device::flex();
        let set = data(2);
        let experts = [net(2, 0), net(3, 0)];
        let sampler = SamplerConfig { solver: Solver::Euler, grid: TimeGrid::Exp, steps: 2 };
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let extra = target_examples(&experts, &set, 2, &sampler, &mut rng, &dev);
        assert_eq!(extra.len(), 2 * set.len());
        assert!(extra.obs.is_empty(), "no observation is copied");
        // Redo the first sample of task 1 by hand: the same noise order (task 0's first).
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let d = set.d;
        let n0 = 2 * set.task.iter().filter(|&&k| k == 0).count();
        let skip: Vec<f32> = (0..n0 * d).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
        assert_eq!(skip.len(), n0 * d);
        let x0: Vec<f32> = (0..d).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
        let i = set.task.iter().position(|&k| k == 1).unwrap();
        let obs =
            Tensor::<2>::from_data(TensorData::new(set.obs_row(set.obs_of[i]).to_vec(), [1, set.o]), &dev);
        let want = sample_flow(&experts[1], &sampler, x0, d, experts[1].encode(Some(obs)), &dev, false).last;
        let j = extra.task.iter().position(|&k| k == 1).unwrap();
        assert_eq!(extra.obs_of[j], set.obs_of[i]);
        assert_eq!(&extra.task_id[j * 2..j * 2 + 2], &[0.0, 1.0]);
        let got = &extra.action[j * d..(j + 1) * d];
        let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "{worst}");
    }

    /// Every method resumed from each of its checkpoints (with and without EMA, two tasks'
    /// shares, the warm-up and the cosine both crossed) ends with the bits of the
    /// uninterrupted training, and saving checkpoints changes nothing: the checkpoint holds
    /// all of a method's training state, the encoder's BatchNorm statistics included.
    #[test]
    fn every_method_resumes_from_any_checkpoint_to_the_same_bits() {
        use std::cell::RefCell;
        let compute = crate::learn::Compute::default();
        let (plain, ad) = (compute.plain().clone(), compute.autodiff());
        let teachers = [net(2, 0), net(3, 0)];
        let optim = |ema_decay| OptimConfig {
            steps: 12,
            batch_size: 4,
            lr: 1e-3,
            weight_decay: 1e-6,
            beta1: 0.95,
            beta2: 0.999,
            eps: 1e-8,
            warmup_steps: 3,
            cosine: true,
            ema_decay,
            ema_power: 0.75,
            divergence_threshold: 1e9,
            task_steps: vec![2, 1],
        };
        let sampler = SamplerConfig { solver: Solver::Euler, grid: TimeGrid::Exp, steps: 2 };
        let validation = validation_batches(&data(2), 1, 4, &mut ChaCha8Rng::seed_from_u64(5), &plain);
        let methods = [
            Method::Cfm,
            Method::Target { per_state: 1 },
            Method::Velocity { lambda: LambdaSchedule::Linear { start: 0.2, end: 0.8 } },
            Method::Amalgamation { weight: 0.5, hidden: 8, site: FeatureSite::Condition },
        ];
        for (method, optim) in methods.iter().flat_map(|m| [0.0, 0.99].map(|e| (m, optim(e)))) {
            let saved = RefCell::new(Vec::new());
            let save = |step: usize, state: &[u8]| {
                saved.borrow_mut().push((step, state.to_vec()));
                Ok(())
            };
            let train = |resume: Option<Vec<u8>>, every: usize| {
                let c = Checkpoints { every, resume, save: &save };
                let run = Run {
                    teachers: &teachers,
                    optim: &optim,
                    sampler: &sampler,
                    weights: &DimWeights::Uniform,
                    log_every: 2,
                    plain: &plain,
                    autodiff: &ad,
                    validation: &validation,
                    checkpoints: Some(&c),
                };
                let net = crate::learn::pfp::PfpConfig { extra_cond: 2, ..tiny() }
                    .init(&mut ChaCha8Rng::seed_from_u64(11), &ad);
                let mut rngs = [12, 13, 14].map(ChaCha8Rng::seed_from_u64);
                let [init, tr, generate] = &mut rngs;
                let t =
                    train_method(method, net, data(2), &run, init, tr, generate, &mut Vec::new()).unwrap();
                (crate::learn::pfp::checkpoint_bytes(&t.model).unwrap(), t.curve, t.val_curve)
            };
            let (whole, ema) = (train(None, 0), optim.ema_decay);
            assert!(
                train(None, 3).0 == whole.0,
                "{method:?} (EMA {ema}): saving checkpoints changed the training"
            );
            let states = saved.take();
            assert_eq!(states.iter().map(|s| s.0).collect::<Vec<_>>(), [3, 6, 9], "{method:?}");
            for (step, state) in states {
                let resumed = train(Some(state), 3);
                assert!(resumed.0 == whole.0, "{method:?} (EMA {ema}) resumed at step {step}: other weights");
                assert_eq!((&resumed.1, &resumed.2), (&whole.1, &whole.2), "{method:?} at step {step}");
            }
        }
    }

    /// Amalgamation on the condition vector of PFP nets, with the task id given: the output
    /// term is the distillation error to each row's expert; the other terms are finite.
    #[test]
    fn amalgamation_on_the_condition_of_pfp_nets() {
        let dev = Device::flex();
        let set = data(2);
        let b = batch(&set);
        let experts = [net(2, 0), net(3, 0)];
        let student_net = net(4, 2);
        let cw = condition_width(&student_net, &set, &dev);
        assert_eq!(cw, tiny().encoded_width() + 2);
        let ew = condition_width(&experts[0], &set, &dev) - set.c;
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let student = AmalgamStudent {
            net: student_net.clone(),
            block: CommonFeatureBlock::new(&mut rng, cw, &[ew, ew], 8, &dev),
        };
        let l = amalgam_loss(&student, &experts, &b, FeatureSite::Condition, &DimWeights::Uniform);
        let velo = velocity_objective(
            &student_net,
            &experts,
            &b,
            &LambdaSchedule::Constant { value: 1.0 },
            &dev,
            &DimWeights::Uniform,
        );
        let (o, v) = (l.output.into_scalar::<f32>(), velo.into_scalar::<f32>());
        assert!((o - v).abs() < 1e-5 * v, "{o} vs {v}");
        for x in [l.mmd.into_scalar::<f32>(), l.recon.into_scalar::<f32>()] {
            assert!(x.is_finite() && x >= 0.0);
        }
    }
}
