//! ODE samplers for Eq. 1, `d/dt phi_t(z) = v(phi_t(z), t)`, from `t = 0` to `t = 1`.
//!
//! The state is a flat `Vec<f32>` of `n` points of width `d` (row-major); the field is any
//! closure `(state, t) -> velocity` of the same shape, so the samplers know nothing of
//! networks and are tested on fields with closed-form flows.

use serde::{Deserialize, Serialize};

/// The integration rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Solver {
    Euler,
    Midpoint,
    Rk4,
}

/// Where the steps fall in `[0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeGrid {
    /// `dt = 1 / n`.
    Uniform,
    /// PointFlowMatch's schedule: `dt_i` proportional to `exp(-4 i / n)`, normalised to sum
    /// to 1 (long steps early, short steps near the data).
    Exp,
}

/// A solver, a time grid and a number of steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SamplerConfig {
    pub solver: Solver,
    pub grid: TimeGrid,
    pub steps: usize,
}

impl TimeGrid {
    /// The `steps + 1` times `0 = t_0 < ... < t_n = 1`.
    pub fn times(self, steps: usize) -> Vec<f64> {
        let n = steps.max(1);
        let dts: Vec<f64> = match self {
            TimeGrid::Uniform => vec![1.0 / n as f64; n],
            TimeGrid::Exp => {
                let w: Vec<f64> = (0..n).map(|i| (-4.0 * i as f64 / n as f64).exp()).collect();
                let s: f64 = w.iter().sum();
                w.into_iter().map(|x| x / s).collect()
            }
        };
        let mut ts = Vec::with_capacity(n + 1);
        let mut t = 0.0;
        ts.push(0.0);
        for dt in dts {
            t += dt;
            ts.push(t);
        }
        *ts.last_mut().expect("n >= 1") = 1.0;
        ts
    }
}

fn axpy(x: &[f32], a: f64, v: &[f32]) -> Vec<f32> {
    x.iter().zip(v).map(|(&x, &v)| (x as f64 + a * v as f64) as f32).collect()
}

/// What an integration returns: the final state and, when asked for, the state at every
/// grid time (`states[i]` at `times[i]`; `states[0]` is the start).
#[derive(Debug, Clone)]
pub struct Integration {
    pub times: Vec<f64>,
    pub states: Vec<Vec<f32>>,
    pub last: Vec<f32>,
}

/// Integrates `x0` from 0 to 1 with `field`. Calls of `field` per step: Euler 1, midpoint 2,
/// RK4 4.
pub fn integrate<F>(cfg: &SamplerConfig, x0: Vec<f32>, mut field: F, keep_states: bool) -> Integration
where
    F: FnMut(&[f32], f64) -> Vec<f32>,
{
    let times = cfg.grid.times(cfg.steps);
    let mut x = x0;
    let mut states = Vec::new();
    if keep_states {
        states.push(x.clone());
    }
    for w in times.windows(2) {
        let (t, h) = (w[0], w[1] - w[0]);
        x = match cfg.solver {
            Solver::Euler => {
                let k1 = field(&x, t);
                axpy(&x, h, &k1)
            }
            Solver::Midpoint => {
                let k1 = field(&x, t);
                let k2 = field(&axpy(&x, h / 2.0, &k1), t + h / 2.0);
                axpy(&x, h, &k2)
            }
            Solver::Rk4 => {
                let k1 = field(&x, t);
                let k2 = field(&axpy(&x, h / 2.0, &k1), t + h / 2.0);
                let k3 = field(&axpy(&x, h / 2.0, &k2), t + h / 2.0);
                let k4 = field(&axpy(&x, h, &k3), t + h);
                x.iter()
                    .enumerate()
                    .map(|(i, &xi)| {
                        let s = k1[i] as f64 + 2.0 * k2[i] as f64 + 2.0 * k3[i] as f64 + k4[i] as f64;
                        (xi as f64 + h / 6.0 * s) as f32
                    })
                    .collect()
            }
        };
        if keep_states {
            states.push(x.clone());
        }
    }
    Integration { times, states, last: x }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The marginal CFM field from `N(0, 1)` to `N(mu, sigma^2)` with the linear path:
    /// `x_t ~ N(t mu, (1-t)^2 + t^2 sigma^2)` and its flow maps `x0` to `mu + sigma x0`.
    fn gaussian_field(mu: f64, sigma: f64) -> impl FnMut(&[f32], f64) -> Vec<f32> {
        move |x: &[f32], t: f64| {
            let var = (1.0 - t).powi(2) + t * t * sigma * sigma;
            let dvar_half = t * sigma * sigma - (1.0 - t);
            x.iter().map(|&x| (mu + (x as f64 - t * mu) * dvar_half / var) as f32).collect()
        }
    }

    fn max_err(solver: Solver, grid: TimeGrid, steps: usize) -> f64 {
        let cfg = SamplerConfig { solver, grid, steps };
        let x0: Vec<f32> = (-20..=20).map(|i| i as f32 / 10.0).collect();
        let out = integrate(&cfg, x0.clone(), gaussian_field(5.0, 0.2), false);
        out.last
            .iter()
            .zip(&x0)
            .map(|(&x1, &x0)| (x1 as f64 - (5.0 + 0.2 * x0 as f64)).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn grids_span_zero_to_one() {
        for grid in [TimeGrid::Uniform, TimeGrid::Exp] {
            let ts = grid.times(50);
            assert_eq!(ts.len(), 51);
            assert_eq!(ts[0], 0.0);
            assert_eq!(ts[50], 1.0);
            assert!(ts.windows(2).all(|w| w[1] > w[0]));
        }
        // The exp grid's steps shrink: the first is e^4 times the last (up to 4/n).
        let ts = TimeGrid::Exp.times(50);
        let (first, last) = (ts[1] - ts[0], ts[50] - ts[49]);
        assert!((first / last - (4.0f64 * 49.0 / 50.0).exp()).abs() < 1e-6);
    }

    #[test]
    fn linear_field_has_exponential_flow() {
        // v = x: phi_1(x0) = e x0.
        for (solver, tol) in [(Solver::Euler, 3e-2), (Solver::Midpoint, 3e-4), (Solver::Rk4, 1e-6)] {
            let cfg = SamplerConfig { solver, grid: TimeGrid::Uniform, steps: 50 };
            let out = integrate(&cfg, vec![1.0, -2.0], |x, _| x.to_vec(), false);
            let e = std::f64::consts::E;
            assert!((out.last[0] as f64 - e).abs() < tol, "{solver:?} {}", out.last[0]);
            assert!((out.last[1] as f64 + 2.0 * e).abs() < 2.0 * tol, "{solver:?}");
        }
    }

    #[test]
    fn gaussian_flow_is_recovered_and_higher_orders_converge_faster() {
        let e_euler = max_err(Solver::Euler, TimeGrid::Uniform, 50);
        let e_mid = max_err(Solver::Midpoint, TimeGrid::Uniform, 50);
        let e_rk4 = max_err(Solver::Rk4, TimeGrid::Uniform, 50);
        assert!(e_rk4 < 1e-4, "rk4 {e_rk4}");
        assert!(e_mid < e_euler && e_rk4 < e_mid, "{e_euler} {e_mid} {e_rk4}");
        // Euler's error halves (roughly) when the steps double: first order.
        let ratio = max_err(Solver::Euler, TimeGrid::Uniform, 100) / e_euler;
        assert!((0.4..0.6).contains(&ratio), "{ratio}");
        // The exp grid spends its steps near t = 1, where this field bends most.
        assert!(max_err(Solver::Euler, TimeGrid::Exp, 50) < e_euler);
    }

    #[test]
    fn states_are_kept_on_request() {
        let cfg = SamplerConfig { solver: Solver::Euler, grid: TimeGrid::Uniform, steps: 4 };
        let out = integrate(&cfg, vec![0.0], |_, _| vec![1.0], true);
        assert_eq!(out.states.len(), 5);
        assert!((out.states[2][0] - 0.5).abs() < 1e-6);
        assert!((out.last[0] - 1.0).abs() < 1e-6);
    }
}
