//! The screen against its definition written out by brute force, in chunks and whole.

use detect::candidates::{Candidate, LongWave, QuietTrack, Screen, ScreenParams};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The module's definition, sample by sample, O(n·R).
fn brute_force(
    x: &[f32],
    fs: f64,
    p: &ScreenParams,
    speed_at: &dyn Fn(f64) -> Option<f64>,
) -> Vec<u64> {
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let h = (p.high_pass_half_window_s * fs).round() as usize;
    let e: Vec<f32> = (0..x.len())
        .map(|i| {
            let (a, b) = (i.saturating_sub(h), (i + h + 1).min(x.len()));
            #[allow(clippy::cast_precision_loss)]
            let mean = x[a..b].iter().map(|v| f64::from(*v)).sum::<f64>() / (b - a) as f64;
            #[allow(clippy::cast_possible_truncation)]
            let d = (f64::from(x[i]) - mean) as f32;
            d.abs()
        })
        .collect();
    let lowest = p
        .quiet
        .map_or(p.threshold_m_per_s2, |q| q.threshold_m_per_s2);
    // The long wave on blocks of 32 samples from the first: |short mean − long mean|.
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let halves = |s: f64| (s * fs / 32.0).round() as usize;
    let hs = halves(1.6e-3).max(1);
    let hl = halves(25e-3).max(hs + 1);
    let blocks: Vec<&[f32]> = x.chunks(32).collect();
    let block_mean = |j: usize, h: usize| {
        let w = &blocks[j.saturating_sub(h)..(j + h + 1).min(blocks.len())];
        let sum: f64 = w
            .iter()
            .map(|b| b.iter().map(|v| f64::from(*v)).sum::<f64>())
            .sum();
        #[allow(clippy::cast_precision_loss)]
        let n = w.iter().map(|b| b.len()).sum::<usize>() as f64;
        sum / n
    };
    let l: Vec<f64> = (0..blocks.len())
        .map(|j| (block_mean(j, hs) - block_mean(j, hl)).abs())
        .collect();
    let mut out = Vec::new();
    for n in 0..x.len() {
        #[allow(clippy::cast_precision_loss)]
        let t = n as f64 / fs;
        #[allow(clippy::cast_possible_truncation)]
        if e[n] < lowest as f32 {
            continue;
        }
        let Some(v) = speed_at(t).filter(|v| *v >= p.min_speed_m_per_s) else {
            continue;
        };
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let r = ((p.suppression_radius_m * fs / v).round() as usize).max(32);
        let before = (n.saturating_sub(r)..n).all(|m| e[m] < e[n]);
        let after = (n + 1..=(n + r).min(x.len() - 1)).all(|m| e[m] <= e[n]);
        if !(before && after) {
            continue;
        }
        // Background: rms of e over ±background_radius_m of rail, clipped to the signal.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let rb = ((p.background_radius_m * fs / v).round() as usize).max(32);
        let w = &e[n.saturating_sub(rb)..(n + rb + 1).min(x.len())];
        #[allow(clippy::cast_precision_loss)]
        let b = (w.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>() / w.len() as f64).sqrt();
        let peak = f64::from(e[n]);
        let loud = peak >= p.threshold_m_per_s2;
        let quiet = p
            .quiet
            .is_some_and(|q| peak >= q.min_peak_to_background * b);
        let long_wave = p.long_wave.is_some_and(|w| {
            let k = n / 32;
            let near = &l[k.saturating_sub(r.div_ceil(32))..(k + r.div_ceil(32) + 1).min(l.len())];
            let around =
                &l[k.saturating_sub(rb.div_ceil(32))..(k + rb.div_ceil(32) + 1).min(l.len())];
            let peak = near.iter().copied().fold(0.0, f64::max);
            #[allow(clippy::cast_precision_loss)]
            let rms = (around.iter().map(|v| v * v).sum::<f64>() / around.len() as f64).sqrt();
            rms > 0.0 && peak >= w.min_peak_to_background * rms
        });
        if peak >= p.min_peak_to_background * b && (loud || quiet || long_wave) {
            out.push(n as u64);
        }
    }
    out
}

/// Roughness-like noise with impulses, on an integer grid so that equal peaks occur.
fn signal(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    let mut x: Vec<f32> = (0..n)
        .map(|_| f32::from(rng.random_range(-12i8..=12)))
        .collect();
    for _ in 0..n / 500 {
        let at = rng.random_range(0..n);
        x[at] += f32::from(rng.random_range(-60i8..=60));
    }
    // Long waves: 10-30 ms humps of a few m/s² (integers, so sums stay exact).
    for _ in 0..n / 4000 {
        let (at, len) = (rng.random_range(0..n), rng.random_range(100..300));
        let height = f32::from(rng.random_range(2i8..=6));
        for v in x.iter_mut().skip(at).take(len) {
            *v += height;
        }
    }
    x
}

fn speed_profile(t: f64) -> Option<f64> {
    // 3 – 45 m/s, unknown for a stretch, standing still for another.
    if (0.30..0.35).contains(&t) {
        None
    } else if (0.6..0.62).contains(&t) {
        Some(0.5)
    } else {
        Some(24.0 + 21.0 * (7.0 * t).sin())
    }
}

#[test]
fn the_screen_finds_exactly_the_peaks_of_its_definition() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let fs = 10_000.0;
    // The quiet tier at the noise's own level, and off; a global ratio on and off;
    // the long wave alone, and on top of the quiet tier.
    for p in [
        ScreenParams {
            threshold_m_per_s2: 40.0,
            quiet: Some(QuietTrack {
                threshold_m_per_s2: 12.0,
                min_peak_to_background: 2.2,
            }),
            long_wave: None,
            ..ScreenParams::default()
        },
        ScreenParams {
            threshold_m_per_s2: 25.0,
            quiet: None,
            long_wave: None,
            min_peak_to_background: 1.5,
            ..ScreenParams::default()
        },
        ScreenParams {
            threshold_m_per_s2: 40.0,
            quiet: Some(QuietTrack {
                threshold_m_per_s2: 12.0,
                min_peak_to_background: 50.0,
            }),
            long_wave: Some(LongWave {
                min_peak_to_background: 2.0,
            }),
            ..ScreenParams::default()
        },
        ScreenParams {
            threshold_m_per_s2: 40.0,
            quiet: Some(QuietTrack {
                threshold_m_per_s2: 12.0,
                min_peak_to_background: 3.0,
            }),
            long_wave: Some(LongWave {
                min_peak_to_background: 2.0,
            }),
            ..ScreenParams::default()
        },
    ] {
        screen_matches_brute_force(&mut rng, fs, p);
    }
}

fn screen_matches_brute_force(rng: &mut ChaCha8Rng, fs: f64, p: ScreenParams) {
    let screen = Screen::new(fs, p).expect("valid");
    let mut quiet_ones = 0;
    for _ in 0..5 {
        let x = signal(rng, 12_000);
        let want = brute_force(&x, fs, &p, &speed_profile);
        let loud = brute_force(
            &x,
            fs,
            &ScreenParams {
                quiet: None,
                long_wave: None,
                ..p
            },
            &speed_profile,
        );
        quiet_ones += want.len() - loud.len();
        let got: Vec<u64> = screen
            .scan(&x, 0, 0..x.len() as u64, &speed_profile)
            .iter()
            .map(|c| c.sample)
            .collect();
        assert!(!want.is_empty());
        assert_eq!(got, want);
    }
    // The quiet tiers, where on, found peaks below the threshold.
    assert_eq!(
        quiet_ones > 0,
        p.quiet.is_some() || p.long_wave.is_some(),
        "{p:?}"
    );
}

#[test]
fn a_channel_screened_in_chunks_gives_the_candidates_of_the_whole() {
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let fs = 10_000.0;
    let p = ScreenParams::default();
    let screen = Screen::new(fs, p).expect("valid");
    let x = signal(&mut rng, 40_000);
    let whole = screen.scan(&x, 0, 0..x.len() as u64, &speed_profile);
    for _ in 0..10 {
        let mut got: Vec<Candidate> = Vec::new();
        let mut start = 0usize;
        while start < x.len() {
            let end = (start + rng.random_range(1..9000)).min(x.len());
            let (a, b) = (
                start.saturating_sub(screen.margin()),
                (end + screen.margin()).min(x.len()),
            );
            got.extend(screen.scan(&x[a..b], a as u64, start as u64..end as u64, &speed_profile));
            start = end;
        }
        assert_eq!(got, whole);
    }
}

#[test]
fn impulses_on_a_quasi_static_swing_are_found_where_they_are() {
    let fs = 20_000.0;
    // A 3 Hz swing of ±150 m/s² (far above the threshold, but quasi-static), white
    // noise of 2 m/s², and five impulses 1 m apart at 30 m/s.
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let n = 60_000;
    let impulses = [10_000usize, 10_667, 20_000, 33_333, 50_001];
    #[allow(clippy::cast_precision_loss, clippy::cast_possible_truncation)]
    let mut x: Vec<f32> = (0..n)
        .map(|i| {
            let t = i as f64 / fs;
            (150.0 * (2.0 * std::f64::consts::PI * 3.0 * t).sin()
                + 2.0 * super::logistic::normal(&mut rng)) as f32
        })
        .collect();
    for &i in &impulses {
        x[i] += 80.0;
    }
    // The threshold's tier alone (white noise has 4σ peaks that the quiet tier takes).
    let p = ScreenParams {
        quiet: None,
        long_wave: None,
        ..ScreenParams::default()
    };
    let screen = Screen::new(fs, p).expect("valid");
    let found = screen.scan(&x, 0, 0..n as u64, &|_| Some(30.0));
    let at: Vec<u64> = found.iter().map(|c| c.sample).collect();
    assert_eq!(at, impulses.map(|i| i as u64).to_vec());
    for c in &found {
        assert!((c.peak_m_per_s2 - 80.0).abs() < 10.0, "{c:?}");
    }
}

#[test]
fn a_weak_impact_is_a_candidate_on_quiet_track_and_not_among_loud_roughness() {
    // An impulse of 12 m/s², below the 20 m/s² threshold, on white noise of rms σ
    // (rms of its high-passed magnitude ≈ σ): a candidate at σ = 1 (ratio ≈ 12 ≥ 4),
    // not at σ = 4 (ratio ≈ 3 < 4), and never with the quiet tier off.
    let fs = 20_000.0;
    let at = 20_000usize;
    for (sigma, quiet_on, want) in [(1.0, true, true), (4.0, true, false), (1.0, false, false)] {
        let mut rng = ChaCha8Rng::seed_from_u64(24);
        #[allow(clippy::cast_possible_truncation)]
        let mut x: Vec<f32> = (0..40_000)
            .map(|_| {
                (sigma * super::logistic::normal(&mut rng)).clamp(-2.5 * sigma, 2.5 * sigma) as f32
            })
            .collect();
        x[at] += 12.0;
        let mut p = ScreenParams {
            long_wave: None,
            ..ScreenParams::default()
        };
        if !quiet_on {
            p.quiet = None;
        }
        let found = Screen::new(fs, p)
            .expect("valid")
            .scan(&x, 0, 0..x.len() as u64, &|_| Some(15.0));
        let hit = found.iter().any(|c| c.sample == at as u64);
        assert_eq!(hit, want, "σ = {sigma}, quiet tier {quiet_on}: {found:?}");
        // Nothing else stands out: the noise is clipped at 2.5σ, below 8 m/s² or 4 b.
        assert!(found.iter().all(|c| c.sample == at as u64), "{found:?}");
    }
}

#[test]
fn a_weak_peak_on_a_long_wave_is_a_candidate_where_the_quiet_tier_misses_it() {
    // The impulse of 12 m/s² on white noise of σ = 4 (ratio ≈ 3 < 4: the quiet tier
    // misses it, above), now on a weld-like long wave: a raised cosine of 20 m/s² over
    // 20 ms (50 Hz; the 5 ms high-pass leaves it a few m/s²). Its long-wave value
    // stands tens of times out of the noise's block means (σ/√160 ≈ 0.3 m/s²), so the
    // long-wave tier offers the peak; without the tier, or without the wave, not.
    let fs = 20_000.0;
    let at = 20_000usize;
    for (wave, tier, want) in [
        (true, true, true),
        (true, false, false),
        (false, true, false),
    ] {
        let mut rng = ChaCha8Rng::seed_from_u64(24);
        #[allow(clippy::cast_possible_truncation)]
        let mut x: Vec<f32> = (0..40_000)
            .map(|_| (4.0 * super::logistic::normal(&mut rng)).clamp(-10.0, 10.0) as f32)
            .collect();
        x[at] += 12.0;
        if wave {
            for (i, v) in x[at - 200..at + 200].iter_mut().enumerate() {
                #[allow(clippy::cast_precision_loss, clippy::cast_possible_truncation)]
                let phase = std::f64::consts::TAU * i as f64 / 400.0;
                *v += (10.0 * (1.0 - phase.cos())) as f32;
            }
        }
        let mut p = ScreenParams::default();
        if !tier {
            p.long_wave = None;
        }
        let screen = Screen::new(fs, p).expect("valid");
        let found = screen.scan(&x, 0, 0..x.len() as u64, &|_| Some(15.0));
        let hit = found.iter().any(|c| c.sample == at as u64);
        assert_eq!(hit, want, "wave {wave}, long-wave tier {tier}: {found:?}");
        // The published measure is the one the tier decided by.
        let stands_out = screen.long_wave_stand_out(&x, 0, &[(at as u64, 15.0)])[0];
        if tier {
            assert_eq!(stands_out >= 3.0, hit, "{stands_out}");
        }
    }
}

#[test]
fn artefacts_saved_without_the_quiet_tier_screen_as_before() {
    let old = serde_json::json!({
        "threshold_m_per_s2": 20.0, "suppression_radius_m": 0.5,
        "high_pass_half_window_s": 0.0025, "min_speed_m_per_s": 2.0,
        "background_radius_m": 5.0, "min_peak_to_background": 0.0
    });
    let p: ScreenParams = serde_json::from_value(old).expect("old artefact");
    assert_eq!((p.quiet, p.long_wave), (None, None));
}

#[test]
fn screen_settings_are_checked() {
    let bad = ScreenParams {
        suppression_radius_m: 0.0,
        ..ScreenParams::default()
    };
    assert!(matches!(
        Screen::new(20_000.0, bad),
        Err(detect::DetectError::InvalidParam {
            field: "suppression_radius_m",
            ..
        })
    ));
    for (q, field) in [
        ((25.0, 4.0), "quiet.threshold_m_per_s2"),
        ((0.0, 4.0), "quiet.threshold_m_per_s2"),
        ((8.0, 0.5), "quiet.min_peak_to_background"),
        ((8.0, f64::NAN), "quiet.min_peak_to_background"),
    ] {
        let bad = ScreenParams {
            quiet: Some(QuietTrack {
                threshold_m_per_s2: q.0,
                min_peak_to_background: q.1,
            }),
            ..ScreenParams::default()
        };
        assert!(
            matches!(Screen::new(20_000.0, bad), Err(detect::DetectError::InvalidParam { field: f, .. }) if f == field),
            "{q:?}"
        );
    }
    for (p, field) in [
        (
            ScreenParams {
                quiet: None,
                ..ScreenParams::default()
            },
            "long_wave",
        ),
        (
            ScreenParams {
                long_wave: Some(LongWave {
                    min_peak_to_background: 0.9,
                }),
                ..ScreenParams::default()
            },
            "long_wave.min_peak_to_background",
        ),
    ] {
        assert!(
            matches!(Screen::new(20_000.0, p), Err(detect::DetectError::InvalidParam { field: f, .. }) if f == field),
            "{field}"
        );
    }
}
