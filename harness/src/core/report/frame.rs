//! Reading archive tables into plain rows (the reports' only view of the archive).

use polars::prelude::*;

use super::super::archive::{Archive, ArchiveError, Manifest};
use super::super::method::MethodName;

fn col<'a>(df: &'a DataFrame, name: &str) -> PolarsResult<&'a Series> {
    Ok(df.column(name)?.as_materialized_series())
}

pub use super::super::archive::str_column as strs;

pub fn floats(df: &DataFrame, name: &str) -> PolarsResult<Vec<Option<f64>>> {
    Ok(col(df, name)?.cast(&DataType::Float64)?.f64()?.iter().collect())
}

pub fn uints(df: &DataFrame, name: &str) -> PolarsResult<Vec<Option<u64>>> {
    Ok(col(df, name)?.cast(&DataType::UInt64)?.u64()?.iter().collect())
}

/// Which model a row is about (the key columns every table shares).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ModelKey {
    pub task_set: String,
    pub variant: String,
    pub method: String,
    pub label: String,
    pub schedule: Option<String>,
}

impl ModelKey {
    /// The method of a model's rows (`None` for a data cell's).
    pub fn method_name(&self) -> Option<MethodName> {
        MethodName::ALL.into_iter().find(|m| m.as_str() == self.method)
    }
    pub fn is(&self, method: MethodName) -> bool {
        self.method_name() == Some(method)
    }
}

/// One row of `metrics.parquet`.
#[derive(Debug, Clone)]
pub struct MetricRow {
    pub cell: String,
    pub model: ModelKey,
    pub lambda: Option<f64>,
    /// The training seed; none for a data cell.
    pub seed: Option<u64>,
    pub task: Option<String>,
    pub metric: String,
    pub value: f64,
    pub n: u64,
}

/// Each row's variant as `k=v,...` of the swept settings' columns (empty when none).
fn variant_labels(df: &DataFrame, axes: &[String]) -> PolarsResult<Vec<String>> {
    let mut parts: Vec<Vec<String>> = vec![Vec::new(); df.height()];
    for a in axes {
        let c = col(df, a)?;
        let vals: Vec<String> = match c.dtype() {
            DataType::Int64 => {
                c.i64()?.iter().map(|v| v.map(|v| v.to_string()).unwrap_or_default()).collect()
            }
            DataType::Float64 => {
                c.f64()?.iter().map(|v| v.map(|v| v.to_string()).unwrap_or_default()).collect()
            }
            DataType::Boolean => {
                c.bool()?.iter().map(|v| v.map(|v| v.to_string()).unwrap_or_default()).collect()
            }
            _ => strs(df, a)?.into_iter().map(Option::unwrap_or_default).collect(),
        };
        for (p, v) in parts.iter_mut().zip(vals) {
            p.push(format!("{a}={v}"));
        }
    }
    Ok(parts.into_iter().map(|p| p.join(",")).collect())
}

fn model_keys(df: &DataFrame, axes: &[String]) -> PolarsResult<Vec<ModelKey>> {
    let ts = strs(df, "task_set")?;
    let va = variant_labels(df, axes)?;
    let me = strs(df, "method")?;
    let la = strs(df, "label")?;
    let sc = strs(df, "schedule")?;
    Ok((0..df.height())
        .map(|i| ModelKey {
            task_set: ts[i].clone().unwrap_or_default(),
            variant: va[i].clone(),
            method: me[i].clone().unwrap_or_default(),
            label: la[i].clone().unwrap_or_default(),
            schedule: sc[i].clone(),
        })
        .collect())
}

fn polars_err(archive: &Archive, table: &str) -> impl FnOnce(PolarsError) -> ArchiveError {
    let path = archive.table_path(table);
    move |source| ArchiveError::Polars { path, source }
}

pub fn metrics(archive: &Archive, manifest: &Manifest) -> Result<Vec<MetricRow>, ArchiveError> {
    let df = archive.read_table("metrics")?;
    let read = || -> PolarsResult<Vec<MetricRow>> {
        let keys = model_keys(&df, &manifest.axes)?;
        let cell = strs(&df, "cell")?;
        let lambda = floats(&df, "lambda")?;
        let seed = uints(&df, "seed")?;
        let task = strs(&df, "task")?;
        let metric = strs(&df, "metric")?;
        let value = floats(&df, "value")?;
        let n = uints(&df, "n")?;
        Ok((0..df.height())
            .map(|i| MetricRow {
                cell: cell[i].clone().unwrap_or_default(),
                model: keys[i].clone(),
                lambda: lambda[i],
                seed: seed[i],
                task: task[i].clone(),
                metric: metric[i].clone().unwrap_or_default(),
                value: value[i].unwrap_or(f64::NAN),
                n: n[i].unwrap_or_default(),
            })
            .collect())
    };
    read().map_err(polars_err(archive, "metrics"))
}

/// Rows of a per-model table as `(cell, model, seed, task, columns...)` for the figure.
pub struct Table {
    pub cell: Vec<String>,
    pub model: Vec<ModelKey>,
    pub seed: Vec<u64>,
    pub task: Vec<Option<String>>,
    pub df: DataFrame,
}

pub fn table(archive: &Archive, manifest: &Manifest, name: &str) -> Result<Table, ArchiveError> {
    let df = archive.read_table(name)?;
    let read = || -> PolarsResult<Table> {
        let task = if df.schema().contains("task") { strs(&df, "task")? } else { vec![None; df.height()] };
        Ok(Table {
            cell: strs(&df, "cell")?.into_iter().map(Option::unwrap_or_default).collect(),
            model: model_keys(&df, &manifest.axes)?,
            seed: uints(&df, "seed")?.into_iter().map(Option::unwrap_or_default).collect(),
            task,
            df: df.clone(),
        })
    };
    read().map_err(polars_err(archive, name))
}

pub fn table_floats(
    archive: &Archive,
    t: &Table,
    name: &str,
    column: &str,
) -> Result<Vec<f64>, ArchiveError> {
    floats(&t.df, column)
        .map(|v| v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
        .map_err(polars_err(archive, name))
}

pub fn table_strs(
    archive: &Archive,
    t: &Table,
    name: &str,
    column: &str,
) -> Result<Vec<Option<String>>, ArchiveError> {
    strs(&t.df, column).map_err(polars_err(archive, name))
}

/// A cell of the plan with no result (`cells.parquet`'s status is not `ok`).
#[derive(Debug, Clone, PartialEq)]
pub struct Unfinished {
    pub label: String,
    /// The task-set size of a student (none for an expert or a data cell, whose label names
    /// its task).
    pub k: Option<u64>,
    /// `k=v,...` of the swept settings (empty when none), as the report's groups name it.
    pub variant: String,
    /// The training seed; none for a data cell.
    pub seed: Option<u64>,
    /// `failed` (which includes "not run") or `skipped`.
    pub status: String,
    pub reason: String,
}

/// The cells without a result, in plan order, and how many cells the plan has.
pub fn unfinished(archive: &Archive, manifest: &Manifest) -> Result<(Vec<Unfinished>, usize), ArchiveError> {
    let df = archive.read_table("cells")?;
    let read = || -> PolarsResult<Vec<Unfinished>> {
        let (label, seed, kind) = (strs(&df, "label")?, uints(&df, "seed")?, strs(&df, "kind")?);
        let (method, k) = (strs(&df, "method")?, uints(&df, "k")?);
        let variant = variant_labels(&df, &manifest.axes)?;
        let student = |i: usize| {
            kind[i].as_deref() == Some("model") && method[i].as_deref() != Some(MethodName::Expert.as_str())
        };
        let (status, reason) = (strs(&df, "status")?, strs(&df, "reason")?);
        Ok((0..df.height())
            .filter(|&i| status[i].as_deref() != Some("ok"))
            .map(|i| Unfinished {
                label: label[i].clone().unwrap_or_default(),
                k: k[i].filter(|_| student(i)),
                variant: variant[i].clone(),
                seed: seed[i].filter(|_| kind[i].as_deref() == Some("model")),
                status: status[i].clone().unwrap_or_default(),
                reason: reason[i].clone().unwrap_or_default(),
            })
            .collect())
    };
    Ok((read().map_err(polars_err(archive, "cells"))?, df.height()))
}
