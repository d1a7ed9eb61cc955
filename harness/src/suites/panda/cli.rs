//! The Panda suite's own commands (`tasks ...`, `render`, `step-cost`, `task-loss`), which reach the
//! command line through [`crate::suites::SuiteCommand`].

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Subcommand;

use super::files as panda;
use super::key;
use crate::core::archive::Archive;
use crate::core::suite::{CommandFailure as Failure, Registry};
use crate::core::{engine, slurm};
use crate::learn::{Backend, Compute};

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Simulate one evaluation episode of a trained Panda model again (from a full archive:
    /// it needs the weights) and draw it: `--out F.gif` an animation of every `--every`-th
    /// step, `--out F.png` a strip of `--frames` frames; the step, the gripper and the
    /// outcome marked. Prints the outcome beside the one the archive recorded.
    Render {
        archive: PathBuf,
        /// The model cell (its id, as `plan` and `cells.parquet` give it).
        #[arg(long)]
        cell: String,
        /// One of the cell's tasks.
        #[arg(long)]
        task: String,
        /// The evaluation episode's index (0 .. eval_episodes).
        #[arg(long, default_value_t = 0)]
        episode: u64,
        #[arg(long)]
        out: PathBuf,
        /// An animation's step between frames.
        #[arg(long, default_value_t = 2)]
        every: usize,
        /// A strip's frames.
        #[arg(long, default_value_t = 8)]
        frames: usize,
        /// Which burn backend runs the net (the cell's own gives its episode to the bit).
        #[arg(long, value_enum, default_value_t = Backend::Flex)]
        backend: Backend,
        /// Draw the observation clouds (as the report's strips are) even where MuJoCo's
        /// renderer runs.
        #[arg(long)]
        clouds: bool,
    },
    /// Each model's validation loss per task, from a full archive (it needs the weights and
    /// the demos): the mean CFM loss on each task's validation windows, the same examples for
    /// every model of the task, with a student's against the task's expert's (how much one
    /// net for every task costs each task).
    TaskLoss {
        archive: PathBuf,
        /// Model cells to score (ids), a student beside its tasks' experts whose weights are
        /// here [default: every Panda model cell whose weights are here]
        #[arg(long = "cell")]
        cells: Vec<String>,
        /// Validation batches of 256 windows per task.
        #[arg(long, default_value_t = crate::suites::panda::model::TASK_LOSS_BATCHES)]
        batches: usize,
        #[arg(long, value_enum, default_value_t = Backend::Flex)]
        backend: Backend,
        /// Print JSON rows instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Time and peak memory of the Panda policy's training step at a profile's size, on random
    /// data: to choose a batch that fits a machine before a long run.
    StepCost {
        /// A Panda profile (cpu, paper, smoke).
        #[arg(long, default_value = "cpu")]
        profile: String,
        /// Examples per step [default: the profile's batch_size]
        #[arg(long)]
        batch: Option<usize>,
        /// Steps timed (after one untimed).
        #[arg(long, default_value_t = 3)]
        steps: usize,
        #[arg(long, value_enum, default_value_t = Backend::Flex)]
        backend: Backend,
        /// Threads for the network [default: all cores]
        #[arg(long)]
        threads: Option<usize>,
    },
    /// The MuJoCo Franka Panda task suite: list, export, check and look at its tasks.
    Tasks {
        #[command(subcommand)]
        command: TasksCommand,
    },
}

#[derive(Debug, Subcommand)]
pub enum TasksCommand {
    /// List the tasks: name, what the scene holds, success condition.
    List {
        /// Print a JSON list of objects instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Write a task's randomised reset scene as standalone MJCF (with its reset keyframe).
    Show {
        task: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Run episodes of tasks (all when none is named) and count successes.
    Check {
        tasks: Vec<String>,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Evaluation seed: episode i is seeded eval_seed(seed, i), a stream no demo seed is in.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// expert, replay, idle or random; several, comma-separated, give a row each.
        #[arg(long, default_value = "expert", value_delimiter = ',')]
        policy: Vec<String>,
        /// Print a JSON list of objects (task, policy, episodes, successes, mean_steps, failed).
        #[arg(long)]
        json: bool,
        /// Episodes run at once [default: all cores]
        #[arg(long)]
        jobs: Option<usize>,
    },
    /// Draw what the policy sees at reset: the camera point cloud in 3-D, coloured by height.
    Snapshot {
        task: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        cloud: CloudArgs,
    },
    /// Draw an episode of the scripted expert from its seed: `--out F.gif` an animation of
    /// every `--every`-th step, `--out F.png` a strip of `--frames` frames.
    Render {
        task: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 2)]
        every: usize,
        #[arg(long, default_value_t = 8)]
        frames: usize,
        /// Draw the observation clouds even where MuJoCo's renderer runs.
        #[arg(long)]
        clouds: bool,
        #[command(flatten)]
        cloud: CloudArgs,
    },
    /// Collect the expert's demos of a task into a folder (parquet + demos.json).
    Demos {
        task: String,
        /// Training demos.
        #[arg(long, default_value_t = 100)]
        n: usize,
        /// Validation demos, kept after the training ones.
        #[arg(long, default_value_t = 10)]
        validation: usize,
        /// Demo seed: attempt i is seeded demo_seed(seed, i).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        cloud: CloudArgs,
        #[arg(long)]
        jobs: Option<usize>,
    },
}

/// How the observation clouds are made (the defaults are PointFlowMatch's).
#[derive(Debug, clap::Args)]
pub struct CloudArgs {
    /// Points in each cloud.
    #[arg(long, default_value_t = 4096)]
    points: usize,
    /// Pixels per camera side.
    #[arg(long, default_value_t = 128)]
    resolution: usize,
}

impl Command {
    pub fn run(self, registry: &Registry) -> Result<ExitCode, Failure> {
        match self {
            Command::Render { archive, cell, task, episode, out, every, frames, backend, clouds } => {
                let picture = crate::suites::panda::rollout::Picture::for_path(&out, every, frames)
                    .map_err(Failure::input)?;
                render(registry, &archive, (&cell, &task, episode), &out, picture, backend, clouds)
            }
            Command::StepCost { profile, batch, steps, backend, threads } => {
                step_cost(&profile, batch, steps, backend, threads)
            }
            Command::TaskLoss { archive, cells, batches, backend, json } => {
                task_loss(registry, &archive, &cells, batches, backend, json)
            }
            Command::Tasks { command } => tasks_command(command),
        }
    }
}

fn step_cost(
    profile: &str,
    batch: Option<usize>,
    steps: usize,
    backend: Backend,
    threads: Option<usize>,
) -> Result<ExitCode, Failure> {
    for (flag, v) in [("--batch", batch), ("--steps", Some(steps)), ("--threads", threads)] {
        if v == Some(0) {
            return Err(Failure::input(format!("{flag} must be at least 1")));
        }
    }
    let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let threads = threads.unwrap_or(cpus);
    let compute = Compute::new(backend, threads).map_err(Failure::input)?;
    let cost =
        crate::suites::panda::model::step_cost(profile, batch, steps, &compute).map_err(Failure::input)?;
    println!("{}", serde_json::to_string_pretty(&cost).expect("serialises"));
    Ok(ExitCode::SUCCESS)
}

fn tasks_command(command: TasksCommand) -> Result<ExitCode, Failure> {
    match command {
        TasksCommand::List { json } => list(json),
        TasksCommand::Show { task, seed, out } => show(&task, seed, &out),
        TasksCommand::Check { tasks: names, episodes, seed, policy, json, jobs } => {
            check(&names, episodes, seed, &policy, json, jobs)
        }
        TasksCommand::Snapshot { task, seed, out, cloud } => snapshot(&task, seed, &out, &cloud),
        TasksCommand::Render { task, seed, out, every, frames, clouds, cloud } => {
            render_scripted(&task, seed, &out, (every, frames), clouds, &cloud)
        }
        TasksCommand::Demos { task, n, validation, seed, out, cloud, jobs } => {
            demos(&task, (n, validation), seed, &out, &cloud, jobs)
        }
    }
}

fn list(json: bool) -> Result<ExitCode, Failure> {
    use tasks::suite;
    if json {
        let rows: Vec<serde_json::Value> = suite::TASKS
            .iter()
            .map(|t| {
                serde_json::json!({
                    "task": t.name(),
                    "holds": t.holds(),
                    "success": t.success_condition(),
                    "max_steps": t.max_steps(),
                    "yaw_range": t.spawn().yaw,
                })
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&rows).expect("json"));
    } else {
        for t in suite::TASKS {
            println!("{}\n  holds:   {}\n  success: {}", t.name(), t.holds(), t.success_condition());
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn show(task: &str, seed: u64, out: &Path) -> Result<ExitCode, Failure> {
    let t = find_task(task)?;
    let xml = panda::scene_xml(t, seed).map_err(|e| Failure::failed(e))?;
    write_out(out, xml.as_bytes())?;
    eprintln!("wrote {}", out.display());
    Ok(ExitCode::SUCCESS)
}

fn check(
    names: &[String],
    episodes: usize,
    seed: u64,
    policy: &[String],
    json: bool,
    jobs: Option<usize>,
) -> Result<ExitCode, Failure> {
    use tasks::suite;
    for p in policy {
        suite::policy::known(p).map_err(Failure::input)?;
    }
    if episodes == 0 {
        return Err(Failure::input("--episodes must be at least 1"));
    }
    let list: Vec<&'static dyn suite::Task> = if names.is_empty() {
        suite::TASKS.to_vec()
    } else {
        names.iter().map(|n| find_task(n)).collect::<Result<_, _>>()?
    };
    let pool = pool(jobs)?;
    let mut rows = Vec::new();
    for (t, p) in list.iter().flat_map(|t| policy.iter().map(move |p| (*t, p))) {
        let mut pol = suite::policy::scripted(p, t).map_err(|message| Failure { code: 1, message })?;
        let r = pool
            .install(|| suite::check(t, episodes, seed, pol.as_mut()))
            .map_err(|e| Failure { code: 1, message: format!("{}: {e}", t.name()) })?;
        if !json {
            eprint!(
                "{}",
                panda::check_table(std::slice::from_ref(&r))
                    .lines()
                    .nth(1)
                    .map(|l| format!("{l}\n"))
                    .unwrap_or_default()
            );
        }
        rows.push(r);
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows).expect("json"));
    } else {
        print!("{}", panda::check_table(&rows));
    }
    Ok(ExitCode::SUCCESS)
}

fn snapshot(task: &str, seed: u64, out: &Path, cloud: &CloudArgs) -> Result<ExitCode, Failure> {
    let t = find_task(task)?;
    let cfg = cloud_config(cloud)?;
    let png = panda::snapshot_png(t, seed, &cfg, (480, 380)).map_err(|e| Failure::failed(e))?;
    write_out(out, &png)?;
    eprintln!("wrote {}", out.display());
    Ok(ExitCode::SUCCESS)
}

fn render_scripted(
    task: &str,
    seed: u64,
    out: &Path,
    (every, frames): (usize, usize),
    clouds: bool,
    cloud: &CloudArgs,
) -> Result<ExitCode, Failure> {
    use crate::suites::panda::rollout;
    let t = find_task(task)?;
    let cfg = cloud_config(cloud)?;
    let picture = rollout::Picture::for_path(&out, every, frames).map_err(Failure::input)?;
    let drawing = || -> Result<Vec<u8>, panda::FilesError> {
        let run = rollout::scripted_episode(t, seed)?;
        let d = rollout::Drawn { seed, index: 0, success: run.record.success, states: &run.states };
        eprintln!("{task} seed {seed}, scripted expert: {}", outcome(run.record.success, run.record.steps));
        let (bytes, fallback) =
            rollout::draw(t, &format!("scripted expert: {task}, seed {seed}"), &d, picture, &cfg, !clouds)?;
        say_fallback(fallback);
        Ok(bytes)
    };
    let bytes = drawing().map_err(|e| Failure::failed(e))?;
    write_out(out, &bytes)?;
    eprintln!("wrote {}", out.display());
    Ok(ExitCode::SUCCESS)
}

fn demos(
    task: &str,
    (n, validation): (usize, usize),
    seed: u64,
    out: &Path,
    cloud: &CloudArgs,
    jobs: Option<usize>,
) -> Result<ExitCode, Failure> {
    let t = find_task(task)?;
    if n == 0 {
        return Err(Failure::input("--n must be at least 1"));
    }
    let cfg = tasks::suite::demos::DemoConfig { n, validation, seed, cloud: cloud_config(cloud)? };
    let pool = pool(jobs)?;
    let bar = indicatif::ProgressBar::new((n + validation) as u64);
    let t0 = std::time::Instant::now();
    let set = pool
        .install(|| tasks::suite::demos::collect(t, &cfg, &|k| bar.inc(k)))
        .map_err(|e| Failure::failed(e))?;
    bar.finish_and_clear();
    panda::write_demos(&out, &set).map_err(|e| Failure::failed(e))?;
    let steps: usize = set.episodes.iter().map(|e| e.steps.len()).sum();
    eprintln!(
        "{}: kept {} demos ({steps} steps), {} failed attempts, {:.1} s -> {}",
        t.name(),
        set.episodes.len(),
        set.failed.len(),
        t0.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(ExitCode::SUCCESS)
}

fn find_task(name: &str) -> Result<&'static dyn tasks::suite::Task, Failure> {
    tasks::suite::find(name).map_err(Failure::input)
}

fn pool(jobs: Option<usize>) -> Result<rayon::ThreadPool, Failure> {
    if jobs == Some(0) {
        return Err(Failure::input("--jobs must be at least 1"));
    }
    let mut b = rayon::ThreadPoolBuilder::new();
    if let Some(j) = jobs {
        b = b.num_threads(j);
    }
    b.build().map_err(|e| Failure { code: 1, message: format!("cannot start the worker threads: {e}") })
}

fn cloud_config(&CloudArgs { points, resolution }: &CloudArgs) -> Result<tasks::sim::CloudConfig, Failure> {
    if points == 0 {
        return Err(Failure::input("--points must be at least 1"));
    }
    if !(8..=1024).contains(&resolution) {
        return Err(Failure::input(format!("--resolution must be between 8 and 1024, got {resolution}")));
    }
    Ok(tasks::sim::CloudConfig { points, resolution, ..Default::default() })
}

/// Says that MuJoCo's renderer did not open and the clouds were drawn instead.
fn say_fallback(why: Option<String>) {
    if let Some(why) = why {
        eprintln!("MuJoCo's renderer is not available here ({why}): drawing the observation clouds");
    }
}

/// "success in 41 control steps", "failure after 200 control steps".
fn outcome(success: bool, steps: usize) -> String {
    if success {
        format!("success in {steps} control steps")
    } else {
        format!("failure after {steps} control steps")
    }
}

/// `render`: the cell from the archive's plan, its weights (checked against their record),
/// the episode simulated again and drawn.
fn render(
    registry: &Registry,
    archive: &Path,
    (id, task, episode): (&str, &str, u64),
    out: &Path,
    picture: crate::suites::panda::rollout::Picture,
    backend: Backend,
    clouds: bool,
) -> Result<ExitCode, Failure> {
    use crate::suites::panda::{model, rollout};
    let a = Archive::new(archive);
    let m = a.open_verified().map_err(Failure::archive)?;
    let (_, p) = slurm::replan(&slurm::Submission::of_manifest(&m), registry).map_err(Failure::slurm)?;
    let cell = p
        .cell(id)
        .ok_or_else(|| Failure::input(format!("{}: no cell {id} in its plan", archive.display())))?;
    if cell.suite != "panda" || cell.is_data() {
        return Err(Failure::input(format!("{id} is not a Panda model cell: {}", engine::describe(cell))));
    }
    let n = cell.full_settings.get(key::EVAL_EPISODES) as u64;
    if episode >= n {
        return Err(Failure::input(format!(
            "--episode {episode}: the cell evaluated episodes 0 to {}",
            n - 1
        )));
    }
    let trained = a.read_trained(&cell.train_id).map_err(Failure::input)?.ok_or_else(|| {
        Failure::input(format!(
            "{}: the weights of {id} (models/{}.safetensors) are not there; a light archive keeps none, run its spec again",
            archive.display(),
            cell.train_id
        ))
    })?;
    let compute = Compute::new(backend, 1).map_err(Failure::input)?;
    let run = model::rerun_episode(cell, &trained.checkpoint, task, episode, &compute)
        .map_err(|e| Failure::failed(e))?;
    let recorded = rollout::recorded(&a, id, task, episode).map_err(Failure::archive)?;
    eprintln!(
        "{} on {task}, episode {episode}: {} (recorded: {})",
        cell.job.label(),
        outcome(run.record.success, run.record.steps),
        recorded.map_or("none".into(), |(ok, steps)| outcome(ok, steps as usize))
    );
    let d = rollout::Drawn {
        seed: run.record.seed,
        index: episode,
        success: run.record.success,
        states: &run.states,
    };
    let title = format!("{}: {task}, episode {episode}", cell.job.label());
    let cfg = crate::suites::panda::cloud_config(&cell.full_settings);
    let t = tasks::suite::find(task).map_err(Failure::input)?;
    let (bytes, fallback) =
        rollout::draw(t, &title, &d, picture, &cfg, !clouds).map_err(|e| Failure::failed(e))?;
    say_fallback(fallback);
    write_out(out, &bytes)?;
    eprintln!("wrote {}", out.display());
    Ok(ExitCode::SUCCESS)
}

/// One model's validation loss on one of its tasks ([`task_loss`]).
#[derive(Debug, serde::Serialize)]
struct TaskLoss {
    cell: String,
    model: String,
    seed: Option<u64>,
    variant: String,
    task: String,
    loss: f64,
    /// The task's expert's loss on the same examples (its own task), when it was scored.
    expert_loss: Option<f64>,
}

fn task_loss(
    registry: &Registry,
    archive: &Path,
    ids: &[String],
    batches: usize,
    backend: Backend,
    json: bool,
) -> Result<ExitCode, Failure> {
    use crate::core::plan::DepKind;
    use crate::suites::panda::model;
    if batches == 0 {
        return Err(Failure::input("--batches must be at least 1"));
    }
    let a = Archive::new(archive);
    let m = a.open_verified().map_err(Failure::archive)?;
    let (_, p) = slurm::replan(&slurm::Submission::of_manifest(&m), registry).map_err(Failure::slurm)?;
    let here = |c: &&crate::core::plan::Cell| a.cell(&c.id).checkpoint_path().is_file();
    // Each student's row beside its task's expert's: the expert it depends on, or (naive,
    // which has none) the plan's expert of the task on the same demos and seed whose
    // settings agree with the student's wherever both have them.
    let expert_of = |c: &crate::core::plan::Cell, task: &str| {
        let dep = |kind| c.dependencies.iter().find(|d| d.kind == kind && d.task == task);
        if let Some(d) = dep(DepKind::Expert) {
            return Some(d.id.clone());
        }
        let demos = dep(DepKind::Data)?;
        p.cells
            .iter()
            .filter(|e| matches!(&e.job, crate::core::method::Job::Expert { task: t } if t == task))
            .filter(|e| e.seed == c.seed && e.dependencies.first().is_some_and(|d| d.id == demos.id))
            .find(|e| e.settings.iter().all(|(k, v)| c.settings.get(k).is_none_or(|w| w == v)))
            .map(|e| e.id.clone())
    };
    let mut cells: Vec<&crate::core::plan::Cell> = if ids.is_empty() {
        p.cells.iter().filter(|c| c.suite == "panda" && !c.is_data()).filter(here).collect()
    } else {
        ids.iter()
            .map(|id| {
                let c = p.cell(id).ok_or_else(|| {
                    Failure::input(format!("{}: no cell {id} in its plan", archive.display()))
                })?;
                if c.suite != "panda" || c.is_data() {
                    return Err(Failure::input(format!(
                        "{id} is not a Panda model cell: {}",
                        engine::describe(c)
                    )));
                }
                Ok(c)
            })
            .collect::<Result<_, _>>()?
    };
    if !ids.is_empty() {
        // A student named alone is scored beside its tasks' experts whose weights are here,
        // so that its ratio column is filled; the cells in plan order.
        let mut wanted: std::collections::BTreeSet<&str> = cells.iter().map(|c| c.id.as_str()).collect();
        let experts: Vec<String> = cells
            .iter()
            .filter(|c| !c.is_expert())
            .flat_map(|c| c.tasks.iter().filter_map(|t| expert_of(c, &t.name)))
            .collect();
        wanted.extend(experts.iter().filter_map(|e| p.cell(e)).filter(here).map(|c| c.id.as_str()));
        cells = p.cells.iter().filter(|c| wanted.contains(c.id.as_str())).collect();
    }
    if cells.is_empty() {
        return Err(Failure::input(format!(
            "{}: no model cell has its weights here (a light archive keeps only some; run its spec again)",
            archive.display()
        )));
    }
    let compute = Compute::new(backend, std::thread::available_parallelism().map_or(1, |n| n.get()))
        .map_err(Failure::input)?;
    let mut demos: std::collections::BTreeMap<String, Vec<panda::DemoRows>> = Default::default();
    let mut rows = Vec::new();
    for c in &cells {
        // Its weights and its demo cells, each checked against its record before it is read.
        let checked = |id: &str| a.check_dependency(id, &m.pruned).map(|_| a.cell(id));
        let dir = checked(&c.id).map_err(|e| Failure::input(format!("{}: {e}", c.id)))?;
        let weights = dir.read_checkpoint().map_err(Failure::archive)?;
        let mut per_task = Vec::new();
        for t in &c.tasks {
            let dep = c
                .dependencies
                .iter()
                .find(|d| d.kind == DepKind::Data && d.task == t.name)
                .ok_or_else(|| Failure::input(format!("{}: no demo cell for {}", c.id, t.name)))?;
            if !demos.contains_key(&dep.id) {
                // A light archive's demos are pruned: then a whole copy in an archive beside
                // it (one a run would copy from, its files checked against its records).
                let d = match checked(&dep.id) {
                    Ok(d) => d,
                    Err(e) => engine::whole_copy(&dep.id, &engine::default_sources(archive))
                        .map(|src| src.cell(&dep.id))
                        .ok_or_else(|| {
                            Failure::input(format!(
                                "demos of {} ({}): {e}, and no archive beside it holds them whole; \
                                 `run` its spec to rebuild them",
                                t.name, dep.id
                            ))
                        })?,
                };
                demos.insert(dep.id.clone(), panda::read_demos(&d.0).map_err(Failure::archive)?);
            }
            per_task.push(dep.id.clone());
        }
        let per_task: Vec<&[panda::DemoRows]> = per_task.iter().map(|id| demos[id].as_slice()).collect();
        eprintln!("scoring {} on {} task(s)", engine::describe(c), c.tasks.len());
        let losses =
            model::task_losses(c, &weights, &per_task, batches, compute.plain()).map_err(Failure::failed)?;
        for (t, loss) in c.tasks.iter().zip(losses) {
            rows.push(TaskLoss {
                cell: c.id.clone(),
                model: c.job.label(),
                seed: c.seed,
                variant: c.variant_label.clone(),
                task: t.name.clone(),
                loss,
                expert_loss: None,
            });
        }
    }
    let cell_of = |r: &TaskLoss| p.cell(&r.cell).expect("scored cells are the plan's");
    let own: std::collections::BTreeMap<String, f64> =
        rows.iter().filter(|r| cell_of(r).is_expert()).map(|r| (r.cell.clone(), r.loss)).collect();
    for r in rows.iter_mut() {
        let c = cell_of(r);
        r.expert_loss = if c.is_expert() {
            Some(r.loss)
        } else {
            expert_of(c, &r.task).and_then(|e| own.get(&e).copied())
        };
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows).expect("serialises"));
    } else {
        println!(
            "{:<17} {:<30} {:>4} {:<24} {:>10} {:>10} {:>7}  variant",
            "cell", "model", "seed", "task", "loss", "expert", "ratio"
        );
        for r in &rows {
            let seed = r.seed.map_or("-".into(), |s| s.to_string());
            let (e, ratio) = match r.expert_loss {
                Some(e) => (format!("{e:.5}"), format!("{:.3}", r.loss / e)),
                None => ("-".into(), "-".into()),
            };
            let variant = if r.variant.is_empty() { "-" } else { r.variant.as_str() };
            println!(
                "{:<17} {:<30} {:>4} {:<24} {:>10.5} {:>10} {:>7}  {variant}",
                r.cell, r.model, seed, r.task, r.loss, e, ratio
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn write_out(path: &Path, bytes: &[u8]) -> Result<(), Failure> {
    crate::core::archive::atomic_write(path, bytes).map_err(Failure::archive)
}
