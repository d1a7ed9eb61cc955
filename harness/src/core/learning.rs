//! How a model cell learns, resolved from its settings once, when it is planned: its
//! method's objective ([`method_of`], carried by its [`Job`]), and [`Learning`]: its budget
//! (the one place a model's step count is decided), its sampler, whether it is given its
//! task id, and how often it saves a checkpoint. Suites read these fields; none reads the
//! learning rows of the settings table itself.

use super::method::{Job, MethodName};
use super::settings::{Settings, key};
use crate::learn::amalgam::FeatureSite;
use crate::learn::lambda::LambdaSchedule;
use crate::learn::methods::Method;
use crate::learn::sampler::{SamplerConfig, Solver, TimeGrid};
use crate::learn::train::OptimConfig;

/// How a model cell trains and samples ([`Learning::of`]); a data cell has none. What it
/// trains by is its job's [`Method`].
#[derive(Debug, Clone, PartialEq)]
pub struct Learning {
    pub budget: Budget,
    /// How its samples are integrated (evaluation, and target distillation's experts).
    pub sampler: SamplerConfig,
    /// Whether the model is given its task id (a student under `condition: task_id`;
    /// experts never are).
    pub task_id: bool,
    /// Steps between saved training states (0: none); in no id.
    pub checkpoint_every: usize,
}

/// Each of a model's tasks' training budget, the rule a suite picks ([`PerTask::of`] by
/// default: `steps`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PerTask {
    /// Every task's expert trains this many steps.
    Steps(usize),
    /// Every task's expert trains this many epochs of its task's training examples
    /// (PointFlowMatch's recipe): the steps follow the data, known when the cell runs.
    Epochs(usize),
}

impl PerTask {
    /// The `steps` rule: each task's expert trains `steps`.
    pub fn of(s: &Settings) -> Self {
        PerTask::Steps(s.get(key::STEPS))
    }
}

/// A model's budget: its tasks' rule, how a student's steps follow from its experts', and
/// the rest of its optimiser. [`Budget::optim`] decides the steps.
#[derive(Debug, Clone, PartialEq)]
pub struct Budget {
    pub per_task: PerTask,
    /// Its tasks, in order (one for an expert).
    pub tasks: usize,
    /// A student's steps fixed by hand when > 0 (`student_steps`), and the multiple of the
    /// matched (or fixed) budget it trains (`budget`); none for an expert.
    pub student: Option<(usize, f64)>,
    /// The optimiser less what the budget decides (`steps`, `warmup_steps` as set for one
    /// expert, `task_steps`).
    pub base: OptimConfig,
}

impl Budget {
    /// The optimiser of the model, given the training examples of each of its tasks (read
    /// only by the `epochs` rule). An expert trains its task's budget. A student trains the
    /// sum of its experts' (`budget` times it, or `budget` times `student_steps` when that
    /// is set), its warm-up stretched by the same factor as its steps against one expert's,
    /// its cosine over its own length, and its batches drawn from each task in proportion to
    /// that task's budget (`task_steps`), so that it sees each task's examples as often as
    /// the task's expert does.
    pub fn optim(&self, examples: &[usize]) -> OptimConfig {
        let per_task = self.per_task_steps(examples);
        let warmup = self.base.warmup_steps;
        let (steps, warmup_steps, task_steps) = match self.student {
            None => {
                let steps = per_task.first().copied().unwrap_or(1).max(1);
                (steps, warmup.min(steps), Vec::new())
            }
            Some((fixed, budget)) => {
                let matched: usize = per_task.iter().sum::<usize>().max(1);
                let base = if fixed > 0 { fixed } else { matched };
                let steps = ((base as f64 * budget).round() as usize).max(1);
                // One expert's budget is matched / K: the warm-up keeps its fraction of it.
                let stretch = steps as f64 * per_task.len() as f64 / matched as f64;
                let warmup_steps = ((warmup as f64 * stretch).round() as usize).min(steps);
                (steps, warmup_steps, if per_task.len() > 1 { per_task } else { Vec::new() })
            }
        };
        OptimConfig { steps, warmup_steps, task_steps, ..self.base.clone() }
    }

    /// Each task's expert budget in steps: `steps`, or its epochs of the task's `examples`
    /// at the batch size.
    pub fn per_task_steps(&self, examples: &[usize]) -> Vec<usize> {
        match self.per_task {
            PerTask::Steps(steps) => vec![steps; self.tasks.max(1)],
            PerTask::Epochs(epochs) => (0..self.tasks.max(1))
                .map(|t| {
                    (epochs * examples.get(t).copied().unwrap_or(0)).div_ceil(self.base.batch_size).max(1)
                })
                .collect(),
        }
    }

    /// What the model trains for, as `plan` shows it: its steps, or under the `epochs` rule
    /// (the steps known once the data is) its epochs.
    pub fn label(&self) -> String {
        match (self.per_task, self.student) {
            (PerTask::Steps(_), _) | (PerTask::Epochs(_), Some((1.., _))) => {
                self.optim(&[]).steps.to_string()
            }
            (PerTask::Epochs(epochs), None) => format!("{epochs} epochs"),
            (PerTask::Epochs(epochs), Some((_, budget))) if budget == 1.0 => {
                format!("{epochs} epochs of each task")
            }
            (PerTask::Epochs(epochs), Some((_, budget))) => {
                format!("{budget} x {epochs} epochs of each task")
            }
        }
    }
}

/// What a suite's nets and data decide of its models' learning
/// ([`crate::core::suite::Suite::rules`]).
#[derive(Debug, Clone, Copy)]
pub struct Rules {
    /// Each task's budget rule, from the settings.
    pub per_task: fn(&Settings) -> PerTask,
    /// Where the nets' amalgamation block sits.
    pub site: FeatureSite,
}

impl Default for Rules {
    /// Budgets by `steps`, the block on the last hidden layer.
    fn default() -> Self {
        Rules { per_task: PerTask::of, site: FeatureSite::Hidden }
    }
}

/// The objective of the method `name` (velocity's at `lambda`), with the settings it reads
/// from `s` and the amalgamation site of the suite's `rules`; `None` for velocity without
/// a lambda.
pub fn method_of(
    name: MethodName,
    lambda: Option<LambdaSchedule>,
    s: &Settings,
    rules: Rules,
) -> Option<Method> {
    Some(match name {
        MethodName::Expert | MethodName::Naive => Method::Cfm,
        MethodName::Velocity => Method::Velocity { lambda: lambda? },
        // Eq. 7: per training example of task k, `target_samples_per_state` expert samples
        // from fresh noise, added to task k's data.
        MethodName::Target => Method::Target { per_state: s.get(key::TARGET_SAMPLES_PER_STATE) },
        MethodName::Amalgamation => Method::Amalgamation {
            weight: s.get(key::KA_WEIGHT),
            hidden: s.get(key::KA_HIDDEN),
            site: rules.site,
        },
    })
}

impl Learning {
    /// A model cell's learning from its settings, on `tasks` tasks, under its suite's
    /// `rules`; none for a data cell.
    pub fn of(job: &Job, tasks: usize, s: &Settings, rules: Rules) -> Option<Self> {
        // A data cell first: a suite without models has no learning rows to read.
        let expert = match job {
            Job::Data { .. } => return None,
            Job::Expert { .. } => true,
            Job::Student(_) => false,
        };
        let per_task = (rules.per_task)(s);
        Some(Learning {
            budget: Budget {
                per_task,
                tasks,
                student: (!expert).then(|| (s.get(key::STUDENT_STEPS), s.get(key::BUDGET))),
                base: base_optim(s),
            },
            sampler: sampler(s),
            task_id: !expert && s.get(key::CONDITION) == "task_id",
            checkpoint_every: s.get(key::CHECKPOINT_EVERY),
        })
    }

    /// Its task-id width: the task count when it is given its task id, else 0.
    pub fn task_id_width(&self) -> usize {
        if self.task_id { self.budget.tasks } else { 0 }
    }
}

/// One expert's optimiser under the `steps` rule (a step's cost, benchmarks).
pub fn expert_optim(s: &Settings) -> OptimConfig {
    Budget { per_task: PerTask::of(s), tasks: 1, student: None, base: base_optim(s) }.optim(&[])
}

/// The optimiser rows of `s`, with one expert's warm-up and no steps yet.
pub fn base_optim(s: &Settings) -> OptimConfig {
    OptimConfig {
        steps: 0,
        batch_size: s.get(key::BATCH_SIZE),
        lr: s.get(key::LR),
        weight_decay: s.get(key::WEIGHT_DECAY),
        beta1: s.get(key::BETA1),
        beta2: s.get(key::BETA2),
        eps: s.get(key::EPS),
        warmup_steps: s.get(key::WARMUP_STEPS),
        cosine: s.get(key::COSINE),
        ema_decay: s.get(key::EMA_DECAY),
        ema_power: s.get(key::EMA_POWER),
        divergence_threshold: s.get(key::DIVERGENCE_THRESHOLD),
        task_steps: Vec::new(),
    }
}

/// The sampler rows of `s`.
pub fn sampler(s: &Settings) -> SamplerConfig {
    SamplerConfig {
        // The rows' choices: a spec with any other is refused at its line.
        solver: match s.get(key::SOLVER) {
            "euler" => Solver::Euler,
            "midpoint" => Solver::Midpoint,
            "rk4" => Solver::Rk4,
            other => unreachable!("solver {other:?} is not one of the row's choices"),
        },
        grid: match s.get(key::TIME_GRID) {
            "uniform" => TimeGrid::Uniform,
            "exp" => TimeGrid::Exp,
            other => unreachable!("time_grid {other:?} is not one of the row's choices"),
        },
        steps: s.get(key::SAMPLE_STEPS),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::settings::{Table, Value};
    use crate::learn::lambda::LambdaSchedule;

    const ALL: Table = Table { learning: true, suite: &[] };

    const NAIVE: Job = Job::Student(Method::Cfm);
    const TARGET: Job = Job::Student(Method::Target { per_state: 1 });
    const STUDENTS: [Job; 4] = [
        NAIVE,
        Job::Student(Method::Amalgamation { weight: 1.0, hidden: 8, site: FeatureSite::Hidden }),
        TARGET,
        Job::Student(Method::Velocity { lambda: LambdaSchedule::Constant { value: 0.5 } }),
    ];

    fn optim(s: &Settings, job: &Job, k: usize) -> OptimConfig {
        learning(s, job, k, PerTask::of(s)).budget.optim(&[])
    }

    fn learning(s: &Settings, job: &Job, k: usize, per_task: PerTask) -> Learning {
        let mut l = Learning::of(job, k, s, Rules::default()).unwrap();
        l.budget.per_task = per_task;
        l
    }

    const EXPERT: Job = Job::Expert { task: String::new() };

    #[test]
    fn a_student_trains_the_sum_of_its_experts_budgets() {
        let mut s = Settings::profile(ALL, false);
        s.set("steps", Value::Int(300));
        s.set("warmup_steps", Value::Int(20));
        let expert = optim(&s, &EXPERT, 1);
        assert_eq!((expert.steps, expert.warmup_steps, expert.task_steps.len()), (300, 20, 0));
        for m in &STUDENTS {
            for k in [2, 8] {
                let o = optim(&s, m, k);
                assert_eq!((o.steps, o.warmup_steps), (300 * k, 20 * k), "{m:?} K = {k}");
                assert_eq!(o.task_steps, vec![300; k], "{m:?}: each task's share is its expert's budget");
            }
        }
        // A fraction of the matched budget, warm-up alike.
        s.set("budget", Value::Float(0.125));
        let o = optim(&s, &STUDENTS[3], 8);
        assert_eq!((o.steps, o.warmup_steps), (300, 20));
        assert_eq!(optim(&s, &EXPERT, 1).steps, 300, "an expert keeps its budget");
        // Fixed by hand: `student_steps` (times `budget`), the warm-up stretched as the steps.
        s.set("budget", Value::Float(1.0));
        s.set("student_steps", Value::Int(1200));
        let o = optim(&s, &TARGET, 2);
        assert_eq!((o.steps, o.warmup_steps), (1200, 80));
        assert_eq!(optim(&s, &EXPERT, 1).steps, 300);
        // A short fixed budget shortens the warm-up alike; it never outlasts the training.
        s.set("student_steps", Value::Int(30));
        assert_eq!(optim(&s, &NAIVE, 2).warmup_steps, 2);
        s.set("student_steps", Value::Int(0));
        s.set("warmup_steps", Value::Int(500));
        assert_eq!(optim(&s, &NAIVE, 2).warmup_steps, 600);
        assert_eq!(optim(&s, &EXPERT, 1).warmup_steps, 300);
    }

    #[test]
    fn by_epochs_the_steps_follow_each_tasks_examples() {
        let mut s = Settings::profile(ALL, false);
        s.set("batch_size", Value::Int(10));
        s.set("warmup_steps", Value::Int(20));
        // 2 epochs of 50 and of 150 examples at batch 10: experts of 10 and 30 steps.
        let by = PerTask::Epochs(2);
        let expert = learning(&s, &EXPERT, 1, by).budget;
        assert_eq!(expert.optim(&[50]).steps, 10);
        assert_eq!(expert.label(), "2 epochs");
        // A student: the sum, its shares in proportion, its warm-up stretched K = 2 times
        // the steps against the mean expert's.
        let b = learning(&s, &NAIVE, 2, by).budget;
        let o = b.optim(&[50, 150]);
        assert_eq!((o.steps, o.warmup_steps, o.task_steps), (40, 40, vec![10, 30]));
        assert_eq!(b.label(), "2 epochs of each task");
        // Epochs round up, and a task without examples still takes a step.
        assert_eq!(b.per_task_steps(&[51, 0]), vec![11, 1]);
        s.set("budget", Value::Float(0.5));
        assert_eq!(learning(&s, &NAIVE, 2, by).budget.label(), "0.5 x 2 epochs of each task");
        s.set("student_steps", Value::Int(64));
        let fixed = learning(&s, &NAIVE, 2, by).budget;
        assert_eq!((fixed.label(), fixed.optim(&[50, 150]).steps), ("32".to_string(), 32));
        // Under the `steps` rule the label is the steps.
        assert_eq!(learning(&s, &NAIVE, 2, PerTask::Steps(7)).budget.label(), "32");
        s.set("student_steps", Value::Int(0));
        assert_eq!(learning(&s, &NAIVE, 2, PerTask::Steps(7)).budget.label(), "7");
    }

    #[test]
    fn a_cells_learning_reads_its_methods_rows() {
        for smoke in [true, false] {
            let s = Settings::profile(ALL, smoke);
            for job in STUDENTS.iter().chain([&EXPERT]) {
                assert!(Learning::of(job, 8, &s, Rules::default()).is_some(), "{job:?}");
            }
        }
        let mut s = Settings::profile(ALL, true);
        let data = Job::Data { task: "a".into(), data: "demos" };
        assert!(Learning::of(&data, 1, &s, Rules::default()).is_none());
        s.set("condition", Value::Str("task_id"));
        s.set("checkpoint_every", Value::Int(40));
        let target = learning(&s, &TARGET, 4, PerTask::of(&s));
        assert_eq!((target.task_id, target.task_id_width(), target.checkpoint_every), (true, 4, 40));
        let expert = learning(&s, &EXPERT, 1, PerTask::of(&s));
        assert_eq!((EXPERT.method(), expert.task_id, expert.task_id_width()), (Some(&Method::Cfm), false, 0));
    }

    #[test]
    fn a_method_reads_its_rows_and_its_suites_site() {
        let mut s = Settings::profile(ALL, true);
        s.set("target_samples_per_state", Value::Int(3));
        s.set("ka_weight", Value::Float(0.25));
        s.set("ka_hidden", Value::Int(24));
        let by = |name| method_of(name, None, &s, Rules::default());
        assert_eq!(by(MethodName::Target), Some(Method::Target { per_state: 3 }));
        assert_eq!((by(MethodName::Expert), by(MethodName::Naive)), (Some(Method::Cfm), Some(Method::Cfm)));
        assert_eq!(by(MethodName::Velocity), None, "velocity's lambda is the spec's");
        let rules = Rules { site: FeatureSite::Condition, ..Rules::default() };
        let ka = method_of(MethodName::Amalgamation, None, &s, rules);
        assert_eq!(ka, Some(Method::Amalgamation { weight: 0.25, hidden: 24, site: FeatureSite::Condition }));
        let half = LambdaSchedule::Constant { value: 0.5 };
        let v = method_of(MethodName::Velocity, Some(half), &s, rules);
        assert_eq!(v, Some(Method::Velocity { lambda: half }));
        // What the job says of itself: its name and lambda, from its method.
        let job = Job::Student(v.unwrap());
        assert_eq!(
            (job.method_name(), job.lambda(), job.label()),
            (Some(MethodName::Velocity), Some(&half), "velocity[0.5]".into())
        );
        assert_eq!((NAIVE.method_name(), NAIVE.label()), (Some(MethodName::Naive), "naive".into()));
    }
}
