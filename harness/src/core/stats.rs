//! The statistics reports and `compare` use: Wilson intervals of a success rate, exact
//! McNemar tests with Holm's correction for paired episodes, and seeded bootstrap intervals
//! (stratified over tasks, as rliable does) of a task average and of a paired difference.
//!
//! Every bootstrap draws from a ChaCha stream with a fixed seed, so a report regenerated
//! from the same archive is the same to the byte.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use statrs::distribution::{ContinuousCDF, Normal};
use statrs::function::factorial::ln_binomial;

/// Resamples of every bootstrap interval in reports and `compare`.
pub const BOOTSTRAP_RESAMPLES: usize = 2000;
/// Seed of their random stream.
pub const BOOTSTRAP_SEED: u64 = 0x5eed_b007;

/// The Wilson score interval of a success rate at confidence `level` (e.g. 0.95): `(lo, hi)`
/// in [0, 1]; `(0, 1)` when there are no trials.
pub fn wilson(successes: usize, trials: usize, level: f64) -> (f64, f64) {
    if trials == 0 {
        return (0.0, 1.0);
    }
    let z = Normal::standard().inverse_cdf(0.5 + level / 2.0);
    let (k, n) = (successes as f64, trials as f64);
    let p = k / n;
    let d = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / d;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / d;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// The two-sided exact McNemar test of paired binary outcomes: `b` pairs where only the
/// first succeeded, `c` where only the second did. Under the null each discordant pair is a
/// fair coin, so p = 2 P(Binomial(b + c, 1/2) <= min(b, c)), capped at 1; 1 when no pair
/// is discordant.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    let ln_half_n = -(n as f64) * std::f64::consts::LN_2;
    let tail: f64 = (0..=k).map(|i| (ln_binomial(n as u64, i as u64) + ln_half_n).exp()).sum();
    (2.0 * tail).min(1.0)
}

/// Holm's step-down adjustment of `p` (same order as given): the i-th smallest p-value is
/// multiplied by (m - i), made monotone, and capped at 1. Rejecting where the adjusted
/// value is below alpha controls the family-wise error rate at alpha.
pub fn holm(p: &[f64]) -> Vec<f64> {
    let m = p.len();
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_by(|&a, &b| p[a].total_cmp(&p[b]).then(a.cmp(&b)));
    let mut out = vec![0.0; m];
    let mut running = 0.0f64;
    for (rank, &i) in order.iter().enumerate() {
        running = running.max(((m - rank) as f64 * p[i]).min(1.0));
        out[i] = running;
    }
    out
}

/// The interquartile mean: the mean of the middle half of `xs` (rliable's IQM, i.e. SciPy's
/// `trim_mean(xs, 0.25)`: floor(n / 4) values cut from each end). NaN when empty.
pub fn iqm(xs: &[f64]) -> f64 {
    let mut v: Vec<f64> = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let cut = v.len() / 4;
    let mid = &v[cut..v.len() - cut];
    mid.iter().sum::<f64>() / mid.len() as f64
}

/// The `level` percentile interval of bootstrap replicates (sorted in place).
fn percentile(reps: &mut [f64], level: f64) -> (f64, f64) {
    reps.sort_by(f64::total_cmp);
    let n = reps.len();
    let at = |q: f64| {
        let pos = q * (n - 1) as f64;
        let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
        reps[lo] + (reps[hi] - reps[lo]) * (pos - lo as f64)
    };
    let a = (1.0 - level) / 2.0;
    (at(a), at(1.0 - a))
}

fn rng() -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(BOOTSTRAP_SEED)
}

/// Episode outcomes of one model: `runs[task][seed]` = that training seed's episodes on
/// that task.
pub type Runs = Vec<Vec<Vec<bool>>>;

fn rate(xs: &[bool]) -> f64 {
    xs.iter().filter(|&&x| x).count() as f64 / xs.len().max(1) as f64
}

/// The task average's point value: the mean over tasks of each task's mean over seeds.
pub fn task_average(runs: &Runs) -> f64 {
    let per_task: Vec<f64> = runs
        .iter()
        .map(|seeds| seeds.iter().map(|e| rate(e)).sum::<f64>() / seeds.len().max(1) as f64)
        .collect();
    per_task.iter().sum::<f64>() / per_task.len().max(1) as f64
}

/// Per (task, seed) success rates, flattened (what the IQM is taken over).
pub fn run_rates(runs: &Runs) -> Vec<f64> {
    runs.iter().flat_map(|seeds| seeds.iter().map(|e| rate(e))).collect()
}

/// A stratified two-level bootstrap interval of the task average and of the IQM over (task,
/// seed) rates: per task, its seeds are resampled with replacement (the strata are tasks, as
/// in rliable), and within each drawn seed its episodes are (so one seed still carries the
/// episodes' uncertainty). Returns `((avg_lo, avg_hi), (iqm_lo, iqm_hi))`.
pub fn bootstrap_task_average(runs: &Runs, level: f64) -> ((f64, f64), (f64, f64)) {
    let mut r = rng();
    let mut avg = Vec::with_capacity(BOOTSTRAP_RESAMPLES);
    let mut iq = Vec::with_capacity(BOOTSTRAP_RESAMPLES);
    let mut rates = Vec::new();
    for _ in 0..BOOTSTRAP_RESAMPLES {
        rates.clear();
        let mut total = 0.0;
        for seeds in runs {
            let mut task_sum = 0.0;
            for _ in 0..seeds.len() {
                let eps = &seeds[r.random_range(0..seeds.len())];
                let wins = (0..eps.len()).filter(|_| eps[r.random_range(0..eps.len())]).count();
                let v = wins as f64 / eps.len().max(1) as f64;
                task_sum += v;
                rates.push(v);
            }
            total += task_sum / seeds.len().max(1) as f64;
        }
        avg.push(total / runs.len().max(1) as f64);
        iq.push(iqm(&rates));
    }
    (percentile(&mut avg, level), percentile(&mut iq, level))
}

/// Paired outcomes `(a, b)` of the same episodes, per task.
pub type Pairs = Vec<Vec<(bool, bool)>>;

/// The difference of task averages (B - A) over paired episodes, and its paired bootstrap
/// interval: per task, episode pairs are resampled with replacement (tasks are strata).
pub fn paired_bootstrap_difference(pairs: &Pairs, level: f64) -> (f64, (f64, f64)) {
    let diff = |sel: &mut dyn FnMut(&[(bool, bool)]) -> f64| -> f64 {
        pairs.iter().map(|p| sel(p)).sum::<f64>() / pairs.len().max(1) as f64
    };
    let point = diff(&mut |p: &[(bool, bool)]| {
        p.iter().map(|&(a, b)| f64::from(u8::from(b)) - f64::from(u8::from(a))).sum::<f64>()
            / p.len().max(1) as f64
    });
    let mut r = rng();
    let mut reps: Vec<f64> = (0..BOOTSTRAP_RESAMPLES)
        .map(|_| {
            diff(&mut |p: &[(bool, bool)]| {
                let n = p.len();
                (0..n)
                    .map(|_| {
                        let (a, b) = p[r.random_range(0..n)];
                        f64::from(u8::from(b)) - f64::from(u8::from(a))
                    })
                    .sum::<f64>()
                    / n.max(1) as f64
            })
        })
        .collect();
    (point, percentile(&mut reps, level))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_by_hand() {
        // 7 of 10 at 95% (z = 1.959964): centre (0.7 + z^2/20) / (1 + z^2/10) = 0.64814,
        // half z sqrt(0.021 + z^2/400) / (1 + z^2/10) = 0.25052 -> [0.3968, 0.8922].
        let (lo, hi) = wilson(7, 10, 0.95);
        assert!((lo - 0.39676).abs() < 1e-4, "{lo}");
        assert!((hi - 0.89222).abs() < 1e-4, "{hi}");
        // 0 of 100: [0, z^2/(100 + z^2)] = [0, 0.03699].
        let (lo, hi) = wilson(0, 100, 0.95);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.036995).abs() < 1e-5, "{hi}");
        // 100 of 100 mirrors it.
        let (lo, hi) = wilson(100, 100, 0.95);
        assert!((lo - (1.0 - 0.036995)).abs() < 1e-5 && hi == 1.0);
    }

    #[test]
    fn mcnemar_on_a_hand_made_table() {
        // b = 1, c = 9: p = 2 (C(10,0) + C(10,1)) / 2^10 = 22 / 1024.
        assert!((mcnemar_exact(1, 9) - 22.0 / 1024.0).abs() < 1e-12);
        assert!((mcnemar_exact(9, 1) - 22.0 / 1024.0).abs() < 1e-12);
        // b = 0, c = 5: 2 / 32.
        assert!((mcnemar_exact(0, 5) - 2.0 / 32.0).abs() < 1e-12);
        // Balanced tables and no discordant pairs are p = 1.
        assert_eq!(mcnemar_exact(3, 3), 1.0);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        // b = 2, c = 12: 2 (1 + 14 + 91) / 16384.
        assert!((mcnemar_exact(2, 12) - 212.0 / 16384.0).abs() < 1e-12);
    }

    #[test]
    fn holm_orders_and_caps() {
        // Sorted 0.01, 0.02, 0.03, 0.5 -> x4, x3, x2, x1 = 0.04, 0.06, 0.06 (monotone), 0.5.
        let adj = holm(&[0.03, 0.5, 0.01, 0.02]);
        let want = [0.06, 0.5, 0.04, 0.06];
        for (a, w) in adj.iter().zip(want) {
            assert!((a - w).abs() < 1e-12, "{adj:?}");
        }
        // The step-down stops where a larger p exceeds alpha / (m - i): at 0.05, 0.04 is
        // rejected, the rest are not.
        let rejected: Vec<bool> = adj.iter().map(|p| *p < 0.05).collect();
        assert_eq!(rejected, [false, false, true, false]);
        // 0.6 x 2 = 1.2 -> 1; 0.9 x 1 = 0.9 -> 1 (monotone).
        assert_eq!(holm(&[0.6, 0.9]), vec![1.0, 1.0]);
        assert!(holm(&[]).is_empty());
    }

    #[test]
    fn iqm_trims_a_quarter_each_side() {
        assert_eq!(iqm(&[1.0, 2.0, 3.0, 4.0]), 2.5);
        assert_eq!(iqm(&[100.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -50.0]), 3.5);
        assert_eq!(iqm(&[7.0]), 7.0);
    }

    #[test]
    fn task_average_bootstrap_brackets_the_point() {
        let runs: Runs = vec![
            vec![(0..100).map(|i| i % 2 == 0).collect(), (0..100).map(|i| i % 4 == 0).collect()],
            vec![(0..100).map(|i| i % 10 == 0).collect(), (0..100).map(|i| i % 5 == 0).collect()],
        ];
        let avg = task_average(&runs);
        assert!((avg - (0.375 + 0.15) / 2.0).abs() < 1e-12);
        let ((lo, hi), (ilo, ihi)) = bootstrap_task_average(&runs, 0.95);
        assert!(lo < avg && avg < hi && hi - lo < 0.2, "{lo} {hi}");
        let q = iqm(&run_rates(&runs));
        assert!(ilo <= q && q <= ihi);
        // Seeded: the same interval every time.
        assert_eq!(bootstrap_task_average(&runs, 0.95).0, (lo, hi));
    }

    /// A seeded simulation of a paired experiment (not a timing): 4 tasks, 100 episodes,
    /// outcomes of A and B correlated through a shared episode difficulty. The 95% paired
    /// bootstrap interval of the task-average difference covers the true difference in
    /// about 95% of 400 repetitions (binomial sd 1.1 points; 0.90-0.99 accepted).
    #[test]
    fn paired_bootstrap_covers_the_true_difference() {
        let pa = [0.2, 0.5, 0.7, 0.9];
        let pb = [0.3, 0.5, 0.8, 0.85];
        let truth = pb.iter().zip(&pa).map(|(b, a)| b - a).sum::<f64>() / 4.0;
        let mut r = ChaCha8Rng::seed_from_u64(42);
        let reps = 400;
        let mut covered = 0;
        for _ in 0..reps {
            let pairs: Pairs = (0..4)
                .map(|t| {
                    (0..100)
                        .map(|_| {
                            let u: f64 = r.random();
                            // Same uniform for both (maximal positive correlation), then a
                            // little independent noise so discordant pairs occur both ways.
                            let v: f64 = if r.random::<f64>() < 0.2 { r.random() } else { u };
                            (u < pa[t], v < pb[t])
                        })
                        .collect()
                })
                .collect();
            let (_, (lo, hi)) = paired_bootstrap_difference(&pairs, 0.95);
            covered += usize::from(lo <= truth && truth <= hi);
        }
        let rate = covered as f64 / reps as f64;
        assert!((0.90..=0.99).contains(&rate), "coverage {rate}");
    }
}
