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
//! 5. **Long wave.** Such a peak is also a candidate where a long wave carries it:
//!    a weld's dip or crown of 100–400 mm moves the wheel at 20–150 Hz, which the
//!    high-pass mostly removes, so on rough track its peak can stand no more than 2–4
//!    times out of `b[n]`. On the grid of the blocks of [`BLOCK`] samples aligned to
//!    absolute multiples of it, with `s_j`, `c_j` the sum and count of block `j`'s
//!    samples: `l_j = |S_j − L_j|`, `S_j`, `L_j` the means `Σ s_i / Σ c_i` over the
//!    blocks `|i − j| ≤ h_s` and `≤ h_l` (each `s_j` rounded to 2⁻¹⁰ m/s²: exact integer
//!    sums), `h_s = max(1, round(1.6 ms·f_s/32))`,
//!    `h_l = max(h_s + 1, round(25 ms·f_s/32))` (at 20 kHz 4.8 ms against 52.8 ms: the
//!    ABA between about 20 and 150 Hz). The peak's block `k` needs
//!    `max_{|j−k|≤ρ} l_j >= long_wave.min_peak_to_background · rms_{|j−k|≤β} l_j`,
//!    `ρ`, `β` the blocks of `R` and `B` rounded up (clipped to the recording). On plain
//!    track a 1 m piece of rail passes this at 3 about once in 90 m.
//! 6. Where the speed is unknown or below `min_speed_m_per_s`, nothing is a candidate.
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
    /// Peaks from the quiet track's threshold that a long wave carries (`None`: none,
    /// as in artefacts saved before it existed; needs `quiet`).
    #[serde(default)]
    pub long_wave: Option<LongWave>,
}

/// Step 5: peaks below the threshold that a long wave carries.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LongWave {
    /// The long-wave magnitude's peak near the candidate is at least this many times
    /// its rms around.
    pub min_peak_to_background: f64,
}

/// Half widths of the long wave's short and long means, s (step 5).
const LONG_WAVE_HALF_S: (f64, f64) = (1.6e-3, 25e-3);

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
    /// the background rms over ±5 m, or where the long wave stands 3 times out of its
    /// own.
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
            long_wave: Some(LongWave {
                min_peak_to_background: 3.0,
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
        if let Some(w) = self.long_wave {
            if self.quiet.is_none() {
                return Err(DetectError::InvalidParam {
                    field: "long_wave",
                    reason: "needs `quiet`, whose threshold its peaks share".into(),
                });
            }
            if !(w.min_peak_to_background.is_finite() && w.min_peak_to_background >= 1.0) {
                return Err(DetectError::InvalidParam {
                    field: "long_wave.min_peak_to_background",
                    reason: format!("must be finite and >= 1, got {}", w.min_peak_to_background),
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
    /// `(h_s, h_l)` of step 5, blocks.
    long_wave_halves: (usize, usize),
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
        let blocks = |half_s: f64| {
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let b = (half_s * sample_rate_hz / BLOCK as f64).round().min(1e9) as usize;
            b
        };
        let short = blocks(LONG_WAVE_HALF_S.0).max(1);
        let s = Self {
            params,
            sample_rate_hz,
            half_window,
            max_radius: 0,
            max_background_radius: 0,
            long_wave_halves: (short, blocks(LONG_WAVE_HALF_S.1).max(short + 1)),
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
    /// neighbourhood plus the high-pass window, or the long wave's mean and a block on
    /// each side of it (a chunk's first block can be partial).
    pub fn margin(&self) -> usize {
        let reach = match self.params.long_wave {
            Some(_) => self.half_window.max((self.long_wave_halves.1 + 3) * BLOCK),
            None => self.half_window,
        };
        self.max_radius.max(self.max_background_radius) + reach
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
        let e = self.high_passed_magnitude(x, x_start);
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
        let block_range = |b: usize| {
            let start = (b * BLOCK).saturating_sub(offset);
            let end = ((b + 1) * BLOCK - offset).min(len);
            (start, end)
        };
        let block_max: Vec<f32> = (0..n_blocks)
            .map(|b| {
                let (start, end) = block_range(b);
                block_maximum(&e[start..end])
            })
            .collect();
        let squares = SquareSums::new(&e, offset);
        let waves = self
            .params
            .long_wave
            .map(|_| LongWaves::new(x, offset, self.long_wave_halves));
        #[allow(clippy::cast_possible_truncation)]
        let lowest = self.params.lowest_peak_m_per_s2() as f32;
        let mut out = Vec::new();
        for b in (lo + offset) / BLOCK..(hi + offset).div_ceil(BLOCK) {
            let peak = block_max[b];
            if peak < lowest {
                continue;
            }
            // The block's first maximum (the maximum is one of its values, never NaN:
            // compared exactly, by bits).
            let (start, end) = block_range(b);
            let n = start
                + e[start..end]
                    .iter()
                    .position(|v| v.to_bits() == peak.to_bits())
                    .unwrap_or(0);
            if n < lo || n >= hi {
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
            let background_radius = self.radius(self.params.background_radius_m, v);
            let background = squares.rms(&e, n, background_radius);
            let ratio = f64::from(peak) / background;
            if ratio < self.params.min_peak_to_background {
                continue;
            }
            let quiet = || {
                self.params
                    .quiet
                    .is_some_and(|q| ratio >= q.min_peak_to_background)
            };
            let long_wave = || {
                self.params
                    .long_wave
                    .zip(waves.as_ref())
                    .is_some_and(|(w, l)| {
                        l.stands_out(b, r.div_ceil(BLOCK), background_radius.div_ceil(BLOCK))
                            >= w.min_peak_to_background
                    })
            };
            if f64::from(peak) < self.params.threshold_m_per_s2 && !quiet() && !long_wave() {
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

    /// Step 5's measure, `max_{|j−k|≤ρ} l_j / rms_{|j−k|≤β} l_j`, at each `(sample,
    /// speed m/s)` of `at` (absolute samples within `x`, whose first sample is
    /// `x_start`), whether or not the screen has the tier: how far the long wave
    /// stands out at known places (`synth_eval`'s `LOWFREQ`).
    pub fn long_wave_stand_out(&self, x: &[f32], x_start: u64, at: &[(u64, f64)]) -> Vec<f64> {
        let offset = usize::try_from(x_start % BLOCK as u64).unwrap_or(0);
        let waves = LongWaves::new(x, offset, self.long_wave_halves);
        at.iter()
            .map(|&(sample, v)| {
                let v = self.params.min_speed_m_per_s.max(v);
                let rel = usize::try_from(sample.saturating_sub(x_start)).unwrap_or(usize::MAX);
                waves.stands_out(
                    (rel.min(x.len().saturating_sub(1)) + offset) / BLOCK,
                    self.radius(self.params.suppression_radius_m, v)
                        .div_ceil(BLOCK),
                    self.radius(self.params.background_radius_m, v)
                        .div_ceil(BLOCK),
                )
            })
            .collect()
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
        let e = self.high_passed_magnitude(x, x_start);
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

    /// `e[n]` of step 1 over `x` (whose first sample is `x_start` of the channel), the
    /// moving mean clipped at `x`'s ends.
    ///
    /// A window's sum is a difference of prefix sums that restart at every absolute
    /// multiple of a segment (at least the window's length, so a window meets two
    /// segments at most): `Σ_[a,b) = E[b] − E[a]` within one segment, else
    /// `T − E[a] + E[b]`, `E` the sum from the segment's start, `T` the whole of `a`'s
    /// segment. The sums depend on absolute positions alone, so a window gives the same
    /// `e` in any chunk whose segment it lies in whole, and one add per sample builds
    /// them. They are built a cache-sized block of outputs at a time.
    fn high_passed_magnitude(&self, x: &[f32], x_start: u64) -> Vec<f32> {
        let h = self.half_window;
        let n = x.len();
        let seg = (2 * h + 1).next_power_of_two().max(1024);
        let mask = seg - 1;
        let off = usize::try_from(x_start % seg as u64).unwrap_or(0);
        // First sample of the segment holding relative index i (0 for the partial first).
        let seg_start = |i: usize| ((i + off) & !mask).saturating_sub(off);
        let block = 16 * seg;
        let mut out = Vec::with_capacity(n);
        let mut partial: Vec<f64> = Vec::with_capacity(block + 2 * seg + 2);
        // (relative index where a segment ends, its total).
        let mut totals: Vec<(usize, f64)> = Vec::new();
        #[allow(clippy::cast_precision_loss)]
        let inv = 1.0 / (2 * h + 1) as f64;
        let mut lo = 0;
        while lo < n {
            let hi = (lo + block).min(n);
            // E over [p0, p1]: from the start of the segment of the first window.
            let p0 = seg_start(lo.saturating_sub(h));
            let p1 = (hi + h).min(n);
            partial.clear();
            partial.resize(p1 - p0 + 1, 0.0);
            totals.clear();
            // Segment by segment, so the running sum stays in a register.
            let mut i = p0;
            let mut acc = 0.0f64;
            while i < p1 {
                if i > p0 {
                    totals.push((i, acc));
                    acc = 0.0;
                }
                let end = (((i + off) | mask) + 1 - off).min(p1);
                for (e, &v) in partial[i - p0..end - p0].iter_mut().zip(&x[i..end]) {
                    *e = acc;
                    acc += f64::from(v);
                }
                i = end;
            }
            if p1 > p0 && (p1 + off) & mask == 0 {
                totals.push((p1, acc));
                acc = 0.0;
            }
            partial[p1 - p0] = acc;
            let value = |i: usize, mean: f64| {
                #[allow(clippy::cast_possible_truncation)]
                let d = (f64::from(x[i]) - mean) as f32;
                d.abs()
            };
            // Any window: clipped at x's ends, or crossing into the next segment (then
            // the total of a's segment enters).
            let general = |i: usize| {
                let (a, b) = (i.saturating_sub(h), (i + h + 1).min(n));
                let (ea, eb) = (partial[a - p0], partial[b - p0]);
                let sum = if seg_start(a) == seg_start(b) {
                    eb - ea
                } else {
                    let end = seg_start(b);
                    let t = totals
                        .iter()
                        .find(|(e, _)| *e == end)
                        .map_or(0.0, |(_, t)| *t);
                    (t - ea) + eb
                };
                #[allow(clippy::cast_precision_loss)]
                let mean = if b - a == 2 * h + 1 {
                    sum * inv
                } else {
                    sum / (b - a) as f64
                };
                value(i, mean)
            };
            // Whole windows inside one segment: one difference each.
            let w_lo = lo.max(h).min(hi);
            let w_hi = hi.min(n.saturating_sub(h)).max(w_lo);
            out.extend((lo..w_lo).map(general));
            let first = out.len();
            out.extend(
                (w_lo..w_hi)
                    .map(|i| value(i, (partial[i + h + 1 - p0] - partial[i - h - p0]) * inv)),
            );
            for &(next, _) in &totals {
                let (a, b) = (
                    (next + 1).saturating_sub(h + 2).max(w_lo),
                    (next + h).min(w_hi),
                );
                for i in a..b {
                    out[first + i - w_lo] = general(i);
                }
            }
            out.extend((w_hi..hi).map(general));
            lo = hi;
        }
        out
    }
}

/// `l_j` of step 5 for every block of `x` (the blocks aligned to absolute multiples of
/// [`BLOCK`], like the block maxima). A block's sum is kept in units of
/// [`LONG_WAVE_QUANTUM`] as an integer, so the windows' sums are exact differences of
/// integer prefix sums: any chunk gives the whole channel's values wherever its margin
/// reaches, at two subtractions per block.
struct LongWaves {
    l: Vec<f64>,
}

/// Resolution of a block's sum for the long wave, m/s² (2⁻¹⁰; the sum of 32 samples
/// of ±10⁹ m/s² over a 60 s chunk at 20 kHz still fits an `i64`).
const LONG_WAVE_QUANTUM: f64 = 1.0 / 1024.0;

impl LongWaves {
    fn new(x: &[f32], offset: usize, (short, long): (usize, usize)) -> Self {
        let first = ((BLOCK - offset % BLOCK) % BLOCK).min(x.len());
        let (head, rest) = x.split_at(first);
        // Prefix sums of the blocks' quantised sums and of their sample counts.
        let mut sums: Vec<(i64, usize)> = vec![(0, 0)];
        let mut push = |b: &[f32]| {
            #[allow(clippy::cast_possible_truncation)]
            let q = (lane_sum(b, |v| v) / LONG_WAVE_QUANTUM).round() as i64;
            let (s, c) = *sums.last().unwrap_or(&(0, 0));
            sums.push((s.saturating_add(q), c + b.len()));
        };
        if !head.is_empty() {
            push(head);
        }
        rest.chunks(BLOCK).for_each(&mut push);
        let n = sums.len() - 1;
        let mean = |j: usize, h: usize| {
            let (a, b) = (sums[j.saturating_sub(h)], sums[(j + h + 1).min(n)]);
            #[allow(clippy::cast_precision_loss)]
            let m = (b.0 - a.0) as f64 * LONG_WAVE_QUANTUM / (b.1 - a.1).max(1) as f64;
            m
        };
        Self {
            l: (0..n)
                .map(|j| (mean(j, short) - mean(j, long)).abs())
                .collect(),
        }
    }

    /// `max_{|j−k|≤ρ} l_j / rms_{|j−k|≤β} l_j`, both clipped to the blocks (0 over a
    /// flat signal).
    fn stands_out(&self, k: usize, rho: usize, beta: usize) -> f64 {
        let window = |h: usize| &self.l[k.saturating_sub(h)..(k + h + 1).min(self.l.len())];
        let peak = window(rho).iter().copied().fold(0.0, f64::max);
        let around = window(beta);
        #[allow(clippy::cast_precision_loss)]
        let rms = (around.iter().map(|v| v * v).sum::<f64>() / around.len().max(1) as f64).sqrt();
        if rms > 0.0 { peak / rms } else { 0.0 }
    }
}

/// The largest of `v` ignoring NaN (−∞ when empty), over eight independent lanes
/// (a select per lane, which the compiler turns into vector maxima).
fn block_maximum(v: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 8];
    let chunks = v.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for k in 0..8 {
            lanes[k] = if c[k] > lanes[k] { c[k] } else { lanes[k] };
        }
    }
    let mut m = f32::NEG_INFINITY;
    for &x in lanes.iter().chain(tail) {
        m = if x > m { x } else { m };
    }
    m
}

/// `Σ term(v)` in f64 over four lanes in a fixed order (vectorised): a block's sum is
/// the same whichever chunk it is computed in.
fn lane_sum(v: &[f32], term: impl Fn(f64) -> f64) -> f64 {
    let mut lanes = [0.0f64; 4];
    let chunks = v.chunks_exact(4);
    let tail = chunks.remainder();
    for c in chunks {
        for k in 0..4 {
            lanes[k] += term(f64::from(c[k]));
        }
    }
    let tail: f64 = tail.iter().map(|&x| term(f64::from(x))).sum();
    (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]) + tail
}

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
        let first = (BLOCK - offset % BLOCK) % BLOCK; // samples before the first whole block
        let head = &e[..first.min(e.len())];
        let mut sums = Vec::with_capacity((offset + e.len()).div_ceil(BLOCK));
        if !head.is_empty() {
            sums.push(lane_sum(head, |v| v * v));
        }
        sums.extend(
            e[head.len()..]
                .chunks(BLOCK)
                .map(|b| lane_sum(b, |v| v * v)),
        );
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
