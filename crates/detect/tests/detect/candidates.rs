//! The screen against its definition written out by brute force, in chunks and whole.

use detect::candidates::{Candidate, Screen, ScreenParams};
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
    let mut out = Vec::new();
    for n in 0..x.len() {
        #[allow(clippy::cast_precision_loss)]
        let t = n as f64 / fs;
        #[allow(clippy::cast_possible_truncation)]
        if e[n] < p.threshold_m_per_s2 as f32 {
            continue;
        }
        let Some(v) = speed_at(t).filter(|v| *v >= p.min_speed_m_per_s) else {
            continue;
        };
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let r = ((p.suppression_radius_m * fs / v).round() as usize).max(32);
        let before = (n.saturating_sub(r)..n).all(|m| e[m] < e[n]);
        let after = (n + 1..=(n + r).min(x.len() - 1)).all(|m| e[m] <= e[n]);
        if before && after {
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
    let p = ScreenParams {
        threshold_m_per_s2: 25.0,
        ..ScreenParams::default()
    };
    let screen = Screen::new(fs, p).expect("valid");
    for _ in 0..5 {
        let x = signal(&mut rng, 12_000);
        let want = brute_force(&x, fs, &p, &speed_profile);
        let got: Vec<u64> = screen
            .scan(&x, 0, 0..x.len() as u64, &speed_profile)
            .iter()
            .map(|c| c.sample)
            .collect();
        assert!(!want.is_empty());
        assert_eq!(got, want);
    }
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
    let screen = Screen::new(fs, ScreenParams::default()).expect("valid");
    let found = screen.scan(&x, 0, 0..n as u64, &|_| Some(30.0));
    let at: Vec<u64> = found.iter().map(|c| c.sample).collect();
    assert_eq!(at, impulses.map(|i| i as u64).to_vec());
    for c in &found {
        assert!((c.peak_m_per_s2 - 80.0).abs() < 10.0, "{c:?}");
    }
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
}
