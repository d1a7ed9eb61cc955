//! What each model of a Panda archive trained for and how far it got, from the archive
//! alone: its steps, size (parameters and multiply-adds per decision, from its settings in
//! the manifest's plan) and convergence (from `panda_curves`).
//!
//! - `training.md` / `training.csv`: one row per model cell.
//! - `curves.csv`: every logged training and validation loss, per model cell.
//! - [`improving_note`]: the line `success_table.md` carries under its title when a compared
//!   model was still improving when its training stopped.
//!
//! A model is *still improving* when its validation loss (its training loss without
//! validation demos) fell by more than [`STILL_IMPROVING`] over the last fifth of its
//! training: the mean of its last three logs against the mean of the three logs nearest
//! 80% of its steps. Every number is a function of the archive (no timings), so the files
//! regenerate to the same bytes.

use std::collections::{BTreeMap, BTreeSet};

use super::key;
use super::model::net_config;
use crate::core::archive::ArchiveError;
use crate::core::method::MethodName;
use crate::core::report::frame::{self, ModelKey};
use crate::core::report::{ReportFile, csv_field, display_name};
use crate::core::settings::{Scalar, Settings, check};
use crate::core::suite::ReportView;

/// A model whose loss fell by more than this fraction over the last fifth of its training
/// is marked as still improving.
pub const STILL_IMPROVING: f64 = 0.05;

/// A net's size: parameters and multiply-adds per decision (one encoding of the
/// observation, then the sampler's U-Net passes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Size {
    pub parameters: u64,
    pub macs: u64,
}

/// How a training ended: its steps, the curve judged (`validation` or `training`), its
/// last logged loss, and its relative drop over the last fifth (none with fewer than six
/// logs).
#[derive(Debug, Clone, PartialEq)]
pub struct Convergence {
    pub steps: u64,
    pub split: &'static str,
    pub final_loss: f64,
    pub drop: Option<f64>,
}

impl Convergence {
    pub fn improving(&self) -> bool {
        self.drop.is_some_and(|d| d > STILL_IMPROVING)
    }
}

/// The relative drop of `curve` (`(step, loss)` in step order) over the last fifth of
/// `steps`: `1 - mean(last three) / mean(the three nearest 0.8 steps)`.
pub fn last_fifth_drop(curve: &[(f64, f64)], steps: f64) -> Option<f64> {
    if curve.len() < 6 {
        return None;
    }
    let mean = |xs: &[(f64, f64)]| xs.iter().map(|p| p.1).sum::<f64>() / xs.len() as f64;
    let last = mean(&curve[curve.len() - 3..]);
    let at = 0.8 * steps;
    let mut near: Vec<(f64, f64)> = curve.to_vec();
    // Nearest first; of two as near, the earlier step (a stable, documented choice).
    near.sort_by(|a, b| (a.0 - at).abs().total_cmp(&(b.0 - at).abs()).then(a.0.total_cmp(&b.0)));
    let before = mean(&near[..3]);
    (before > 0.0).then(|| 1.0 - last / before)
}

/// A model cell's training curves, by split, in step order.
#[derive(Debug, Default, Clone)]
pub struct Curves {
    pub training: Vec<(f64, f64)>,
    pub validation: Vec<(f64, f64)>,
}

impl Curves {
    pub fn convergence(&self) -> Option<Convergence> {
        let (split, curve) = if self.validation.is_empty() {
            ("training", &self.training)
        } else {
            ("validation", &self.validation)
        };
        // The loop logs its last step, so the steps are the last logged one's + 1.
        let last = self.training.iter().chain(curve).map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
        let &(_, final_loss) = curve.last()?;
        let steps = last + 1.0;
        Some(Convergence { steps: steps as u64, split, final_loss, drop: last_fifth_drop(curve, steps) })
    }
}

/// One model cell of the archive, as the training report shows it.
#[derive(Debug, Clone)]
pub struct Trained {
    pub cell: String,
    pub key: ModelKey,
    pub seed: u64,
    pub k: usize,
    pub size: Option<Size>,
    pub curves: Curves,
}

/// A model cell's settings as `plan` resolved them, from the manifest's plan (none when the
/// plan lacks the cell or a value does not read).
pub(super) fn plan_settings(view: &ReportView<'_>, cell: &str) -> Option<Settings> {
    let cells = view.manifest.plan.get("cells")?.as_array()?;
    let c = cells.iter().find(|c| c.get("id").and_then(|v| v.as_str()) == Some(cell))?;
    let mut s = super::model::profile_settings("paper").ok()?;
    for (name, v) in c.get("settings")?.as_object()? {
        let def = s.table().rows().find(|d| d.name == name)?;
        let raw = match v {
            serde_json::Value::Bool(b) => Scalar::Bool(*b),
            serde_json::Value::Number(n) if n.is_i64() => Scalar::Int(n.as_i64()?),
            serde_json::Value::Number(n) => Scalar::Float(n.as_f64()?),
            serde_json::Value::String(x) => Scalar::Str(x.clone()),
            _ => return None,
        };
        s.set(def.name, check(def, &raw).ok()?);
    }
    Some(s)
}

/// The size of the net a model cell of `method` on `k` tasks deploys (a student's
/// amalgamation heads train only, so they are not counted).
fn size_of(s: &Settings, method: MethodName, k: usize, cache: &mut BTreeMap<String, u64>) -> Size {
    use burn::module::Module;
    let student = method != MethodName::Expert;
    let given = student && s.lookup(key::CONDITION) == Some("task_id");
    let cfg = net_config(s, student, if given { k } else { 0 });
    let parameters = *cache.entry(format!("{cfg:?}")).or_insert_with(|| {
        cfg.init(&mut crate::learn::seeded(0, "parameter count"), &burn::tensor::Device::flex()).num_params()
            as u64
    });
    let (encoder, unet) = cfg.forward_macs();
    let passes = match s.lookup(key::SOLVER) {
        Some("midpoint") => 2,
        Some("rk4") => 4,
        _ => 1,
    };
    let steps = s.lookup(key::SAMPLE_STEPS).map_or(1, |n| n as u64);
    Size { parameters, macs: encoder + steps * passes * unet }
}

/// Every model cell with curves, in the order of `models` (the report's model order), each
/// seed's cell in seed order.
pub fn trained(view: &ReportView<'_>, models: &[super::report::Model]) -> Result<Vec<Trained>, ArchiveError> {
    if !view.manifest.tables.contains_key("panda_curves") {
        return Ok(Vec::new());
    }
    let t = frame::table(view.archive, view.manifest, "panda_curves")?;
    let split = frame::table_strs(view.archive, &t, "panda_curves", "split")?;
    let step = frame::table_floats(view.archive, &t, "panda_curves", "step")?;
    let loss = frame::table_floats(view.archive, &t, "panda_curves", "loss")?;
    let mut by_cell: BTreeMap<&str, (usize, Curves)> = BTreeMap::new();
    for i in 0..t.cell.len() {
        let (_, c) = by_cell.entry(t.cell[i].as_str()).or_insert((i, Curves::default()));
        let side =
            if split[i].as_deref() == Some("validation") { &mut c.validation } else { &mut c.training };
        side.push((step[i], loss[i]));
    }
    let mut cache = BTreeMap::new();
    let mut out: Vec<Trained> = Vec::new();
    for (cell, (i, mut curves)) in by_cell {
        for c in [&mut curves.training, &mut curves.validation] {
            c.sort_by(|a, b| a.0.total_cmp(&b.0));
        }
        let key = t.model[i].clone();
        let k = key.task_set.split(',').count();
        let size = match (plan_settings(view, cell), key.method_name()) {
            (Some(s), Some(m)) => Some(size_of(&s, m, k, &mut cache)),
            _ => None,
        };
        out.push(Trained { cell: cell.to_string(), key, seed: t.seed[i], k, size, curves });
    }
    // The experts first, then the students, each in the report's model order.
    let rank = |k: &ModelKey| {
        (!k.is(MethodName::Expert), models.iter().position(|m| &m.key == k).unwrap_or(usize::MAX))
    };
    out.sort_by(|a, b| (rank(&a.key), &a.key, a.seed).cmp(&(rank(&b.key), &b.key, b.seed)));
    Ok(out)
}

/// `1.41 M`, `73.7 M`, `950 k`: a count in the table's units.
pub fn millions(n: u64) -> String {
    let m = n as f64 / 1e6;
    if m >= 100.0 {
        format!("{m:.0} M")
    } else if m >= 1.0 {
        format!("{m:.2} M")
    } else {
        format!("{:.0} k", n as f64 / 1e3)
    }
}

fn pct_drop(c: &Convergence) -> String {
    c.drop.map_or("–".into(), |d| format!("{:.1}%", 100.0 * d))
}

/// `Expert (close_door)`, `Naive multi-task`, with the variant where there is one.
fn name(t: &Trained) -> String {
    let mut n = display_name(&t.key);
    if !t.key.variant.is_empty() {
        n.push_str(&format!(" ({})", t.key.variant));
    }
    n
}

/// `training.md`, `training.csv` and `curves.csv` (nothing without curves).
pub fn files(view: &ReportView<'_>, trained: &[Trained]) -> Vec<ReportFile> {
    if trained.is_empty() {
        return Vec::new();
    }
    let mut md = format!(
        "# {}: training\n\nEach model cell: its optimiser steps, its net's parameters and \
         multiply-adds per decision (one encoding of the observation and the sampler's U-Net \
         passes; norms and activations not counted), its last logged loss and the relative drop \
         of that loss over the last fifth of its training (the mean of the last three logs \
         against the mean of the three logs nearest 80% of the steps; validation loss where the \
         model has validation demos, else training loss). *still improving*: a drop above {:.0}%.\n\n\
         | Model | K | seed | steps | parameters | MACs / decision | curve | final loss | drop over last fifth | |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
        view.manifest.spec_name,
        100.0 * STILL_IMPROVING
    );
    let mut csv = String::from(
        "cell,method,label,task_set,variant,seed,k,steps,parameters,macs_per_decision,loss_split,final_loss,last_fifth_drop,still_improving\n",
    );
    for t in trained {
        let c = t.curves.convergence();
        let (params, macs) =
            t.size.map_or(("–".into(), "–".into()), |s| (millions(s.parameters), millions(s.macs)));
        md.push_str(&format!(
            "| {} | {} | {} | {} | {params} | {macs} | {} | {} | {} | {} |\n",
            name(t),
            t.k,
            t.seed,
            c.as_ref().map_or("–".into(), |c| c.steps.to_string()),
            c.as_ref().map_or("–", |c| c.split),
            c.as_ref().map_or("–".into(), |c| format!("{:.4}", c.final_loss)),
            c.as_ref().map_or("–".into(), pct_drop),
            if c.as_ref().is_some_and(Convergence::improving) { "*still improving*" } else { "" },
        ));
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            t.cell,
            t.key.method,
            csv_field(&t.key.label),
            csv_field(&t.key.task_set),
            csv_field(&t.key.variant),
            t.seed,
            t.k,
            c.as_ref().map_or(String::new(), |c| c.steps.to_string()),
            t.size.map_or(String::new(), |s| s.parameters.to_string()),
            t.size.map_or(String::new(), |s| s.macs.to_string()),
            c.as_ref().map_or("", |c| c.split),
            c.as_ref().map_or(String::new(), |c| format!("{:.6e}", c.final_loss)),
            c.as_ref().and_then(|c| c.drop).map_or(String::new(), |d| format!("{d:.6}")),
            c.as_ref().is_some_and(Convergence::improving),
        ));
    }
    let mut curves = String::from("cell,method,label,task_set,variant,seed,split,step,loss\n");
    for t in trained {
        for (split, curve) in [("training", &t.curves.training), ("validation", &t.curves.validation)] {
            for (step, loss) in curve {
                curves.push_str(&format!(
                    "{},{},{},{},{},{},{split},{step},{loss:.6e}\n",
                    t.cell,
                    t.key.method,
                    csv_field(&t.key.label),
                    csv_field(&t.key.task_set),
                    csv_field(&t.key.variant),
                    t.seed,
                ));
            }
        }
    }
    vec![
        ("training.md".into(), md.into_bytes()),
        ("training.csv".into(), csv.into_bytes()),
        ("curves.csv".into(), curves.into_bytes()),
    ]
}

/// The line under `success_table.md`'s title when any model it compares was still
/// improving, experts included; none when none was.
pub fn improving_note(trained: &[Trained]) -> Option<String> {
    let marked: Vec<(&Trained, Convergence)> = trained
        .iter()
        .filter_map(|t| t.curves.convergence().filter(Convergence::improving).map(|c| (t, c)))
        .collect();
    if marked.is_empty() {
        return None;
    }
    // Where the students span several task-set sizes (a budget study's K = 2 and 4), one
    // label and variant names a student of each: its K tells them apart.
    let student_ks: BTreeSet<usize> =
        trained.iter().filter(|t| !t.key.is(MethodName::Expert)).map(|t| t.k).collect();
    let list: Vec<String> = marked
        .iter()
        .map(|(t, c)| {
            let k = if student_ks.len() > 1 && !t.key.is(MethodName::Expert) {
                format!("K = {}, ", t.k)
            } else {
                String::new()
            };
            format!("{} ({k}seed {}, {} loss {} lower)", name(t), t.seed, c.split, pct_drop(c))
        })
        .collect();
    let mut note = format!(
        "Still improving when training stopped (loss down by more than {:.0}% over the last fifth \
         of training; training.md): {}. Their rates are those of models not yet converged.",
        100.0 * STILL_IMPROVING,
        list.join("; ")
    );
    let experts: Vec<&(&Trained, Convergence)> =
        marked.iter().filter(|(t, _)| t.key.is(MethodName::Expert)).collect();
    if !experts.is_empty() {
        let steps: u64 = experts.iter().map(|(_, c)| c.steps).sum();
        let who = match experts.len() {
            1 => "One of them is an expert".to_string(),
            n => format!("{n} of them are experts"),
        };
        note.push_str(&format!(
            " {who}: twice their budget costs {steps} more expert steps, and by the budget rule \
             doubles every student's; this archive holds no such longer training."
        ));
    }
    Some(note)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A loss `a + b exp(-step / tau)` logged every 100 of 5000 steps and at the last.
    fn curve(a: f64, b: f64, tau: f64) -> Vec<(f64, f64)> {
        let mut steps: Vec<f64> = (0..50).map(|i| 100.0 * i as f64).collect();
        steps.push(4999.0);
        steps.into_iter().map(|s| (s, a + b * (-s / tau).exp())).collect()
    }

    #[test]
    fn a_curve_still_falling_is_marked_and_a_flat_one_is_not() {
        // Falling: tau as long as the training; 0.8 of the steps is 4000.
        let falling = Curves { training: curve(0.1, 1.0, 5000.0), validation: curve(0.2, 1.0, 5000.0) };
        let c = falling.convergence().unwrap();
        assert_eq!((c.steps, c.split), (5000, "validation"));
        let want = 1.0
            - (0.2
                + (-4900.0f64 / 5000.0).exp()
                + 0.2
                + (-4800.0f64 / 5000.0).exp()
                + 0.2
                + (-4999.0f64 / 5000.0).exp())
                / 3.0
                / ((0.2
                    + (-3900.0f64 / 5000.0).exp()
                    + 0.2
                    + (-4000.0f64 / 5000.0).exp()
                    + 0.2
                    + (-4100.0f64 / 5000.0).exp())
                    / 3.0);
        assert!((c.drop.unwrap() - want).abs() < 1e-12, "{:?} vs {want}", c.drop);
        assert!(c.improving(), "an 11% drop: {:?}", c.drop);
        // Converged: tau a tenth of the training, the last fifth flat to well under 5%.
        let flat = Curves { training: curve(0.1, 1.0, 500.0), validation: curve(0.2, 1.0, 500.0) };
        let c = flat.convergence().unwrap();
        assert!(c.drop.unwrap() < 0.005 && !c.improving(), "{:?}", c.drop);
        // Rising (over-fitting) is a negative drop, not improving.
        let rising: Vec<(f64, f64)> =
            curve(0.2, 1.0, 500.0).into_iter().map(|(s, l)| (s, l + s / 1e4)).collect();
        let c = Curves { training: rising.clone(), validation: rising }.convergence().unwrap();
        assert!(c.drop.unwrap() < 0.0 && !c.improving());
        // Without validation the training loss is judged; too few logs judge nothing.
        let c = Curves { training: curve(0.1, 1.0, 5000.0), validation: vec![] }.convergence().unwrap();
        assert_eq!(c.split, "training");
        assert!(c.improving());
        let short = Curves { training: curve(0.1, 1.0, 5000.0)[..5].to_vec(), validation: vec![] };
        assert_eq!(short.convergence().unwrap().drop, None);
    }

    #[test]
    fn the_note_names_the_marked_models_and_the_experts_cost() {
        let key = |method: &str, set: &str| ModelKey {
            method: method.into(),
            label: if method == "expert" { format!("expert[{set}]") } else { method.into() },
            task_set: set.into(),
            variant: String::new(),
            schedule: None,
        };
        let t = |method: &str, set: &str, tau: f64| Trained {
            cell: format!("{method}-{set}"),
            key: key(method, set),
            seed: 0,
            k: set.split(',').count(),
            size: None,
            curves: Curves { training: curve(0.1, 1.0, tau), validation: curve(0.2, 1.0, tau) },
        };
        assert_eq!(improving_note(&[t("expert", "a", 500.0), t("naive", "a,b", 500.0)]), None);
        let note =
            improving_note(&[t("expert", "a", 5000.0), t("naive", "a,b", 5000.0), t("expert", "b", 500.0)])
                .unwrap();
        assert!(note.contains("Naive multi-task (seed 0, validation loss 11.4% lower)"), "{note}");
        assert!(note.contains("Expert (a) (seed 0") && !note.contains("Expert (b)"), "{note}");
        assert!(
            note.contains("One of them is an expert: twice their budget costs 5000 more expert steps"),
            "{note}"
        );
        // Students of two sizes under one label each name their K; the experts do not.
        let note = improving_note(&[
            t("expert", "a", 5000.0),
            t("naive", "a,b", 5000.0),
            t("naive", "a,b,c,d", 5000.0),
        ])
        .unwrap();
        assert!(note.contains("Naive multi-task (K = 2, seed 0, validation loss"), "{note}");
        assert!(note.contains("Naive multi-task (K = 4, seed 0, validation loss"), "{note}");
        assert!(note.contains("Expert (a) (seed 0"), "{note}");
    }

    #[test]
    fn sizes_read_in_the_tables_units() {
        assert_eq!(millions(1_410_000), "1.41 M");
        assert_eq!(millions(73_700_000), "73.70 M");
        assert_eq!(millions(950_000), "950 k");
        assert_eq!(millions(123_400_000), "123 M");
    }
}
