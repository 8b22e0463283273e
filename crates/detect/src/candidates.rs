//! The candidate screen: where in a channel the classifier looks.
//!
//! 1. **High-pass.** `e[n] = |x[n] − (1/(2H+1))·Σ_{|m−n|≤H} x[m]|` with
//!    `H = round(high_pass_half_window_s·f_s)`: the moving mean over 5 ms removes the
//!    quasi-static part (gain below 1e-3 at 5 Hz, 0.36 at 100 Hz, ≈ 1 above 200 Hz).
//! 2. **Peaks.** Sample `n` is a candidate when `e[n] >= threshold` and it is the
//!    largest of its neighbourhood `[n − R, n + R]`, `R = round(suppression_radius_m ·
//!    f_s / v(t_n))` at the vehicle's speed `v` there: earlier samples strictly
//!    smaller, later ones not larger (so of equal peaks the first one wins). This is
//!    non-maximum suppression over ±`suppression_radius_m` of rail, decided by the
//!    neighbourhood alone, so a channel screened in chunks (with [`Screen::margin`]
//!    samples of context on each side) gives exactly the candidates of the whole.
//! 3. **Background.** `b[n]`, the rms of `e` over `[n − B, n + B]` with `B` the samples
//!    of ±`background_radius_m` at the local speed; a candidate also needs
//!    `e[n] >= min_peak_to_background·b[n]`: an impact stands out of the roughness
//!    that surrounds it, whatever the speed and the track.
//! 4. **Quiet track.** A peak below the threshold but at least
//!    `quiet.threshold_m_per_s2` is still a candidate where it stands
//!    `quiet.min_peak_to_background` times out of its background: at 40–60 km/h the
//!    rolling background is a few m/s² and an insulated joint's impact peaks near
//!    10 m/s², below any fixed threshold that is safe at 160 km/h.
//! 5. Where the speed is unknown or below `min_speed_m_per_s`, nothing is a candidate.
//!
//! Cost: the high-pass and the maxima of 32-sample blocks touch every sample once;
//! only blocks that reach the threshold are looked at further (a candidate is the
//! first maximum of its block, since `R >= 32`).

use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::DetectError;

/// Samples per block of the block maxima; also the smallest suppression radius.
const BLOCK: usize = 32;

/// Unchecked screen settings; [`ScreenParams::validate`] checks them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScreenParams {
    /// Peaks of the high-passed ABA below this are not candidates, m/s².
    pub threshold_m_per_s2: f64,
    /// Non-maximum suppression over ± this much rail, m.
    pub suppression_radius_m: f64,
    /// Half width of the moving mean that the high-pass subtracts, s.
    pub high_pass_half_window_s: f64,
    /// Below this speed nothing is screened, m/s.
    pub min_speed_m_per_s: f64,
    /// Half length of rail over which the background rms is taken, m.
    pub background_radius_m: f64,
    /// A candidate's peak is at least this many times the background rms (0: off).
    pub min_peak_to_background: f64,
    /// Candidates below the threshold on quiet track (`None`: none, as in artefacts
    /// saved before it existed).
    #[serde(default)]
    pub quiet: Option<QuietTrack>,
}

/// Step 4: peaks below the threshold that stand out of a quiet background.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QuietTrack {
    /// Peaks from this up to the screen's threshold may be candidates, m/s².
    pub threshold_m_per_s2: f64,
    /// Such a peak is at least this many times its background rms.
    pub min_peak_to_background: f64,
}

impl Default for ScreenParams {
    /// 20 m/s² (half the reporting floor, so borderline cases reach the classifier),
    /// ±0.5 m, a 5 ms moving mean, 2 m/s (7.2 km/h); on quiet track 8 m/s² at 4 times
    /// the background rms over ±5 m.
    fn default() -> Self {
        Self {
            threshold_m_per_s2: 20.0,
            suppression_radius_m: 0.5,
            high_pass_half_window_s: 2.5e-3,
            min_speed_m_per_s: 2.0,
            background_radius_m: 5.0,
            min_peak_to_background: 0.0,
            quiet: Some(QuietTrack {
                threshold_m_per_s2: 8.0,
                min_peak_to_background: 4.0,
            }),
        }
    }
}

impl ScreenParams {
    /// Every field checked against its range.
    pub fn validate(self) -> Result<Self, DetectError> {
        let positive = [
            ("threshold_m_per_s2", self.threshold_m_per_s2),
            ("suppression_radius_m", self.suppression_radius_m),
            ("high_pass_half_window_s", self.high_pass_half_window_s),
            ("min_speed_m_per_s", self.min_speed_m_per_s),
            ("background_radius_m", self.background_radius_m),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(DetectError::InvalidParam {
                    field,
                    reason: format!("must be finite and > 0, got {v}"),
                });
            }
        }
        if !(self.min_peak_to_background.is_finite() && self.min_peak_to_background >= 0.0) {
            return Err(DetectError::InvalidParam {
                field: "min_peak_to_background",
                reason: format!(
                    "must be finite and >= 0, got {}",
                    self.min_peak_to_background
                ),
            });
        }
        if let Some(q) = self.quiet {
            if !(q.threshold_m_per_s2.is_finite()
                && q.threshold_m_per_s2 > 0.0
                && q.threshold_m_per_s2 <= self.threshold_m_per_s2)
            {
                return Err(DetectError::InvalidParam {
                    field: "quiet.threshold_m_per_s2",
                    reason: format!(
                        "must be finite, > 0 and <= threshold_m_per_s2 ({}), got {}",
                        self.threshold_m_per_s2, q.threshold_m_per_s2
                    ),
                });
            }
            if !(q.min_peak_to_background.is_finite() && q.min_peak_to_background >= 1.0) {
                return Err(DetectError::InvalidParam {
                    field: "quiet.min_peak_to_background",
                    reason: format!("must be finite and >= 1, got {}", q.min_peak_to_background),
                });
            }
        }
        Ok(self)
    }

    /// The lowest peak that can be a candidate, m/s².
    fn lowest_peak_m_per_s2(&self) -> f64 {
        self.quiet
            .map_or(self.threshold_m_per_s2, |q| q.threshold_m_per_s2)
    }
}

/// A place worth classifying.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Candidate {
    /// Sample index in the channel.
    pub sample: u64,
    /// Time of the sample, s after the first one.
    pub t_s: f64,
    /// `e[n]`, the high-passed ABA's magnitude there, m/s².
    pub peak_m_per_s2: f32,
    /// `b[n]`, the rms of `e` around it, m/s².
    pub background_rms_m_per_s2: f32,
}

/// The screen for one sample rate.
#[derive(Debug, Clone)]
pub struct Screen {
    params: ScreenParams,
    sample_rate_hz: f64,
    half_window: usize,
    max_radius: usize,
    max_background_radius: usize,
}

impl Screen {
    /// A screen for a channel sampled at `sample_rate_hz`.
    pub fn new(sample_rate_hz: f64, params: ScreenParams) -> Result<Self, DetectError> {
        let params = params.validate()?;
        if !(sample_rate_hz.is_finite() && sample_rate_hz > 0.0) {
            return Err(DetectError::InvalidParam {
                field: "sample_rate_hz",
                reason: format!("must be finite and > 0, got {sample_rate_hz}"),
            });
        }
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let half_window = (params.high_pass_half_window_s * sample_rate_hz).round() as usize;
        let s = Self {
            params,
            sample_rate_hz,
            half_window,
            max_radius: 0,
            max_background_radius: 0,
        };
        let max_radius = s.radius(params.suppression_radius_m, params.min_speed_m_per_s);
        let max_background_radius = s.radius(params.background_radius_m, params.min_speed_m_per_s);
        Ok(Self {
            max_radius,
            max_background_radius,
            ..s
        })
    }

    /// Samples of ±`metres` at speed `v` (at least one block).
    fn radius(&self, metres: f64, speed_m_per_s: f64) -> usize {
        let r = metres * self.sample_rate_hz / speed_m_per_s;
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let r = r.round().min(1e9) as usize;
        r.max(BLOCK)
    }

    /// Context needed on each side of the samples screened, samples: the largest
    /// neighbourhood plus the high-pass window.
    pub fn margin(&self) -> usize {
        self.max_radius.max(self.max_background_radius) + self.half_window
    }

    /// The candidates at absolute sample indices in `own`, given the channel's samples
    /// `x` starting at absolute index `x_start`. `x` should reach [`Screen::margin`]
    /// samples beyond `own` on both sides, except at the ends of the recording.
    /// `speed_at(t_s)` is the vehicle's speed, m/s, `None` where unknown.
    pub fn scan(
        &self,
        x: &[f32],
        x_start: u64,
        own: Range<u64>,
        speed_at: &dyn Fn(f64) -> Option<f64>,
    ) -> Vec<Candidate> {
        let e = self.high_passed_magnitude(x);
        let len = e.len();
        let to_rel = |abs: u64| usize::try_from(abs.saturating_sub(x_start)).unwrap_or(usize::MAX);
        let lo = to_rel(own.start.max(x_start)).min(len);
        let hi = to_rel(own.end).min(len);
        if lo >= hi {
            return Vec::new();
        }
        // Block maxima over blocks aligned to absolute multiples of BLOCK, so the blocks
        // do not depend on where `x` starts.
        let first_block_abs = x_start / BLOCK as u64;
        let offset = usize::try_from(x_start - first_block_abs * BLOCK as u64).unwrap_or(0);
        let n_blocks = (offset + len).div_ceil(BLOCK);
        let mut block_max = vec![f32::NEG_INFINITY; n_blocks];
        let mut block_arg = vec![0usize; n_blocks];
        for (i, &v) in e.iter().enumerate() {
            let b = (i + offset) / BLOCK;
            if v > block_max[b] {
                block_max[b] = v;
                block_arg[b] = i;
            }
        }
        let squares = SquareSums::new(&e, offset);
        let block_range = |b: usize| {
            let start = (b * BLOCK).saturating_sub(offset);
            let end = ((b + 1) * BLOCK - offset).min(len);
            (start, end)
        };
        #[allow(clippy::cast_possible_truncation)]
        let lowest = self.params.lowest_peak_m_per_s2() as f32;
        let mut out = Vec::new();
        for b in (lo + offset) / BLOCK..(hi + offset).div_ceil(BLOCK) {
            let n = block_arg[b];
            let peak = block_max[b];
            if peak < lowest || n < lo || n >= hi {
                continue;
            }
            let abs = x_start + n as u64;
            #[allow(clippy::cast_precision_loss)]
            let t_s = abs as f64 / self.sample_rate_hz;
            let Some(v) = speed_at(t_s).filter(|v| *v >= self.params.min_speed_m_per_s) else {
                continue;
            };
            let r = self.radius(self.params.suppression_radius_m, v);
            if !self.dominates(&e, n, r, &block_max, offset, &block_range) {
                continue;
            }
            let background = squares.rms(&e, n, self.radius(self.params.background_radius_m, v));
            let ratio = f64::from(peak) / background;
            if ratio < self.params.min_peak_to_background {
                continue;
            }
            if f64::from(peak) < self.params.threshold_m_per_s2
                && self
                    .params
                    .quiet
                    .is_none_or(|q| ratio < q.min_peak_to_background)
            {
                continue;
            }
            #[allow(clippy::cast_possible_truncation)]
            out.push(Candidate {
                sample: abs,
                t_s,
                peak_m_per_s2: peak,
                background_rms_m_per_s2: background as f32,
            });
        }
        out
    }

    /// Whether `e[n]` beats `[n − r, n)` strictly and `(n, n + r]` or ties it (clipped to `e`).
    fn dominates(
        &self,
        e: &[f32],
        n: usize,
        r: usize,
        block_max: &[f32],
        offset: usize,
        block_range: &dyn Fn(usize) -> (usize, usize),
    ) -> bool {
        let peak = e[n];
        let (from, to) = (n.saturating_sub(r), (n + r).min(e.len() - 1));
        // Earlier samples, strictly smaller: whole blocks by their maxima.
        let mut i = from;
        while i < n {
            let b = (i + offset) / BLOCK;
            let (bs, be) = block_range(b);
            if bs == i && be <= n {
                if block_max[b] >= peak {
                    return false;
                }
                i = be;
            } else {
                if e[i] >= peak {
                    return false;
                }
                i += 1;
            }
        }
        // Later samples, not larger.
        let mut i = n + 1;
        while i <= to {
            let b = (i + offset) / BLOCK;
            let (bs, be) = block_range(b);
            if bs == i && be <= to + 1 {
                if block_max[b] > peak {
                    return false;
                }
                i = be;
            } else {
                if e[i] > peak {
                    return false;
                }
                i += 1;
            }
        }
        true
    }

    /// The largest `e[n]` with `n` in `range` (absolute indices; the first of equal
    /// ones), whatever the threshold: where a known defect's passage is labelled.
    /// `speed_m_per_s` sets the background's window.
    pub fn peak_in(
        &self,
        x: &[f32],
        x_start: u64,
        range: Range<u64>,
        speed_m_per_s: f64,
    ) -> Option<Candidate> {
        let e = self.high_passed_magnitude(x);
        let to_rel = |abs: u64| usize::try_from(abs.saturating_sub(x_start)).unwrap_or(usize::MAX);
        let (lo, hi) = (
            to_rel(range.start).min(e.len()),
            to_rel(range.end).min(e.len()),
        );
        let (n, &peak) =
            e[lo..hi]
                .iter()
                .enumerate()
                .fold(None, |best: Option<(usize, &f32)>, (i, v)| match best {
                    Some((_, b)) if b >= v => best,
                    _ => Some((i, v)),
                })?;
        let abs = x_start + (lo + n) as u64;
        #[allow(clippy::cast_precision_loss)]
        let t_s = abs as f64 / self.sample_rate_hz;
        let v = self.params.min_speed_m_per_s.max(speed_m_per_s);
        let offset = usize::try_from(x_start % BLOCK as u64).unwrap_or(0);
        let background = SquareSums::new(&e, offset).rms(
            &e,
            lo + n,
            self.radius(self.params.background_radius_m, v),
        );
        #[allow(clippy::cast_possible_truncation)]
        Some(Candidate {
            sample: abs,
            t_s,
            peak_m_per_s2: peak,
            background_rms_m_per_s2: background as f32,
        })
    }

    /// `e[n]` of step 1 over `x`, the moving mean clipped at `x`'s ends.
    fn high_passed_magnitude(&self, x: &[f32]) -> Vec<f32> {
        let h = self.half_window;
        let n = x.len();
        let mut out = vec![0.0f32; n];
        let clipped = |i: usize| -> f32 {
            let (a, b) = (i.saturating_sub(h), (i + h + 1).min(n));
            let sum: f64 = x[a..b].iter().map(|&v| f64::from(v)).sum();
            #[allow(clippy::cast_precision_loss, clippy::cast_possible_truncation)]
            let d = (f64::from(x[i]) - sum / (b - a) as f64) as f32;
            d.abs()
        };
        let w = 2 * h + 1;
        if n < w + LANES {
            for (i, o) in out.iter_mut().enumerate() {
                *o = clipped(i);
            }
            return out;
        }
        // Where the window is whole, its sum slides in f64 along LANES interleaved
        // chains (independent additions, so they pipeline): chain k holds the sum
        // around i ≡ k, and steps by LANES samples entering and leaving. Exact enough
        // for any recording chunk (the candidates' ties are decided on f32 values).
        let first = h;
        let last = n - h - 1; // the last i with a whole window
        let mut sums = [0.0f64; LANES];
        for (k, s) in sums.iter_mut().enumerate() {
            let i = first + k;
            *s = x[i - h..=i + h].iter().map(|&v| f64::from(v)).sum();
        }
        #[allow(clippy::cast_precision_loss)]
        let inv = 1.0 / w as f64;
        let mut i = first;
        while i + LANES - 1 <= last {
            for k in 0..LANES {
                #[allow(clippy::cast_possible_truncation)]
                let d = (f64::from(x[i + k]) - sums[k] * inv) as f32;
                out[i + k] = d.abs();
            }
            if i + 2 * LANES - 1 > last {
                i += LANES;
                break;
            }
            for (k, s) in sums.iter_mut().enumerate() {
                let j = i + k;
                let entering: f64 = x[j + h + 1..j + h + 1 + LANES]
                    .iter()
                    .map(|&v| f64::from(v))
                    .sum();
                let leaving: f64 = x[j - h..j - h + LANES].iter().map(|&v| f64::from(v)).sum();
                *s += entering - leaving;
            }
            i += LANES;
        }
        for (j, o) in out.iter_mut().enumerate() {
            if j < first || j >= i {
                *o = clipped(j);
            }
        }
        out
    }
}

/// Interleaved chains of the high-pass's sliding sum.
const LANES: usize = 4;

/// Sums of `e²` (f64) over the blocks of [`BLOCK`] samples aligned to absolute
/// multiples of it, like the block maxima: a window's sum is then the same whichever
/// chunk it is taken from, and costs a block sum per 32 samples.
struct SquareSums {
    sums: Vec<f64>,
    /// `x_start mod BLOCK`: sample `i` of `e` is in block `(i + offset) / BLOCK`.
    offset: usize,
}

impl SquareSums {
    fn new(e: &[f32], offset: usize) -> Self {
        let mut sums = vec![0.0f64; (offset + e.len()).div_ceil(BLOCK)];
        for (i, &v) in e.iter().enumerate() {
            sums[(i + offset) / BLOCK] += f64::from(v) * f64::from(v);
        }
        Self { sums, offset }
    }

    /// rms of `e` over `[n − r, n + r]` clipped to `e`, in index order: the blocks that
    /// lie whole inside the window by their sums, the samples at its ends one by one.
    fn rms(&self, e: &[f32], n: usize, r: usize) -> f64 {
        let (a, b) = (n.saturating_sub(r), (n + r + 1).min(e.len()));
        let mut sum = 0.0f64;
        let mut i = a;
        while i < b {
            let aligned = i + self.offset;
            if aligned.is_multiple_of(BLOCK) && i + BLOCK <= b {
                sum += self.sums[aligned / BLOCK];
                i += BLOCK;
            } else {
                sum += f64::from(e[i]) * f64::from(e[i]);
                i += 1;
            }
        }
        #[allow(clippy::cast_precision_loss)]
        let mean = sum / (b - a).max(1) as f64;
        mean.max(0.0).sqrt()
    }
}
