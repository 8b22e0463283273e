//! The detector's offline path, no server needed: `squatwatch train DATASET.json`
//! (campaigns generated here), `squatwatch detect BUNDLE --model M.json` (the
//! detections CSV of the API's columns) and `squatwatch evaluate --detections D.csv
//! --truth defects.csv` (the protocol, `detect::evaluate::evaluate_rows`).

use std::io::{Read, Write};
use std::path::Path;

use anyhow::{Context, bail};
use bundle::{BundleError, BundleSource};
use detect::candidates::ScreenParams;
use detect::dataset::{DatasetDef, TrainingSet};
use detect::detector::{ChunkWindow, Detector};
use detect::layout::TripLayout;

use crate::commands::write_file;
use crate::config::{DetectArgs, EvaluateArgs, TrainArgs, read_text};
use worker::green::GreenStore;

/// The columns of a detections CSV (`GET /api/v1/trips/{trip}/detections`).
pub const DETECTIONS_CSV_HEADER: &str =
    "trip_id,channel,t_s,line,track,km,rail,kind,probability,peak_aba_m_per_s2,site_id";

pub fn train(a: &TrainArgs) -> anyhow::Result<()> {
    let origin = a.dataset.display().to_string();
    let text = read_text(&a.dataset)?;
    let de = &mut serde_json::Deserializer::from_str(&text);
    let def: DatasetDef = serde_path_to_error::deserialize(de)
        .map_err(|e| anyhow::anyhow!("{origin}: `{}`: {}", e.path(), e.inner()))?;
    let mut issues = def.issues();
    if !def.trips.is_empty() {
        issues.push(detect::dataset::DatasetIssue {
            field: "trips".into(),
            reason: "offline training reads campaigns only: train on uploaded trips with \
                     POST /api/v1/models"
                .into(),
        });
    }
    if !issues.is_empty() {
        let list: Vec<String> = issues
            .iter()
            .map(|i| format!("`{}`: {}", i.field, i.reason))
            .collect();
        bail!("{origin}: invalid dataset: {}", list.join("; "));
    }
    let screen = ScreenParams::default();
    let params = def.channel_params();
    let green = GreenStore::disk(a.green.cache_dir.clone());
    let train_params = def.train_params();
    let mut set = TrainingSet::with_none_cap(train_params.max_none_patches);
    for (ci, c) in def.campaigns.iter().enumerate() {
        let g = synth::Generator::new(c.clone())
            .with_context(|| format!("{origin}: `campaigns[{ci}]`"))?;
        for r in 0..c.runs.len() {
            eprintln!("campaign {ci} ({}), run {}/{}", c.name, r + 1, c.runs.len());
            set.add_campaign_run(&g, ci, r, &green, &|| false, screen, &params)
                .with_context(|| format!("{origin}: `campaigns[{ci}]` run {r}"))?;
        }
    }
    eprintln!(
        "patches kept (none, squat, insulated_joint, weld): {:?} of {} none screened; training",
        set.rows_per_class(),
        set.none_rows_screened()
    );
    let (detector, report) = Detector::train(&set, screen, params, &train_params, &|p| {
        if p.iteration == 0 {
            eprintln!("fit {}/{}", p.fits_done + 1, p.fits_total);
        }
        true
    })
    .context("training")?;
    write_file(&a.out, |w| {
        serde_json::to_writer(&mut *w, &detector)?;
        Ok(())
    })?;
    let report_path = a.out.with_extension("report.json");
    write_file(&report_path, |w| {
        serde_json::to_writer_pretty(&mut *w, &report)?;
        writeln!(w)?;
        Ok(())
    })?;
    println!(
        "{}: λ = {}, threshold {:.3}, out-of-fold false alarms {:.3} per channel-km; report {}",
        a.out.display(),
        report.lambda,
        report.threshold,
        report.out_of_fold_false_alarms_per_channel_km,
        report_path.display()
    );
    Ok(())
}

/// A bundle folder on disk.
struct FolderSource<'p>(&'p Path);

impl BundleSource for FolderSource<'_> {
    fn list(&self) -> Vec<String> {
        std::fs::read_dir(self.0)
            .map(|d| {
                d.filter_map(Result::ok)
                    .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
                    .filter_map(|e| e.file_name().into_string().ok())
                    .collect()
            })
            .unwrap_or_default()
    }

    fn open(&mut self, name: &str) -> std::io::Result<Box<dyn Read + '_>> {
        let f = std::fs::File::open(self.0.join(name))?;
        Ok(Box::new(std::io::BufReader::new(f)))
    }
}

pub fn detect(a: &DetectArgs) -> anyhow::Result<()> {
    let text = read_text(&a.model)?;
    let detector: Detector = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a trained detector", a.model.display()))?;
    detector
        .validate()
        .with_context(|| format!("{}: cannot be used", a.model.display()))?;
    // The whole recording in memory: the offline path reads bundles of research size.
    let mut channels: Vec<Vec<f32>> = Vec::new();
    let sink = |ch: usize, x: &[f32]| {
        if channels.len() <= ch {
            channels.resize_with(ch + 1, Vec::new);
        }
        channels[ch].extend_from_slice(x);
        Ok(())
    };
    let shown = a.bundle.display().to_string();
    let validated = if a.bundle.is_dir() {
        bundle::validate_bundle(&mut FolderSource(&a.bundle), sink)
    } else {
        let f = std::fs::File::open(&a.bundle).with_context(|| format!("cannot read {shown}"))?;
        bundle::validate_tar(std::io::BufReader::new(f), sink)
    };
    let v = match validated {
        Ok(v) => v,
        Err(BundleError::Invalid(errs)) => {
            for e in &errs.errors {
                eprintln!("{shown}: {}", e.message);
            }
            bail!("{shown}: invalid bundle ({} findings)", errs.errors.len());
        }
        Err(e) => bail!("{shown}: {e}"),
    };
    let layout = TripLayout::new(
        &v.trip,
        &v.fixes,
        v.duration_s,
        bundle::trajectory::SmoothingParams::default(),
    )
    .with_context(|| format!("{shown}: positions"))?;
    let fs = f64::from(v.wav_format.sample_rate_hz);
    let prepared = detector
        .prepare(fs)
        .context("the detector at this sample rate")?;
    // Each channel whole, on a thread of its own.
    let found: Vec<Vec<detect::channel::Detection>> = std::thread::scope(|s| {
        let tasks: Vec<_> = layout
            .vertical_channels()
            .into_iter()
            .map(|ch| {
                let (layout, prepared) = (&layout, &prepared);
                let x: &[f32] = channels.get(ch).map_or(&[], Vec::as_slice);
                s.spawn(move || {
                    let n = x.len() as u64;
                    let whole = ChunkWindow {
                        read: 0..n,
                        own: 0..n,
                    };
                    prepared.detect(layout, ch, &whole, x)
                })
            })
            .collect();
        tasks
            .into_iter()
            .map(|t| match t.join() {
                Ok(r) => r.context("detecting"),
                Err(_) => Err(anyhow::anyhow!("a channel's detection thread panicked")),
            })
            .collect::<anyhow::Result<_>>()
    })?;
    let all = detector.finish(&layout, found.into_iter().flatten().collect());
    let mut out: Box<dyn Write> = match &a.out {
        Some(p) => Box::new(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("cannot write {}", p.display()))?,
        )),
        None => Box::new(std::io::stdout().lock()),
    };
    writeln!(out, "{DETECTIONS_CSV_HEADER}")?;
    for d in &all {
        writeln!(
            out,
            ",{},{:.4},{},{},{:.4},{},{},{:.4},{:.1},",
            d.channel,
            d.t_s,
            d.place.line,
            d.place.track.as_deref().unwrap_or(""),
            d.place.chainage_m / 1000.0,
            db::trips::wire_name(&d.place.rail),
            d.class.name(),
            d.probability,
            d.peak_m_per_s2,
        )?;
    }
    out.flush()?;
    let uncovered = detect::detector::Coverage::of(&layout).uncovered_s;
    if !uncovered.is_empty() {
        eprintln!("{shown}: no positions (not processed) in {uncovered:?} s");
    }
    Ok(())
}

/// A detections CSV (the columns of [`DETECTIONS_CSV_HEADER`], any order, extra columns
/// ignored) as rows; every bad row named.
fn read_detections(path: &Path) -> anyhow::Result<Vec<detect::evaluate::DetectionRow>> {
    let shown = path.display().to_string();
    let text = read_text(path)?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .with_context(|| format!("{shown}: empty, expected the header {DETECTIONS_CSV_HEADER}"))?
        .trim_start_matches('\u{feff}')
        .split(',')
        .map(str::trim)
        .collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{shown}: no column `{name}` in the header"))
    };
    let (trip, channel, line, km, rail, kind, probability) = (
        col("trip_id")?,
        col("channel")?,
        col("line")?,
        col("km")?,
        col("rail")?,
        col("kind")?,
        col("probability")?,
    );
    let mut out = Vec::new();
    let mut errors = Vec::new();
    for (i, raw) in lines.enumerate() {
        let row = i + 2;
        if raw.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = raw.split(',').map(str::trim).collect();
        let get = |k: usize| f.get(k).copied().unwrap_or("");
        let parsed = (|| -> Result<detect::evaluate::DetectionRow, String> {
            let num = |k: usize, what: &str| -> Result<f64, String> {
                get(k)
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| format!("`{what}` {:?} is not a number", get(k)))
            };
            Ok(detect::evaluate::DetectionRow {
                trip: get(trip).to_owned(),
                channel: get(channel)
                    .parse()
                    .map_err(|_| format!("`channel` {:?} is not a channel index", get(channel)))?,
                line: get(line).to_owned(),
                chainage_m: num(km, "km")? * 1000.0,
                rail: serde_json::from_value(serde_json::json!(get(rail)))
                    .map_err(|_| format!("`rail` {:?} is not left or right", get(rail)))?,
                class: detect::Class::ALL
                    .into_iter()
                    .find(|c| *c != detect::Class::None && c.name() == get(kind))
                    .ok_or_else(|| {
                        format!(
                            "`kind` {:?} is not squat, insulated_joint or weld",
                            get(kind)
                        )
                    })?,
                probability: num(probability, "probability")?,
            })
        })();
        match parsed {
            Ok(r) => out.push(r),
            Err(e) => errors.push(format!("{shown}:{row}: {e}")),
        }
    }
    if !errors.is_empty() {
        bail!("{}", errors.join("\n"));
    }
    Ok(out)
}

/// `A:B` km → metres.
fn free_range(s: &str) -> anyhow::Result<(f64, f64)> {
    let (a, b) = s
        .split_once(':')
        .with_context(|| format!("--free-km {s:?}: expected FROM:TO in km"))?;
    let (a, b): (f64, f64) = (
        a.trim()
            .parse()
            .with_context(|| format!("--free-km {s:?}: {a:?} is not a number"))?,
        b.trim()
            .parse()
            .with_context(|| format!("--free-km {s:?}: {b:?} is not a number"))?,
    );
    anyhow::ensure!(
        a.is_finite() && b.is_finite() && a < b,
        "--free-km {s:?}: FROM must be below TO"
    );
    Ok((a * 1000.0, b * 1000.0))
}

pub fn evaluate(a: &EvaluateArgs) -> anyhow::Result<()> {
    let rows = read_detections(&a.detections)?;
    let shown = a.truth.display().to_string();
    let text = read_text(&a.truth)?;
    let mut warnings = Vec::new();
    let truth = bundle::parse_defects(text.as_bytes(), &mut warnings).map_err(|issues| {
        let list: Vec<String> = issues
            .iter()
            .map(|i| format!("{shown}: {}", i.message))
            .collect();
        anyhow::anyhow!("{}", list.join("\n"))
    })?;
    let free: Vec<(f64, f64)> = a
        .free_km
        .iter()
        .map(|s| free_range(s))
        .collect::<anyhow::Result<_>>()?;
    let ev = detect::evaluate::evaluate_rows(
        &rows,
        &truth,
        &free,
        detect::evaluate::EvalParams::default(),
    )?;
    print!("{}", ev.table());
    Ok(())
}
