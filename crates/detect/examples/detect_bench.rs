//! `cargo run --release -p detect --example detect_bench -- CAMPAIGN.json [RUN]`: the
//! detector's pure part on a `synth` run, as `process_trip` streams it: every vertical
//! channel in `detector::WINDOW_S` windows with the screen's margins, on the rayon pool (the channels in
//! parallel). A model is fitted on the run's own patches first (its values do not change
//! the cost). Prints the real-time factor beside the 1 000× (which also counts
//! reading the recording store) and where the time goes.

mod support;

use std::time::Instant;

use detect::candidates::{Screen, ScreenParams};
use detect::channel::ChannelParams;
use detect::detector::{Detector, chunk_windows};
use detect::features::FeatureDef;
use detect::lbfgs::LbfgsParams;
use detect::train::{Dataset, fit_penalty};
use rayon::prelude::*;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let run: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(0);
    let trips = support::runs(&args[0]);
    let trip = &trips[run.min(trips.len() - 1)];
    let screen_params = ScreenParams::default();
    let params = ChannelParams::default();
    let (patches, groups, km) =
        support::labelled(std::slice::from_ref(trip), screen_params, &params);
    let (features, labels, peaks) = support::columns(&patches);
    let data = Dataset {
        feature: FeatureDef::CURRENT,
        features: &features,
        labels: &labels,
        groups: &groups,
        peaks_m_per_s2: &peaks,
        none_channel_km: km,
        screened: None,
    };
    let opt = LbfgsParams {
        grad_tol: 1e-3,
        ..LbfgsParams::default()
    };
    let (model, _) = fit_penalty(&data, 1.0, opt, &|_| true).expect("fits");
    let detector = Detector {
        model,
        screen: screen_params,
        channel: params,
        size: None,
    };
    let prepared = detector.prepare(trip.fs).expect("prepared");
    let screen = Screen::new(trip.fs, screen_params).expect("screen");
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let chunk = (detect::detector::WINDOW_S * trip.fs) as u64;
    let channels = trip.layout.vertical_channels();
    // Every channel in windows, as `process_trip` reads them: the detections found.
    let run = || -> Vec<usize> {
        channels
            .par_iter()
            .map(|&ch| {
                let x = &trip.channels[ch];
                chunk_windows(x.len() as u64, chunk, prepared.margin())
                    .map(|w| {
                        #[allow(clippy::cast_possible_truncation)]
                        let samples = &x[w.read.start as usize..w.read.end as usize];
                        prepared
                            .detect(&trip.layout, ch, &w, samples)
                            .expect("detects")
                            .len()
                    })
                    .sum()
            })
            .collect()
    };
    // PROFILE_REPEAT=k runs the detection k times before the timed run (for a profiler).
    let repeat: usize = std::env::var("PROFILE_REPEAT")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    for _ in 0..repeat {
        run();
    }
    // RUNS=k times the detection k times and reports the median (a noisy host).
    let runs: usize = std::env::var("RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    let mut walls = Vec::new();
    let mut found = Vec::new();
    let cpu_before = support::cpu_seconds();
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        found = run();
        walls.push(t.elapsed().as_secs_f64());
    }
    #[allow(clippy::cast_precision_loss)]
    let cpu_per_run = (support::cpu_seconds() - cpu_before) / walls.len() as f64;
    walls.sort_by(f64::total_cmp);
    let wall = walls[walls.len() / 2];
    let duration = trip.layout.duration_s();
    // Candidates that reach the floor: the ones classified.
    let speed = |t: f64| trip.layout.speed_at(t);
    let classified: usize = channels
        .iter()
        .map(|&ch| {
            let x = &trip.channels[ch];
            screen
                .scan(x, 0, 0..x.len() as u64, &speed)
                .iter()
                .filter(|c| f64::from(c.peak_m_per_s2) >= params.floors.lowest())
                .count()
        })
        .sum();
    #[allow(clippy::cast_precision_loss)]
    let channel_km: f64 = channels
        .iter()
        .map(|&ch| trip.layout.distance_m(ch, 0.0, duration) / 1000.0)
        .sum();
    println!(
        "{} channels × {duration:.0} s at {:.0} Hz: {wall:.2} s wall = {:.0}× real time (target ≥ 1000×, reading the store included)",
        channels.len(),
        trip.fs,
        duration / wall
    );
    println!(
        "CPU per detection {cpu_per_run:.2} s = {:.0}× real time per core",
        duration / cpu_per_run
    );
    #[allow(clippy::cast_precision_loss)]
    let per_patch_us = wall * 2.0 / classified.max(1) as f64 * 1e6;
    println!(
        "candidates at or above the floor: {classified} ({:.0} per channel-km), detections {}; {per_patch_us:.0} µs of a core per classified candidate at most",
        classified as f64 / channel_km,
        found.iter().sum::<usize>()
    );
}
