//! The distillation weight `lambda(t)` of Eq. 6, constant (the paper) or time-dependent
//! (the paper's future work: favour distillation early in the flow, data late).

use serde::{Deserialize, Serialize};

/// `lambda` as a function of the flow time `t` in `[0, 1]`. Every variant stays in `[0, 1]`
/// when its parameters do (the spec checks them).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LambdaSchedule {
    /// `lambda(t) = value` (Eq. 6).
    Constant { value: f64 },
    /// `lambda(t) = start + (end - start) t`.
    Linear { start: f64, end: f64 },
    /// `lambda(t) = end + (start - end) (1 + cos(pi t)) / 2`: `start` at 0, `end` at 1.
    Cosine { start: f64, end: f64 },
    /// `lambda(t) = before` for `t < at`, `after` from `at` on.
    Step { before: f64, after: f64, at: f64 },
}

impl LambdaSchedule {
    pub fn at(&self, t: f64) -> f64 {
        match *self {
            LambdaSchedule::Constant { value } => value,
            LambdaSchedule::Linear { start, end } => start + (end - start) * t,
            LambdaSchedule::Cosine { start, end } => {
                end + (start - end) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
            }
            LambdaSchedule::Step { before, after, at } => {
                if t < at {
                    before
                } else {
                    after
                }
            }
        }
    }

    /// The constant value, if this schedule is constant.
    pub fn constant(&self) -> Option<f64> {
        match *self {
            LambdaSchedule::Constant { value } => Some(value),
            _ => None,
        }
    }

    /// The numbers that define it, for validation.
    pub fn parameters(&self) -> Vec<(&'static str, f64)> {
        match *self {
            LambdaSchedule::Constant { value } => vec![("value", value)],
            LambdaSchedule::Linear { start, end } | LambdaSchedule::Cosine { start, end } => {
                vec![("start", start), ("end", end)]
            }
            LambdaSchedule::Step { before, after, at } => {
                vec![("before", before), ("after", after), ("at", at)]
            }
        }
    }

    /// A short label for tables and folder names: `0.5`, `linear(1->0)`, `step(1->0@0.5)`.
    pub fn label(&self) -> String {
        match *self {
            LambdaSchedule::Constant { value } => format!("{value}"),
            LambdaSchedule::Linear { start, end } => format!("linear({start}->{end})"),
            LambdaSchedule::Cosine { start, end } => format!("cosine({start}->{end})"),
            LambdaSchedule::Step { before, after, at } => format!("step({before}->{after}@{at})"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedules_hit_their_ends() {
        let lin = LambdaSchedule::Linear { start: 1.0, end: 0.0 };
        assert_eq!(lin.at(0.0), 1.0);
        assert_eq!(lin.at(0.25), 0.75);
        let cos = LambdaSchedule::Cosine { start: 1.0, end: 0.2 };
        assert!((cos.at(0.0) - 1.0).abs() < 1e-12);
        assert!((cos.at(1.0) - 0.2).abs() < 1e-12);
        assert!((cos.at(0.5) - 0.6).abs() < 1e-12);
        let step = LambdaSchedule::Step { before: 0.9, after: 0.1, at: 0.5 };
        assert_eq!(step.at(0.49), 0.9);
        assert_eq!(step.at(0.5), 0.1);
        assert_eq!(LambdaSchedule::Constant { value: 0.5 }.at(0.7), 0.5);
    }
}
