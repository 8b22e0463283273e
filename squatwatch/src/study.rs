//! `squatwatch study STUDY.json`: a parameter study (`docs/simulations.md`), submitted
//! to a server and followed to its table (`--server`, the default), or run on this
//! machine's cores (`--local`). Either way the table is written as CSV (the server's
//! `table?format=csv`, or the same columns built here by `weran::grid`).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde_json::Value;
use synth::GreenSource;
use weran::grid::{self, CaseOutcome, GridSpec};

use crate::config::{StudyArgs, read_text};

/// Cases a local study may have (the server's default bound too).
const MAX_LOCAL_CASES: usize = 10_000;
/// Green's functions kept in memory by a local run: 512 of the default track's.
const LOCAL_GREEN_MEMORY_BYTES: usize = 256 << 20;

pub async fn run(a: StudyArgs) -> anyhow::Result<()> {
    let text = read_text(&a.study)?;
    let def: Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", a.study.display()))?;
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| a.study.with_extension("table.csv"));
    let csv = if a.local {
        let green = a.green.cache_dir.clone();
        tokio::task::spawn_blocking(move || local(&def, &green)).await??
    } else {
        remote(&a, &def).await?
    };
    crate::commands::write_file(&out, |w| {
        use std::io::Write;
        w.write_all(csv.as_bytes())?;
        Ok(())
    })?;
    println!("{}", out.display());
    Ok(())
}

/// Every finding of a definition, one a line.
fn findings(errors: &[weran::FieldError]) -> String {
    errors
        .iter()
        .map(|e| format!("  {}: {}", e.path, e.message))
        .collect::<Vec<_>>()
        .join("\n")
}

fn bar(total: u64, what: &str) -> ProgressBar {
    let style = ProgressStyle::with_template("{msg:10} [{bar:40}] {pos}/{len} cases, ETA {eta}")
        .unwrap_or_else(|_| ProgressStyle::default_bar());
    ProgressBar::new(total)
        .with_style(style)
        .with_message(what.to_owned())
}

/// Runs every case here, Green's functions from the disk cache, on rayon's threads.
fn local(def: &Value, green_dir: &std::path::Path) -> anyhow::Result<String> {
    let spec: GridSpec = serde_path_to_error::deserialize(def)
        .map_err(|e| anyhow::anyhow!("invalid study at `{}`: {}", e.path(), e.inner()))?;
    let cases = grid::expand(&spec, &weran::RunLimits::default(), MAX_LOCAL_CASES)
        .map_err(|e| anyhow::anyhow!("invalid study:\n{}", findings(&e)))?;
    // Each distinct track's Green's functions once, before the cases (their computation
    // is itself parallel), kept in memory for the cases.
    let mut distinct: Vec<(String, weran::GreenInputs)> = Vec::new();
    for c in &cases {
        let inputs = c.valid.green_inputs();
        let key = weran::GreenFunctions::cache_key(&inputs);
        if !distinct.iter().any(|(k, _)| *k == key) {
            distinct.push((key, inputs));
        }
    }
    let store = worker::green::GreenStore::disk(green_dir).with_memory(LOCAL_GREEN_MEMORY_BYTES);
    for (_, inputs) in &distinct {
        // A failure here is the cases' own, reported per case below.
        let _ = store.green(inputs);
    }
    let done = AtomicUsize::new(0);
    let progress = bar(cases.len() as u64, "simulating");
    let outcomes: Vec<CaseOutcome> = cases
        .par_iter()
        .map(|c| {
            let run = store
                .green(&c.valid.green_inputs())
                .map_err(|e| e.to_string())
                .and_then(|g| weran::simulate(&c.valid, &g).map_err(|e| e.to_string()));
            progress.set_position(done.fetch_add(1, Ordering::Relaxed) as u64 + 1);
            match run {
                Ok(sim) => CaseOutcome {
                    coordinates: c.coordinates.clone(),
                    summary: serde_json::to_value(sim.summary()).ok(),
                    error: None,
                },
                Err(e) => CaseOutcome {
                    coordinates: c.coordinates.clone(),
                    summary: None,
                    error: Some(e),
                },
            }
        })
        .collect();
    progress.finish_and_clear();
    let failed = outcomes.iter().filter(|o| o.summary.is_none()).count();
    eprintln!("{} cases, {failed} failed", outcomes.len());
    let axes: Vec<String> = spec.axes.iter().map(|a| a.path.clone()).collect();
    Ok(grid::table_csv(&grid::table_json(&axes, &outcomes)))
}

/// Submits the study, follows it and fetches its table.
async fn remote(a: &StudyArgs, def: &Value) -> anyhow::Result<String> {
    let base = a.client.base();
    let token = a.client.token()?;
    let http = reqwest::Client::new();
    let req = |m: reqwest::Method, url: String| {
        let r = http.request(m, url);
        match &token {
            Some(t) => r.bearer_auth(t),
            None => r,
        }
    };
    let r = req(reqwest::Method::POST, format!("{base}/api/v1/studies"))
        .json(def)
        .send()
        .await
        .with_context(|| format!("cannot reach {base}"))?;
    if r.status() != reqwest::StatusCode::ACCEPTED {
        bail!(
            "the study was refused: {}",
            crate::upload::problem_text(r).await
        );
    }
    let body: Value = r.json().await.context("the study's answer")?;
    let id = body["id"].as_i64().context("no study id in the answer")?;
    let total = body["n_cases"].as_u64().unwrap_or(0);
    eprintln!("study {id}: {total} cases");
    let progress = bar(total, "running");
    let view = loop {
        let v: Value = req(reqwest::Method::GET, format!("{base}/api/v1/studies/{id}"))
            .send()
            .await?
            .error_for_status()?
            .json()
            .await?;
        let c = &v["cases"];
        let ended = ["done", "failed", "cancelled"]
            .iter()
            .filter_map(|k| c[*k].as_u64())
            .sum::<u64>();
        progress.set_position(ended);
        match v["state"].as_str() {
            Some("done") => break v,
            Some("cancelled") => {
                progress.finish_and_clear();
                bail!("study {id} was cancelled");
            }
            _ => tokio::time::sleep(Duration::from_millis(500)).await,
        }
    };
    progress.finish_and_clear();
    eprintln!(
        "study {id} done: {} cases, {} failed",
        view["cases"]["total"], view["cases"]["failed"]
    );
    let csv = req(
        reqwest::Method::GET,
        format!("{base}/api/v1/studies/{id}/table?format=csv"),
    )
    .send()
    .await?
    .error_for_status()?
    .text()
    .await?;
    Ok(csv)
}
