//! Validated STFT plan, spectrogram and Welch average. Conventions: crate docs.

use std::sync::Arc;

use num_complex::Complex;
use rayon::prelude::*;
use realfft::{RealFftPlanner, RealToComplex};

use crate::{DbScale, Detrend, Sample, Scaling, SignalError, Window};

/// Frames handed to one rayon task in [`Stft::spectrogram_par`]: large enough
/// that the per-task scratch allocation is negligible, small enough to balance.
const FRAMES_PER_TASK: usize = 256;
const _: () = assert!(
    FRAMES_PER_TASK.is_multiple_of(2),
    "tasks must start on a frame pair"
);

/// Two frames share one complex FFT ([`Stft::frame_pair_power`]) only while their
/// windowed energies are within this ratio: the rounding of the louder frame leaks
/// into the quieter one at ~ε·√ratio of the quieter frame's own amplitude
/// (ε = 6e-8 for f32: ≤ 6e-6 of it here); farther apart, each gets its own FFT.
const PAIR_MAX_ENERGY_RATIO: f64 = 1e4;

/// Unchecked STFT parameters; [`Stft::new`] validates them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StftParams {
    /// Window shape.
    pub window: Window,
    /// Samples per frame (scipy `nperseg`), `>= 2`.
    pub window_len: usize,
    /// Frame advance in samples (`nperseg − noverlap`), `1 ..= window_len`.
    pub hop: usize,
    /// FFT length (`nfft`), `>= window_len`; the windowed frame is zero-padded.
    pub fft_len: usize,
    /// Sampling rate in Hz, finite and `> 0`.
    pub sample_rate_hz: f64,
    /// PSD or power-spectrum normalisation.
    pub scaling: Scaling,
    /// Per-frame detrend.
    pub detrend: Detrend,
}

impl StftParams {
    /// Frames of a signal of `n_samples` (whole windows only, one every `hop`); `u64`
    /// so that a recording's sample count needs no conversion.
    pub fn n_frames(&self, n_samples: u64) -> u64 {
        let (w, hop) = (self.window_len as u64, self.hop as u64);
        if n_samples < w || hop == 0 {
            0
        } else {
            (n_samples - w) / hop + 1
        }
    }

    /// The tile parameters used across squatwatch for time-domain spectrogram
    /// tiles: 1024-sample periodic Hann, hop 256 (75% overlap), no padding,
    /// PSD scaling, constant detrend.
    pub fn tiles(sample_rate_hz: f64) -> Self {
        Self {
            window: Window::HannPeriodic,
            window_len: 1024,
            hop: 256,
            fft_len: 1024,
            sample_rate_hz,
            scaling: Scaling::Density,
            detrend: Detrend::Constant,
        }
    }

    /// Every violated constraint, so a caller can report them together.
    fn violations(&self) -> Vec<SignalError> {
        let mut errs = Vec::new();
        let mut bad =
            |field, reason: String| errs.push(SignalError::InvalidParam { field, reason });
        if self.window_len < 2 {
            bad(
                "window_len",
                format!("must be >= 2, got {}", self.window_len),
            );
        }
        if self.hop == 0 || self.hop > self.window_len {
            bad(
                "hop",
                format!(
                    "must be in 1..=window_len ({}), got {}",
                    self.window_len, self.hop
                ),
            );
        }
        if self.fft_len < self.window_len {
            bad(
                "fft_len",
                format!(
                    "must be >= window_len ({}), got {}",
                    self.window_len, self.fft_len
                ),
            );
        }
        if !(self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0) {
            bad(
                "sample_rate_hz",
                format!("must be finite and > 0, got {}", self.sample_rate_hz),
            );
        }
        errs
    }
}

/// Σ `v` in f64, in eight independent partial sums (one serial chain of dependent adds
/// would not vectorise).
fn sum8<T: Sample>(v: &[T]) -> f64 {
    let mut acc = [0f64; 8];
    let chunks = v.chunks_exact(8);
    let tail: f64 = chunks.remainder().iter().map(|x| x.widen()).sum();
    for c in chunks {
        for (a, x) in acc.iter_mut().zip(c) {
            *a += x.widen();
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// A validated STFT plan: window, FFT plan and scale factors, built once.
pub struct Stft<T: Sample> {
    params: StftParams,
    window: Vec<T>,
    fft: Arc<dyn RealToComplex<T>>,
    /// Complex FFT of `fft_len` for frames taken two at a time.
    pair_fft: Arc<dyn rustfft::Fft<T>>,
    /// Normalisation `s` of the crate docs, times 1 (DC/Nyquist) or 2 (others).
    scale_edge: T,
    scale_inner: T,
    n_bins: usize,
}

impl<T: Sample> std::fmt::Debug for Stft<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Stft")
            .field("params", &self.params)
            .finish_non_exhaustive()
    }
}

/// Caller-owned working memory for one thread; see [`Stft::make_scratch`].
#[derive(Debug, Clone)]
pub struct StftScratch<T: Sample> {
    frame: Vec<T>,
    spectrum: Vec<Complex<T>>,
    fft: Vec<Complex<T>>,
    /// Two frames as one complex signal, and the complex FFT's scratch.
    pair: Vec<Complex<T>>,
    pair_fft: Vec<Complex<T>>,
}

/// A one-sided spectrogram, frame-major. Conventions: crate docs.
#[derive(Debug, Clone, PartialEq)]
pub struct Spectrogram<T> {
    /// Number of frames.
    pub n_frames: usize,
    /// Bins per frame, `fft_len / 2 + 1`.
    pub n_bins: usize,
    /// `values[i·n_bins + k]`: frame `i`, bin `k`; (unit)²/Hz or (unit)².
    pub values: Vec<T>,
    /// The parameters that produced it.
    pub params: StftParams,
}

/// A Welch-averaged one-sided power spectrum (f64 accumulation).
#[derive(Debug, Clone, PartialEq)]
pub struct PowerSpectrum {
    /// `values[k]`: mean over frames of bin `k`.
    pub values: Vec<f64>,
    /// How many frames were averaged.
    pub n_frames: usize,
    /// The parameters that produced it.
    pub params: StftParams,
}

#[allow(clippy::cast_precision_loss)]
fn bin_hz(params: &StftParams, k: usize) -> f64 {
    k as f64 * params.sample_rate_hz / params.fft_len as f64
}

impl<T> Spectrogram<T> {
    /// Centre of frame `i` in s after the first sample: `(window_len/2 + i·hop) / fs`.
    #[allow(clippy::cast_precision_loss)]
    pub fn frame_centre_s(&self, i: usize) -> f64 {
        (self.params.window_len as f64 / 2.0 + (i * self.params.hop) as f64)
            / self.params.sample_rate_hz
    }

    /// Frequency of bin `k` in Hz: `k·fs / fft_len`.
    pub fn bin_hz(&self, k: usize) -> f64 {
        bin_hz(&self.params, k)
    }

    /// Frame `i` as a slice of `n_bins` values.
    pub fn frame(&self, i: usize) -> &[T] {
        &self.values[i * self.n_bins..(i + 1) * self.n_bins]
    }
}

impl<T: Sample> Spectrogram<T> {
    /// All values in dB on `scale` (same frame-major order), never NaN.
    #[allow(clippy::cast_possible_truncation)]
    pub fn to_db(&self, scale: &DbScale) -> Vec<f32> {
        self.values
            .iter()
            .map(|v| scale.to_db(v.widen()) as f32)
            .collect()
    }
}

impl PowerSpectrum {
    /// Frequency of bin `k` in Hz: `k·fs / fft_len`.
    pub fn bin_hz(&self, k: usize) -> f64 {
        bin_hz(&self.params, k)
    }
}

fn check_finite<T: Sample>(x: &[T]) -> Result<(), SignalError> {
    match x.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(SignalError::NonFinite { index }),
        None => Ok(()),
    }
}

impl<T: Sample> Stft<T> {
    /// Validate `params` and plan the FFT. Returns the first violated
    /// constraint; [`Stft::validate_all`] lists all of them.
    pub fn new(params: StftParams) -> Result<Self, SignalError> {
        if let Some(e) = params.violations().into_iter().next() {
            return Err(e);
        }
        let w = params.window.coefficients(params.window_len);
        let sum_w: f64 = w.iter().sum();
        let sum_w2: f64 = w.iter().map(|v| v * v).sum();
        let s = match params.scaling {
            Scaling::Density => 1.0 / (params.sample_rate_hz * sum_w2),
            Scaling::Spectrum => 1.0 / (sum_w * sum_w),
        };
        let fft = RealFftPlanner::<T>::new().plan_fft_forward(params.fft_len);
        let pair_fft = rustfft::FftPlanner::<T>::new().plan_fft_forward(params.fft_len);
        Ok(Self {
            params,
            window: w.into_iter().map(T::narrow).collect(),
            fft,
            pair_fft,
            scale_edge: T::narrow(s),
            scale_inner: T::narrow(2.0 * s),
            n_bins: params.fft_len / 2 + 1,
        })
    }

    /// Every violated constraint of `params` (empty when valid).
    pub fn validate_all(params: &StftParams) -> Vec<SignalError> {
        params.violations()
    }

    /// The validated parameters.
    pub fn params(&self) -> &StftParams {
        &self.params
    }

    /// Bins per frame, `fft_len / 2 + 1`.
    pub fn n_bins(&self) -> usize {
        self.n_bins
    }

    /// Complete frames in a signal of `len` samples (0 if shorter than a window).
    pub fn n_frames(&self, len: usize) -> usize {
        usize::try_from(self.params.n_frames(len as u64)).unwrap_or(usize::MAX)
    }

    /// Working memory for [`Stft::frame_power`] / [`Stft::spectrogram_into`].
    pub fn make_scratch(&self) -> StftScratch<T> {
        StftScratch {
            frame: self.fft.make_input_vec(),
            spectrum: self.fft.make_output_vec(),
            fft: self.fft.make_scratch_vec(),
            pair: vec![Complex::new(T::zero(), T::zero()); self.params.fft_len],
            pair_fft: vec![
                Complex::new(T::zero(), T::zero());
                self.pair_fft.get_inplace_scratch_len()
            ],
        }
    }

    /// One-sided power of one frame (`frame.len() == window_len`) into
    /// `out` (`n_bins` values). Does not check finiteness.
    pub fn frame_power(
        &self,
        frame: &[T],
        out: &mut [T],
        scratch: &mut StftScratch<T>,
    ) -> Result<(), SignalError> {
        expect_len("frame", frame.len(), self.params.window_len)?;
        expect_len("out", out.len(), self.n_bins)?;
        self.frame_power_unchecked(frame, out, scratch)
    }

    fn frame_power_unchecked(
        &self,
        frame: &[T],
        out: &mut [T],
        s: &mut StftScratch<T>,
    ) -> Result<(), SignalError> {
        let n = self.params.window_len;
        if s.frame.len() != self.params.fft_len {
            return Err(SignalError::BufferLength {
                what: "scratch",
                got: s.frame.len(),
                expected: self.params.fft_len,
            });
        }
        let mean = self.detrend_mean(frame);
        for ((d, &x), &w) in s.frame[..n].iter_mut().zip(frame).zip(&self.window) {
            *d = (x - mean) * w;
        }
        s.frame[n..].fill(T::zero());
        // realfft only fails on buffer lengths: a scratch made by another plan.
        self.fft
            .process_with_scratch(&mut s.frame, &mut s.spectrum, &mut s.fft)
            .map_err(|_| SignalError::BufferLength {
                what: "scratch",
                got: s.frame.len(),
                expected: self.params.fft_len,
            })?;
        for (o, c) in out.iter_mut().zip(&s.spectrum) {
            *o = c.norm_sqr() * self.scale_inner;
        }
        out[0] = s.spectrum[0].norm_sqr() * self.scale_edge;
        if self.params.fft_len & 1 == 0 {
            let last = self.n_bins - 1;
            out[last] = s.spectrum[last].norm_sqr() * self.scale_edge;
        }
        Ok(())
    }

    /// What the detrend subtracts from `frame`: nothing, or its mean.
    fn detrend_mean(&self, frame: &[T]) -> T {
        match self.params.detrend {
            Detrend::None => T::zero(),
            // f64 accumulation keeps the mean exact enough for f32 frames.
            #[allow(clippy::cast_precision_loss)]
            Detrend::Constant => T::narrow(sum8(frame) / frame.len() as f64),
        }
    }

    /// The powers of frames `a` and `b` from one complex FFT of `z = a + i·b`
    /// (both windowed): with `Z = FFT(z)`, `A[k] = (Z[k] + conj Z[N−k]) / 2` and
    /// `B[k] = (Z[k] − conj Z[N−k]) / 2i`: one complex FFT instead of a real FFT and
    /// its unpacking per frame. Frames whose energies differ by more than
    /// [`PAIR_MAX_ENERGY_RATIO`] are transformed again one by one.
    fn frame_pair_power(
        &self,
        (a, b): (&[T], &[T]),
        (out_a, out_b): (&mut [T], &mut [T]),
        s: &mut StftScratch<T>,
    ) -> Result<(), SignalError> {
        let (n, len) = (self.params.window_len, self.params.fft_len);
        if s.pair.len() != len {
            return Err(SignalError::BufferLength {
                what: "scratch",
                got: s.pair.len(),
                expected: len,
            });
        }
        let (mean_a, mean_b) = (self.detrend_mean(a), self.detrend_mean(b));
        for ((z, (&xa, &xb)), &w) in s.pair[..n]
            .iter_mut()
            .zip(a.iter().zip(b))
            .zip(&self.window)
        {
            *z = Complex::new((xa - mean_a) * w, (xb - mean_b) * w);
        }
        s.pair[n..].fill(Complex::new(T::zero(), T::zero()));
        self.pair_fft
            .process_with_scratch(&mut s.pair, &mut s.pair_fft);
        let z = &s.pair;
        let quarter = T::narrow(0.25);
        let (inner, edge) = (self.scale_inner * quarter, self.scale_edge * quarter);
        let split = |p: Complex<T>, q: Complex<T>| {
            let (sr, si, dr, di) = (p.re + q.re, p.im - q.im, p.re - q.re, p.im + q.im);
            (sr * sr + si * si, dr * dr + di * di)
        };
        // Bin k pairs with N − k (k = 1 .. nb−1, equal lengths so the loop has no
        // bounds checks); bin 0, and N/2 when N is even, with themselves.
        let nb = self.n_bins;
        let m = nb - 1;
        let (lo, hi) = (&z[1..nb], &z[len + 1 - nb..len]);
        let (oa, ob) = (&mut out_a[1..nb], &mut out_b[1..nb]);
        assert!(lo.len() == m && hi.len() == m && oa.len() == m && ob.len() == m);
        for j in 0..m {
            let (pa, pb) = split(lo[j], hi[m - 1 - j]);
            (oa[j], ob[j]) = (pa * inner, pb * inner);
        }
        let (pa, pb) = split(z[0], z[0]);
        (out_a[0], out_b[0]) = (pa * edge, pb * edge);
        if len & 1 == 0 {
            let (pa, pb) = split(z[nb - 1], z[nb - 1]);
            (out_a[nb - 1], out_b[nb - 1]) = (pa * edge, pb * edge);
        }
        // Σ of a one-sided power is s·N·(energy of the windowed frame) (Parseval), so
        // the sums compare the two frames' energies.
        let (e_a, e_b) = (sum8(out_a), sum8(out_b));
        if e_a > PAIR_MAX_ENERGY_RATIO * e_b || e_b > PAIR_MAX_ENERGY_RATIO * e_a {
            self.frame_power_unchecked(a, out_a, s)?;
            self.frame_power_unchecked(b, out_b, s)?;
        }
        Ok(())
    }

    /// The frame count of `x`, which must hold at least one window.
    fn check_len(&self, x: &[T]) -> Result<usize, SignalError> {
        if x.len() < self.params.window_len {
            return Err(SignalError::TooShort {
                len: x.len(),
                window_len: self.params.window_len,
            });
        }
        Ok(self.n_frames(x.len()))
    }

    fn check_signal(&self, x: &[T]) -> Result<usize, SignalError> {
        let n_frames = self.check_len(x)?;
        check_finite(x)?;
        Ok(n_frames)
    }

    /// Spectrogram of `x` into `out` (`n_frames(x.len()) · n_bins` values),
    /// single-threaded, allocation-free.
    pub fn spectrogram_into(
        &self,
        x: &[T],
        out: &mut [T],
        scratch: &mut StftScratch<T>,
    ) -> Result<usize, SignalError> {
        self.check_signal(x)?;
        self.frames_power_into(x, out, scratch)
    }

    /// [`Stft::spectrogram_into`] without its finiteness check, like
    /// [`Stft::frame_power`]: for callers that validate the samples themselves.
    ///
    /// Frames are transformed in pairs, (0, 1), (2, 3), … of `x` (an odd last one
    /// alone), so pieces of a signal that start at its even frames give the powers of
    /// the whole signal's spectrogram bit for bit. A non-finite sample spoils both
    /// frames of its pair.
    pub fn frames_power_into(
        &self,
        x: &[T],
        out: &mut [T],
        scratch: &mut StftScratch<T>,
    ) -> Result<usize, SignalError> {
        let n_frames = self.check_len(x)?;
        expect_len("out", out.len(), n_frames * self.n_bins)?;
        self.frames_into(x, 0, out, scratch)?;
        Ok(n_frames)
    }

    /// Frames `first..` of `x` into `out` (whole rows of `n_bins`).
    fn frames_into(
        &self,
        x: &[T],
        first: usize,
        out: &mut [T],
        s: &mut StftScratch<T>,
    ) -> Result<(), SignalError> {
        let (n, hop, nb) = (self.params.window_len, self.params.hop, self.n_bins);
        let frame = |i: usize| &x[i * hop..i * hop + n];
        // Two frames per FFT; an odd last frame alone. `first` is 0 or a multiple of
        // FRAMES_PER_TASK (even), so the serial and parallel paths pair the same frames.
        let mut pairs = out.chunks_exact_mut(2 * nb);
        let mut i = first;
        for rows in &mut pairs {
            let (ra, rb) = rows.split_at_mut(nb);
            self.frame_pair_power((frame(i), frame(i + 1)), (ra, rb), s)?;
            i += 2;
        }
        let last = pairs.into_remainder();
        if !last.is_empty() {
            self.frame_power_unchecked(frame(i), last, s)?;
        }
        Ok(())
    }

    /// Spectrogram of `x`, single-threaded.
    pub fn spectrogram(&self, x: &[T]) -> Result<Spectrogram<T>, SignalError> {
        let n_frames = self.n_frames(x.len());
        let mut values = vec![T::zero(); n_frames * self.n_bins];
        let mut scratch = self.make_scratch();
        self.spectrogram_into(x, &mut values, &mut scratch)?;
        Ok(self.wrap(n_frames, values))
    }

    /// Spectrogram of `x` with frames split over the rayon pool; the same
    /// values as [`Stft::spectrogram`] (each frame is computed identically).
    pub fn spectrogram_par(&self, x: &[T]) -> Result<Spectrogram<T>, SignalError> {
        let n_frames = self.n_frames(x.len());
        let mut values = vec![T::zero(); n_frames * self.n_bins];
        self.spectrogram_par_into(x, &mut values)?;
        Ok(self.wrap(n_frames, values))
    }

    /// [`Stft::spectrogram_par`] into a caller-owned buffer of
    /// `n_frames(x.len()) · n_bins` values (reused across channels, so no
    /// page faults of a fresh allocation per call). Returns `n_frames`.
    pub fn spectrogram_par_into(&self, x: &[T], out: &mut [T]) -> Result<usize, SignalError> {
        let n_frames = self.check_len(x)?;
        if let Some(index) = x
            .par_chunks(1 << 16)
            .enumerate()
            .filter_map(|(c, chunk)| {
                chunk
                    .iter()
                    .position(|v| !v.is_finite())
                    .map(|p| (c << 16) + p)
            })
            .min()
        {
            return Err(SignalError::NonFinite { index });
        }
        expect_len("out", out.len(), n_frames * self.n_bins)?;
        out.par_chunks_mut(FRAMES_PER_TASK * self.n_bins)
            .enumerate()
            .try_for_each_init(
                || self.make_scratch(),
                |scratch, (task, out)| self.frames_into(x, task * FRAMES_PER_TASK, out, scratch),
            )?;
        Ok(n_frames)
    }

    fn wrap(&self, n_frames: usize, values: Vec<T>) -> Spectrogram<T> {
        Spectrogram {
            n_frames,
            n_bins: self.n_bins,
            values,
            params: self.params,
        }
    }

    /// Welch power spectrum of `x`: the mean of all spectrogram frames,
    /// accumulated in f64 without storing the spectrogram. Parallel over frames.
    pub fn welch(&self, x: &[T]) -> Result<PowerSpectrum, SignalError> {
        let n_frames = self.check_signal(x)?;
        let nb = self.n_bins;
        let sum = (0..n_frames.div_ceil(FRAMES_PER_TASK))
            .into_par_iter()
            .map_init(
                || (self.make_scratch(), vec![T::zero(); nb]),
                |(scratch, row), task| -> Result<Vec<f64>, SignalError> {
                    let mut acc = vec![0.0f64; nb];
                    let end = ((task + 1) * FRAMES_PER_TASK).min(n_frames);
                    for i in task * FRAMES_PER_TASK..end {
                        let start = i * self.params.hop;
                        let frame = &x[start..start + self.params.window_len];
                        self.frame_power_unchecked(frame, row, scratch)?;
                        for (a, v) in acc.iter_mut().zip(row.iter()) {
                            *a += v.widen();
                        }
                    }
                    Ok(acc)
                },
            )
            .try_reduce(
                || vec![0.0f64; nb],
                |mut a, b| {
                    for (x, y) in a.iter_mut().zip(b) {
                        *x += y;
                    }
                    Ok(a)
                },
            )?;
        #[allow(clippy::cast_precision_loss)]
        let inv = 1.0 / n_frames as f64;
        Ok(PowerSpectrum {
            values: sum.into_iter().map(|v| v * inv).collect(),
            n_frames,
            params: self.params,
        })
    }
}

fn expect_len(what: &'static str, got: usize, expected: usize) -> Result<(), SignalError> {
    if got == expected {
        Ok(())
    } else {
        Err(SignalError::BufferLength {
            what,
            got,
            expected,
        })
    }
}
