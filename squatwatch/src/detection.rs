//! The detector's offline path, no server needed: `squatwatch train DATASET.json`
//! (campaigns generated here) and `squatwatch detect BUNDLE --model M.json` (the
//! detections CSV of the API's columns).

use std::io::{Read, Write};
use std::path::Path;

use anyhow::{Context, bail};
use bundle::{BundleError, BundleSource};
use detect::candidates::ScreenParams;
use detect::dataset::{DatasetDef, TrainingSet};
use detect::detector::{ChunkWindow, Detector};
use detect::layout::TripLayout;

use crate::commands::write_file;
use crate::config::{DetectArgs, TrainArgs, read_text};
use crate::synth::DiskGreen;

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
    let green = DiskGreen(a.green.cache_dir.clone());
    let mut set = TrainingSet::new();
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
        "patches (none, squat, insulated_joint, weld): {:?}; training",
        set.rows_per_class()
    );
    let (detector, report) = Detector::train(&set, screen, params, &def.train_params(), &|p| {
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
    let all = prepared.finish(&layout, found.into_iter().flatten().collect());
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
