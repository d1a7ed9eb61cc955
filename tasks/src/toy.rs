//! The paper's 1-D toy: tasks are Gaussian targets `N(mu, sigma)` reached from `N(0, 1)`.
//!
//! Shapes: an action is one scalar `x`; a state is empty (the paper's toy conditions on
//! nothing) or, as an option of the harness, the task id.

use rand::Rng;
use rand_distr::{Distribution, Normal as NormalDist};
use serde::{Deserialize, Serialize};
use statrs::distribution::{ContinuousCDF, Normal};

/// A sample counts as "in" a mode when it lies within this many of the mode's standard
/// deviations of its mean; a sample that lies strictly between the outermost modes and in
/// none of them counts as "between modes".
pub const MODE_RADIUS_SIGMAS: f64 = 4.0;

/// One toy task: a 1-D Gaussian target distribution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ToyTask {
    pub name: String,
    pub mu: f64,
    pub sigma: f64,
}

impl ToyTask {
    pub fn new(name: impl Into<String>, mu: f64, sigma: f64) -> Self {
        Self { name: name.into(), mu, sigma }
    }

    /// The paper's two tasks: A = N(-5, 0.2), B = N(5, 0.2).
    pub fn paper_pair() -> Vec<ToyTask> {
        vec![ToyTask::new("a", -5.0, 0.2), ToyTask::new("b", 5.0, 0.2)]
    }

    /// `n` samples of the target, drawn with `rng`.
    pub fn sample<R: Rng + ?Sized>(&self, n: usize, rng: &mut R) -> Vec<f32> {
        let d = NormalDist::new(self.mu, self.sigma).expect("sigma was validated positive");
        (0..n).map(|_| d.sample(rng) as f32).collect()
    }

    fn normal(&self) -> Normal {
        Normal::new(self.mu, self.sigma).expect("sigma was validated positive")
    }
}

/// One measured number: `task` is `None` for a number about the whole distribution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metric {
    pub name: String,
    pub task: Option<String>,
    pub value: f64,
}

impl Metric {
    fn pooled(name: &str, value: f64) -> Self {
        Self { name: name.into(), task: None, value }
    }
    fn of(name: &str, task: &str, value: f64) -> Self {
        Self { name: name.into(), task: Some(task.into()), value }
    }
}

/// Quantile function of the equal-weight mixture of `tasks`, by bisection on its CDF.
pub fn mixture_quantile(tasks: &[ToyTask], u: f64) -> f64 {
    if tasks.len() == 1 {
        return tasks[0].normal().inverse_cdf(u);
    }
    let normals: Vec<Normal> = tasks.iter().map(ToyTask::normal).collect();
    let cdf = |x: f64| normals.iter().map(|n| n.cdf(x)).sum::<f64>() / normals.len() as f64;
    let lo0 = tasks.iter().map(|t| t.mu - 12.0 * t.sigma).fold(f64::INFINITY, f64::min);
    let hi0 = tasks.iter().map(|t| t.mu + 12.0 * t.sigma).fold(f64::NEG_INFINITY, f64::max);
    let (mut lo, mut hi) = (lo0, hi0);
    for _ in 0..80 {
        let mid = 0.5 * (lo + hi);
        if cdf(mid) < u { lo = mid } else { hi = mid }
    }
    0.5 * (lo + hi)
}

/// Wasserstein-1 distance between the empirical distribution of `samples` and the
/// equal-weight mixture of `tasks`: in 1-D, `W1 = int_0^1 |Q_n(u) - Q(u)| du`, evaluated
/// with the midpoint rule on each of the `n` quantile intervals.
pub fn w1_to_mixture(samples: &[f32], tasks: &[ToyTask]) -> f64 {
    if samples.is_empty() || tasks.is_empty() {
        return f64::NAN;
    }
    let mut xs: Vec<f64> = samples.iter().map(|&x| x as f64).collect();
    xs.sort_by(f64::total_cmp);
    let n = xs.len() as f64;
    xs.iter()
        .enumerate()
        .map(|(i, &x)| (x - mixture_quantile(tasks, (i as f64 + 0.5) / n)).abs())
        .sum::<f64>()
        / n
}

/// Index of the mode `x` belongs to: the nearest mean in units of each mode's sigma.
pub fn nearest_mode(x: f64, tasks: &[ToyTask]) -> usize {
    let mut best = (0, f64::INFINITY);
    for (k, t) in tasks.iter().enumerate() {
        let d = ((x - t.mu) / t.sigma).abs();
        if d < best.1 {
            best = (k, d);
        }
    }
    best.0
}

fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 { xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

/// Everything the toy reports about one set of final samples.
///
/// `tasks` are the tasks the model was trained to reach (one for an expert, all of the
/// task set for a student); the target is their equal-weight mixture.
///
/// Metrics (names as in `metrics.parquet`):
/// - `w1_pooled`: W1 of all samples to the mixture target;
/// - `mass_error`: total-variation distance between the mass split over modes and the
///   target's equal split, `0.5 * sum_k |m_k - 1/K|`;
/// - `between_frac`: fraction of samples strictly between the outermost means and farther
///   than [`MODE_RADIUS_SIGMAS`] sigmas from every mean;
/// - per task: `mass` (fraction assigned to the mode), `mean`, `std` and `w1_task` (W1 of
///   the samples assigned to the mode to that task's Gaussian); `mean`, `std` and `w1_task`
///   are left out for a mode that got fewer than two samples.
pub fn evaluate(samples: &[f32], tasks: &[ToyTask]) -> Vec<Metric> {
    let xs: Vec<f64> = samples.iter().map(|&x| x as f64).collect();
    let n = xs.len() as f64;
    let k = tasks.len();
    let mut per_mode: Vec<Vec<f64>> = vec![Vec::new(); k];
    for &x in &xs {
        per_mode[nearest_mode(x, tasks)].push(x);
    }
    let lo = tasks.iter().map(|t| t.mu).fold(f64::INFINITY, f64::min);
    let hi = tasks.iter().map(|t| t.mu).fold(f64::NEG_INFINITY, f64::max);
    let between = xs
        .iter()
        .filter(|&&x| {
            x > lo && x < hi && tasks.iter().all(|t| (x - t.mu).abs() > MODE_RADIUS_SIGMAS * t.sigma)
        })
        .count() as f64;

    let mut out = vec![
        Metric::pooled("w1_pooled", w1_to_mixture(samples, tasks)),
        Metric::pooled(
            "mass_error",
            0.5 * per_mode.iter().map(|m| (m.len() as f64 / n - 1.0 / k as f64).abs()).sum::<f64>(),
        ),
        Metric::pooled("between_frac", between / n),
    ];
    for (t, mode) in tasks.iter().zip(&per_mode) {
        out.push(Metric::of("mass", &t.name, mode.len() as f64 / n));
        if mode.len() >= 2 {
            let (mean, std) = mean_std(mode);
            let as_f32: Vec<f32> = mode.iter().map(|&x| x as f32).collect();
            out.push(Metric::of("mean", &t.name, mean));
            out.push(Metric::of("std", &t.name, std));
            out.push(Metric::of("w1_task", &t.name, w1_to_mixture(&as_f32, std::slice::from_ref(t))));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn get(ms: &[Metric], name: &str, task: Option<&str>) -> f64 {
        ms.iter()
            .find(|m| m.name == name && m.task.as_deref() == task)
            .unwrap_or_else(|| panic!("no metric {name} {task:?}"))
            .value
    }

    #[test]
    fn quantile_of_one_gaussian_is_its_inverse_cdf() {
        let t = ToyTask::new("a", 2.0, 0.5);
        assert!((mixture_quantile(std::slice::from_ref(&t), 0.5) - 2.0).abs() < 1e-9);
        // The mixture code path with two equal components is the same distribution.
        let q = mixture_quantile(&[t.clone(), t.clone()], 0.975);
        assert!((q - (2.0 + 0.5 * 1.959964)).abs() < 1e-4, "{q}");
    }

    #[test]
    fn w1_of_target_samples_is_small_and_of_shifted_samples_is_the_shift() {
        let t = ToyTask::new("a", -5.0, 0.2);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let xs = t.sample(4000, &mut rng);
        assert!(w1_to_mixture(&xs, std::slice::from_ref(&t)) < 0.02);
        let shifted: Vec<f32> = xs.iter().map(|x| x + 1.0).collect();
        let w = w1_to_mixture(&shifted, &[t]);
        assert!((w - 1.0).abs() < 0.02, "{w}");
    }

    #[test]
    fn w1_counts_the_mass_split() {
        // All samples exactly on mode A's quantiles: half the mass sits 10 away from B.
        let tasks = ToyTask::paper_pair();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let xs = tasks[0].sample(2000, &mut rng);
        let w = w1_to_mixture(&xs, &tasks);
        assert!((w - 5.0).abs() < 0.05, "{w}");
        let ms = evaluate(&xs, &tasks);
        assert!((get(&ms, "mass_error", None) - 0.5).abs() < 1e-12);
        assert_eq!(get(&ms, "mass", Some("b")), 0.0);
    }

    #[test]
    fn evaluate_reports_each_mode() {
        let tasks = ToyTask::paper_pair();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut xs = tasks[0].sample(3000, &mut rng);
        xs.extend(tasks[1].sample(1000, &mut rng));
        let ms = evaluate(&xs, &tasks);
        assert!((get(&ms, "mean", Some("a")) + 5.0).abs() < 0.02);
        assert!((get(&ms, "std", Some("b")) - 0.2).abs() < 0.02);
        assert!((get(&ms, "mass", Some("a")) - 0.75).abs() < 1e-12);
        assert!((get(&ms, "mass_error", None) - 0.25).abs() < 1e-12);
        assert!(get(&ms, "w1_task", Some("a")) < 0.03);
        assert_eq!(get(&ms, "between_frac", None), 0.0);
        // Two between the modes, one outside both; 0.0 is a tie and goes to the first mode.
        xs.extend([0.0f32, 1.0, 9.0]);
        let ms = evaluate(&xs, &tasks);
        assert!((get(&ms, "between_frac", None) - 2.0 / 4003.0).abs() < 1e-12);
        assert!((get(&ms, "mass", Some("a")) - 3001.0 / 4003.0).abs() < 1e-12);
    }

    #[test]
    fn nearest_mode_uses_each_sigma() {
        let tasks = vec![ToyTask::new("wide", 0.0, 2.0), ToyTask::new("narrow", 3.0, 0.1)];
        assert_eq!(nearest_mode(2.0, &tasks), 0); // 1 sigma from wide, 10 from narrow
        assert_eq!(nearest_mode(2.95, &tasks), 1);
    }
}
