//! STFT tests against truths: Parseval, closed-form sine spectra, the white-noise
//! PSD level, and an independent naive DFT.

use std::f64::consts::PI;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use signal::{DbScale, Detrend, Scaling, SignalError, Stft, StftParams, Window};

fn params(
    window: Window,
    n: usize,
    hop: usize,
    nfft: usize,
    scaling: Scaling,
    detrend: Detrend,
) -> StftParams {
    StftParams {
        window,
        window_len: n,
        hop,
        fft_len: nfft,
        sample_rate_hz: 20_000.0,
        scaling,
        detrend,
    }
}

fn noise(seed: u64, len: usize, offset: f64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..len)
        .map(|_| offset + rng.random_range(-1.0..1.0))
        .collect()
}

/// Gaussian samples by Box–Muller (independent of the code under test).
fn gaussian(seed: u64, len: usize, sigma: f64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..len)
        .map(|_| {
            let u1: f64 = rng.random_range(f64::EPSILON..1.0);
            let u2: f64 = rng.random_range(0.0..1.0);
            sigma * (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
        })
        .collect()
}

fn window_coeffs(window: Window, n: usize) -> Vec<f64> {
    // Written from the textbook definitions, not from the crate.
    (0..n)
        .map(|i| {
            let i = i as f64;
            match window {
                Window::HannPeriodic => (PI * i / n as f64).sin().powi(2),
                Window::HannSymmetric => (PI * i / (n as f64 - 1.0)).sin().powi(2),
                Window::Rectangular => 1.0,
            }
        })
        .collect()
}

/// Independent one-sided PSD of one frame by direct summation of the DFT.
fn naive_frame(p: &StftParams, frame: &[f64]) -> Vec<f64> {
    let w = window_coeffs(p.window, p.window_len);
    let mean = match p.detrend {
        Detrend::None => 0.0,
        Detrend::Constant => frame.iter().sum::<f64>() / frame.len() as f64,
    };
    let xw: Vec<f64> = frame.iter().zip(&w).map(|(x, w)| (x - mean) * w).collect();
    let nb = p.fft_len / 2 + 1;
    let scale = match p.scaling {
        Scaling::Density => 1.0 / (p.sample_rate_hz * w.iter().map(|v| v * v).sum::<f64>()),
        Scaling::Spectrum => 1.0 / w.iter().sum::<f64>().powi(2),
    };
    (0..nb)
        .map(|k| {
            let (mut re, mut im) = (0.0, 0.0);
            for (n, v) in xw.iter().enumerate() {
                let ph = -2.0 * PI * (k * n) as f64 / p.fft_len as f64;
                re += v * ph.cos();
                im += v * ph.sin();
            }
            let edge = k == 0 || (p.fft_len & 1 == 0 && k == p.fft_len / 2);
            (re * re + im * im) * scale * if edge { 1.0 } else { 2.0 }
        })
        .collect()
}

/// Truth: direct DFT summation. Covers both windows, odd and even (padded) FFT
/// lengths, both scalings and both detrends. Tolerance 1e-10 of the frame max (f64).
#[test]
fn spectrogram_matches_naive_dft() {
    let x = noise(1, 400, 0.3);
    for window in [
        Window::HannPeriodic,
        Window::HannSymmetric,
        Window::Rectangular,
    ] {
        for (n, hop, nfft) in [(32, 8, 32), (31, 10, 45), (16, 16, 64), (20, 7, 21)] {
            for scaling in [Scaling::Density, Scaling::Spectrum] {
                for detrend in [Detrend::None, Detrend::Constant] {
                    let p = params(window, n, hop, nfft, scaling, detrend);
                    let stft = Stft::<f64>::new(p).expect("valid");
                    let s = stft.spectrogram(&x).expect("ok");
                    assert_eq!(s.n_frames, (x.len() - n) / hop + 1);
                    assert_eq!(s.n_bins, nfft / 2 + 1);
                    for i in 0..s.n_frames {
                        let truth = naive_frame(&p, &x[i * hop..i * hop + n]);
                        let max = truth.iter().cloned().fold(0.0, f64::max);
                        for (a, b) in s.frame(i).iter().zip(&truth) {
                            assert!((a - b).abs() <= 1e-10 * max, "{p:?} frame {i}: {a} vs {b}");
                        }
                    }
                }
            }
        }
    }
}

/// Truth: Parseval. With density scaling Σ_k P_k·Δf = Σ(w·x')² / Σw² for every
/// frame, exactly (here within 1e-12 relative), also with zero padding.
#[test]
fn parseval_holds_per_frame() {
    let x = noise(2, 5000, -0.7);
    for (window, nfft) in [
        (Window::HannPeriodic, 1024),
        (Window::Rectangular, 1500),
        (Window::HannSymmetric, 1023),
    ] {
        let p = params(window, 1000, 250, nfft, Scaling::Density, Detrend::Constant);
        let s = Stft::<f64>::new(p)
            .expect("valid")
            .spectrogram(&x)
            .expect("ok");
        let w = window_coeffs(window, 1000);
        let sw2: f64 = w.iter().map(|v| v * v).sum();
        let df = p.sample_rate_hz / nfft as f64;
        for i in 0..s.n_frames {
            let f = &x[i * 250..i * 250 + 1000];
            let mean = f.iter().sum::<f64>() / 1000.0;
            let energy: f64 = f
                .iter()
                .zip(&w)
                .map(|(x, w)| ((x - mean) * w).powi(2))
                .sum::<f64>()
                / sw2;
            let spec: f64 = s.frame(i).iter().sum::<f64>() * df;
            assert!(
                (spec - energy).abs() <= 1e-12 * energy,
                "{window:?} frame {i}: {spec} vs {energy}"
            );
        }
    }
}

/// Truth: closed form. A sine of amplitude A exactly on bin k0 under a periodic
/// Hann window reads A²/2 at k0 and A²/8 at k0 ± 1 (the window's only other
/// non-zero DFT coefficients are ±1/2 of the centre one) and ~0 elsewhere, with
/// spectrum scaling. Tolerance 1e-9 relative / 1e-12 A² absolute.
#[test]
fn sine_on_a_bin_has_closed_form_spectrum() {
    let (n, fs, amp, k0) = (1024usize, 20_000.0, 3.0, 100usize);
    let f0 = k0 as f64 * fs / n as f64;
    let x: Vec<f64> = (0..4096)
        .map(|i| amp * (2.0 * PI * f0 * i as f64 / fs + 0.4).sin())
        .collect();
    let p = params(
        Window::HannPeriodic,
        n,
        256,
        n,
        Scaling::Spectrum,
        Detrend::None,
    );
    let s = Stft::<f64>::new(p)
        .expect("valid")
        .spectrogram(&x)
        .expect("ok");
    assert!((s.bin_hz(k0) - f0).abs() < 1e-9);
    for i in 0..s.n_frames {
        let fr = s.frame(i);
        let peak = (0..s.n_bins)
            .max_by(|&a, &b| fr[a].total_cmp(&fr[b]))
            .expect("bins");
        assert_eq!(peak, k0);
        assert!((fr[k0] - amp * amp / 2.0).abs() < 1e-9 * amp * amp);
        assert!((fr[k0 - 1] - amp * amp / 8.0).abs() < 1e-9 * amp * amp);
        assert!((fr[k0 + 1] - amp * amp / 8.0).abs() < 1e-9 * amp * amp);
        for (k, v) in fr.iter().enumerate() {
            if k.abs_diff(k0) > 1 {
                assert!(*v < 1e-12 * amp * amp, "leak at bin {k}: {v}");
            }
        }
    }
}

/// Truth: the one-sided PSD of white noise of variance σ² is 2σ²/fs. The Welch
/// average over ~780 frames × 511 inner bins has a relative standard error
/// well under 1%; tolerance 3%. Also checked: Welch equals the mean of frames.
#[test]
fn white_noise_psd_level_and_welch_is_frame_mean() {
    let sigma = 0.5;
    let x = gaussian(3, 200_000, sigma);
    let p = params(
        Window::HannPeriodic,
        1024,
        256,
        1024,
        Scaling::Density,
        Detrend::None,
    );
    let stft = Stft::<f64>::new(p).expect("valid");
    let welch = stft.welch(&x).expect("ok");
    let inner = &welch.values[1..welch.values.len() - 1];
    let level = inner.iter().sum::<f64>() / inner.len() as f64;
    let truth = 2.0 * sigma * sigma / p.sample_rate_hz;
    assert!(
        (level / truth - 1.0).abs() < 0.03,
        "level {level} vs {truth}"
    );

    // Property: Welch is the plain mean of the spectrogram's frames.
    let s = stft.spectrogram(&x).expect("ok");
    assert_eq!(welch.n_frames, s.n_frames);
    for k in 0..s.n_bins {
        let mean = (0..s.n_frames).map(|i| s.frame(i)[k]).sum::<f64>() / s.n_frames as f64;
        assert!((mean - welch.values[k]).abs() <= 1e-12 * truth, "bin {k}");
    }
}

/// Property: the parallel spectrogram computes each frame exactly like the
/// sequential one (no tolerance needed beyond rounding: 0 ulp expected, 1e-15 allowed).
#[test]
fn parallel_equals_sequential() {
    let x: Vec<f32> = noise(4, 300_000, 0.1)
        .into_iter()
        .map(|v| v as f32)
        .collect();
    let stft = Stft::<f32>::new(StftParams::tiles(20_000.0)).expect("valid");
    let a = stft.spectrogram(&x).expect("ok");
    let b = stft.spectrogram_par(&x).expect("ok");
    assert_eq!(a.n_frames, b.n_frames);
    for (u, v) in a.values.iter().zip(&b.values) {
        assert!((u - v).abs() <= 1e-15 * u.abs().max(f32::MIN_POSITIVE));
    }
}

/// Per frame, the largest difference between the spectrogram of `x` rounded to f32
/// and the f64 one, relative to the f64 frame's maximum.
fn f32_errors(p: StftParams, x: &[f64]) -> Vec<f64> {
    let xf: Vec<f32> = x.iter().map(|&v| v as f32).collect();
    let a = Stft::<f64>::new(p)
        .expect("valid")
        .spectrogram(x)
        .expect("ok");
    let b = Stft::<f32>::new(p)
        .expect("valid")
        .spectrogram(&xf)
        .expect("ok");
    (0..a.n_frames)
        .map(|i| {
            let max = a.frame(i).iter().cloned().fold(0.0, f64::max);
            a.frame(i)
                .iter()
                .zip(b.frame(i))
                .map(|(u, v)| (u - f64::from(*v)).abs() / max)
                .fold(0.0, f64::max)
        })
        .collect()
}

/// Truth: the f64 transform. f32 input keeps ~1e-6 relative accuracy per frame
/// (tolerance 1e-4 of the frame max, the benchmark's target against scipy).
#[test]
fn f32_agrees_with_f64() {
    let errors = f32_errors(StftParams::tiles(20_000.0), &noise(5, 50_000, 2.0));
    assert!(errors.iter().all(|&e| e <= 1e-4));
}

/// Truth: the f64 transform, frame by frame. Frames are transformed two per complex
/// FFT, so rounding of one leaks into its partner; a quiet frame beside a loud one
/// (a 1e5 × louder tone starting or stopping between them, at either parity of the
/// frame pair) must still meet the benchmark's 1e-4 of its own maximum in f32.
#[test]
fn a_quiet_frame_beside_a_loud_one_keeps_its_accuracy() {
    let p = StftParams::tiles(20_000.0);
    let (n, hop) = (p.window_len, p.hop);
    let quiet = gaussian(7, 40_000, 1e-3);
    // Loud stretches whose edges fall just inside frames 11, 30, 61 and 90: the
    // frames before (or after) them see only the quiet noise.
    let loud = [
        (10 * hop + n + 10, 29 * hop + n),
        (60 * hop + n + 10, 90 * hop - 10),
    ];
    let x: Vec<f64> = quiet
        .iter()
        .enumerate()
        .map(|(i, q)| {
            let on = loud.iter().any(|&(a, b)| (a..b).contains(&i));
            q + if on {
                100.0 * (2.0 * PI * 0.1 * i as f64).sin()
            } else {
                0.0
            }
        })
        .collect();
    let errors = f32_errors(p, &x);
    let worst = errors.iter().cloned().fold(0.0, f64::max);
    let quiet_frames = (0..errors.len())
        .filter(|&i| {
            loud.iter()
                .all(|&(on, off)| i * hop + n <= on || i * hop >= off)
        })
        .count();
    assert!(quiet_frames > 40, "the signal has quiet frames");
    assert!(worst <= 1e-4, "worst error {worst:e} of a frame's maximum");
}

/// Truth: frame centre definition. An impulse at sample m gives its largest
/// (Hann) frame energy in the frame whose centre is nearest to m / fs.
#[test]
fn frame_centre_locates_an_impulse() {
    let p = params(
        Window::HannPeriodic,
        64,
        16,
        64,
        Scaling::Density,
        Detrend::None,
    );
    let stft = Stft::<f64>::new(p).expect("valid");
    for m in [100usize, 173, 250, 301] {
        let mut x = vec![0.0; 600];
        x[m] = 1.0;
        let s = stft.spectrogram(&x).expect("ok");
        let best = (0..s.n_frames)
            .max_by(|&a, &b| s.frame(a)[0].total_cmp(&s.frame(b)[0]))
            .expect("frames");
        let t = m as f64 / p.sample_rate_hz;
        let nearest = (0..s.n_frames)
            .min_by(|&a, &b| {
                (s.frame_centre_s(a) - t)
                    .abs()
                    .total_cmp(&(s.frame_centre_s(b) - t).abs())
            })
            .expect("frames");
        assert_eq!(best, nearest, "impulse at {m}");
        assert!((s.frame_centre_s(best) - t).abs() <= 8.0 / p.sample_rate_hz + 1e-12);
    }
}

/// Every violated parameter is named; bad signals give errors, not NaN.
#[test]
fn invalid_input_is_rejected_with_named_errors() {
    let mut p = params(
        Window::HannPeriodic,
        1,
        0,
        0,
        Scaling::Density,
        Detrend::None,
    );
    p.sample_rate_hz = f64::NAN;
    let fields: Vec<&str> = Stft::<f64>::validate_all(&p)
        .into_iter()
        .map(|e| match e {
            SignalError::InvalidParam { field, .. } => field,
            other => panic!("unexpected {other:?}"),
        })
        .collect();
    assert_eq!(fields, ["window_len", "hop", "fft_len", "sample_rate_hz"]);
    assert!(Stft::<f64>::new(p).is_err());

    let stft = Stft::<f64>::new(params(
        Window::HannPeriodic,
        8,
        4,
        8,
        Scaling::Density,
        Detrend::None,
    ))
    .expect("valid");
    assert_eq!(
        stft.spectrogram(&[0.0; 7]),
        Err(SignalError::TooShort {
            len: 7,
            window_len: 8
        })
    );
    let mut x = vec![0.0; 100];
    x[42] = f64::INFINITY;
    assert_eq!(
        stft.spectrogram(&x),
        Err(SignalError::NonFinite { index: 42 })
    );
    assert_eq!(
        stft.spectrogram_par(&x),
        Err(SignalError::NonFinite { index: 42 })
    );
    assert!(matches!(
        stft.welch(&x),
        Err(SignalError::NonFinite { index: 42 })
    ));

    let other = Stft::<f64>::new(params(
        Window::HannPeriodic,
        8,
        4,
        16,
        Scaling::Density,
        Detrend::None,
    ))
    .expect("valid");
    let mut wrong = other.make_scratch();
    let mut out = vec![0.0; 5];
    assert!(matches!(
        stft.frame_power(&[0.0; 8], &mut out, &mut wrong),
        Err(SignalError::BufferLength {
            what: "scratch",
            ..
        })
    ));
}

/// Truth: 10·log10 by hand; the floor replaces -inf and NaN.
#[test]
fn decibels_have_a_floor() {
    let db = DbScale::new(1e-6, -150.0).expect("valid");
    assert!((db.to_db(1e-4) - 20.0).abs() < 1e-12);
    assert!((db.to_db(1e-6) - 0.0).abs() < 1e-12);
    assert!((db.from_db(db.to_db(3.7e-3)) - 3.7e-3).abs() < 1e-15);
    for p in [0.0, -1.0, f64::NAN, 1e-300] {
        assert!((db.to_db(p) - -150.0).abs() < 1e-12, "{p}");
    }
    // The f32 path: the f64 one's values within f32's precision, the same floor.
    for p in [1e-4f32, 1e-6, 3.7e-3, 2.5e4, 1e-20] {
        let want = db.to_db(f64::from(p));
        assert!(
            (f64::from(db.to_db_f32(p)) - want).abs() < 1e-4,
            "{p}: {want}"
        );
    }
    for p in [0.0f32, -1.0, f32::NAN] {
        assert!((db.to_db_f32(p) - -150.0).abs() < 1e-4, "{p}");
    }
    // Spectrogram in dB: silence sits on the floor instead of -inf.
    let stft = Stft::<f64>::new(params(
        Window::HannPeriodic,
        8,
        4,
        8,
        Scaling::Density,
        Detrend::None,
    ))
    .expect("valid");
    let s = stft.spectrogram(&[0.0; 16]).expect("ok");
    assert!(
        s.to_db(&db)
            .iter()
            .all(|v| (f64::from(*v) + 150.0).abs() < 1e-4)
    );
    assert!(DbScale::new(0.0, -100.0).is_err());
    assert!(DbScale::new(1.0, f64::NEG_INFINITY).is_err());
}
