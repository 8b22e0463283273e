//! The feature patch: 93 × 29 dB values of the ABA around a candidate
//! (`docs/detection.md`, "Feature patch", states the same definition for users).
//!
//! # Definition (version [`FEATURE_VERSION`])
//!
//! The seed reads the ABA at 80 km/h on a 1 mm grid: a 1024-sample window is
//! 1.024 m, i.e. 46.08 ms, giving 21.70 Hz bins. Wheelset resonances and their
//! decay are fixed in time and Hz whatever the speed, so squatwatch keeps the
//! seed's patch **in time**, the same as the seed's at 80 km/h and physically the
//! same at any other speed. Only 0–2 kHz is kept, so the signal is first brought to
//! a quarter of the seed's rate:
//!
//! 1. The channel is resampled around the candidate time `t_c` to the rate
//!    `f_p = 80 km/h / 4 mm = 5 555.6 Hz` (spacing `Δt = 180 µs`): output sample `m`
//!    is at `t_c + (m − M/2)·Δt`, `M = 28·13 + 256 = 620`. Band-limited
//!    interpolation: `y(t) = Σ_n x[n]·h(t − n/f_s) / Σ_n h(t − n/f_s)` with
//!    `h(τ) = sinc(2f_c·τ)·w(τ)`, `f_c = f_p/2`, `w` a Kaiser window (β = 6.5) over
//!    `|τ| ≤ 1.4 ms`: flat within 0.005 dB to 2 kHz, and what would fold into
//!    0–2 kHz (3.56 kHz and up) is attenuated by more than 65 dB (`f_s ≥ 8 kHz`).
//!    (Version 3 used β = 8 over 2 ms, 82 dB: 40 % more taps for a margin no
//!    recording's noise floor shows.)
//! 2. 29 frames of 256 samples (46.08 ms), hop 13 samples (2.34 ms, 94.9 % overlap:
//!    52 mm at 80 km/h where the seed has 51), frame `j` centred at
//!    `t_c + (j − 14)·13·Δt`.
//! 3. Each frame: constant detrend, periodic Hann window, one-sided PSD
//!    (`signal` conventions, density scaling), bins `k = 0 … 92` at
//!    `k·f_p/256 = k·21.70 Hz` (0 – 1 996 Hz), the seed's bins.
//! 4. Value: `10·log10(PSD / 1 (m/s²)²/Hz)`, floored at [`FLOOR_DB`].
//! 5. Order: frame-major, `patch[j·93 + k]`.
//! 6. **Signed shape** (version 2): a PSD cannot tell a dip from a crown (`x` and
//!    `−x` have the same spectrogram), yet a squat is a depression and a weld is often
//!    a hump. [`N_SHAPE`] block means of [`SHAPE_BLOCK`] resampled samples (1.44 ms,
//!    ≈ 0–350 Hz, where the wheel's drop and rise show) centred on `t_c`, minus
//!    their mean and divided by their rms: the waveform's sign and shape, free of its
//!    scale (the level is in the dB values). They follow the 2 697 dB values.
//! 7. **Relative to the background** (version 3; on a lattice since version 4): more
//!    frames, as in steps 1–4, centred on the recording's samples `n = i·L`,
//!    `L = round(`[`BACKGROUND_STEP_S`]` · f_s)` (every 125 ms, counted from the
//!    recording's first sample), for every `i` whose centre lies 0.1 … 1.0 s before or
//!    after `t_c` ([`BACKGROUND_NEAR_S`], [`BACKGROUND_FAR_S`]): 7 or 8 on each side,
//!    away from the impact. Each bin's median over them (of an even count, the mean of
//!    the middle two) is the rolling background there, and it is subtracted from that
//!    bin of every frame. Distances are whole samples: `round(0.1 s · f_s)` to
//!    `round(1 s · f_s)` from the recording's sample nearest `t_c`. Neighbouring
//!    candidates share the lattice's frames, so each is computed once per window of
//!    the recording. The ABA is the wheelset's transfer times the excitation, so in dB
//!    the transfer (its resonances, another wheelset's other ones) and the
//!    speed's overall level cancel, leaving how far the impact rises above the
//!    track's own noise in each band. A model trained on one wheelset then reads
//!    another's patches alike. The shape values are unchanged.
//!
//! The same code computes the patches of recordings, of `synth` bundles and of
//! WERAN outputs, so simulated and measured patches are comparable by
//! construction.

use serde::{Deserialize, Serialize};
use signal::{DbScale, Detrend, Scaling, Stft, StftParams, StftScratch, Window};

use crate::DetectError;

/// Version of the definition above; a model records the one it was trained on.
pub const FEATURE_VERSION: u32 = 4;
/// Patch rate `f_p`, Hz: a quarter of the seed's 1 mm grid at 80 km/h.
pub const PATCH_RATE_HZ: f64 = (80.0 / 3.6) / 4e-3;
/// Samples per frame (46.08 ms).
pub const FRAME_LEN: usize = 256;
/// Frame advance, samples of the patch rate.
pub const HOP: usize = 13;
/// Frames per patch.
pub const N_FRAMES: usize = 29;
/// Frequency bins per frame.
pub const N_BINS: usize = 93;
/// Values of the signed shape (step 6), ±23.8 ms around the centre.
pub const N_SHAPE: usize = 33;
/// Resampled samples per shape value (1.44 ms).
pub const SHAPE_BLOCK: usize = 8;
/// Values per patch, `N_FRAMES · N_BINS + N_SHAPE`.
pub const N_FEATURES: usize = N_FRAMES * N_BINS + N_SHAPE;
/// Floor of the dB values, dB re 1 (m/s²)²/Hz: far below any sensor's noise.
pub const FLOOR_DB: f64 = -120.0;
/// Resampled span of one patch, samples of the patch rate.
const SPAN: usize = (N_FRAMES - 1) * HOP + FRAME_LEN;
/// Spacing of the background frames' lattice (step 7), s.
pub const BACKGROUND_STEP_S: f64 = 0.125;
/// Nearest and farthest background frame centres from the patch centre, s.
pub const BACKGROUND_NEAR_S: f64 = 0.1;
pub const BACKGROUND_FAR_S: f64 = 1.0;
/// Most background frames of one patch: `2·(⌊0.9 s / 125 ms⌋ + 1)`.
const MAX_BACKGROUND: usize = 16;
const _: () = assert!(
    MAX_BACKGROUND.is_power_of_two(),
    "the median's sorting network is Batcher's, of a power of two"
);
/// Interpolation kernel: cut-off, half width and Kaiser β.
const CUTOFF_HZ: f64 = PATCH_RATE_HZ / 2.0;
const KERNEL_HALF_WIDTH_S: f64 = 1.4e-3;
const KAISER_BETA: f64 = 6.5;
/// Lowest input rate the kernel serves: its stop band (from ~3.5 kHz) below Nyquist.
pub const MIN_SAMPLE_RATE_HZ: f64 = 8000.0;
/// Kernel table resolution: values per input sample spacing.
const TABLE_STEPS: usize = 256;

/// Which patch definition a model uses; serialised into the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FeatureDef {
    /// [`FEATURE_VERSION`] of the definition.
    pub version: u32,
    /// Frames per patch.
    pub n_frames: usize,
    /// Bins per frame.
    pub n_bins: usize,
    /// Signed-shape values after the dB values (0 before version 2).
    #[serde(default)]
    pub n_shape: usize,
}

impl FeatureDef {
    /// The definition this crate computes.
    pub const CURRENT: Self = Self {
        version: FEATURE_VERSION,
        n_frames: N_FRAMES,
        n_bins: N_BINS,
        n_shape: N_SHAPE,
    };

    /// Values per patch.
    pub fn len(&self) -> usize {
        self.n_frames * self.n_bins + self.n_shape
    }

    /// Whether a patch is empty (never, for the current definition).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Half the time span of the patch's own frames around its centre, s, including the
/// kernel: [`SignalPatches::levels`] needs this much signal on each side.
pub fn levels_half_span_s() -> f64 {
    #[allow(clippy::cast_precision_loss)]
    let half = SPAN as f64 / 2.0 / PATCH_RATE_HZ;
    half + KERNEL_HALF_WIDTH_S
}

/// Half the patch's time span with its background frames, s, including the kernel:
/// a candidate needs this much signal on each side for [`SignalPatches::patch`].
pub fn half_span_s() -> f64 {
    #[allow(clippy::cast_precision_loss)]
    let frame = FRAME_LEN as f64 / 2.0 / PATCH_RATE_HZ;
    levels_half_span_s().max(BACKGROUND_FAR_S + frame + KERNEL_HALF_WIDTH_S)
}

/// Patch computer for one input sample rate: the kernel table and the STFT plan
/// built once; [`PatchExtractor::over`] gives the patches of one signal.
pub struct PatchExtractor {
    sample_rate_hz: f64,
    /// `h` sampled every `1/(TABLE_STEPS·f_s)` from `τ = 0` to the half width.
    kernel: Vec<f64>,
    /// Kernel half width in input samples (taps on each side).
    taps: usize,
    stft: Stft<f32>,
    /// Step 4's scale: re 1 (m/s²)²/Hz, floored at [`FLOOR_DB`].
    db: DbScale,
}

impl std::fmt::Debug for PatchExtractor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PatchExtractor")
            .field("sample_rate_hz", &self.sample_rate_hz)
            .field("taps", &self.taps)
            .finish_non_exhaustive()
    }
}

/// Working memory of the patches of one signal.
#[derive(Debug)]
struct PatchScratch {
    resampled: Vec<f32>,
    power: Vec<f32>,
    stft: StftScratch<f32>,
    /// Kernels by quantised phase ([`PHASE_STEPS`] per sample), each normalised to unit
    /// sum. Candidates sit on input samples, so every patch of a recording meets the
    /// same few phases (5 at 20 kHz) and the kernels are computed once.
    kernels: Vec<(u32, Vec<f64>)>,
}

/// The patches of one signal: its samples, where they start in the recording (the
/// background lattice is on the recording's samples), and the lattice frames already
/// computed, so candidates near each other share them.
#[derive(Debug)]
pub struct SignalPatches<'a> {
    extractor: &'a PatchExtractor,
    x: &'a [f32],
    x_start: u64,
    scratch: PatchScratch,
    /// dB levels of lattice frames by lattice index, the ones near the last patch.
    lattice: Vec<(u64, [f32; N_BINS])>,
    /// Lattice spacing, input samples.
    step: u64,
}

/// Resolution of a resampling phase, steps per input sample: a phase error below
/// 2^-17 samples (under 0.4 ns at 20 kHz, 5e-6 rad at 2 kHz).
const PHASE_STEPS: f64 = 65_536.0;
/// Distinct phases kept in a scratch; beyond that kernels are computed each time.
const MAX_CACHED_PHASES: usize = 256;

/// Modified Bessel function of the first kind, order 0 (power series; converges for
/// the arguments of a Kaiser window, `x <= β`).
fn bessel_i0(x: f64) -> f64 {
    let (mut sum, mut term) = (1.0, 1.0);
    let q = x * x / 4.0;
    for k in 1..64 {
        #[allow(clippy::cast_precision_loss)]
        let k = k as f64;
        term *= q / (k * k);
        sum += term;
        if term < 1e-17 * sum {
            break;
        }
    }
    sum
}

fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-12 {
        1.0
    } else {
        let px = std::f64::consts::PI * x;
        px.sin() / px
    }
}

/// Each bin's median over the first `n` rows of `levels` (of an even count, the mean
/// of the middle two; the levels are finite). Every bin at once: the rows go through
/// Batcher's odd–even merge sorting network of [`MAX_BACKGROUND`] inputs, each
/// comparator a min and a max of two whole rows (which vectorise), the rows beyond `n`
/// padded with −∞ and +∞ in equal numbers (one more +∞ when `16 − n` is odd), so that
/// the `n` levels sit in order from row ⌊(16 − n)/2⌋.
fn bin_medians(levels: &mut [[f32; N_BINS]; MAX_BACKGROUND], n: usize) -> [f32; N_BINS] {
    let pad = MAX_BACKGROUND - n;
    for (i, row) in levels[n..].iter_mut().enumerate() {
        row.fill(if i < pad / 2 {
            f32::NEG_INFINITY
        } else {
            f32::INFINITY
        });
    }
    for &(a, b) in SORTING_NETWORK.iter() {
        let (lo, hi) = levels.split_at_mut(b);
        for (x, y) in lo[a].iter_mut().zip(hi[0].iter_mut()) {
            let (min, max) = (x.min(*y), x.max(*y));
            *x = min;
            *y = max;
        }
    }
    let first = pad / 2;
    let mut median = [0.0f32; N_BINS];
    for (k, m) in median.iter_mut().enumerate() {
        *m = if n % 2 == 1 {
            levels[first + n / 2][k]
        } else {
            0.5 * (levels[first + n / 2 - 1][k] + levels[first + n / 2][k])
        };
    }
    median
}

/// The comparators (a, b), a < b, of Batcher's odd–even merge sort of
/// [`MAX_BACKGROUND`] (a power of two) inputs: 63 of them (Knuth, TAOCP 5.3.4).
static SORTING_NETWORK: std::sync::LazyLock<Vec<(usize, usize)>> = std::sync::LazyLock::new(|| {
    let n = MAX_BACKGROUND;
    let mut out = Vec::new();
    let mut p = 1;
    while p < n {
        let mut k = p;
        while k >= 1 {
            let mut j = k % p;
            while j + k < n {
                for i in 0..k.min(n - j - k) {
                    if (i + j) / (2 * p) == (i + j + k) / (2 * p) {
                        out.push((i + j, i + j + k));
                    }
                }
                j += 2 * k;
            }
            k /= 2;
        }
        p *= 2;
    }
    out
});

impl SignalPatches<'_> {
    /// The patch around `centre_s` (seconds after `x[0]`) into `out`
    /// ([`N_FEATURES`] values): steps 1–7. `x` must hold [`half_span_s`] of signal on
    /// each side of the centre; samples in m/s², finite.
    pub fn patch(&mut self, centre_s: f64, out: &mut [f32]) -> Result<(), DetectError> {
        let ex = self.extractor;
        let fs = ex.sample_rate_hz;
        // The whole reach is checked: the levels' and the lattice frames' lie inside it.
        ex.check_reach(self.x, centre_s, half_span_s())?;
        ex.compute_levels(self.x, centre_s, out, &mut self.scratch)?;
        // 7. The lattice points 0.1–1.0 s away on either side of the recording's sample
        // nearest the centre, in whole samples: no rounding decides a frame at the
        // range's ends, so the set is the same from any window.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let (centre, near, far) = (
            (self.x_start as f64 + centre_s * fs).round() as u64,
            (BACKGROUND_NEAR_S * fs).round() as u64,
            (BACKGROUND_FAR_S * fs).round() as u64,
        );
        let step = self.step;
        // The reach check keeps `centre − far` above the signal's first sample.
        let start = centre.checked_sub(far).ok_or(DetectError::OutOfRange {
            centre_s,
            needed_s: half_span_s(),
        })?;
        let (before, after) = (
            start.div_ceil(step)..=(centre - near) / step,
            (centre + near).div_ceil(step)..=(centre + far) / step,
        );
        let (first, last) = (*before.start(), *after.end());
        // Frames more than a patch's reach from this one are not needed again soon.
        self.lattice.retain(|(i, _)| {
            *i + MAX_BACKGROUND as u64 >= first && *i <= last + MAX_BACKGROUND as u64
        });
        // Row `i`: background frame `i`'s level in every bin.
        let mut levels = [[0.0f32; N_BINS]; MAX_BACKGROUND];
        let mut n = 0;
        for i in before.chain(after).take(MAX_BACKGROUND) {
            let at = match self.lattice.iter().position(|(j, _)| *j == i) {
                Some(at) => at,
                None => {
                    let frame = self.lattice_frame(i)?;
                    self.lattice.push((i, frame));
                    self.lattice.len() - 1
                }
            };
            levels[n] = self.lattice[at].1;
            n += 1;
        }
        if n == 0 {
            return Err(DetectError::OutOfRange {
                centre_s,
                needed_s: half_span_s(),
            });
        }
        let median = bin_medians(&mut levels, n);
        for frame in out[..N_FRAMES * N_BINS].chunks_exact_mut(N_BINS) {
            for (v, m) in frame.iter_mut().zip(&median) {
                *v -= m;
            }
        }
        Ok(())
    }

    /// [`SignalPatches::patch`] centred on sample `sample` of the recording.
    pub fn patch_at_sample(&mut self, sample: u64, out: &mut [f32]) -> Result<(), DetectError> {
        #[allow(clippy::cast_precision_loss)]
        let centre_s = if sample >= self.x_start {
            (sample - self.x_start) as f64 / self.extractor.sample_rate_hz
        } else {
            -((self.x_start - sample) as f64) / self.extractor.sample_rate_hz
        };
        self.patch(centre_s, out)
    }

    /// Steps 1–6 alone around `centre_s`: the absolute dB levels (re 1 (m/s²)²/Hz) and
    /// the signed shape, in the layout of [`SignalPatches::patch`]. `x` must hold
    /// [`levels_half_span_s`] of signal on each side of the centre.
    pub fn levels(&mut self, centre_s: f64, out: &mut [f32]) -> Result<(), DetectError> {
        let ex = self.extractor;
        ex.check_reach(self.x, centre_s, levels_half_span_s())?;
        ex.compute_levels(self.x, centre_s, out, &mut self.scratch)
    }

    /// Steps 1–4 for the frame centred on lattice point `i` (recording sample
    /// `i·step`), inside the reach the caller checked.
    fn lattice_frame(&mut self, i: u64) -> Result<[f32; N_BINS], DetectError> {
        let ex = self.extractor;
        #[allow(clippy::cast_precision_loss)]
        let first_s = (i * self.step - self.x_start) as f64 / ex.sample_rate_hz
            - FRAME_LEN as f64 / 2.0 / PATCH_RATE_HZ;
        let PatchScratch {
            resampled,
            kernels,
            power,
            stft,
        } = &mut self.scratch;
        let frame = &mut resampled[..FRAME_LEN];
        ex.resample(self.x, first_s, frame, kernels);
        ex.stft
            .frame_power(frame, power, stft)
            .map_err(|e| DetectError::Signal(e.to_string()))?;
        let mut out = [0.0f32; N_BINS];
        for (o, &p) in out.iter_mut().zip(power.iter()) {
            *o = ex.db.to_db_f32(p);
        }
        Ok(out)
    }
}

impl PatchExtractor {
    /// Plan for recordings sampled at `sample_rate_hz` (finite, `>= 8 kHz`).
    pub fn new(sample_rate_hz: f64) -> Result<Self, DetectError> {
        if !(sample_rate_hz.is_finite() && sample_rate_hz >= MIN_SAMPLE_RATE_HZ) {
            return Err(DetectError::InvalidParam {
                field: "sample_rate_hz",
                reason: format!(
                    "the feature patch needs a finite rate >= {MIN_SAMPLE_RATE_HZ} Hz, got {sample_rate_hz}"
                ),
            });
        }
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let taps = (KERNEL_HALF_WIDTH_S * sample_rate_hz).ceil() as usize;
        #[allow(clippy::cast_precision_loss)]
        let kernel = (0..=taps * TABLE_STEPS)
            .map(|i| {
                let tau = i as f64 / (TABLE_STEPS as f64 * sample_rate_hz);
                let u = tau / KERNEL_HALF_WIDTH_S;
                let taper = if u < 1.0 {
                    bessel_i0(KAISER_BETA * (1.0 - u * u).sqrt()) / bessel_i0(KAISER_BETA)
                } else {
                    0.0
                };
                sinc(2.0 * CUTOFF_HZ * tau) * taper
            })
            .collect();
        let stft = Stft::new(StftParams {
            window: Window::HannPeriodic,
            window_len: FRAME_LEN,
            hop: HOP,
            fft_len: FRAME_LEN,
            sample_rate_hz: PATCH_RATE_HZ,
            scaling: Scaling::Density,
            detrend: Detrend::Constant,
        })
        .map_err(|e| DetectError::Signal(e.to_string()))?;
        let db = DbScale::new(1.0, FLOOR_DB).map_err(|e| DetectError::Signal(e.to_string()))?;
        Ok(Self {
            sample_rate_hz,
            kernel,
            taps,
            stft,
            db,
        })
    }

    /// Input sample rate, Hz.
    pub fn sample_rate_hz(&self) -> f64 {
        self.sample_rate_hz
    }

    /// The patches of `x`, a signal whose first sample is sample `x_start` of its
    /// recording (a window of a channel, or the whole of it with 0).
    pub fn over<'a>(&'a self, x: &'a [f32], x_start: u64) -> SignalPatches<'a> {
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let step = ((BACKGROUND_STEP_S * self.sample_rate_hz).round() as u64).max(1);
        SignalPatches {
            extractor: self,
            x,
            x_start,
            scratch: PatchScratch {
                resampled: vec![0.0; SPAN],
                power: vec![0.0; self.stft.n_bins()],
                stft: self.stft.make_scratch(),
                kernels: Vec::new(),
            },
            lattice: Vec::new(),
            step,
        }
    }

    /// The `2·taps` kernel values for input samples `n0 + 1 − taps ..= n0 + taps` at
    /// phase `q / PHASE_STEPS` past `n0`, normalised to unit sum (unit DC gain).
    fn kernel_for_phase(&self, q: u32) -> Vec<f64> {
        let frac = f64::from(q) / PHASE_STEPS;
        #[allow(clippy::cast_precision_loss)]
        let h: Vec<f64> = (0..2 * self.taps)
            .map(|j| self.kernel_at(j as f64 + 1.0 - self.taps as f64 - frac))
            .collect();
        let norm: f64 = h.iter().sum();
        h.into_iter().map(|v| v / norm).collect()
    }

    /// Kernel value at `τ = offset / f_s` (offset in input samples), linearly
    /// interpolated in the table.
    fn kernel_at(&self, offset_samples: f64) -> f64 {
        #[allow(clippy::cast_precision_loss)]
        let pos = offset_samples.abs() * TABLE_STEPS as f64;
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let i = pos as usize;
        if i + 1 >= self.kernel.len() {
            return 0.0;
        }
        #[allow(clippy::cast_precision_loss)]
        let frac = pos - i as f64;
        self.kernel[i] + frac * (self.kernel[i + 1] - self.kernel[i])
    }

    /// Steps 1–6 into `out` ([`N_FEATURES`] values), `x` checked by the caller.
    fn compute_levels(
        &self,
        x: &[f32],
        centre_s: f64,
        out: &mut [f32],
        scratch: &mut PatchScratch,
    ) -> Result<(), DetectError> {
        if out.len() != N_FEATURES {
            return Err(DetectError::Dimension {
                what: "patch",
                got: out.len(),
                expected: N_FEATURES,
            });
        }
        #[allow(clippy::cast_precision_loss)]
        let first_s = centre_s - SPAN as f64 / 2.0 / PATCH_RATE_HZ;
        let PatchScratch {
            resampled,
            kernels,
            power,
            stft,
            ..
        } = scratch;
        // 1. Band-limited resampling.
        self.resample(x, first_s, resampled, kernels);
        // 2.–5. Frames, PSD, dB.
        for j in 0..N_FRAMES {
            let frame = &resampled[j * HOP..j * HOP + FRAME_LEN];
            self.stft
                .frame_power(frame, power, stft)
                .map_err(|e| DetectError::Signal(e.to_string()))?;
            for (o, &p) in out[j * N_BINS..(j + 1) * N_BINS]
                .iter_mut()
                .zip(power.iter())
            {
                *o = self.db.to_db_f32(p);
            }
        }
        signed_shape(resampled, &mut out[N_FRAMES * N_BINS..]);
        Ok(())
    }

    /// `OutOfRange` when `x` does not hold the input samples that ±`half_s` around
    /// `centre_s` reads (a half span of [`half_span_s`]'s kind, whose kernel allowance
    /// is replaced by this rate's `taps + 2` samples: one for the floor of a kernel's
    /// position, one for a lattice frame's centre and range rounded to whole samples),
    /// `NonFiniteSample` when
    /// one of them is not finite.
    fn check_reach(&self, x: &[f32], centre_s: f64, half_s: f64) -> Result<(), DetectError> {
        let fs = self.sample_rate_hz;
        #[allow(clippy::cast_precision_loss)]
        let len_s = x.len() as f64 / fs;
        #[allow(clippy::cast_precision_loss)]
        let reach_s = half_s - KERNEL_HALF_WIDTH_S + (self.taps + 2) as f64 / fs;
        let (lo_s, hi_s) = (centre_s - reach_s, centre_s + reach_s);
        if !(centre_s.is_finite() && lo_s >= 0.0 && hi_s < len_s) {
            return Err(DetectError::OutOfRange {
                centre_s,
                needed_s: half_s,
            });
        }
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let (n_lo, n_hi) = (
            (lo_s * fs).floor() as usize,
            ((hi_s * fs).ceil() as usize).min(x.len() - 1),
        );
        match x[n_lo..=n_hi].iter().position(|v| !v.is_finite()) {
            Some(i) => Err(DetectError::NonFiniteSample { index: n_lo + i }),
            None => Ok(()),
        }
    }

    /// `out.len()` samples at the patch rate from `first_s` (seconds after `x[0]`), by
    /// band-limited interpolation normalised to unit DC gain at every output: input
    /// samples `n0 + 1 − taps ..= n0 + taps` around `t_in = n0 + frac`. The caller
    /// has checked that `x` holds them.
    fn resample(
        &self,
        x: &[f32],
        first_s: f64,
        out: &mut [f32],
        kernels: &mut Vec<(u32, Vec<f64>)>,
    ) {
        let fs = self.sample_rate_hz;
        for (m, y) in out.iter_mut().enumerate() {
            #[allow(clippy::cast_precision_loss)]
            let t_in = (first_s + m as f64 / PATCH_RATE_HZ) * fs;
            // `t_in >= 0` (the reach is checked), so truncation is the floor and
            // `+ 0.5` then truncation the rounding: inline, without libm's calls.
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let mut n0 = t_in as usize;
            #[allow(
                clippy::cast_possible_truncation,
                clippy::cast_sign_loss,
                clippy::cast_precision_loss
            )]
            let mut q = ((t_in - n0 as f64) * PHASE_STEPS + 0.5) as u32;
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            if q == PHASE_STEPS as u32 {
                (n0, q) = (n0 + 1, 0);
            }
            let window = &x[n0 + 1 - self.taps..=n0 + self.taps];
            let dot = |h: &[f64]| -> f64 { dot4(h, window) };
            let value = match kernels.iter().find(|(k, _)| *k == q) {
                Some((_, h)) => dot(h),
                None => {
                    let h = self.kernel_for_phase(q);
                    let v = dot(&h);
                    if kernels.len() < MAX_CACHED_PHASES {
                        kernels.push((q, h));
                    }
                    v
                }
            };
            #[allow(clippy::cast_possible_truncation)]
            {
                *y = value as f32;
            }
        }
    }
}

/// Step 6: block means of the resampled span around its centre, minus their mean,
/// over their rms (all zeros for a constant signal).
fn signed_shape(resampled: &[f32], out: &mut [f32]) {
    let centre = resampled.len() / 2;
    let first = centre - (N_SHAPE / 2) * SHAPE_BLOCK - SHAPE_BLOCK / 2;
    let mut means = [0.0f64; N_SHAPE];
    for (i, m) in means.iter_mut().enumerate() {
        let block = &resampled[first + i * SHAPE_BLOCK..first + (i + 1) * SHAPE_BLOCK];
        #[allow(clippy::cast_precision_loss)]
        let n = SHAPE_BLOCK as f64;
        *m = block.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    }
    #[allow(clippy::cast_precision_loss)]
    let n = N_SHAPE as f64;
    let mean = means.iter().sum::<f64>() / n;
    let rms = (means.iter().map(|m| (m - mean).powi(2)).sum::<f64>() / n).sqrt();
    // A constant span has no shape: zeros.
    let scale = if rms > 1e-12 { 1.0 / rms } else { 0.0 };
    for (o, m) in out.iter_mut().zip(means) {
        #[allow(clippy::cast_possible_truncation)]
        {
            *o = ((m - mean) * scale) as f32;
        }
    }
}

/// `Σ h[i]·x[i]` in f64 over four lanes (the serial sum of one lane was the patch's
/// bottleneck; the lanes' order is fixed, so the result is deterministic).
fn dot4(h: &[f64], x: &[f32]) -> f64 {
    let mut lanes = [0.0f64; 4];
    let (hc, xc) = (h.chunks_exact(4), x.chunks_exact(4));
    let (hr, xr) = (hc.remainder(), xc.remainder());
    for (a, b) in hc.zip(xc) {
        for k in 0..4 {
            lanes[k] += a[k] * f64::from(b[k]);
        }
    }
    let tail: f64 = hr.iter().zip(xr).map(|(a, b)| a * f64::from(*b)).sum();
    (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]) + tail
}

/// Frequency of bin `k`, Hz.
pub fn bin_hz(k: usize) -> f64 {
    #[allow(clippy::cast_precision_loss)]
    let k = k as f64;
    #[allow(clippy::cast_precision_loss)]
    let len = FRAME_LEN as f64;
    k * PATCH_RATE_HZ / len
}

/// Offset of frame `j`'s centre from the patch centre, s.
pub fn frame_offset_s(j: usize) -> f64 {
    #[allow(clippy::cast_precision_loss)]
    let steps = j as f64 - ((N_FRAMES - 1) / 2) as f64;
    #[allow(clippy::cast_precision_loss)]
    let hop = HOP as f64;
    steps * hop / PATCH_RATE_HZ
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Truth: the 0–1 principle (a comparator network sorts every input if and only if
    /// it sorts every input of 0s and 1s), over all 2^16 of them.
    #[test]
    fn the_network_sorts_every_input() {
        assert_eq!(SORTING_NETWORK.len(), 63);
        for bits in 0u32..1 << MAX_BACKGROUND {
            let mut v: Vec<u32> = (0..MAX_BACKGROUND).map(|i| (bits >> i) & 1).collect();
            for &(a, b) in SORTING_NETWORK.iter() {
                if v[a] > v[b] {
                    v.swap(a, b);
                }
            }
            assert!(v.windows(2).all(|w| w[0] <= w[1]), "{bits:016b}");
        }
    }

    /// Truth: a sort of each bin's values, for every count of rows 1–16, on values
    /// with ties.
    #[test]
    fn the_bin_medians_are_the_sorted_medians() {
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        for n in 1..=MAX_BACKGROUND {
            for _ in 0..20 {
                let mut levels = [[0.0f32; N_BINS]; MAX_BACKGROUND];
                for row in &mut levels[..n] {
                    for v in row.iter_mut() {
                        state ^= state << 13;
                        state ^= state >> 7;
                        state ^= state << 17;
                        #[allow(clippy::cast_precision_loss)]
                        let q = (state % 64) as f32;
                        *v = q * 0.5 - 40.0;
                    }
                }
                let want: Vec<f32> = (0..N_BINS)
                    .map(|k| {
                        let mut b: Vec<f32> = levels[..n].iter().map(|r| r[k]).collect();
                        b.sort_by(f32::total_cmp);
                        if n % 2 == 1 {
                            b[n / 2]
                        } else {
                            0.5 * (b[n / 2 - 1] + b[n / 2])
                        }
                    })
                    .collect();
                let got = bin_medians(&mut levels, n);
                assert_eq!(got.to_vec(), want, "{n} rows");
            }
        }
    }
}
