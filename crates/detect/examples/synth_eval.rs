//! `cargo run --release -p detect --example synth_eval -- TRAIN.json[,MORE.json] [TEST.json ...]`:
//! generates the runs of the training campaign with `synth`, trains a model on their
//! labelled patches (penalty by grouped CV), then detects in every run of each test
//! campaign and prints the evaluation protocol's tables. A development tool for the
//! detector; `bench/detect/run` is the benchmark.

mod support;

use std::time::Instant;

use detect::candidates::{Screen, ScreenParams};
use detect::channel::{ChannelParams, Detection, detect_chunk};
use detect::detector::Detector;
use detect::evaluate::{EvalParams, TripResult, evaluate};
use detect::features::{FeatureDef, PatchExtractor};
use detect::train::{Dataset, TrainParams, train};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut screen_params = ScreenParams::default();
    // QUIET_RATIO=r: the quiet-track screen's peak-to-background ratio, for comparison.
    if let (Some(q), Some(r)) = (
        screen_params.quiet.as_mut(),
        std::env::var("QUIET_RATIO")
            .ok()
            .and_then(|v| v.parse().ok()),
    ) {
        q.min_peak_to_background = r;
    }
    let mut params = ChannelParams::default();
    if std::env::var_os("NO_OPPOSITE").is_some() {
        // Welds opposite a joint left welds, for comparison.
        params.welds_opposite_joints_are_joints = false;
    }
    if std::env::var_os("NO_PAIRING").is_some() {
        // Every lone joint kept: the post-filter off, for comparison.
        params.unpaired_joint_min_score = 0.0;
    }
    // TRAIN may name several campaign files, comma-separated.
    let train_trips: Vec<support::Trip> = args[0].split(',').flat_map(support::runs).collect();
    let first_campaign_runs = support::runs_in(args[0].split(',').next().expect("a campaign"));
    let (patches, groups, none_channel_km) =
        support::labelled(&train_trips, screen_params, &params);
    let (features, labels, peaks) = support::columns(&patches);
    let data = Dataset {
        feature: FeatureDef::CURRENT,
        features: &features,
        labels: &labels,
        groups: &groups,
        peaks_m_per_s2: &peaks,
        none_channel_km,
        screened: None,
    };
    let t = Instant::now();
    let train_params = TrainParams::default().validate().expect("valid");
    let (model, report) = train(&data, &train_params, &|_| true).expect("trains");
    eprintln!(
        "trained in {:.1} s: λ = {}, threshold {:.3}, search {:?}",
        t.elapsed().as_secs_f64(),
        report.lambda,
        report.threshold,
        report
            .search
            .iter()
            .map(|s| (s.lambda, s.mean_log_loss, s.fold_iterations.clone()))
            .collect::<Vec<_>>()
    );
    eprintln!(
        "out-of-fold confusion {:?}, false alarms {:.2} per channel-km; final fit {:?}",
        report.out_of_fold.counts, report.out_of_fold_false_alarms_per_channel_km, report.fit
    );
    // LOO=N: leave out every N-th defect of the first training campaign (1: all).
    if let Some(every) = std::env::var("LOO").ok().and_then(|v| v.parse().ok()) {
        leave_one_out(
            &data,
            &train_params,
            &model,
            &train_trips[..first_campaign_runs],
            every,
        );
    }
    let detector = Detector {
        model,
        screen: screen_params,
        channel: params,
        size: None,
    };
    for test in &args[1..] {
        let trips = support::runs(test);
        if std::env::var_os("PEAKS").is_some() {
            // Where the floor alone caps the hit rate: passages whose peak is below it.
            let (tp, _, _) = support::labelled(&trips, screen_params, &params);
            let mut below = std::collections::BTreeMap::<String, (usize, usize)>::new();
            for p in tp.iter().filter(|p| p.defect.is_some()) {
                let e = below.entry(format!("{:?}", p.class)).or_default();
                e.1 += 1;
                e.0 += usize::from(f64::from(p.peak_m_per_s2) < params.floors.of(p.class));
            }
            eprintln!("passages below the floor (below, all): {below:?}");
        }
        if std::env::var_os("SQUATS").is_some() {
            squat_calls(&trips, screen_params, &params, &detector.model);
        }
        if std::env::var_os("LOWFREQ").is_some() {
            low_frequency_ratios(&trips, screen_params);
        }
        match std::env::var("WITHOUT").as_deref() {
            Ok("weld") => detectability(test, &trips, screen_params, &detector.model, Kind::Weld),
            Ok("joint") => detectability(test, &trips, screen_params, &detector.model, Kind::Joint),
            Ok(other) => eprintln!("WITHOUT={other}: weld or joint"),
            Err(_) => {}
        }
        if std::env::var_os("WELD_CALLS").is_some() {
            weld_calls(test, &trips, screen_params, &params, &detector.model);
        }
        let mut all: Vec<Vec<Detection>> = Vec::new();
        for trip in &trips {
            let screen = Screen::new(trip.fs, screen_params).expect("screen");
            let ex = PatchExtractor::new(trip.fs).expect("extractor");
            let mut dets = Vec::new();
            for ch in trip.layout.vertical_channels() {
                let x = &trip.channels[ch];
                dets.extend(
                    detect_chunk(
                        &trip.layout,
                        ch,
                        x,
                        0,
                        0..x.len() as u64,
                        &screen,
                        &ex,
                        &detector.model,
                        None,
                        &params,
                    )
                    .expect("detects"),
                );
            }
            // The service's post-filters and fusion.
            all.push(detector.finish(&trip.layout, dets));
        }
        let results: Vec<TripResult<'_>> = trips
            .iter()
            .zip(&all)
            .map(|(t, d)| TripResult {
                layout: &t.layout,
                defects: &t.defects,
                detections: d,
            })
            .collect();
        if std::env::var_os("FALSE_ALARMS").is_some() {
            for (ti, r) in results.iter().enumerate() {
                for d in r.detections.iter().filter(|d| {
                    !r.defects.iter().any(|k| {
                        k.rail == d.place.rail && (k.chainage_m - d.place.chainage_m).abs() <= 2.0
                    })
                }) {
                    eprintln!(
                        "false alarm: run {ti} channel {} at {:.1} m ({:?}), {:?} p = {:.2}, peak {:.0} m/s², {:.0} km/h",
                        d.channel,
                        d.place.chainage_m,
                        d.place.rail,
                        d.class,
                        d.probability,
                        d.peak_m_per_s2,
                        d.speed_m_per_s * 3.6
                    );
                }
            }
        }
        if std::env::var_os("WELDS").is_some() {
            // Weld passages by crown or dip and by length (100 mm bins): what they were
            // called. The shapes come from the campaign's line, by defect id.
            let welds = weld_shapes(test);
            let mut calls = std::collections::BTreeMap::<(bool, u32, String), usize>::new();
            for r in &results {
                for ch in r.layout.vertical_channels() {
                    for p in r.layout.passages(ch, r.defects) {
                        let d = &r.defects[p.defect];
                        let Some(&(height_m, length_m)) = welds.get(&d.id) else {
                            continue;
                        };
                        let call = r
                            .detections
                            .iter()
                            .filter(|x| {
                                x.channel == ch && (x.t_s - p.t_s).abs() < 0.5 / p.speed_m_per_s
                            })
                            .map(|x| format!("{:?}", x.class))
                            .next()
                            .unwrap_or_else(|| "None".into());
                        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                        let bin = (length_m * 10.0).floor() as u32 * 100;
                        *calls.entry((height_m > 0.0, bin, call)).or_default() += 1;
                    }
                }
            }
            eprintln!("weld passages (crown?, length from mm, called): {calls:?}");
        }
        let ev = evaluate(&results, EvalParams::default()).expect("evaluates");
        println!("== {test}\n{}", ev.table());
    }
}

/// `SQUATS=1`: what the model calls each squat passage's labelled patch (its peak,
/// wherever the screen put candidates), by severity and 20 km/h band, and how many
/// peaks are below the floor: whether a miss is the classifier's or the signal's.
fn squat_calls(
    trips: &[support::Trip],
    screen: ScreenParams,
    params: &ChannelParams,
    model: &detect::logistic::Model,
) {
    let mut calls = std::collections::BTreeMap::<(String, u32), [usize; 5]>::new();
    let mut work = Vec::new();
    for trip in trips {
        let (patches, _, _) = support::labelled(std::slice::from_ref(trip), screen, params);
        for p in patches.iter().filter(|p| p.class == detect::Class::Squat) {
            let Some(d) = p.defect.map(|i| &trip.defects[i]) else {
                continue;
            };
            let severity = match (d.depth_m, d.length_m) {
                (Some(depth), Some(length)) => bundle::Severity::of_squat(depth, length).name(),
                _ => "unknown",
            };
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let band = (p.speed_m_per_s * 3.6 / 20.0).floor() as u32 * 20;
            let e = calls.entry((severity.to_owned(), band)).or_default();
            if f64::from(p.peak_m_per_s2) < params.floors.of(detect::Class::Squat) {
                e[4] += 1;
            }
            count_call(e, model, &p.features, &mut work);
        }
    }
    eprintln!("squat passages' patches called (none, squat, joint, weld; peak below the floor):");
    for ((severity, band), c) in calls {
        eprintln!("  {severity:9} {band:3}-{:3} km/h: {c:?}", band + 20);
    }
}

/// Leave-one-defect-out over every `every`-th defect of `trips` (the first training
/// campaign's runs, defects in group order): each defect's passages called by a model
/// trained without them.
fn leave_one_out(
    data: &Dataset<'_>,
    params: &detect::train::ValidTrainParams,
    model: &detect::logistic::Model,
    trips: &[support::Trip],
    every: usize,
) {
    let mut target = std::collections::BTreeMap::<u64, String>::new();
    for t in trips {
        for d in &t.defects {
            let name = match d.severity {
                Some(s) => format!("squat {}", s.name()),
                None => d.kind.name().to_owned(),
            };
            target
                .entry(detect::dataset::defect_group(d))
                .or_insert(name);
        }
    }
    let groups: Vec<u64> = target.keys().copied().step_by(every.max(1)).collect();
    let t = Instant::now();
    let held = detect::leave_out::leave_one_defect_out(data, params, model, &groups, &|done| {
        if done % 20 == 0 {
            eprintln!("left out {done} of {} defects", groups.len());
        }
        true
    })
    .expect("leave-one-out");
    let mut by = std::collections::BTreeMap::<&str, (usize, usize, usize)>::new();
    for h in &held {
        let (hits, all) = h.hits();
        let e = by.entry(target[&h.group].as_str()).or_default();
        e.0 += hits;
        e.1 += all;
        e.2 += 1;
    }
    println!(
        "== leave-one-defect-out: {} of {} defects (every {every}th) in {:.0} s (passages called their own class by a model trained without them)",
        held.len(),
        target.len(),
        t.elapsed().as_secs_f64()
    );
    for (name, (hits, all, defects)) in by {
        #[allow(clippy::cast_precision_loss)]
        let pct = 100.0 * hits as f64 / all.max(1) as f64;
        println!("  {name:<16} {hits:>4} / {all:<4} {pct:5.1} %  ({defects} defects)");
    }
}

/// `WELD_CALLS=1`: what the model calls each weld passage's labelled patch, by crown or
/// dip, length (100 mm bins) and how far its peak stands out of the background
/// (peak / background rms, bins of 2), with how many the threshold and quiet tiers
/// would not offer (the long-wave tier may):
/// whether a miss is the classifier's or the signal's.
fn weld_calls(
    campaign_file: &str,
    trips: &[support::Trip],
    screen: ScreenParams,
    params: &ChannelParams,
    model: &detect::logistic::Model,
) {
    let welds = weld_shapes(campaign_file);
    let quiet = screen.quiet.expect("quiet track screen");
    let mut calls = std::collections::BTreeMap::<(bool, u32, u32), [usize; 5]>::new();
    let mut work = Vec::new();
    for trip in trips {
        let (patches, _, _) = support::labelled(std::slice::from_ref(trip), screen, params);
        for p in patches.iter().filter(|p| p.class == detect::Class::Weld) {
            let Some(d) = p.defect.map(|i| &trip.defects[i]) else {
                continue;
            };
            let Some(&(height_m, length_m)) = welds.get(&d.id) else {
                continue;
            };
            let ratio = f64::from(p.peak_m_per_s2) / f64::from(p.background_rms_m_per_s2);
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let key = (
                height_m > 0.0,
                (length_m * 10.0).floor() as u32 * 100,
                (ratio / 2.0).floor().min(5.0) as u32 * 2,
            );
            let e = calls.entry(key).or_default();
            let peak = f64::from(p.peak_m_per_s2);
            let offered = peak >= screen.threshold_m_per_s2
                || (peak >= quiet.threshold_m_per_s2 && ratio >= quiet.min_peak_to_background);
            if !offered {
                e[4] += 1;
            }
            count_call(e, model, &p.features, &mut work);
        }
    }
    eprintln!(
        "weld passages' patches called (none, squat, joint, weld; not offered by the screen):"
    );
    for ((crown, length, ratio), c) in calls {
        let shape = if crown { "crown" } else { "dip" };
        eprintln!(
            "  {shape:5} {length:3}-{:3} mm, peak/background {ratio:2}-{:2}: {c:?}",
            length + 100,
            ratio + 2
        );
    }
}

/// The defect kind of a `WITHOUT` comparison.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Kind {
    Weld,
    Joint,
}

/// `WITHOUT=weld` or `WITHOUT=joint`: how far each passage of that kind stands out of
/// the same runs made without the campaign's defects of that kind (`random_welds` and
/// `welds`, or `random_joints` and `joints`, removed: the roughness, motion and noise
/// are drawn from streams of their own; the other kinds' random places, which avoid
/// this kind's, may move, and a passage where the bare run has a defect within two
/// passage radii is left out). For each passage: the peak of the high-passed ABA within the passage radius with the
/// defect over the peak at the same place without it, and what the model calls each
/// patch, by speed band: whether a miss is physics.
fn detectability(
    campaign_file: &str,
    trips: &[support::Trip],
    screen_params: ScreenParams,
    model: &detect::logistic::Model,
    kind: Kind,
) {
    let (keys, defect_kind, class, name) = match kind {
        Kind::Weld => (
            ["random_welds", "welds"],
            bundle::DefectKind::Weld,
            detect::Class::Weld,
            "weld",
        ),
        Kind::Joint => (
            ["random_joints", "joints"],
            bundle::DefectKind::InsulatedJoint,
            detect::Class::InsulatedJoint,
            "joint",
        ),
    };
    let mut campaign: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(campaign_file).expect("campaign"))
            .expect("json");
    let obj = campaign.as_object_mut().expect("object");
    for k in keys {
        obj.remove(k);
    }
    let without_file = std::env::temp_dir().join(format!(
        "{}-without-{name}s.json",
        std::path::Path::new(campaign_file)
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("campaign")
    ));
    std::fs::write(&without_file, campaign.to_string()).expect("write");
    let without = support::runs(without_file.to_str().expect("path"));
    let params = ChannelParams::default();
    // By band: passages, ratio >= 1.5, >= 2, and calls (with, without) of weld / none.
    let mut by_band = std::collections::BTreeMap::<String, [usize; 7]>::new();
    let mut occupied = 0;
    let mut work = Vec::new();
    let mut out = vec![0.0f32; detect::features::N_FEATURES];
    for (trip, bare) in trips.iter().zip(&without) {
        let screen = Screen::new(trip.fs, screen_params).expect("screen");
        let ex = PatchExtractor::new(trip.fs).expect("extractor");
        for ch in trip.layout.vertical_channels() {
            let (x, y) = (&trip.channels[ch], &bare.channels[ch]);
            let mut px = ex.over(x, 0);
            let mut py = ex.over(y, 0);
            for p in trip.layout.passages(ch, &trip.defects) {
                let d = &trip.defects[p.defect];
                if d.kind != defect_kind {
                    continue;
                }
                // The other kinds' random places avoid this kind's, so without it they
                // may differ: a place where the bare run has a defect of its own is no
                // bare track.
                if bare.defects.iter().any(|o| {
                    o.line == d.line
                        && (o.chainage_m - d.chainage_m).abs() < 2.0 * params.passage_radius_m
                }) {
                    occupied += 1;
                    continue;
                }
                #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                let centre = (p.t_s * trip.fs).round() as u64;
                #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                let r = (params.passage_radius_m / p.speed_m_per_s * trip.fs).ceil() as u64;
                let m = screen.margin() as u64;
                let (a, b) = (
                    centre.saturating_sub(r + m) as usize,
                    ((centre + r + m + 1) as usize).min(x.len()),
                );
                let range = centre.saturating_sub(r)..centre + r + 1;
                let (Some(cx), Some(cy)) = (
                    screen.peak_in(&x[a..b], a as u64, range.clone(), p.speed_m_per_s),
                    screen.peak_in(&y[a..b], a as u64, range, p.speed_m_per_s),
                ) else {
                    continue;
                };
                let ratio = f64::from(cx.peak_m_per_s2) / f64::from(cy.peak_m_per_s2).max(1e-9);
                let mut call = |patches: &mut detect::features::SignalPatches<'_>, sample| {
                    patches
                        .patch_at_sample(sample, &mut out)
                        .ok()
                        .map(|()| model.decide(&out, &mut work).class)
                };
                let (kx, ky) = (call(&mut px, cx.sample), call(&mut py, cy.sample));
                #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                let band = (p.speed_m_per_s * 3.6 / 20.0).floor() as u32 * 20;
                let e = by_band
                    .entry(format!("{band:3}-{:3}", band + 20))
                    .or_default();
                e[0] += 1;
                e[1] += usize::from(ratio >= 1.5);
                e[2] += usize::from(ratio >= 2.0);
                e[3] += usize::from(kx == Some(class));
                e[4] += usize::from(kx == Some(detect::Class::None));
                e[5] += usize::from(ky == Some(detect::Class::None));
                e[6] += usize::from(kx == Some(detect::Class::None) && ratio < 1.5);
            }
        }
    }
    eprintln!(
        "{name} passages against the same runs without {name}s, by km/h: passages, peak ratio >= 1.5, >= 2; \
         called {name}, called none; the bare place called none; called none with ratio < 1.5"
    );
    for (band, e) in by_band {
        eprintln!("  {band}: {e:?}");
    }
    eprintln!("  left out: {occupied} passages where the run without {name}s has a defect");
}

/// `LOWFREQ=1`: the screen's long-wave measure (`Screen::long_wave_stand_out`, step 5
/// of `detect::candidates`) at each passage, by kind; and on track at least 5 m from
/// any defect, how often 1 m of rail reaches each ratio.
fn low_frequency_ratios(trips: &[support::Trip], screen_params: ScreenParams) {
    let ratios = [3.0, 4.0, 5.0, 6.0, 8.0, 10.0];
    let bucket = |ratio: f64| ratios.iter().take_while(|r| ratio >= **r).count();
    let mut by_kind = std::collections::BTreeMap::<String, [usize; 7]>::new();
    let (mut plain_m, mut plain_hits) = (0.0f64, [0usize; 6]);
    for trip in trips {
        let screen = Screen::new(trip.fs, screen_params).expect("screen");
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let sample = |t: f64| (t * trip.fs).round() as u64;
        for ch in trip.layout.vertical_channels() {
            let x = &trip.channels[ch];
            let passages = trip.layout.passages(ch, &trip.defects);
            let at: Vec<(u64, f64)> = passages
                .iter()
                .map(|p| (sample(p.t_s), p.speed_m_per_s))
                .collect();
            for (p, r) in passages.iter().zip(screen.long_wave_stand_out(x, 0, &at)) {
                let kind = format!("{:?}", trip.defects[p.defect].kind);
                by_kind.entry(kind).or_default()[bucket(r)] += 1;
            }
            // Plain track: the centres of 1 m pieces 5 m or more from every defect.
            let mut at = Vec::new();
            #[allow(clippy::cast_precision_loss)]
            let end_s = x.len() as f64 / trip.fs - 1.0;
            let mut t = 1.0;
            while t < end_s {
                let v = trip.layout.speed_at(t).unwrap_or(0.0);
                let place = trip.layout.place(ch, t);
                if v < 5.0 || place.is_none() {
                    t += 0.1;
                    continue;
                }
                let near = place.is_some_and(|place| {
                    trip.defects.iter().any(|d| {
                        d.line == place.line && (d.chainage_m - place.chainage_m).abs() < 5.0
                    })
                });
                if !near {
                    at.push((sample(t), v));
                }
                t += 1.0 / v;
            }
            for r in screen.long_wave_stand_out(x, 0, &at) {
                for hit in plain_hits.iter_mut().take(bucket(r)) {
                    *hit += 1;
                }
                plain_m += 1.0;
            }
        }
    }
    eprintln!("long-wave peak/background by kind (below {ratios:?}, then above the last):");
    for (kind, c) in by_kind {
        eprintln!("  {kind:16} {c:?}");
    }
    for (r, h) in ratios.iter().zip(plain_hits) {
        #[allow(clippy::cast_precision_loss)]
        let per_km = h as f64 / plain_m * 1000.0;
        eprintln!("  plain track: ratio >= {r}: {per_km:.1} per km of one channel");
    }
}

/// Adds one to `counts` at the class the model calls `features` (in `Class::ALL` order).
fn count_call(
    counts: &mut [usize; 5],
    model: &detect::logistic::Model,
    features: &[f32],
    work: &mut Vec<f32>,
) {
    let call = model.decide(features, work).class;
    counts[detect::Class::ALL
        .iter()
        .position(|c| *c == call)
        .unwrap_or(0)] += 1;
}

/// The welds of the campaign file's line: defect id → (height m, negative for a dip;
/// length m).
fn weld_shapes(campaign_file: &str) -> std::collections::HashMap<String, (f64, f64)> {
    let campaign =
        synth::Campaign::from_json_str(&std::fs::read_to_string(campaign_file).expect("campaign"))
            .expect("campaign");
    let generator = synth::Generator::new(campaign).expect("valid campaign");
    generator
        .line()
        .defects
        .iter()
        .filter_map(|d| match d.shape {
            synth::line::Shape::Weld { height_m, length_m } => {
                Some((d.id.clone(), (height_m, length_m)))
            }
            _ => None,
        })
        .collect()
}
