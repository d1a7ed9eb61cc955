//! The training loop every method shares: seeded batches, AdamW, warm-up + cosine learning
//! rate, optional EMA of the weights, and a guard against NaN and divergence.
//!
//! What is learned is the caller's: it passes a loss closure over a [`Batch`]. The loop never
//! knows which method runs.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::{
    AdamWState, AdaptiveMomentumState, GradientsParams, LearningRate, ModuleOptimizer, Optimizer,
    OptimizerRecord,
};
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device, Tensor, TensorData};
use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::fused;

/// Optimisation settings (paper: AdamW, lr 3e-5, weight decay 1e-6; PFP: betas (0.95,
/// 0.999), cosine schedule with warm-up, EMA of the weights).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimConfig {
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    /// AdamW's epsilon; burn defaults to 1e-5, PyTorch to 1e-8 (we follow PyTorch).
    pub eps: f64,
    pub warmup_steps: usize,
    /// Cosine decay to zero after the warm-up; constant when false.
    pub cosine: bool,
    /// EMA decay of the weights (0: no EMA; the trained weights are used as they are).
    pub ema_decay: f64,
    /// Warm-up of the EMA decay (diffusion_policy's `EMAModel`, `inv_gamma` 1): at step `s`
    /// the decay is `min(ema_decay, 1 - (1 + s)^-ema_power)`; 0 keeps `ema_decay` throughout.
    #[serde(default)]
    pub ema_power: f64,
    /// Loss above this (or not finite) stops the cell as diverged.
    pub divergence_threshold: f64,
    /// Each task's share of the examples drawn, as the steps its expert trains (one entry
    /// per task of the training set, by task index); empty: every example alike, in
    /// epochs over the whole set.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub task_steps: Vec<usize>,
}

impl OptimConfig {
    /// The EMA decay after step `step` (0-based).
    pub fn ema_decay_at(&self, step: usize) -> f64 {
        if self.ema_power <= 0.0 {
            return self.ema_decay;
        }
        (1.0 - (1.0 + step as f64).powf(-self.ema_power)).clamp(0.0, self.ema_decay)
    }

    /// Learning rate at `step` (0-based).
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        if !self.cosine {
            return self.lr;
        }
        let span = self.steps.saturating_sub(self.warmup_steps).max(1) as f64;
        let p = ((step - self.warmup_steps) as f64 / span).min(1.0);
        self.lr * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

/// A training set of `n` examples: the task of each (its position in the cell's task set,
/// which routes it to its expert), its flow target `z1` (an action, width `d`), its
/// observation (width `o`, none when 0) and the task id a student may be given (width `c`,
/// one-hot, none when 0).
///
/// Observations are stored once and referenced by index (`obs_of`): target distillation
/// adds examples at states already held, and a Panda observation is two point clouds.
#[derive(Debug, Clone, Default)]
pub struct TrainSet {
    pub d: usize,
    pub o: usize,
    pub c: usize,
    pub task: Vec<usize>,
    pub action: Vec<f32>,
    /// Observation rows (`o` wide each), referenced by `obs_of`.
    pub obs: Vec<f32>,
    /// The observation row of each example.
    pub obs_of: Vec<usize>,
    pub task_id: Vec<f32>,
}

impl TrainSet {
    pub fn new(d: usize, o: usize, c: usize) -> Self {
        Self { d, o, c, ..Default::default() }
    }
    pub fn len(&self) -> usize {
        self.task.len()
    }
    pub fn is_empty(&self) -> bool {
        self.task.is_empty()
    }
    /// Observation rows held.
    pub fn obs_rows(&self) -> usize {
        self.obs.len().checked_div(self.o).unwrap_or(0)
    }
    /// Observation row `r`.
    pub fn obs_row(&self, r: usize) -> &[f32] {
        &self.obs[r * self.o..(r + 1) * self.o]
    }
    /// Adds an observation row; returns its index for [`push_ref`](Self::push_ref).
    pub fn add_obs(&mut self, obs: &[f32]) -> usize {
        debug_assert_eq!(obs.len(), self.o);
        let r = self.obs_rows();
        self.obs.extend_from_slice(obs);
        r
    }
    /// An example with its own observation.
    pub fn push(&mut self, task: usize, action: &[f32], obs: &[f32], task_id: &[f32]) {
        let r = if self.o == 0 { 0 } else { self.add_obs(obs) };
        self.push_ref(task, action, r, task_id);
    }
    /// An example at observation row `obs_row`.
    pub fn push_ref(&mut self, task: usize, action: &[f32], obs_row: usize, task_id: &[f32]) {
        debug_assert_eq!(action.len(), self.d);
        debug_assert_eq!(task_id.len(), self.c);
        self.task.push(task);
        self.action.extend_from_slice(action);
        self.obs_of.push(obs_row);
        self.task_id.extend_from_slice(task_id);
    }
    pub fn extend(&mut self, other: &TrainSet) {
        let offset = if self.o == 0 { 0 } else { self.obs_rows() };
        self.task.extend_from_slice(&other.task);
        self.action.extend_from_slice(&other.action);
        self.obs.extend_from_slice(&other.obs);
        self.obs_of.extend(other.obs_of.iter().map(|r| r + offset));
        self.task_id.extend_from_slice(&other.task_id);
    }
}

/// One minibatch, on the plain (non-autodiff) device, rows grouped by task.
///
/// Shapes: `z0`, `z1`, `zt` `[B, D]`; `t` `[B, 1]`; `obs` `[B, O]` or none; `task_id`
/// `[B, K]` or none. `segments` lists `(task, first row, rows)` for each task present.
#[derive(Debug, Clone)]
pub struct Batch {
    pub z0: Tensor<2>,
    pub z1: Tensor<2>,
    pub zt: Tensor<2>,
    pub t: Tensor<2>,
    pub t_values: Vec<f32>,
    pub obs: Option<Tensor<2>>,
    pub task_id: Option<Tensor<2>>,
    pub segments: Vec<(usize, usize, usize)>,
}

impl Batch {
    /// Rows `[start, start + len)` of `x`.
    pub fn rows(x: &Tensor<2>, start: usize, len: usize) -> Tensor<2> {
        x.clone().narrow(0, start, len)
    }
    /// A student's condition for this batch: its encoding of the observation, then the
    /// task id if it is given one.
    pub fn condition<N: super::net::VelocityNet>(&self, net: &N) -> Option<Tensor<2>> {
        super::condition(net.encode(self.obs.clone()), self.task_id.clone())
    }
}

/// Draws batches: an epoch is a seeded permutation of the examples; `t ~ U(0, 1)`,
/// `z0 ~ N(0, I)`, `z_t` by Eq. 2.
///
/// With per-task shares ([`Batcher::weighted`]) each task has its own epochs over its own
/// examples, and the first `n` examples drawn hold `floor(n P_k / T) - floor(n P_(k-1) / T)`
/// of task `k`'s (`P_k` the shares summed up to task `k`, `T` all of them): each task gets
/// its share of every batch to within one example, exactly over the training.
pub struct Batcher<'a> {
    data: &'a TrainSet,
    /// The permutation of the examples (with shares: grouped by task, each task's slice
    /// permuted on its own).
    order: Vec<usize>,
    pos: usize,
    batch_size: usize,
    /// Per task, with shares: its slice of `order`, its position there and its share.
    shares: Vec<Share>,
    /// Examples drawn so far.
    drawn: u64,
}

#[derive(Debug, Clone)]
struct Share {
    start: usize,
    len: usize,
    pos: usize,
    weight: u64,
}

impl<'a> Batcher<'a> {
    pub fn new(data: &'a TrainSet, batch_size: usize) -> Self {
        Self {
            data,
            order: (0..data.len()).collect(),
            pos: data.len(),
            batch_size,
            shares: Vec::new(),
            drawn: 0,
        }
    }

    /// Draws task `k`'s examples in proportion to `weights[k]` (the steps of its expert);
    /// with fewer than two weights, as [`Batcher::new`]. Refused when a weight is zero, when
    /// a task with a weight has no example, or when the set holds tasks without one.
    pub fn weighted(data: &'a TrainSet, batch_size: usize, weights: &[usize]) -> Result<Self, String> {
        let mut b = Self::new(data, batch_size);
        if weights.len() < 2 {
            return Ok(b);
        }
        if let Some(&t) = data.task.iter().find(|&&t| t >= weights.len()) {
            return Err(format!("an example of task {t}, but shares for {} tasks", weights.len()));
        }
        b.order.clear();
        for (k, &w) in weights.iter().enumerate() {
            let start = b.order.len();
            b.order.extend((0..data.len()).filter(|&i| data.task[i] == k));
            let len = b.order.len() - start;
            if w == 0 || len == 0 {
                return Err(format!("task {k} has {len} training examples and a share of {w} steps"));
            }
            b.shares.push(Share { start, len, pos: len, weight: w as u64 });
        }
        Ok(b)
    }

    /// Where the batcher is in its epochs: the permutation, the next position and, with
    /// shares, each task's position.
    fn state(&self) -> (Vec<usize>, usize, Vec<usize>) {
        (self.order.clone(), self.pos, self.shares.iter().map(|s| s.pos).collect())
    }
    /// Back to a [`Batcher::state`] taken after `step` batches.
    fn restore(
        &mut self,
        order: Vec<usize>,
        pos: usize,
        task_pos: Vec<usize>,
        step: usize,
    ) -> Result<(), String> {
        if order.len() != self.order.len() || pos > order.len() {
            return Err(format!(
                "the checkpoint's epoch has {} examples, this training set {}",
                order.len(),
                self.order.len()
            ));
        }
        if task_pos.len() != self.shares.len() || self.shares.iter().zip(&task_pos).any(|(s, &p)| p > s.len) {
            return Err(format!(
                "the checkpoint draws from {} tasks' shares, this training from {}",
                task_pos.len(),
                self.shares.len()
            ));
        }
        self.order = order;
        self.pos = pos;
        for (s, p) in self.shares.iter_mut().zip(task_pos) {
            s.pos = p;
        }
        self.drawn = (step * self.batch_size) as u64;
        Ok(())
    }

    /// The indices of the next batch's examples.
    fn indices(&mut self, rng: &mut ChaCha8Rng) -> Vec<usize> {
        let b = self.batch_size;
        let mut idx = Vec::with_capacity(b);
        if self.shares.is_empty() {
            while idx.len() < b {
                if self.pos >= self.order.len() {
                    self.order.shuffle(rng);
                    self.pos = 0;
                }
                idx.push(self.order[self.pos]);
                self.pos += 1;
            }
            return idx;
        }
        let total: u128 = self.shares.iter().map(|s| s.weight as u128).sum();
        let (n0, n1) = (self.drawn as u128, (self.drawn + b as u64) as u128);
        let upto = |n: u128, p: u128| n * p / total;
        let mut below = 0u128;
        for s in &mut self.shares {
            let above = below + s.weight as u128;
            let quota = (upto(n1, above) - upto(n1, below)) - (upto(n0, above) - upto(n0, below));
            below = above;
            for _ in 0..quota {
                if s.pos >= s.len {
                    self.order[s.start..s.start + s.len].shuffle(rng);
                    s.pos = 0;
                }
                idx.push(self.order[s.start + s.pos]);
                s.pos += 1;
            }
        }
        self.drawn += b as u64;
        idx
    }

    pub fn next(&mut self, rng: &mut ChaCha8Rng, device: &Device) -> Batch {
        let (d, o, c, b) = (self.data.d, self.data.o, self.data.c, self.batch_size);
        let mut idx = self.indices(rng);
        // Group rows by task so each teacher sees one contiguous slice.
        idx.sort_by_key(|&i| self.data.task[i]);
        let mut segments: Vec<(usize, usize, usize)> = Vec::new();
        for (row, &i) in idx.iter().enumerate() {
            let k = self.data.task[i];
            match segments.last_mut() {
                Some((task, _, len)) if *task == k => *len += 1,
                _ => segments.push((k, row, 1)),
            }
        }
        let mut z1 = Vec::with_capacity(b * d);
        let mut obs = Vec::with_capacity(b * o);
        let mut task_id = Vec::with_capacity(b * c);
        for &i in &idx {
            z1.extend_from_slice(&self.data.action[i * d..(i + 1) * d]);
            if o > 0 {
                obs.extend_from_slice(self.data.obs_row(self.data.obs_of[i]));
            }
            task_id.extend_from_slice(&self.data.task_id[i * c..(i + 1) * c]);
        }
        let z0: Vec<f32> = (0..b * d).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
        let t_values: Vec<f32> = (0..b).map(|_| rng.random::<f32>()).collect();
        let zt: Vec<f32> = (0..b * d)
            .map(|j| {
                let t = t_values[j / d];
                (1.0 - t) * z0[j] + t * z1[j]
            })
            .collect();
        let mk = |v: Vec<f32>, w: usize| Tensor::<2>::from_data(TensorData::new(v, [b, w]), device);
        Batch {
            z0: mk(z0, d),
            z1: mk(z1, d),
            zt: mk(zt, d),
            t: mk(t_values.clone(), 1),
            t_values,
            obs: (o > 0).then(|| mk(obs, o)),
            task_id: (c > 0).then(|| mk(task_id, c)),
            segments,
        }
    }
}

/// Why training stopped early.
#[derive(Debug, Clone, thiserror::Error)]
pub enum TrainError {
    #[error("loss became {loss} at step {step} (not finite)")]
    NotFinite { step: usize, loss: f64 },
    #[error("loss {loss:.3e} at step {step} exceeds the divergence threshold {threshold:.1e}")]
    Diverged { step: usize, loss: f64, threshold: f64 },
    /// The training set cannot be drawn as the shares ask.
    #[error("training data: {0}")]
    Data(String),
    /// A training checkpoint could not be written, or the one to resume from not read.
    #[error("training checkpoint: {0}")]
    Checkpoint(String),
}

/// Training checkpoints: every `every` steps (0: never) the loop hands `save` the whole state
/// of the training (weights, EMA weights, AdamW's moments, the step, the batch stream's RNG
/// and epoch position, the loss curves so far), and it continues from `resume`, a state an
/// earlier `save` of the same training gave, so that a training killed after a checkpoint
/// and resumed ends with the bits an uninterrupted one gives (same backend and threads).
/// The caller decides where the bytes go: the loop never touches the disk.
pub struct Checkpoints<'a> {
    pub every: usize,
    pub resume: Option<Vec<u8>>,
    /// Takes `(steps done, state)`.
    pub save: &'a dyn Fn(usize, &[u8]) -> Result<(), String>,
}

/// The magic bytes of a training state (the learner's part of a checkpoint).
const STATE_MAGIC: &[u8; 8] = b"FDSTATE1";

/// A training state's header; the model, EMA and optimiser records follow it.
#[derive(Serialize, Deserialize)]
struct StateHeader {
    step: usize,
    rng_seed: Vec<u8>,
    rng_stream: u64,
    /// `ChaCha8Rng::get_word_pos` (a u128), in decimal.
    rng_word_pos: String,
    order: Vec<usize>,
    pos: usize,
    /// Each task's position in its own epoch, when the batches draw by shares.
    #[serde(default)]
    task_pos: Vec<usize>,
    curve: Vec<(usize, f64)>,
    val_curve: Vec<(usize, f64)>,
    /// Byte lengths of the model's, the EMA's (0 without EMA) and the optimiser's records.
    parts: [usize; 3],
}

fn encode_state(header: &StateHeader, parts: [&[u8]; 3]) -> Vec<u8> {
    let json = serde_json::to_vec(header).expect("state headers serialise");
    let mut out = Vec::with_capacity(16 + json.len() + parts.iter().map(|p| p.len()).sum::<usize>());
    out.extend_from_slice(STATE_MAGIC);
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    for p in parts {
        out.extend_from_slice(p);
    }
    out
}

fn decode_state(bytes: &[u8]) -> Result<(StateHeader, [Vec<u8>; 3]), String> {
    if bytes.len() < 16 || &bytes[..8] != STATE_MAGIC {
        return Err("not a training state".into());
    }
    let n = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes")) as usize;
    let json = bytes.get(16..16usize.saturating_add(n)).ok_or("truncated header")?;
    let h: StateHeader = serde_json::from_slice(json).map_err(|e| e.to_string())?;
    let mut at = 16 + n;
    let mut parts: [Vec<u8>; 3] = Default::default();
    for (i, len) in h.parts.iter().enumerate() {
        parts[i] = bytes.get(at..at.saturating_add(*len)).ok_or("truncated state")?.to_vec();
        at += len;
    }
    if at != bytes.len() {
        return Err("trailing bytes after the state".into());
    }
    Ok((h, parts))
}

fn record_bytes<M: Module + Clone>(m: &M) -> Result<Vec<u8>, String> {
    Ok(m.clone().into_record().into_bytes().map_err(|e| format!("{e:?}"))?.to_vec())
}

fn load_module<M: Module>(m: M, bytes: Vec<u8>) -> Result<M, String> {
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes)).map_err(|e| format!("{e:?}"))?;
    m.try_load_record(record).map_err(|e| format!("{e:?}"))
}

/// What training returns: the model to evaluate (the EMA weights when EMA is on), the
/// loss curve (`(step, loss)` every `log_every` steps and at the last step) and the
/// validation curve at the same steps (empty without validation).
pub struct Trained<M> {
    pub model: M,
    pub curve: Vec<(usize, f64)>,
    pub val_curve: Vec<(usize, f64)>,
}

/// Trains `model` on `data` with `loss` for `cfg.steps` steps.
///
/// `model` lives on the autodiff device; batches are built on `plain` (the same backend
/// without autodiff), so teachers run without a graph. Returns the model moved to the plain
/// device (`valid()`).
#[allow(clippy::too_many_arguments)] // each is a different concern; a struct would only rename them
pub fn train<M, L>(
    model: M,
    cfg: &OptimConfig,
    data: &TrainSet,
    rng: &mut ChaCha8Rng,
    plain: &Device,
    log_every: usize,
    loss: L,
    on_log: impl FnMut(usize, f64),
) -> Result<Trained<M>, TrainError>
where
    M: Module + Clone,
    L: FnMut(&M, &Batch) -> Tensor<1>,
{
    train_validated(model, cfg, data, rng, plain, log_every, loss, on_log, |_: &M| None, None)
}

/// [`train`], and at every logged step `validate` is given the model as it would be
/// evaluated then (the EMA weights when EMA is on, on the plain device); what it returns
/// goes into the validation curve. With `checkpoints`, the state is saved every so many
/// steps and training continues from the one it names ([`Checkpoints`]); `on_log` is then
/// first called for the steps logged before it.
#[allow(clippy::too_many_arguments)] // as `train`, and the validation and checkpoints
pub fn train_validated<M, L, V>(
    model: M,
    cfg: &OptimConfig,
    data: &TrainSet,
    rng: &mut ChaCha8Rng,
    plain: &Device,
    log_every: usize,
    mut loss: L,
    mut on_log: impl FnMut(usize, f64),
    mut validate: V,
    checkpoints: Option<&Checkpoints<'_>>,
) -> Result<Trained<M>, TrainError>
where
    M: Module + Clone,
    L: FnMut(&M, &Batch) -> Tensor<1>,
    V: FnMut(&M) -> Option<f64>,
{
    let mut val_curve = Vec::new();
    let mut optim = ModuleOptimizer::from(FusedAdamW {
        beta_1: cfg.beta1 as f32,
        beta_2: cfg.beta2 as f32,
        epsilon: cfg.eps as f32,
        weight_decay: cfg.weight_decay as f32,
    });
    let mut batcher = Batcher::weighted(data, cfg.batch_size, &cfg.task_steps).map_err(TrainError::Data)?;
    let mut model = model;
    let mut ema = (cfg.ema_decay > 0.0).then(|| model.valid());
    let mut curve = Vec::new();
    let mut start = 0;
    let ck = |e: String| TrainError::Checkpoint(e);
    if let Some(state) = checkpoints.and_then(|c| c.resume.as_deref()) {
        let (h, [m, e, o]) = decode_state(state).map_err(ck)?;
        if h.step > cfg.steps {
            return Err(ck(format!("its step {} is past this training's {}", h.step, cfg.steps)));
        }
        model = load_module(model, m).map_err(ck)?;
        ema = match ema {
            Some(x) => Some(load_module(x, e).map_err(ck)?),
            None => None,
        };
        let record =
            OptimizerRecord::from_bytes(Bytes::from_bytes_vec(o)).map_err(|e| ck(format!("{e:?}")))?;
        optim = optim.load_record(record);
        let seed: [u8; 32] =
            h.rng_seed.as_slice().try_into().map_err(|_| ck("an RNG seed of 32 bytes".into()))?;
        let word_pos: u128 = h.rng_word_pos.parse().map_err(|_| ck("an RNG position".into()))?;
        *rng = <ChaCha8Rng as rand::SeedableRng>::from_seed(seed);
        rng.set_stream(h.rng_stream);
        rng.set_word_pos(word_pos);
        batcher.restore(h.order, h.pos, h.task_pos, h.step).map_err(ck)?;
        for &(s, v) in &h.curve {
            on_log(s, v);
        }
        curve = h.curve;
        val_curve = h.val_curve;
        start = h.step;
    }
    for step in start..cfg.steps {
        let batch = batcher.next(rng, plain);
        let l = loss(&model, &batch);
        let want_value = step % log_every == 0 || step + 1 == cfg.steps || step % 25 == 0;
        if want_value {
            let v = l.clone().into_scalar::<f32>() as f64;
            if !v.is_finite() {
                return Err(TrainError::NotFinite { step, loss: v });
            }
            if v > cfg.divergence_threshold {
                return Err(TrainError::Diverged { step, loss: v, threshold: cfg.divergence_threshold });
            }
            if step % log_every == 0 || step + 1 == cfg.steps {
                curve.push((step, v));
                on_log(step, v);
            }
        }
        let logged = step % log_every == 0 || step + 1 == cfg.steps;
        let grads = GradientsParams::from_grads(l.backward(), &model);
        model = optim.step(cfg.lr_at(step), model, grads);
        if let Some(e) = ema.take() {
            ema = Some(ema_update(e, &model, cfg.ema_decay_at(step)));
        }
        if logged {
            let current = match &ema {
                Some(e) => e.clone(),
                None => model.valid(),
            };
            if let Some(v) = validate(&current) {
                val_curve.push((step, v));
            }
        }
        if let Some(c) = checkpoints
            && c.every > 0
            && (step + 1) % c.every == 0
            && step + 1 < cfg.steps
        {
            let (order, pos, task_pos) = batcher.state();
            // burn's `RunningState` (BatchNorm's running statistics) holds its last update
            // aside until the next forward folds it in, and a record reads only the folded
            // value: one update behind, so a training resumed from it drifted from the
            // uninterrupted one. `valid` folds it in now (on this model's own state), which
            // the next forward would do first anyway: the training goes on as without a save.
            let _ = model.valid();
            let (m, o) = (record_bytes(&model).map_err(ck)?, optim.to_record().into_bytes());
            let o = o.map_err(|e| ck(format!("{e:?}")))?.to_vec();
            let e = match &ema {
                Some(x) => record_bytes(x).map_err(ck)?,
                None => Vec::new(),
            };
            let header = StateHeader {
                step: step + 1,
                rng_seed: rng.get_seed().to_vec(),
                rng_stream: rng.get_stream(),
                rng_word_pos: rng.get_word_pos().to_string(),
                order,
                pos,
                task_pos,
                curve: curve.clone(),
                val_curve: val_curve.clone(),
                parts: [m.len(), e.len(), o.len()],
            };
            (c.save)(step + 1, &encode_state(&header, [&m, &e, &o])).map_err(ck)?;
        }
    }
    let model = match ema {
        Some(e) => e,
        None => model.valid(),
    };
    Ok(Trained { model, curve, val_curve })
}

struct Flatten(Vec<Tensor<1>>);

impl ModuleVisitor for Flatten {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val().without_autodiff();
        let n = t.shape().num_elements();
        self.0.push(t.reshape([n]));
    }
}

/// burn's `AdamW` (burn-optim 0.22.1, without AMSGrad or cautious decay) as one fused op per
/// parameter ([`fused::adamw`]): the same `f32` operations in the same order, so the same
/// bits (`fused_adamw_and_ema_give_burns_bits_on_flex`), and the same state type, so a
/// checkpoint's optimiser record is the one burn's would be. burn's composes about twelve
/// passes per parameter, each on one thread: 7% of a cpu-profile step, the other core idle.
#[derive(Debug, Clone)]
pub(crate) struct FusedAdamW {
    pub beta_1: f32,
    pub beta_2: f32,
    pub epsilon: f32,
    pub weight_decay: f32,
}

impl Optimizer for FusedAdamW {
    type State<const D: usize> = AdamWState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let (time, moments) = match state {
            Some(s) => (s.momentum.time + 1, Some((s.momentum.moment_1, s.momentum.moment_2))),
            None => (1, None),
        };
        let t = time as i32;
        // burn: `tensor.mul_scalar(1 - lr wd)` unless the decay is 0, then `- delta.mul_scalar(lr)`.
        let decay_rate = lr * self.weight_decay as f64;
        let step = fused::AdamStep {
            beta_1: self.beta_1,
            beta_2: self.beta_2,
            epsilon: self.epsilon,
            correction_1: 1f32 - self.beta_1.powi(t),
            correction_2: 1f32 - self.beta_2.powi(t),
            keep: if decay_rate == 0.0 { 1.0 } else { (1.0 - decay_rate) as f32 },
            lr: lr as f32,
        };
        let (p, m1, m2) = fused::adamw(tensor, grad, moments, step);
        (p, Some(AdamWState::new(AdaptiveMomentumState::new(time, m1, m2))))
    }

    fn to_device<const D: usize>(mut state: Self::State<D>, device: &Device) -> Self::State<D> {
        state.momentum = state.momentum.to_device(device);
        state
    }
}

struct EmaMix {
    src: std::vec::IntoIter<Tensor<1>>,
    decay: f64,
}

impl ModuleMapper for EmaMix {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let src = self.src.next().expect("EMA and model have the same parameters");
        let decay = self.decay;
        param.map(|t| {
            let shape = t.shape();
            let s: Tensor<D> = src.reshape(shape);
            fused::ema_mix(t, s, decay)
        })
    }
}

/// `ema <- decay * ema + (1 - decay) * model`, parameter by parameter (same visiting order).
pub fn ema_update<M: Module>(ema: M, model: &M, decay: f64) -> M {
    let mut flat = Flatten(Vec::new());
    model.visit(&mut flat);
    ema.map(&mut EmaMix { src: flat.0.into_iter(), decay })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn cfg() -> OptimConfig {
        OptimConfig {
            steps: 100,
            batch_size: 4,
            lr: 1.0,
            weight_decay: 0.0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            warmup_steps: 10,
            cosine: true,
            ema_decay: 0.0,
            ema_power: 0.0,
            divergence_threshold: 1e6,
            task_steps: Vec::new(),
        }
    }

    #[test]
    fn warmup_then_cosine() {
        let c = cfg();
        assert!((c.lr_at(0) - 0.1).abs() < 1e-12);
        assert!((c.lr_at(9) - 1.0).abs() < 1e-12);
        assert!((c.lr_at(10) - 1.0).abs() < 1e-12);
        assert!((c.lr_at(55) - 0.5).abs() < 1e-12);
        assert!(c.lr_at(99) < 0.01);
        let flat = OptimConfig { cosine: false, warmup_steps: 0, ..c };
        assert_eq!(flat.lr_at(99), 1.0);
    }

    #[test]
    fn ema_decay_warms_up_to_its_cap() {
        let c = OptimConfig { ema_decay: 0.999, ema_power: 0.75, ..cfg() };
        assert_eq!(c.ema_decay_at(0), 0.0, "the first step copies the model");
        assert!((c.ema_decay_at(99) - (1.0 - 100f64.powf(-0.75))).abs() < 1e-12);
        assert_eq!(c.ema_decay_at(1_000_000), 0.999);
        assert_eq!(OptimConfig { ema_power: 0.0, ..c }.ema_decay_at(5), 0.999);
    }

    #[test]
    fn batches_are_grouped_by_task_and_seeded() {
        let mut data = TrainSet::new(1, 1, 0);
        for i in 0..10 {
            data.push(i % 3, &[i as f32], &[i as f32 * 10.0], &[]);
        }
        let dev = Device::flex();
        let draw = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut b = Batcher::new(&data, 7);
            let x = b.next(&mut rng, &dev);
            let v = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap();
            (x.segments.clone(), v(x.z1), v(x.obs.unwrap()))
        };
        let (segs, z1, obs) = draw(5);
        assert_eq!(draw(5).1, z1);
        assert_eq!(segs.iter().map(|s| s.2).sum::<usize>(), 7);
        for &(task, start, len) in &segs {
            assert!(z1[start..start + len].iter().all(|&x| x as usize % 3 == task));
        }
        // Each row's observation travels with its action.
        assert!(z1.iter().zip(&obs).all(|(a, o)| *o == a * 10.0));
    }

    /// The batches training draws are Eq. 2: `z_t = (1 - t) z0 + t z1`, row by row, with
    /// `t` in `[0, 1)` and `z0` drawn fresh.
    #[test]
    fn batches_interpolate_by_eq2() {
        let mut data = TrainSet::new(2, 0, 0);
        for i in 0..8 {
            data.push(0, &[i as f32, -(i as f32)], &[], &[]);
        }
        let dev = Device::flex();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let b = Batcher::new(&data, 8).next(&mut rng, &dev);
        let v = |t: &Tensor<2>| t.clone().into_data().try_to_vec::<f32>().unwrap();
        let want = v(&crate::learn::loss::interpolate(b.z0.clone(), b.z1.clone(), b.t.clone()));
        for (a, w) in v(&b.zt).iter().zip(&want) {
            assert!((a - w).abs() < 1e-6, "{a} vs {w}");
        }
        assert!(b.t_values.iter().all(|t| (0.0..1.0).contains(t)));
        assert_ne!(v(&b.zt), v(&b.z1));
    }

    /// Three tasks of 5, 20 and 3 examples, as a student's training set: uneven, as the
    /// Panda's demos are (67 to 444 control steps a demo).
    fn uneven() -> TrainSet {
        let mut data = TrainSet::new(1, 0, 0);
        for (task, n) in [(0, 5), (1, 20), (2, 3)] {
            for i in 0..n {
                data.push(task, &[(task * 100 + i) as f32], &[], &[]);
            }
        }
        data
    }

    fn draws(b: &mut Batcher<'_>, rng: &mut ChaCha8Rng, steps: usize) -> Vec<usize> {
        (0..steps).flat_map(|_| b.indices(rng)).collect()
    }

    #[test]
    fn shares_give_each_task_its_quota_of_every_batch() {
        let data = uneven();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        // Equal budgets (the cpu profile's experts): a third of each batch each, whatever
        // the tasks' sizes.
        let mut b = Batcher::weighted(&data, 6, &[100, 100, 100]).unwrap();
        for _ in 0..40 {
            let idx = b.indices(&mut rng);
            let count = |k: usize| idx.iter().filter(|&&i| data.task[i] == k).count();
            assert_eq!([count(0), count(1), count(2)], [2, 2, 2]);
        }
        // Uneven budgets, a batch that does not divide: within one example of the share in
        // every batch, exact over the whole.
        let mut b = Batcher::weighted(&data, 5, &[1, 2, 4]).unwrap();
        let mut total = [0usize; 3];
        for step in 1..=70 {
            for i in b.indices(&mut rng) {
                total[data.task[i]] += 1;
            }
            for (k, w) in [1, 2, 4].into_iter().enumerate() {
                let want = (step * 5 * w) as f64 / 7.0;
                assert!((total[k] as f64 - want).abs() < 1.0 + 1e-9, "task {k} after {step}: {total:?}");
            }
        }
        assert_eq!(total, [50, 100, 200]);
    }

    #[test]
    fn each_task_draws_epochs_of_its_own_examples() {
        let data = uneven();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut b = Batcher::weighted(&data, 6, &[1, 1, 1]).unwrap();
        // 10 batches: 20 draws per task, so task 0 (5 examples) has run 4 epochs, task 2
        // (3 examples) 6 and two thirds: each example of an epoch once.
        let idx = draws(&mut b, &mut rng, 10);
        let of = |k: usize| idx.iter().copied().filter(|&i| data.task[i] == k).collect::<Vec<_>>();
        for (k, n) in [(0, 5), (1, 20), (2, 3)] {
            for epoch in of(k).chunks(n).filter(|c| c.len() == n) {
                let mut e = epoch.to_vec();
                e.sort();
                e.dedup();
                assert_eq!(e.len(), n, "task {k}: an epoch draws each example once");
            }
        }
    }

    #[test]
    fn one_share_draws_as_the_plain_batcher() {
        let data = uneven();
        let seeded = || ChaCha8Rng::seed_from_u64(4);
        let plain = draws(&mut Batcher::new(&data, 7), &mut seeded(), 12);
        for w in [&[][..], &[5][..]] {
            assert_eq!(
                draws(&mut Batcher::weighted(&data, 7, w).unwrap(), &mut seeded(), 12),
                plain,
                "{w:?}"
            );
        }
    }

    #[test]
    fn shares_resume_from_their_state() {
        let data = uneven();
        let w = [3, 1, 2];
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut whole = Batcher::weighted(&data, 4, &w).unwrap();
        let first = draws(&mut whole, &mut rng, 9);
        let (order, pos, task_pos) = whole.state();
        let mut later = rng.clone();
        let rest = draws(&mut whole, &mut rng, 9);
        let mut resumed = Batcher::weighted(&data, 4, &w).unwrap();
        resumed.restore(order, pos, task_pos, 9).unwrap();
        assert_eq!(draws(&mut resumed, &mut later, 9), rest);
        assert_eq!(first.len(), 36);
        // A state of another set of shares is refused, not misread.
        let mut other = Batcher::weighted(&data, 4, &[1, 1]);
        assert!(other.is_err(), "an example of task 2 with shares for 2 tasks");
        let (order, pos, _) = whole.state();
        assert!(Batcher::weighted(&data, 4, &w).unwrap().restore(order, pos, vec![0, 0], 9).is_err());
        other = Batcher::weighted(&data, 4, &[1, 0, 1]);
        assert!(other.is_err(), "a zero share");
    }
}
