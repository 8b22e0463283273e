//! Synthetic campaigns against independent truths: the bundle contract's own validator,
//! the position mapping of `bundle::trajectory` (the detector's), a Welch estimate of the
//! roughness spectrum, the full non-linear WERAN model, and byte equality under a seed.

use bundle::trajectory::{SmoothingParams, Trajectory, rail_side};
use bundle::{Orientation, Rail};
use synth::campaign::{
    Campaign, JointPlacement, RecorderSpec, RoughnessSpec, RunSpec, SquatPlacement, Travel,
    WavEncoding,
};
use synth::linear::LinearResponse;
use synth::roughness::{PROFILE_DX_M, band_edges};
use synth::{ComputeGreen, Generator, RunBundle};
use weran::scenario::{RunLimits, Scenario, SurfaceSpec};
use weran::surface::{ISO3095_LIMIT, MeasuredLines, Surface};

fn no_cancel() -> bool {
    false
}

fn generate(c: &Campaign, run: usize) -> RunBundle {
    Generator::new(c.clone())
        .expect("valid campaign")
        .generate_run(run, &ComputeGreen, &no_cancel)
        .expect("generated")
}

fn validated(b: &RunBundle) -> bundle::ValidatedBundle {
    let mut src = b.to_memory_source().expect("in memory");
    match bundle::validate_bundle(&mut src, |_, _| Ok(())) {
        Ok(v) => v,
        Err(e) => panic!("{} rejected: {e}", b.name),
    }
}

/// A short section with squats on both rails and a joint; runs in both directions and
/// both orientations.
fn impact_campaign() -> Campaign {
    let squat = |id: &str, pos: f64, rail: Rail, depth: f64, len: f64| SquatPlacement {
        id: Some(id.into()),
        position_m: pos,
        rail,
        depth_mm: depth,
        length_mm: len,
        width_mm: len * 0.9,
        depth_growth_mm_per_run: 0.1,
        ..SquatPlacement::default()
    };
    let run = |travel, orientation, speed: f64, date: &str| RunSpec {
        recorded_at: date.into(),
        travel,
        orientation,
        cruise_speed_kmh: speed,
        speed_spread_kmh: 8.0,
        speed_change_every_m: 100.0,
        odometry_jitter_m: 0.03,
        ..RunSpec::default()
    };
    Campaign {
        name: "impacts".into(),
        seed: 11,
        length_m: 240.0,
        roughness: RoughnessSpec {
            offset_db: -5.0,
            ..RoughnessSpec::default()
        },
        squats: vec![
            squat("A", 40.3, Rail::Left, 0.8, 30.0),
            squat("B", 95.17, Rail::Right, 1.0, 40.0),
            squat("C", 150.41, Rail::Left, 0.6, 25.0),
        ],
        joints: vec![JointPlacement {
            id: Some("J".into()),
            position_m: 200.0,
            ..JointPlacement::default()
        }],
        runs: vec![
            run(
                Travel::Increasing,
                Orientation::Forward,
                80.0,
                "2026-03-14T09:12:00Z",
            ),
            run(
                Travel::Decreasing,
                Orientation::Forward,
                100.0,
                "2026-05-14T09:12:00Z",
            ),
            run(
                Travel::Increasing,
                Orientation::Reverse,
                60.0,
                "2026-07-14T09:12:00Z",
            ),
        ],
        ..Campaign::default()
    }
}

/// Truth: the `smw-trip/1` validator of the ingest path. Both WAV encodings, lateral
/// channels, several segments, both directions: every bundle is accepted whole, without
/// warnings, as a folder and as a tar; channel count and duration are those generated.
#[test]
fn generated_bundles_pass_the_ingest_validation() {
    let mut c = Campaign {
        name: "valid".into(),
        length_m: 120.0,
        lateral_channels: true,
        squats: vec![SquatPlacement {
            position_m: 60.0,
            ..SquatPlacement::default()
        }],
        recorder: RecorderSpec {
            max_segment_mib: 1,
            ..RecorderSpec::default()
        },
        runs: vec![
            RunSpec::default(),
            RunSpec {
                travel: Travel::Decreasing,
                orientation: Orientation::Reverse,
                ..RunSpec::default()
            },
        ],
        ..Campaign::default()
    };
    for encoding in [WavEncoding::Pcm24, WavEncoding::Float32] {
        c.recorder.encoding = encoding;
        for k in 0..2 {
            let b = generate(&c, k);
            let v = validated(&b);
            assert!(v.warnings.is_empty(), "{:?}", v.warnings);
            assert_eq!(v.trip.channels.len(), 6);
            assert!(v.segments.len() > 1, "expected several segments");
            assert_eq!(v.n_frames as usize, b.channels[0].len());
            assert_eq!(v.defects.as_ref().map(Vec::len), Some(1));
            let mut tar = Vec::new();
            b.write_tar(&mut tar).expect("tar");
            let vt = bundle::validate_tar(std::io::Cursor::new(tar), |_, _| Ok(()))
                .unwrap_or_else(|e| panic!("tar rejected: {e}"));
            assert_eq!(vt.digest, v.digest, "tar and folder are the same bundle");
        }
    }
}

/// Truth: `bundle::trajectory` — the detector's position mapping, from the bundle's own
/// `position.csv` and `trip.json` (smoothing, axle offsets, orientation, rail side). For
/// every defect and every vertical channel on its rail, the impact near the mapped
/// crossing (the first sample reaching half the largest |ABA| within ±0.5 m) lies within
/// ±0.05 m of the defect's km in `defects.csv`; channels on the other rail see no impact
/// there. Runs in both directions, both orientations, 60–100 km/h.
#[test]
fn defect_positions_coincide_with_the_impacts_after_position_mapping() {
    let c = impact_campaign();
    let g = Generator::new(c.clone()).expect("valid");
    let mut worst: f64 = 0.0;
    for k in 0..c.runs.len() {
        let b = g
            .generate_run(k, &ComputeGreen, &no_cancel)
            .expect("generated");
        let v = validated(&b);
        let traj = Trajectory::new(&v.fixes, SmoothingParams::default()).expect("trajectory");
        let fs = f64::from(v.trip.sample_rate_hz);
        let defects = v.defects.clone().expect("defects.csv");
        for d in &defects {
            for (ch, chan) in v.trip.channels.iter().enumerate() {
                if chan.axis != bundle::Axis::Vertical {
                    continue;
                }
                let y = &b.channels[ch];
                let pos = |i: usize| {
                    traj.axle_position_at(i as f64 / fs, chan.offset_m, v.trip.orientation)
                        .expect("mapped")
                };
                // Samples whose mapped position is within 0.5 m of the defect.
                let near: Vec<usize> = (0..y.len())
                    .step_by(4)
                    .filter(|&i| (pos(i).chainage_m - d.chainage_m).abs() < 0.5)
                    .collect();
                assert!(!near.is_empty(), "{} never reached in run {k}", d.id);
                let (a, z) = (
                    near[0].saturating_sub(8),
                    (near[near.len() - 1] + 8).min(y.len()),
                );
                let peak = (a..z)
                    .max_by(|&i, &j| y[i].abs().total_cmp(&y[j].abs()))
                    .expect("non-empty");
                // The impact: the first sample reaching half the window's largest |ABA|
                // (a dipped joint rings on at the same level for half a metre).
                let onset = (a..z)
                    .find(|&i| y[i].abs() >= 0.5 * y[peak].abs())
                    .unwrap_or(peak);
                let p = pos(onset);
                let on_rail = rail_side(chan.side, p.forward_end_towards_increasing_km) == d.rail;
                let rms =
                    (y.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>() / y.len() as f64).sqrt();
                if on_rail {
                    let err = p.chainage_m - d.chainage_m;
                    worst = worst.max(err.abs());
                    eprintln!("run {k} {} {}: {err:+.3} m", d.id, chan.name);
                    assert!(
                        err.abs() <= 0.05,
                        "run {k} {} channel {}: impact at {:.3} m, defect at {:.3} m",
                        d.id,
                        chan.name,
                        p.chainage_m,
                        d.chainage_m
                    );
                    assert!(
                        f64::from(y[peak].abs()) > 8.0 * rms,
                        "{} impact not above the rolling noise",
                        d.id
                    );
                } else if !defects
                    .iter()
                    .any(|o| o.rail != d.rail && (o.chainage_m - d.chainage_m).abs() < 1.0)
                {
                    assert!(
                        f64::from(y[peak].abs()) < 0.5 * 8.0 * rms.max(1.0) + 30.0,
                        "run {k} {} seen on the other rail by {}",
                        d.id,
                        chan.name
                    );
                }
            }
        }
    }
    eprintln!("largest impact position error: {:.4} m", worst);
}

/// Truth: a Welch estimate (the `signal` crate's STFT, independent of the block FFT
/// synthesis) integrated over each one-third-octave band. With the level variation off,
/// both rails match the requested spectrum — ISO 3095 limit curve + 3 dB, and a custom
/// one — within 1 dB in every band.
#[test]
fn roughness_re_measured_from_the_rail_matches_the_requested_spectrum() {
    let custom = vec![
        weran::scenario::BandSpec {
            wavelength_mm: 100.0,
            level_db: 8.0,
        },
        weran::scenario::BandSpec {
            wavelength_mm: 80.0,
            level_db: 2.0,
        },
        weran::scenario::BandSpec {
            wavelength_mm: 63.0,
            level_db: 5.0,
        },
        weran::scenario::BandSpec {
            wavelength_mm: 50.0,
            level_db: -10.0,
        },
        weran::scenario::BandSpec {
            wavelength_mm: 40.0,
            level_db: -3.0,
        },
        weran::scenario::BandSpec {
            wavelength_mm: 31.5,
            level_db: 0.0,
        },
    ];
    for (spectrum, offset) in [(None, 3.0), (Some(custom), 0.0)] {
        let c = Campaign {
            length_m: 600.0,
            roughness: RoughnessSpec {
                spectrum: spectrum.clone(),
                offset_db: offset,
                level_variation_db: 0.0,
                ..RoughnessSpec::default()
            },
            ..Campaign::default()
        };
        let g = Generator::new(c).expect("valid");
        let bands: Vec<(f64, f64)> = match &spectrum {
            Some(b) => b
                .iter()
                .map(|b| (b.wavelength_mm * 1e-3, b.level_db))
                .collect(),
            None => ISO3095_LIMIT
                .iter()
                .map(|&(l, d)| (l, d + offset))
                .collect(),
        };
        for rail in &g.line().roughness {
            let z: Vec<f64> = rail.z_m.iter().map(|&v| f64::from(v)).collect();
            let stft = signal::Stft::<f64>::new(signal::StftParams {
                window: signal::Window::HannPeriodic,
                window_len: 1 << 15,
                hop: 1 << 14,
                fft_len: 1 << 15,
                sample_rate_hz: 1.0 / PROFILE_DX_M,
                scaling: signal::Scaling::Density,
                detrend: signal::Detrend::Constant,
            })
            .expect("stft");
            let psd = stft.welch(&z).expect("welch");
            let dk = 1.0 / (PROFILE_DX_M * (1 << 15) as f64);
            for ((lo, hi, _), &(lambda, level)) in band_edges(&bands).iter().zip(&bands) {
                let ms: f64 = psd
                    .values
                    .iter()
                    .enumerate()
                    .filter(|(k, _)| {
                        let f = *k as f64 * dk;
                        f >= *lo && f < *hi
                    })
                    .map(|(_, p)| p * dk)
                    .sum();
                let measured = 10.0 * (ms / 1e-12).log10();
                assert!(
                    (measured - level).abs() <= 1.0,
                    "band {:.1} mm: measured {measured:.2} dB, requested {level:.2} dB",
                    lambda * 1e3
                );
            }
        }
    }
}

/// Truth: the full non-linear WERAN model (Hertz on the wheel-filtered centre line, moving
/// discrete supports) over the same roughness-only rail at constant speed (60 and
/// 120 km/h). Stated tolerance of the linearisation (`synth::linear`): one-third-octave
/// ABA levels from 100 Hz to 5 kHz within 1 dB, except the band at the pinned-pinned
/// frequency (1 kHz), where the response varies most along the bay and a time-invariant
/// model can only match on average, within 2 dB; waveform correlation ≥ 0.95 — so a
/// cross-fade between the two models dips by at most 10·log10((1 + 0.95)/2) = −0.11 dB at
/// its middle (no seam).
#[test]
fn linear_model_matches_the_nonlinear_model_on_roughness_only_track() {
    let c = Campaign {
        length_m: 50.0,
        roughness: RoughnessSpec {
            level_variation_db: 0.0,
            ..RoughnessSpec::default()
        },
        ..Campaign::default()
    };
    let g = Generator::new(c).expect("valid");
    // The Hertz passage takes the contact-filtered roughness, as synth's windows do.
    let rough = &g.line().contact_roughness[0];
    let effective = &g.line().effective_roughness[0];
    for speed in [60.0, 120.0] {
        let mut sc = Scenario {
            speed_kmh: speed,
            surface: SurfaceSpec {
                squats: Vec::new(),
                ..SurfaceSpec::default()
            },
            ..Scenario::default()
        };
        sc.run.start_m = 10.0;
        sc.run.end_m = 16.0;
        sc.run.run_in_m = 0.6;
        let mut valid = sc.validate(&RunLimits::default()).expect("valid scenario");
        let x0 = valid.x_start_m - 0.1;
        let n = ((valid.x_end_m + 0.1 - x0) / 1e-4) as usize;
        valid.surface = Surface {
            measured: vec![MeasuredLines {
                start_x_m: x0,
                spacing_m: 1e-4,
                lateral_m: vec![0.0],
                heights_m: vec![(0..n).map(|i| rough.at(x0 + 1e-4 * i as f64)).collect()],
            }],
            ..Surface::default()
        };
        let green = weran::GreenFunctions::compute(&valid.green_inputs()).expect("green");
        let nl = weran::simulate(&valid, &green).expect("non-linear passage");
        let fs = valid.sample_rate_hz;
        let lin = LinearResponse::design(
            &green,
            &valid.wheelset,
            &valid.hertz,
            valid.static_load_n,
            fs,
        );
        // Linear input from 2 m before the output start (filter warm-up), at 2·fs.
        let v = valid.speed_m_per_s;
        let warm = (2.0 / v * fs).round() as usize;
        let x_in0 = valid.x_output_m - warm as f64 * v / fs;
        let n_out = nl.recorded.aba_m_per_s2.len();
        let ls = valid.track.sleeper_spacing_m;
        let x: Vec<f64> = (0..2 * (warm + n_out))
            .map(|j| {
                let xj = x_in0 + v * j as f64 / (2.0 * fs);
                effective.at(xj) + lin.sleeper_roughness_at((xj / ls).rem_euclid(1.0))
            })
            .collect();
        let y = lin.apply_decimated(&x);
        let y = &y[warm..warm + n_out];
        let a = &nl.recorded.aba_m_per_s2;
        let rms = |s: &[f64]| (s.iter().map(|v| v * v).sum::<f64>() / s.len() as f64).sqrt();
        let diff: Vec<f64> = a.iter().zip(y).map(|(p, q)| p - q).collect();
        let rel = rms(&diff) / rms(a);
        let rho = a.iter().zip(y).map(|(p, q)| p * q).sum::<f64>()
            / (a.iter().map(|v| v * v).sum::<f64>() * y.iter().map(|v| v * v).sum::<f64>()).sqrt();
        let stft = signal::Stft::<f64>::new(signal::StftParams {
            window: signal::Window::HannPeriodic,
            window_len: 2048,
            hop: 512,
            fft_len: 2048,
            sample_rate_hz: fs,
            scaling: signal::Scaling::Density,
            detrend: signal::Detrend::Constant,
        })
        .expect("stft");
        let (pa, py) = (stft.welch(a).expect("welch"), stft.welch(y).expect("welch"));
        let df = fs / 2048.0;
        let mut worst: f64 = 0.0;
        let mut fc = 100.0;
        while fc <= 5000.0 {
            let (lo, hi) = (fc / 2f64.powf(1.0 / 6.0), fc * 2f64.powf(1.0 / 6.0));
            let band = |p: &signal::PowerSpectrum| -> f64 {
                p.values
                    .iter()
                    .enumerate()
                    .filter(|(k, _)| (*k as f64 * df) >= lo && (*k as f64 * df) < hi)
                    .map(|(_, v)| v)
                    .sum()
            };
            let d = 10.0 * (band(&py) / band(&pa)).log10();
            eprintln!("  {fc:7.0} Hz: linear − non-linear {d:+.2} dB");
            let pinned_pinned = (lo..hi).contains(&1067.0);
            assert!(
                d.abs() <= if pinned_pinned { 2.0 } else { 1.0 },
                "{speed} km/h, {fc:.0} Hz band: linear − non-linear = {d:+.2} dB"
            );
            if !pinned_pinned {
                worst = worst.max(d.abs());
            }
            fc *= 2f64.powf(1.0 / 3.0);
        }
        eprintln!(
            "{speed} km/h: bands within {worst:.2} dB (pinned-pinned band excepted), correlation {rho:.3}, rms difference {:.1} %",
            100.0 * rel
        );
        assert!(rho >= 0.95, "{speed} km/h: correlation {rho:.3}");
    }
}

/// Property: the same campaign and seed give byte-identical bundles; another seed
/// changes the recording. Squats grow from run to run in `defects.csv`.
#[test]
fn the_same_seed_gives_the_same_bytes_and_squats_grow() {
    let mut c = impact_campaign();
    c.length_m = 120.0;
    c.squats.truncate(2);
    c.joints.clear();
    c.runs.truncate(2);
    let tar = |c: &Campaign, k: usize| {
        let mut t = Vec::new();
        generate(c, k).write_tar(&mut t).expect("tar");
        t
    };
    let a = tar(&c, 0);
    assert_eq!(a, tar(&c, 0), "same seed, different bytes");
    let mut other = c.clone();
    other.seed += 1;
    let o = generate(&other, 0);
    assert_ne!(generate(&c, 0).channels[0], o.channels[0]);
    let depth = |b: &RunBundle| -> f64 {
        let line = b
            .defects_csv
            .lines()
            .find(|l| l.starts_with("A,"))
            .expect("A listed");
        line.split(',')
            .nth(6)
            .and_then(|v| v.parse().ok())
            .expect("depth")
    };
    let (d0, d1) = (depth(&generate(&c, 0)), depth(&generate(&c, 1)));
    assert!((d1 - d0 - 0.1).abs() < 1e-9, "depth {d0} -> {d1}");
}

/// Property: a bad campaign is refused before any work with each field named.
#[test]
fn a_bad_campaign_is_refused_naming_every_field() {
    let text = r#"{"length_m": 0, "runs": [{"cruise_speed_kmh": 300}], "sample_rate_hz": 12345}"#;
    let c = Campaign::from_json_str(text).expect("parses");
    let e = Generator::new(c).expect_err("refused");
    let s = e.to_string();
    for field in ["length_m", "runs[0].cruise_speed_kmh", "sample_rate_hz"] {
        assert!(s.contains(field), "{field} not named in {s}");
    }
}

/// Truth: the Hertz campaign of the same line. With the 3D contact selected the bundle is
/// still valid and its impact sits at the same place (±0.01 m) — the contact model changes
/// the impact's shape and size, not where the wheel meets the squat.
#[test]
fn the_3d_contact_can_be_selected_for_the_passages() {
    let mut c = impact_campaign();
    c.length_m = 80.0;
    c.squats.truncate(1);
    c.joints.clear();
    c.runs.truncate(1);
    c.runs[0].speed_spread_kmh = 0.0;
    let hertz = generate(&c, 0);
    c.contact = weran::scenario::ContactModelKind::Kalker3d;
    let k3d = generate(&c, 0);
    validated(&k3d);
    let peak = |b: &RunBundle| {
        let y = &b.channels[0];
        (0..y.len())
            .max_by(|&i, &j| y[i].abs().total_cmp(&y[j].abs()))
            .expect("samples")
    };
    let (ph, pk) = (peak(&hertz), peak(&k3d));
    let v = c.runs[0].cruise_speed_kmh / 3.6;
    let dx = (ph as f64 - pk as f64).abs() / f64::from(c.sample_rate_hz) * v;
    assert!(dx <= 0.01, "impact {dx:.3} m apart");
    assert_ne!(
        hertz.channels[0], k3d.channels[0],
        "the contact model made no difference"
    );
}

/// Property: the campaign's wheelset is the one under the axles. The shipped table named
/// as a table of its own gives the same bytes as the default; the same table with its
/// axle-box modes 15 % lower (another wheelset) changes the impacts' ABA.
#[test]
fn the_campaign_wheelset_is_the_one_simulated() {
    use weran::scenario::WheelsetModel;
    use weran::wheelset::ModeTable;
    let mut c = impact_campaign();
    c.length_m = 80.0;
    c.squats.truncate(1);
    c.joints.clear();
    c.runs.truncate(1);
    let base = generate(&c, 0);
    let shipped: ModeTable =
        serde_json::from_str(weran::wheelset::DEFAULT_TABLE_JSON).expect("shipped table");
    c.wheelset.model = WheelsetModel::Table;
    c.wheelset.table = Some(shipped.clone());
    assert_eq!(
        generate(&c, 0).channels,
        base.channels,
        "same table, other ABA"
    );
    let mut other = shipped;
    for m in other.modes.iter_mut().filter(|m| m.frequency_hz < 2000.0) {
        m.frequency_hz *= 0.85;
    }
    c.wheelset.table = Some(other);
    let changed = generate(&c, 0);
    validated(&changed);
    let rms = |a: &[f32], b: &[f32]| {
        (a.iter()
            .zip(b)
            .map(|(x, y)| f64::from(x - y).powi(2))
            .sum::<f64>()
            / a.len() as f64)
            .sqrt()
    };
    let d = rms(&changed.channels[0], &base.channels[0]);
    let level = rms(&base.channels[0], &vec![0.0; base.channels[0].len()]);
    assert!(
        d > 0.1 * level,
        "another wheelset changed the ABA by {d} of {level} rms"
    );
}

/// Amplitude of the `cos`/`sin` pair at wavenumber `k` in `z` sampled at `x`.
fn amplitude_at(x: &[f64], z: &[f64], k: f64) -> f64 {
    let n = x.len() as f64;
    let c: f64 = x.iter().zip(z).map(|(x, z)| z * (k * x).cos()).sum::<f64>() * 2.0 / n;
    let s: f64 = x.iter().zip(z).map(|(x, z)| z * (k * x).sin()).sum::<f64>() * 2.0 / n;
    c.hypot(s)
}

#[test]
fn the_contact_filter_is_the_patch_average_and_matches_the_3d_contact() {
    use contact::{
        ContactGeometry, LongitudinalProfile, NormalContactSolver, RailProfile, RailSurface,
        SolverOptions,
    };
    use synth::roughness::{RoughnessProfile, contact_filter};

    let g = Generator::new(Campaign::default()).expect("valid");
    let a = g.line().contact_semi_axis_m;
    let sc = Scenario::default()
        .validate(&RunLimits::default())
        .expect("valid");
    assert!((a - sc.hertz.semi_axes_m(sc.static_load_n).0).abs() < 1e-12);
    // The 3D contact of the same wheel and rail under the same load.
    let geometry =
        ContactGeometry::new(sc.contact_params.clone(), RailProfile::Radius).expect("geometry");
    let grid = geometry
        .grid_for_force(sc.static_load_n, 2.5e-4, 1.6)
        .expect("grid");
    let mut solver = NormalContactSolver::new(
        grid,
        geometry.contact_modulus_pa(),
        SolverOptions::default(),
    )
    .expect("solver");
    let flat = RailSurface::smooth();
    let delta_flat = solver
        .solve_for_force(
            &geometry.gap(&grid, &flat, 0.0).expect("gap"),
            sc.static_load_n,
            None,
        )
        .expect("flat contact")
        .approach_m;
    let amplitude = 1e-6; // ≪ the static approach (~70 µm): the linear regime
    for wavelength in [0.08, 0.04, 0.025, 0.016] {
        // ka from 0.48 to 2.4: the filter from 0.96 down to 0.28.
        let k = 2.0 * std::f64::consts::PI / wavelength;
        let ka = k * a;
        // The equal-weight average over the patch length (see `contact_filter`).
        let closed_form = ka.sin() / ka;
        // synth's filter on a sinusoid, against its closed form.
        let dx = PROFILE_DX_M;
        let n = (1.0 / dx) as usize;
        let profile = RoughnessProfile {
            x0_m: 0.0,
            dx_m: dx,
            z_m: (0..n)
                .map(|i| (amplitude * (k * i as f64 * dx).sin()) as f32)
                .collect(),
        };
        let filtered = contact_filter(&profile, a);
        // Whole periods in the middle of the profile, away from its ends.
        let per_period = (wavelength / dx).round() as usize;
        let range = n / 4..n / 4 + (n / 2 / per_period) * per_period;
        let xs: Vec<f64> = range.clone().map(|i| i as f64 * dx).collect();
        let zf: Vec<f64> = range.map(|i| f64::from(filtered.z_m[i])).collect();
        let ours = amplitude_at(&xs, &zf, k) / amplitude;
        assert!(
            (ours - closed_form).abs() < 0.01,
            "λ = {wavelength}: filter {ours} vs sin(ka)/ka = {closed_form}"
        );
        // The 3D contact: the approach at the static load along one wavelength; the
        // rail raised by z needs z less approach, so the equivalent height is δ_flat − δ.
        let heights: Vec<f64> = (0..n)
            .map(|i| amplitude * (k * (i as f64 * dx - 0.5)).sin())
            .collect();
        let surface = RailSurface::smooth()
            .with(LongitudinalProfile::new(-0.5, dx, heights).expect("profile"));
        let positions: Vec<f64> = (0..16).map(|i| wavelength * i as f64 / 16.0).collect();
        let mut warm: Option<Vec<f64>> = None;
        let equivalent: Vec<f64> = positions
            .iter()
            .map(|&x| {
                let gap = geometry.gap(&grid, &surface, x).expect("gap");
                let s = solver
                    .solve_for_force(&gap, sc.static_load_n, warm.as_deref())
                    .expect("contact");
                assert!(!s.touches_edge, "grid too small");
                warm = Some(s.pressure_pa.clone());
                delta_flat - s.approach_m
            })
            .collect();
        let contact_3d = amplitude_at(&positions, &equivalent, k) / amplitude;
        eprintln!(
            "λ = {:.0} mm, ka = {ka:.2}: filter {ours:.3}, closed form {closed_form:.3}, 3D contact {contact_3d:.3}",
            wavelength * 1e3
        );
        assert!(
            (contact_3d - closed_form).abs() < 0.01,
            "λ = {wavelength}: 3D contact {contact_3d} vs the patch average {closed_form}"
        );
    }
}
