//! The toy's pieces of a report: its tables (`metrics.md`, `metrics.tex`) and its figure.

use crate::core::archive::ArchiveError;
use crate::core::method::MethodName;
use crate::core::report::frame::ModelKey;
use crate::core::report::{ReportFile, Style, Summary, TableData, display_name, fmt_agg, latex, markdown};
use crate::core::suite::ReportView;

pub fn report(view: &ReportView<'_>) -> Result<Vec<ReportFile>, ArchiveError> {
    let title = format!("flowdistill report: {}", view.manifest.spec_name);
    let mut files = vec![
        ("metrics.md".to_string(), markdown(&title, &tables_for(view.summary, Style::Markdown)).into_bytes()),
        ("metrics.tex".to_string(), latex(&tables_for(view.summary, Style::Latex)).into_bytes()),
    ];
    files.extend(super::figure::toy_figures(view.archive, view.manifest, view.summary)?);
    Ok(files)
}

/// The toy's tables, one group per (task set, variant): distribution metrics, each mode, and
/// the sensitivity to lambda.
fn tables_for(s: &Summary, style: Style) -> Vec<TableData> {
    let mut out = Vec::new();
    for (set, variant) in s.groups() {
        let models = s.group_models(&set, &variant);
        let tasks: Vec<String> = set.split(',').map(str::to_string).collect();
        let n_of = |m: &ModelKey| s.get(m, "w1_pooled", None).map(|a| a.n).unwrap_or(0);
        let where_ =
            if variant.is_empty() { format!("tasks {set}") } else { format!("tasks {set}, {variant}") };
        // 1. Pooled metrics.
        let mut header = vec!["model".to_string(), "n".into(), "W1 pooled".into()];
        header.extend(tasks.iter().map(|t| format!("W1 {t}")));
        header.extend(["mass error".to_string(), "between modes".into()]);
        let rows = models
            .iter()
            .map(|m| {
                let mut r =
                    vec![display_name(m), n_of(m).to_string(), fmt_agg(s.get(m, "w1_pooled", None), style)];
                for t in &tasks {
                    r.push(if m.is(MethodName::Expert) && m.task_set != *t {
                        String::new()
                    } else {
                        fmt_agg(s.get(m, "w1_task", Some(t)), style)
                    });
                }
                r.push(fmt_agg(s.get(m, "mass_error", None), style));
                r.push(fmt_agg(s.get(m, "between_frac", None), style));
                r
            })
            .collect();
        out.push(TableData {
            caption: format!("Distribution metrics ({where_}); mean ± 95% interval over n seeds. An expert's W1 pooled is to its own task."),
            header,
            rows,
        });
        // 2. Per mode.
        let mut rows = Vec::new();
        for m in &models {
            for t in &tasks {
                if s.get(m, "mass", Some(t)).is_none() {
                    continue;
                }
                rows.push(vec![
                    display_name(m),
                    t.clone(),
                    fmt_agg(s.get(m, "mean", Some(t)), style),
                    fmt_agg(s.get(m, "std", Some(t)), style),
                    fmt_agg(s.get(m, "mass", Some(t)), style),
                ]);
            }
        }
        out.push(TableData {
            caption: format!("Each mode's samples: mean, standard deviation and mass ({where_})."),
            header: ["model", "task", "mean", "std", "mass"].map(String::from).to_vec(),
            rows,
        });
        // 3. Sensitivity to lambda (lambda = 0 is the naive cell).
        let mut lam: Vec<(String, &ModelKey)> = Vec::new();
        for m in &models {
            match m.method_name() {
                Some(MethodName::Naive) => lam.push(("0".into(), m)),
                Some(MethodName::Velocity) => lam.push((m.schedule.clone().unwrap_or_default(), m)),
                _ => {}
            }
        }
        if lam.len() > 1 {
            let mut header = vec!["metric".to_string()];
            header.extend(lam.iter().map(|(l, _)| format!("λ={l}")));
            let rows = ["w1_pooled", "mass_error"]
                .iter()
                .map(|metric| {
                    let mut r = vec![metric.replace('_', " ")];
                    r.extend(lam.iter().map(|(_, m)| fmt_agg(s.get(m, metric, None), style)));
                    r
                })
                .collect();
            out.push(TableData {
                caption: format!("Sensitivity to λ ({where_}); λ=0 is the naive model."),
                header,
                rows,
            });
        }
    }
    out
}
