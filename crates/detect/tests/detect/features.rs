//! The feature patch against hand-checked signals: tones of known level, a burst at
//! a known time, and the same signal sampled at different rates.

use detect::DetectError;
use detect::features::{
    FRAME_LEN, N_BINS, N_FEATURES, N_FRAMES, N_SHAPE, PATCH_RATE_HZ, PatchExtractor, SHAPE_BLOCK,
    bin_hz, frame_offset_s, half_span_s, levels_half_span_s,
};

/// `x(t)` sampled at `fs` for `len_s` seconds.
fn sampled(fs: f64, len_s: f64, mut x: impl FnMut(f64) -> f64) -> Vec<f32> {
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let n = (len_s * fs) as usize;
    #[allow(clippy::cast_precision_loss, clippy::cast_possible_truncation)]
    (0..n).map(|i| x(i as f64 / fs) as f32).collect()
}

/// Steps 1–6: the absolute levels and the shape.
fn patch_of(x: &[f32], fs: f64, centre_s: f64) -> Vec<f32> {
    computed(x, fs, centre_s, false)
}

/// The whole patch, relative to its background (step 7).
fn relative_patch_of(x: &[f32], fs: f64, centre_s: f64) -> Vec<f32> {
    computed(x, fs, centre_s, true)
}

fn computed(x: &[f32], fs: f64, centre_s: f64, relative: bool) -> Vec<f32> {
    let ex = PatchExtractor::new(fs).expect("valid rate");
    let mut out = vec![0.0; N_FEATURES];
    let mut patches = ex.over(x, 0);
    if relative {
        patches.patch(centre_s, &mut out)
    } else {
        patches.levels(centre_s, &mut out)
    }
    .expect("in range");
    out
}

#[test]
fn a_tone_on_a_bin_reads_its_closed_form_level_at_any_input_rate() {
    // A sine of amplitude A exactly on bin k of a periodic Hann frame of N samples:
    // |X_k| = A·N/4, so the one-sided PSD is P_k = 2|X_k|²/(f_p·Σw²) = A²N/(3f_p)
    // (Σw² = 3N/8), and the neighbours k ± 1 read a quarter of it (−6.02 dB);
    // bins two or more away get nothing from the window.
    let amplitude = 12.0; // m/s²
    #[allow(clippy::cast_precision_loss)]
    let level = 10.0 * (amplitude * amplitude * FRAME_LEN as f64 / (3.0 * PATCH_RATE_HZ)).log10();
    for fs in [20_000.0, 48_000.0, 9_600.0] {
        for k in [20usize, 46, 85] {
            let f = bin_hz(k);
            let x = sampled(fs, 0.4, |t| {
                amplitude * (2.0 * std::f64::consts::PI * f * t).sin()
            });
            let p = patch_of(&x, fs, 0.2);
            for j in 0..N_FRAMES {
                let v = &p[j * N_BINS..(j + 1) * N_BINS];
                let on = f64::from(v[k]);
                assert!(
                    (on - level).abs() < 0.05,
                    "fs {fs}, bin {k}, frame {j}: {on} dB vs {level}"
                );
                for nb in [k - 1, k + 1] {
                    let side = f64::from(v[nb]) - on;
                    assert!((side + 6.0206).abs() < 0.05, "fs {fs}, bin {nb}: {side} dB");
                }
                let far = f64::from(v[k + 4]) - on;
                assert!(far < -50.0, "fs {fs}, bin {}: {far} dB", k + 4);
            }
        }
    }
}

#[test]
fn one_signal_sampled_at_two_rates_gives_one_patch() {
    // Tones off the bin grid plus a 640 Hz ring with a smooth onset (u³·e^(−u), so
    // nothing above either Nyquist frequency aliases): the patch must not depend on the
    // recorder's rate.
    let x = |t: f64| {
        let u = (t - 0.21) / 0.004;
        let ring = if u > 0.0 {
            5.0 * u.powi(3) * (-u).exp() * (2.0 * std::f64::consts::PI * 640.0 * t).sin()
        } else {
            0.0
        };
        3.0 * (2.0 * std::f64::consts::PI * 173.3 * t).sin()
            + 1.5 * (2.0 * std::f64::consts::PI * 1234.5 * t + 0.3).sin()
            + ring
    };
    let a = patch_of(&sampled(20_000.0, 0.4, x), 20_000.0, 0.2);
    let b = patch_of(&sampled(44_100.0, 0.4, x), 44_100.0, 0.2);
    let mut worst = 0.0f32;
    for (va, vb) in a.iter().zip(&b) {
        // Where there is signal (well above the leakage floor of the window).
        if va.max(*vb) > -40.0 {
            worst = worst.max((va - vb).abs());
        }
    }
    assert!(worst < 0.1, "patches differ by {worst} dB");
}

#[test]
fn a_burst_lands_in_the_frame_that_covers_its_time() {
    let fs = 20_000.0;
    let centre = 0.2;
    let delay = 0.02;
    // A 5 ms Gaussian burst at 800 Hz, 20 ms after the patch centre.
    let x = sampled(fs, 0.4, |t| {
        let u = (t - centre - delay) / 0.0025;
        50.0 * (-0.5 * u * u).exp() * (2.0 * std::f64::consts::PI * 800.0 * t).sin()
    });
    let p = patch_of(&x, fs, centre);
    let k = 37; // 803 Hz
    let loudest = (0..N_FRAMES)
        .max_by(|&i, &j| p[i * N_BINS + k].total_cmp(&p[j * N_BINS + k]))
        .expect("frames");
    let expected = (0..N_FRAMES)
        .min_by(|&i, &j| {
            (frame_offset_s(i) - delay)
                .abs()
                .total_cmp(&(frame_offset_s(j) - delay).abs())
        })
        .expect("frames");
    assert_eq!(loudest, expected, "burst at +{delay} s");
    assert!((frame_offset_s(14)).abs() < 1e-15, "frame 14 is the centre");
}

#[test]
fn a_patch_needs_its_span_and_finite_samples() {
    let fs = 20_000.0;
    let x = sampled(fs, 2.4, |t| t.sin());
    let ex = PatchExtractor::new(fs).expect("valid");
    let mut out = vec![0.0; N_FEATURES];
    // The whole patch reaches its farthest background frame; its levels alone do not.
    for (edge, len, whole) in [
        (half_span_s(), 2.4, true),
        (levels_half_span_s(), 2.4, false),
    ] {
        let call = |x: &[f32], c: f64, out: &mut [f32]| {
            let mut patches = ex.over(x, 0);
            if whole {
                patches.patch(c, out)
            } else {
                patches.levels(c, out)
            }
        };
        assert!(call(&x, edge + 1e-3, &mut out).is_ok());
        assert!(matches!(
            call(&x, edge - 1e-3, &mut out),
            Err(DetectError::OutOfRange { .. })
        ));
        assert!(matches!(
            call(&x, len - edge + 1e-3, &mut out),
            Err(DetectError::OutOfRange { .. })
        ));
    }
    assert!(half_span_s() > 1.0 && levels_half_span_s() < 0.06);
    // A bad sample in a background frame's reach is found by the whole patch.
    let mut bad = x.clone();
    bad[20_000 + 18_000] = f32::INFINITY;
    assert_eq!(
        ex.over(&bad, 0).patch(1.2, &mut out),
        Err(DetectError::NonFiniteSample { index: 38_000 })
    );
    bad[24_000] = f32::NAN;
    assert_eq!(
        ex.over(&bad, 0).levels(1.2, &mut out),
        Err(DetectError::NonFiniteSample { index: 24_000 })
    );
    assert!(matches!(
        PatchExtractor::new(4000.0),
        Err(DetectError::InvalidParam {
            field: "sample_rate_hz",
            ..
        })
    ));
}

/// Broadband rolling noise (a fixed pseudo-random sequence) plus an 800 Hz impact
/// ring at `centre_s`, sampled at `fs`.
fn noise_and_impact(fs: f64, len_s: f64, centre_s: f64) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    sampled(fs, len_s, |t| {
        let u = (t - centre_s) / 0.003;
        let ring = if u > 0.0 {
            200.0 * u * (-u).exp() * (2.0 * std::f64::consts::PI * 800.0 * t).sin()
        } else {
            0.0
        };
        ring + 3.0 * (rng.random_range(-1.0..1.0f64) + rng.random_range(-1.0..1.0f64))
    })
}

/// The centres (s after the recording's first sample) of the background frames of a
/// patch centred `centre_s` after it, from the definition: the samples `i·L`,
/// `L = round(0.125 s · f_s)`, lying `round(0.1 s · f_s)` to `round(1 s · f_s)`
/// samples from the sample nearest the centre.
fn lattice_centres_s(fs: f64, centre_s: f64) -> Vec<f64> {
    #[allow(clippy::cast_possible_truncation)]
    let whole = |v: f64| v.round() as i64;
    let (step, near, far, c) = (
        whole(0.125 * fs),
        whole(0.1 * fs),
        whole(fs),
        whole(centre_s * fs),
    );
    #[allow(clippy::cast_precision_loss)]
    (0..)
        .map(|i| i * step)
        .take_while(|n| *n <= c + far)
        .filter(|n| (near..=far).contains(&(n - c).abs()))
        .map(|n| n as f64 / fs)
        .collect()
}

/// The median of `v` (the mean of the middle two of an even count).
fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Property (step 7): the patch is the levels minus each bin's median over the
/// background frames, computed here from `levels` at the lattice's centres; so a
/// stationary signal reads about 0 dB, a gain (4×, +12 dB) changes nothing, and a
/// linear filter common to impact and background (another wheelset's transfer, here a
/// 500 Hz resonance) divides out where the signal is above the window's leakage.
#[test]
fn the_patch_is_relative_to_its_own_background() {
    for fs in [20_000.0, 8_000.0, 44_100.0, 48_000.0] {
        let x = noise_and_impact(fs, 2.4, 1.2);
        #[allow(clippy::cast_precision_loss)]
        let step = (0.125 * fs).round();
        // On a lattice point, between two, and a lattice point exactly 0.1 s and
        // exactly 1 s away (both ends of the range are in it).
        let centres = [
            1.2,
            1.27,
            (9.0 * step + (0.1 * fs).round()) / fs,
            (2.0 * step + fs.round()) / fs,
        ];
        for centre in centres {
            let rel = relative_patch_of(&x, fs, centre);
            let abs = patch_of(&x, fs, centre);
            let lattice = lattice_centres_s(fs, centre);
            assert!(
                (14..=16).contains(&lattice.len()),
                "{fs} Hz, {centre} s: {lattice:?}"
            );
            // The background from the levels of frame 14 (the centre frame) of patches
            // centred on each lattice point.
            let frames: Vec<Vec<f32>> = lattice.iter().map(|&t| patch_of(&x, fs, t)).collect();
            for k in [5usize, 37, 80] {
                let m = median(frames.iter().map(|f| f[14 * N_BINS + k]).collect());
                for j in [0usize, 14, 28] {
                    let want = abs[j * N_BINS + k] - m;
                    let got = rel[j * N_BINS + k];
                    assert!(
                        (got - want).abs() < 1e-3,
                        "{fs} Hz, centre {centre} s, bin {k} frame {j}: {got} vs {want}"
                    );
                }
            }
        }
    }
    let (fs, centre) = (20_000.0, 1.2);
    let x = noise_and_impact(fs, 2.4, centre);
    let rel = relative_patch_of(&x, fs, centre);
    let abs = patch_of(&x, fs, centre);
    // The impact rises above the background in its band; the edges of the patch,
    // noise alone, read about 0 dB on average.
    let k = 37; // 803 Hz
    assert!(rel[14 * N_BINS + k] > 15.0, "{}", rel[14 * N_BINS + k]);
    #[allow(clippy::cast_precision_loss)]
    let edge_mean = (0..N_BINS).map(|k| f64::from(rel[k])).sum::<f64>() / N_BINS as f64;
    assert!(
        edge_mean.abs() < 2.0,
        "noise frame reads {edge_mean} dB on average"
    );
    // A gain: the same patch.
    let loud: Vec<f32> = x.iter().map(|v| 4.0 * v).collect();
    let rel_loud = relative_patch_of(&loud, fs, centre);
    let worst = rel
        .iter()
        .zip(&rel_loud)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-3, "a gain changed the patch by {worst} dB");
    // A resonance at 500 Hz (ζ = 0.05, impulse response ~6 ms, short against a frame):
    // y'' + 2ζω y' + ω² y = ω² x, by the bilinear transform.
    let (w, zeta) = (2.0 * std::f64::consts::PI * 500.0, 0.05);
    let c = 2.0 * fs;
    let (a0, a1, a2) = (
        c * c + 2.0 * zeta * w * c + w * w,
        2.0 * w * w - 2.0 * c * c,
        c * c - 2.0 * zeta * w * c + w * w,
    );
    let (b0, b1, b2) = (w * w, 2.0 * w * w, w * w);
    let mut y = vec![0.0f32; x.len()];
    let (mut x1, mut x2, mut y1, mut y2) = (0.0f64, 0.0, 0.0, 0.0);
    for (o, &v) in y.iter_mut().zip(&x) {
        let v = f64::from(v);
        let out = (b0 * v + b1 * x1 + b2 * x2 - a1 * y1 - a2 * y2) / a0;
        (x2, x1, y2, y1) = (x1, v, y1, out);
        #[allow(clippy::cast_possible_truncation)]
        {
            *o = out as f32;
        }
    }
    let abs_y = patch_of(&y, fs, centre);
    let rel_y = relative_patch_of(&y, fs, centre);
    // The absolute levels change by the resonance's gain (up to 20 dB); the relative
    // ones, in the centre frames where the impact is, by little.
    let (mut abs_change, mut rel_change, mut n) = (0.0f64, 0.0f64, 0usize);
    for j in 12..=16 {
        for k in 2..N_BINS {
            let i = j * N_BINS + k;
            abs_change += f64::from((abs_y[i] - abs[i]).abs());
            rel_change += f64::from((rel_y[i] - rel[i]).abs());
            n += 1;
        }
    }
    #[allow(clippy::cast_precision_loss)]
    let (abs_change, rel_change) = (abs_change / n as f64, rel_change / n as f64);
    assert!(
        abs_change > 4.0,
        "the filter changed the levels by {abs_change} dB only"
    );
    assert!(
        rel_change < 0.25 * abs_change && rel_change < 1.5,
        "relative patch changed by {rel_change} dB (levels by {abs_change} dB)"
    );
}

/// Property: a patch depends on the recording's samples around it alone. Taken from a
/// window of the channel (which starts elsewhere on the lattice's grid), or after
/// other patches whose background frames it shares, it is the same to the bit.
#[test]
fn a_patch_is_the_same_from_any_window_and_in_any_order() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    for fs in [20_000.0, 48_000.0] {
        let x = noise_and_impact(fs, 6.0, 3.0);
        let ex = PatchExtractor::new(fs).expect("valid rate");
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let (step, near, far, at) = (
            (0.125 * fs).round() as u64,
            (0.1 * fs).round() as u64,
            fs.round() as u64,
            (2.3 * fs) as u64,
        );
        // Centres 40 ms apart share most of their lattice frames; two have a lattice
        // point exactly at the ends of the range.
        let mut centres: Vec<u64> = (0..10).map(|i| at + 800 * i + 7 * i * i).collect();
        centres.push(at.div_ceil(step) * step + near);
        centres.push(at.div_ceil(step) * step + far);
        let alone = |x: &[f32], start: u64, c: u64| {
            let mut out = vec![0.0; N_FEATURES];
            ex.over(x, start)
                .patch_at_sample(c, &mut out)
                .expect("in range");
            out
        };
        let mut shared = ex.over(&x, 0);
        for &c in centres.iter().chain(centres.iter().rev()) {
            let mut out = vec![0.0; N_FEATURES];
            shared.patch_at_sample(c, &mut out).expect("in range");
            assert_eq!(
                out,
                alone(&x, 0, c),
                "{fs} Hz, patch at sample {c}, frames shared"
            );
            let random: u64 = rng.random_range(1..20_000);
            for start in [1u64, 17, 9_999, 20_001, random] {
                let window = &x[usize::try_from(start).expect("small")..];
                assert_eq!(
                    alone(window, start, c),
                    out,
                    "{fs} Hz, patch at sample {c} from a window starting at {start}"
                );
            }
        }
    }
}

#[test]
fn what_would_fold_into_the_patch_band_is_suppressed() {
    // A tone at f above 3.56 kHz would alias to 5 555.6 − f Hz (4.5 kHz: 1 056 Hz, bin
    // 49) at the patch rate; the interpolation kernel must keep it 60 dB below its own
    // level.
    let fs = 20_000.0;
    let amplitude = 100.0;
    #[allow(clippy::cast_precision_loss)]
    let level = 10.0 * (amplitude * amplitude * FRAME_LEN as f64 / (3.0 * PATCH_RATE_HZ)).log10();
    // 3.6 kHz (the stop band's edge, folding to 1 956 Hz) to well inside it.
    for f in [3600.0, 4500.0, 7000.0] {
        let x = sampled(fs, 0.4, |t| {
            amplitude * (2.0 * std::f64::consts::PI * f * t).sin()
        });
        let p = patch_of(&x, fs, 0.2);
        let loudest = p[..N_FRAMES * N_BINS]
            .iter()
            .copied()
            .fold(f32::NEG_INFINITY, f32::max);
        assert!(
            f64::from(loudest) < level - 60.0,
            "tone at {f} Hz aliased to {loudest} dB, the tone itself {level} dB"
        );
    }
}

#[test]
fn the_signed_shape_is_the_normalised_block_means_and_flips_with_the_sign() {
    // A slow 45 Hz cosine plus a decaying 180 Hz burst from the centre: the shape values must be the block
    // means of the signal itself at the resampling instants (the resampler is flat to
    // 0.01 dB there), minus their mean, over their rms.
    let (fs, centre_s) = (20_000.0, 0.2);
    let signal = |t: f64| {
        let s = t - centre_s;
        30.0 * (2.0 * std::f64::consts::PI * 45.0 * s + 0.7).cos()
            + 80.0
                * (-(s.max(0.0)) / 4e-3).exp()
                * (2.0 * std::f64::consts::PI * 180.0 * s).sin()
                * f64::from(u8::from(s >= 0.0))
    };
    let x = sampled(fs, 0.4, signal);
    let p = patch_of(&x, fs, centre_s);
    let shape = &p[N_FRAMES * N_BINS..];
    assert_eq!(shape.len(), N_SHAPE);
    // Resampled sample m is at centre + (m − SPAN/2)/f_p; block i starts SPAN/2 −
    // (N_SHAPE/2)·B − B/2 + i·B.
    let span = (N_FRAMES - 1) * 13 + FRAME_LEN;
    let first = span / 2 - (N_SHAPE / 2) * SHAPE_BLOCK - SHAPE_BLOCK / 2;
    #[allow(clippy::cast_precision_loss)]
    let means: Vec<f64> = (0..N_SHAPE)
        .map(|i| {
            (0..SHAPE_BLOCK)
                .map(|k| {
                    let m = (first + i * SHAPE_BLOCK + k) as f64 - (span / 2) as f64;
                    signal(centre_s + m / PATCH_RATE_HZ)
                })
                .sum::<f64>()
                / SHAPE_BLOCK as f64
        })
        .collect();
    #[allow(clippy::cast_precision_loss)]
    let n = N_SHAPE as f64;
    let mean = means.iter().sum::<f64>() / n;
    let rms = (means.iter().map(|m| (m - mean).powi(2)).sum::<f64>() / n).sqrt();
    for (i, (&got, m)) in shape.iter().zip(&means).enumerate() {
        let want = (m - mean) / rms;
        assert!(
            (f64::from(got) - want).abs() < 0.02,
            "shape[{i}] = {got}, the block mean gives {want}"
        );
    }
    // −x: the same spectrogram, the shape negated; 4x: the same shape (scale-free).
    let neg: Vec<f32> = x.iter().map(|v| -v).collect();
    let q = patch_of(&neg, fs, centre_s);
    assert_eq!(q[..N_FRAMES * N_BINS], p[..N_FRAMES * N_BINS]);
    let negated: Vec<f32> = shape.iter().map(|v| -v).collect();
    assert_eq!(q[N_FRAMES * N_BINS..], negated);
    let big: Vec<f32> = x.iter().map(|v| 4.0 * v).collect();
    assert_eq!(patch_of(&big, fs, centre_s)[N_FRAMES * N_BINS..], *shape);
}
