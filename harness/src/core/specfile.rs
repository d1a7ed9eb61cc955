//! Reading a sweep spec: YAML, parsed into raw serde structs (`deny_unknown_fields`,
//! every value with its location), then validated into a resolved [`Spec`].
//!
//! One parser for every suite: the common fields (name, suite, profile, tasks / task_sets /
//! k, methods, lambda, lambda_schedules, seeds, settings, grid, zip) are validated here, the
//! same way for all; the suite reads its `tasks:` entries and contributes its settings rows.
//! Every error names `FILE:LINE:COL`, says what is wrong and what was expected. Nothing here
//! writes anything.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use serde::Deserialize;
use serde_saphyr::{Location, Spanned};

use super::method::MethodName;
use super::settings::{self, Scalar, Settings, Table, Value};
use super::spec::{Ctx, Exclude, Spec, SpecError, TaskDef, TaskEntry, Variant, valid_name};
use super::suite::Registry;
use crate::learn::lambda::LambdaSchedule;

/// One value of an `exclude:` entry: an axis's value, or `k`'s list of sizes.
#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum ExcludeValue {
    Sizes(Vec<Spanned<i64>>),
    One(Scalar),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(clippy::type_complexity)] // the shape of the YAML, spans included
struct RawSpec {
    name: Spanned<String>,
    #[serde(default)]
    description: Option<String>,
    #[serde(default)]
    suite: Option<Spanned<String>>,
    #[serde(default)]
    profile: Option<Spanned<String>>,
    #[serde(default)]
    tasks: Option<Spanned<Vec<Spanned<TaskEntry>>>>,
    #[serde(default)]
    task_sets: Option<Spanned<Vec<Spanned<Vec<Spanned<String>>>>>>, // [[a, b], ...]
    #[serde(default)]
    k: Option<Spanned<Vec<Spanned<i64>>>>,
    #[serde(default)]
    methods: Option<Spanned<Vec<Spanned<String>>>>,
    #[serde(default)]
    lambda: Option<Spanned<Vec<Spanned<f64>>>>,
    #[serde(default)]
    lambda_schedules: Option<Spanned<Vec<Spanned<LambdaSchedule>>>>,
    #[serde(default)]
    seeds: Option<Spanned<Vec<Spanned<i64>>>>,
    #[serde(default)]
    settings: Option<BTreeMap<String, Spanned<Scalar>>>,
    #[serde(default)]
    grid: Option<BTreeMap<String, Spanned<Vec<Spanned<Scalar>>>>>,
    #[serde(default)]
    zip: Option<BTreeMap<String, Spanned<Vec<Spanned<Scalar>>>>>,
    #[serde(default)]
    exclude: Option<Spanned<Vec<Spanned<BTreeMap<String, Spanned<ExcludeValue>>>>>>,
}

fn yaml_options() -> serde_saphyr::Options {
    let mut budget = serde_saphyr::Budget::default();
    // A sweep spec is small; these bounds stop alias bombs and runaway documents early.
    budget.max_events = 100_000;
    budget.max_aliases = 1_000;
    budget.max_anchors = 1_000;
    budget.max_nodes = 50_000;
    budget.max_depth = 32;
    let mut options = serde_saphyr::Options::default();
    options.budget = Some(budget);
    options.duplicate_keys = serde_saphyr::DuplicateKeyPolicy::Error;
    options
}

/// Reads and validates the spec at `path` against the suites of `registry`.
pub fn load(path: &Path, registry: &Registry) -> Result<Spec, SpecError> {
    load_with_profile(path, registry, None)
}

/// [`load`], with `profile` (the command line's `--profile`) in place of the file's own.
pub fn load_with_profile(path: &Path, registry: &Registry, profile: Option<&str>) -> Result<Spec, SpecError> {
    let ctx = Ctx { file: path };
    let text = std::fs::read_to_string(path).map_err(|e| ctx.top(format!("cannot read the spec: {e}")))?;
    parse_with_profile(&text, path, registry, profile)
}

/// Validates `text` as the spec of `path` (the path is used in messages only).
pub fn parse(text: &str, path: &Path, registry: &Registry) -> Result<Spec, SpecError> {
    parse_with_profile(text, path, registry, None)
}

/// [`parse`] with a profile that overrides the file's.
pub fn parse_with_profile(
    text: &str,
    path: &Path,
    registry: &Registry,
    profile: Option<&str>,
) -> Result<Spec, SpecError> {
    let ctx = Ctx { file: path };
    if text.lines().all(|l| l.trim().is_empty() || l.trim_start().starts_with('#')) {
        return Err(ctx.top("the spec is empty; expected a mapping with at least `name`"));
    }
    let raw: RawSpec = serde_saphyr::from_str_with_options(text, yaml_options()).map_err(|e| {
        let loc = e.location().unwrap_or(Location::UNKNOWN);
        let msg = e.without_snippet().to_string();
        let msg = msg.trim().lines().next().unwrap_or("not a valid spec").to_string();
        ctx.at(
            loc,
            format!("{msg} (expected a spec mapping: name, suite, methods, seeds, ...; see docs/sweeps.md)"),
        )
    })?;
    resolve(raw, text, &ctx, registry, profile)
}

/// The check every list of a spec shares: a list that is given is not empty.
fn nonempty<'a, T>(
    ctx: &Ctx<'_>,
    list: &'a Spanned<Vec<T>>,
    what: &str,
    expected: &str,
) -> Result<&'a [T], SpecError> {
    if list.value.is_empty() {
        return Err(ctx.at(list.referenced, format!("`{what}` is empty; expected {expected}")));
    }
    Ok(&list.value)
}

fn resolve(
    raw: RawSpec,
    text: &str,
    ctx: &Ctx<'_>,
    registry: &Registry,
    profile_flag: Option<&str>,
) -> Result<Spec, SpecError> {
    // name
    if !valid_name(&raw.name.value) {
        return Err(ctx.at(
            raw.name.referenced,
            format!("spec name {:?} is not valid; expected letters a-z, digits, `_` or `-`", raw.name.value),
        ));
    }
    // suite (the registry's first when none is named)
    let suite = match &raw.suite {
        None => {
            registry.all().first().copied().ok_or_else(|| ctx.top("no `suite` given and no default suite"))?
        }
        Some(s) => registry.get(&s.value).ok_or_else(|| {
            ctx.at(
                s.referenced,
                format!("unknown suite {:?}; expected one of {}", s.value, registry.names().join(", ")),
            )
        })?,
    };
    let table = Table { learning: !suite.methods().is_empty(), suite: suite.settings() };
    // profile: one of the suite's, its first when none is named.
    let profiles = suite.profiles();
    let names = || profiles.iter().map(|q| format!("`{}`", q.name)).collect::<Vec<_>>().join(", ");
    let profile = match (profile_flag, &raw.profile) {
        (Some(flag), _) => profiles.iter().find(|q| q.name == flag).ok_or_else(|| {
            ctx.top(format!(
                "unknown profile {flag:?} (from --profile) for suite {}; expected one of {}",
                suite.name(),
                names()
            ))
        })?,
        (None, None) => &profiles[0],
        (None, Some(p)) => profiles.iter().find(|q| q.name == p.value).ok_or_else(|| {
            ctx.at(p.referenced, format!("unknown profile {:?}; expected one of {}", p.value, names()))
        })?,
    };
    // tasks: the suite reads each entry; names are unique.
    let tasks: Vec<TaskDef> =
        match raw.tasks.as_ref().map(|l| nonempty(ctx, l, "tasks", "at least one task")).transpose()? {
            None => suite.default_tasks(),
            Some(list) => {
                let mut out: Vec<TaskDef> = Vec::new();
                for entry in list {
                    let t = suite.task(entry, ctx)?;
                    if out.iter().any(|o| o.name == t.name) {
                        return Err(ctx.at(entry.referenced, format!("task {:?} is listed twice", t.name)));
                    }
                    out.push(t);
                }
                out
            }
        };
    // task sets: named sets, or the first K tasks, or all of them.
    let task_sets: Vec<Vec<usize>> = match (&raw.task_sets, &raw.k) {
        (Some(_), Some(k)) => {
            return Err(ctx.at(k.referenced, "give either `task_sets` or `k`, not both"));
        }
        (Some(sets), None) => {
            let mut out = Vec::new();
            for set in nonempty(ctx, sets, "task_sets", "at least one list of task names")? {
                if set.value.is_empty() {
                    return Err(
                        ctx.at(set.referenced, "a task set is empty; expected at least one task name")
                    );
                }
                let mut ids = Vec::new();
                for name in &set.value {
                    let Some(i) = tasks.iter().position(|t| t.name == name.value) else {
                        let known: Vec<&str> = tasks.iter().map(|t| t.name.as_str()).collect();
                        return Err(ctx.at(
                            name.referenced,
                            format!("unknown task {:?}; expected one of {}", name.value, known.join(", ")),
                        ));
                    };
                    if ids.contains(&i) {
                        return Err(ctx.at(
                            name.referenced,
                            format!("task {:?} appears twice in this set", name.value),
                        ));
                    }
                    ids.push(i);
                }
                out.push(ids);
            }
            out
        }
        (None, Some(ks)) => {
            let mut out: Vec<Vec<usize>> = Vec::new();
            for k in nonempty(ctx, ks, "k", "at least one task-set size")? {
                if k.value < 1 || k.value as usize > tasks.len() {
                    return Err(ctx.at(
                        k.referenced,
                        format!(
                            "k = {} is out of range; expected 1 to {} (the number of tasks)",
                            k.value,
                            tasks.len()
                        ),
                    ));
                }
                let set: Vec<usize> = (0..k.value as usize).collect();
                if out.contains(&set) {
                    return Err(ctx.at(k.referenced, format!("k = {} is listed twice", k.value)));
                }
                // As the paper: the first K tasks in order (its 8, then 8 more for K = 16).
                out.push(set);
            }
            out
        }
        (None, None) => vec![(0..tasks.len()).collect()],
    };
    // methods: what the suite trains.
    let offered: Vec<&str> = suite.methods().iter().map(|m| m.as_str()).collect();
    let mut methods = Vec::new();
    if let Some(list) = &raw.methods {
        for m in
            nonempty(ctx, list, "methods", "at least one of expert, naive, amalgamation, target, velocity")?
        {
            let Some(name) = MethodName::ALL.into_iter().find(|n| n.as_str() == m.value) else {
                return Err(ctx.at(
                    m.referenced,
                    format!(
                        "unknown method {:?}; expected one of expert, naive, amalgamation, target, velocity",
                        m.value
                    ),
                ));
            };
            if !suite.methods().contains(&name) {
                let what = if offered.is_empty() {
                    format!(
                        "the {} suite trains no method yet (a spec of it plans its data cells only; leave `methods` out)",
                        suite.name()
                    )
                } else {
                    format!("the {} suite trains {}", suite.name(), offered.join(", "))
                };
                return Err(ctx.at(
                    m.referenced,
                    format!("method {:?} does not run on the {} suite: {what}", m.value, suite.name()),
                ));
            }
            if methods.contains(&name) {
                return Err(ctx.at(m.referenced, format!("method {:?} is listed twice", m.value)));
            }
            methods.push(name);
        }
    } else if !offered.is_empty() && suite.data().is_none() {
        // (A suite with data cells plans just those when no method is named.)
        return Err(ctx.top(format!("missing `methods`; expected a list of {}", offered.join(", "))));
    }
    // lambdas
    let mut lambdas = Vec::new();
    if let Some(ls) = &raw.lambda {
        for l in nonempty(ctx, ls, "lambda", "numbers in [0, 1]")? {
            if !(0.0..=1.0).contains(&l.value) {
                return Err(
                    ctx.at(l.referenced, format!("lambda must be a number in [0, 1], got {}", l.value))
                );
            }
            let s = LambdaSchedule::Constant { value: l.value };
            if lambdas.contains(&s) {
                return Err(ctx.at(l.referenced, format!("lambda {} is listed twice", l.value)));
            }
            lambdas.push(s);
        }
    }
    if let Some(ss) = &raw.lambda_schedules {
        for s in nonempty(ctx, ss, "lambda_schedules", "schedules such as {kind: linear, start: 1, end: 0}")?
        {
            for (what, x) in s.value.parameters() {
                if !(0.0..=1.0).contains(&x) {
                    return Err(ctx.at(
                        s.referenced,
                        format!("schedule parameter `{what}` must be in [0, 1], got {x}"),
                    ));
                }
            }
            if lambdas.contains(&s.value) {
                return Err(ctx.at(s.referenced, "this lambda schedule is listed twice"));
            }
            lambdas.push(s.value);
        }
    }
    if methods.contains(&MethodName::Velocity) && lambdas.is_empty() {
        // The paper's setting.
        lambdas.push(LambdaSchedule::Constant { value: 0.5 });
    }
    if !methods.contains(&MethodName::Velocity) && !lambdas.is_empty() {
        let loc =
            raw.lambda.as_ref().map(|l| l.referenced).or(raw.lambda_schedules.as_ref().map(|l| l.referenced));
        return Err(ctx.at(loc.unwrap_or(Location::UNKNOWN), "lambda values are given but `velocity` is not among the methods; expected `velocity` in `methods`"));
    }
    // seeds: training seeds, for suites that train.
    let mut seeds = Vec::new();
    match (&raw.seeds, methods.is_empty()) {
        (Some(list), true) => {
            return Err(ctx.at(
                list.referenced,
                "`seeds` are training seeds and this spec trains no method; expected no `seeds` (data cells have their own seed setting)",
            ));
        }
        (None, false) => return Err(ctx.top("missing `seeds`; expected a list of seeds >= 0")),
        (None, true) => {}
        (Some(list), false) => {
            for s in nonempty(ctx, list, "seeds", "at least one seed >= 0")? {
                if s.value < 0 {
                    return Err(
                        ctx.at(s.referenced, format!("seed must be an integer >= 0, got {}", s.value))
                    );
                }
                if seeds.contains(&(s.value as u64)) {
                    return Err(ctx.at(s.referenced, format!("seed {} is listed twice", s.value)));
                }
                seeds.push(s.value as u64);
            }
        }
    }
    // settings: profile, then `settings`, then the axes.
    let mut base = Settings::of_profile(table, profile);
    let mut given = BTreeSet::new();
    for (key, v) in raw.settings.iter().flatten() {
        let def = setting_def(ctx, table, suite.name(), key, v.referenced)?;
        let value = settings::check(def, &v.value).map_err(|m| ctx.at(v.referenced, m))?;
        base.set(def.name, value);
        given.insert(def.name);
    }
    let (axes, variants) =
        expand_axes(ctx, table, suite.name(), &base, &given, raw.grid.as_ref(), raw.zip.as_ref())?;
    for v in &variants {
        if let Err(c) = suite.check(&v.settings) {
            // At the first of the settings involved that the spec sets itself.
            let at = c.names.iter().find_map(|name| {
                let set = |m: &BTreeMap<String, Spanned<Scalar>>| {
                    m.iter().find(|(k, _)| k == name).map(|(_, v)| v.referenced)
                };
                let swept = |m: &Axes| m.iter().find(|(k, _)| k == name).map(|(_, v)| v.referenced);
                raw.settings
                    .as_ref()
                    .and_then(set)
                    .or_else(|| raw.grid.as_ref().and_then(swept))
                    .or_else(|| raw.zip.as_ref().and_then(swept))
            });
            let message =
                if v.axes.is_empty() { c.message } else { format!("{} (at {})", c.message, v.label()) };
            return Err(match at.or(raw.profile.as_ref().map(|p| p.referenced)) {
                Some(loc) => ctx.at(loc, message),
                None => ctx.top(message),
            });
        }
    }
    let sizes: Vec<usize> = task_sets.iter().map(Vec::len).collect();
    let exclude = match &raw.exclude {
        None => Vec::new(),
        Some(list) => parse_exclude(ctx, table, list, &axes, &variants, &sizes)?,
    };
    Ok(Spec {
        name: raw.name.value,
        description: raw.description,
        suite: suite.name(),
        profile: profile.name.to_string(),
        tasks,
        task_sets,
        methods,
        lambdas,
        seeds,
        axes,
        variants,
        exclude,
        source: text.to_string(),
        path: ctx.file.to_path_buf(),
    })
}

fn setting_def(
    ctx: &Ctx<'_>,
    table: Table,
    suite: &str,
    key: &str,
    loc: Location,
) -> Result<&'static settings::SettingDef, SpecError> {
    table.def(key).ok_or_else(|| {
        ctx.at(
            loc,
            format!(
                "unknown setting `{key}` for the {suite} suite; expected one of {}",
                table.names().join(", ")
            ),
        )
    })
}

/// `exclude:`'s entries, each checked at its line: a key is `k` (a list of the spec's task
/// set sizes) or a swept setting (one of its values).
fn parse_exclude(
    ctx: &Ctx<'_>,
    table: Table,
    list: &Spanned<Vec<Spanned<BTreeMap<String, Spanned<ExcludeValue>>>>>,
    axes: &[&'static str],
    variants: &[Variant],
    sizes: &[usize],
) -> Result<Vec<Exclude>, SpecError> {
    let mut out = Vec::new();
    for entry in &list.value {
        if entry.value.is_empty() {
            return Err(ctx.at(
                entry.referenced,
                "an empty `exclude` entry; expected `k` or swept settings with a value",
            ));
        }
        let mut x = Exclude { axes: BTreeMap::new(), k: None };
        for (key, v) in &entry.value {
            match (key.as_str(), &v.value) {
                ("k", ExcludeValue::Sizes(ks)) => {
                    let mut got = Vec::new();
                    for k in ks {
                        if k.value < 1 || !sizes.contains(&(k.value as usize)) {
                            return Err(ctx.at(
                                entry.referenced,
                                format!(
                                    "no task set of {} tasks in this spec; expected one of {sizes:?}",
                                    k.value
                                ),
                            ));
                        }
                        got.push(k.value as usize);
                    }
                    x.k = Some(got);
                }
                ("k", ExcludeValue::One(_)) => {
                    return Err(
                        ctx.at(entry.referenced, "`k` in `exclude` is a list of task set sizes, e.g. [2, 4]")
                    );
                }
                (name, ExcludeValue::One(raw)) => {
                    let Some(&axis) = axes.iter().find(|a| **a == name) else {
                        return Err(ctx.at(
                            entry.referenced,
                            format!(
                                "`{name}` is not swept by `grid` or `zip`; expected `k` or one of {axes:?}"
                            ),
                        ));
                    };
                    let def = table.def(axis).expect("an axis is a row");
                    let value = settings::check(def, raw).map_err(|m| ctx.at(entry.referenced, m))?;
                    if !variants.iter().any(|var| var.axes.get(axis) == Some(&value)) {
                        return Err(ctx.at(
                            entry.referenced,
                            format!("`{name}` never takes the value {raw} in this spec"),
                        ));
                    }
                    x.axes.insert(axis, value);
                }
                (name, ExcludeValue::Sizes(_)) => {
                    return Err(ctx
                        .at(entry.referenced, format!("`{name}` in `exclude` takes one value, not a list")));
                }
            }
        }
        out.push(x);
    }
    Ok(out)
}

type Axes = BTreeMap<String, Spanned<Vec<Spanned<Scalar>>>>;

/// A validated axis: the setting, where its list is, its values.
type Axis = (&'static str, Location, Vec<Value>);

fn axis_values(
    ctx: &Ctx<'_>,
    table: Table,
    suite: &str,
    axes: Option<&Axes>,
) -> Result<Vec<Axis>, SpecError> {
    let mut out = Vec::new();
    for (key, list) in axes.into_iter().flatten() {
        let def = setting_def(ctx, table, suite, key, list.referenced)?;
        if list.value.is_empty() {
            return Err(
                ctx.at(list.referenced, format!("axis `{key}` is empty; expected at least one value"))
            );
        }
        let mut values = Vec::new();
        for v in &list.value {
            values.push(settings::check(def, &v.value).map_err(|m| ctx.at(v.referenced, m))?);
        }
        out.push((def.name, list.referenced, values));
    }
    Ok(out)
}

/// `grid`: the product of its axes; `zip`: its axes side by side (equal lengths); the two
/// combine as a product.
fn expand_axes(
    ctx: &Ctx<'_>,
    table: Table,
    suite: &str,
    base: &Settings,
    given: &BTreeSet<&'static str>,
    grid: Option<&Axes>,
    zip: Option<&Axes>,
) -> Result<(Vec<&'static str>, Vec<Variant>), SpecError> {
    let grid = axis_values(ctx, table, suite, grid)?;
    let zip = axis_values(ctx, table, suite, zip)?;
    let names: BTreeSet<&'static str> = grid.iter().chain(&zip).map(|a| a.0).collect();
    let mut seen = BTreeSet::new();
    for (name, loc, _) in grid.iter().chain(&zip) {
        if given.contains(name) {
            return Err(ctx.at(
                *loc,
                format!("setting `{name}` is both set in `settings` and swept here; expected it in one"),
            ));
        }
        if !seen.insert(*name) {
            return Err(ctx.at(
                *loc,
                format!("setting `{name}` is swept in both `grid` and `zip`; expected it in one"),
            ));
        }
    }
    if let Some((_, _, first)) = zip.first() {
        for (name, l, vals) in &zip {
            if vals.len() != first.len() {
                return Err(ctx.at(
                    *l,
                    format!(
                        "zip axis `{name}` has {} values but the first has {}; expected equal lengths",
                        vals.len(),
                        first.len()
                    ),
                ));
            }
        }
    }
    let mut points: Vec<BTreeMap<&'static str, Value>> = vec![BTreeMap::new()];
    for (name, _, vals) in &grid {
        points = points
            .into_iter()
            .flat_map(|p| {
                vals.iter().map(move |v| {
                    let mut q = p.clone();
                    q.insert(*name, *v);
                    q
                })
            })
            .collect();
    }
    if let Some((_, _, first)) = zip.first() {
        let rows: Vec<BTreeMap<&'static str, Value>> =
            (0..first.len()).map(|i| zip.iter().map(|(name, _, vals)| (*name, vals[i])).collect()).collect();
        points = points
            .into_iter()
            .flat_map(|p| {
                rows.iter().map(move |r| {
                    let mut q = p.clone();
                    q.extend(r.iter().map(|(k, v)| (*k, *v)));
                    q
                })
            })
            .collect();
    }
    let variants = points
        .into_iter()
        .map(|axes| {
            let mut settings = base.clone();
            for (k, v) in &axes {
                settings.set(k, *v);
            }
            Variant { settings, axes }
        })
        .collect();
    Ok((names.into_iter().collect(), variants))
}
