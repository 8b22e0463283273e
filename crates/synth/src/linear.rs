//! The linearised rolling response to roughness, used away from defects.
//!
//! # Model
//!
//! Around the static equilibrium the WERAN loop is linear but for the Hertz law and the
//! moving supports. Linearising Hertz at the static load Q (`k_H = 1.5 C_H^{2/3} Q^{1/3}`)
//! and averaging the moving rail kernels over the bay phases gives a time-invariant system
//! from the surface height under the wheel `z(t)` (m, up) to the axle-box acceleration:
//!
//! `ΔF = z / (1/k_H + α_w + α_r)`, `a_ab = −ω² α_ab ΔF`,
//!
//! with `α_w` the wheel's contact receptance (up per up, from the modal table), `α_ab` the
//! contact → axle-box transfer receptance and `α_r` the rail receptance seen by the moving
//! contact: the DTFT of the phase-averaged discrete kernels of [`weran::GreenFunctions`]
//! divided by their first-order-hold factor `sinc²(π f Δt)`. So the linear model uses the
//! very Green's functions of the non-linear windows.
//!
//! The sleeper-passing (parametric) excitation enters as an equivalent roughness: under the
//! constant load Q the moving contact sees the rail deflected by
//! `u_Q(ξ) = Q Σ_m h_m(ξ(x − v m Δt))` (the non-linear loop's own history sum at bay phase
//! ξ), and the wheel must follow it, as if the rail had the height `−(u_Q(ξ) − ū_Q)`.
//!
//! The output is band-limited exactly as the non-linear passages are recorded: the
//! response is computed at twice the recording rate, filtered by the recorder's
//! anti-alias filter ([`weran::sim::resample`]'s taps, taken from its impulse response)
//! and decimated by two.
//!
//! The input is the wheel-filtered roughness (`Line::effective_roughness`), as the Hertz
//! passages' is. What the linearisation leaves out: the Hertz non-linearity (second order
//! in z/δ_Q, small for roughness of micrometres against δ_Q ≈ 70 µm) and the modulation of
//! the roughness response by the bay phase. The test
//! `linear_model_matches_the_nonlinear_model_on_roughness_only_track` states the agreement.

use std::f64::consts::PI;

use num_complex::Complex64;
use rustfft::FftPlanner;
use weran::GreenFunctions;
use weran::wheelset::Wheelset;

/// FFT length of the transfer function design (1.6 s at 40 kHz).
const DESIGN_LEN: usize = 1 << 16;
/// Taps kept once the tail holds less than this fraction of the energy.
const TAIL_ENERGY: f64 = 1e-9;
/// Overlap-save FFT length.
const BLOCK: usize = 1 << 15;
/// Bay phases of the sleeper-passing table.
const PHASES: usize = 96;

/// The roughness → ABA filter at twice the recording rate, anti-alias included.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearResponse {
    /// Rate of input and taps, Hz (twice the recording rate).
    pub rate_hz: f64,
    /// Impulse response, (m/s²) per (m of surface height · sample).
    pub taps: Vec<f64>,
    /// Taps before the response's time origin (the symmetric anti-alias filter).
    pub lead: usize,
    /// Equivalent sleeper-passing roughness at `PHASES` bay phases, m.
    pub sleeper_roughness_m: Vec<f64>,
}

fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-12 { 1.0 } else { x.sin() / x }
}

/// The anti-alias taps of [`weran::sim::resample`] for a 2:1 decimation, read from its
/// response to unit impulses (even and odd input positions). Index `lead + u` holds the
/// tap at input offset `u`.
fn anti_alias_taps(rate_out: f64) -> (Vec<f64>, usize) {
    // resample: y_m = Σ_n x_n g(2m − n) in the interior (g symmetric, unit sum). An
    // impulse at p gives g(u) at u = 2m − p: even p the even offsets, odd p the odd ones.
    let n = 1024;
    let mut g = std::collections::BTreeMap::new();
    for p in [n / 2, n / 2 + 1] {
        let mut x = vec![0.0; n];
        x[p] = 1.0;
        for (m, &v) in weran::sim::resample(&x, 2.0 * rate_out, rate_out)
            .iter()
            .enumerate()
        {
            if v != 0.0 {
                g.insert(2 * m as i64 - p as i64, v);
            }
        }
    }
    let lo = g.keys().next().copied().unwrap_or(0);
    let hi = g.keys().next_back().copied().unwrap_or(0);
    let taps = (lo..=hi)
        .map(|u| g.get(&u).copied().unwrap_or(0.0))
        .collect();
    (taps, usize::try_from(-lo).unwrap_or(0))
}

impl LinearResponse {
    /// Designs the filter for one track (its Green's functions), wheelset, Hertz contact
    /// at static load `q_n` and recording rate `rate_out_hz`.
    pub fn design(
        green: &GreenFunctions,
        wheelset: &Wheelset,
        hertz: &contact::HertzContact,
        q_n: f64,
        rate_out_hz: f64,
    ) -> Self {
        let rate = 2.0 * rate_out_hz;
        let tk = green.track();
        let dt_sim = green.inputs().dt_s;
        let npos = tk.positions();
        let (aa, aa_lead) = anti_alias_taps(rate_out_hz);
        let inv_k = 1.0 / hertz.linear_stiffness_n_per_m(q_n);
        let n_half = DESIGN_LEN / 2;
        // Rail receptance per bay phase on a fine frequency grid: FFT of each kernel,
        // zero-padded to ≥ 8 kernel lengths and to a bin spacing below the design's, read
        // by linear interpolation (the spectra are smooth on the scale of 1/kernel length).
        let df_design = rate / DESIGN_LEN as f64;
        let m_fft = ((1.0 / (dt_sim * df_design)).ceil() as usize)
            .max(8 * tk.len())
            .next_power_of_two();
        let df_fft = 1.0 / (dt_sim * m_fft as f64);
        let fft = FftPlanner::<f64>::new().plan_fft_forward(m_fft);
        let rail: Vec<Vec<Complex64>> = (0..npos)
            .map(|j| {
                let mut b: Vec<Complex64> = (0..m_fft)
                    .map(|i| Complex64::new(tk.kernel(j).get(i).copied().unwrap_or(0.0), 0.0))
                    .collect();
                fft.process(&mut b);
                b.truncate(m_fft / 2 + 1);
                b
            })
            .collect();
        let mut spec = vec![Complex64::new(0.0, 0.0); DESIGN_LEN];
        for (k, slot) in spec.iter_mut().enumerate().take(n_half + 1).skip(1) {
            let f = k as f64 * df_design;
            let w = 2.0 * PI * f;
            let p = f / df_fft;
            let i = (p.floor() as usize).min(m_fft / 2 - 1);
            let u = p - i as f64;
            let hold = sinc(PI * f * dt_sim).powi(2);
            let alpha_w = wheelset.contact_receptance(f);
            let alpha_ab = wheelset.axle_box_receptance(f);
            // The response over the bay phases (the contact sweeps them at the
            // sleeper-passing rate, slowly against the frequencies of interest): the
            // power of the phase responses' mean square, the phase of their mean.
            let (mut mean, mut power) = (Complex64::new(0.0, 0.0), 0.0);
            for r in &rail {
                let alpha_r = (r[i] * (1.0 - u) + r[i + 1] * u) / hold;
                let tj = -w * w * alpha_ab / (inv_k + alpha_w + alpha_r);
                mean += tj;
                power += tj.norm_sqr();
            }
            let t = Complex64::from_polar((power / npos as f64).sqrt(), mean.arg());
            // Anti-alias response at this frequency (taps at offsets u = i − lead).
            let mut a = Complex64::new(0.0, 0.0);
            for (i, &h) in aa.iter().enumerate() {
                let u = i as f64 - aa_lead as f64;
                a += Complex64::from_polar(h, -w * u / rate);
            }
            *slot = t * a;
        }
        for k in 1..n_half {
            spec[DESIGN_LEN - k] = spec[k].conj();
        }
        spec[n_half] = Complex64::new(spec[n_half].re, 0.0);
        FftPlanner::new()
            .plan_fft_inverse(DESIGN_LEN)
            .process(&mut spec);
        let h: Vec<f64> = spec.iter().map(|c| c.re / DESIGN_LEN as f64).collect();
        // The anti-alias filter is symmetric: its pre-response sits at the end of the period.
        let lead = aa_lead;
        let mut taps: Vec<f64> = (0..DESIGN_LEN)
            .map(|m| h[(m + DESIGN_LEN - lead) % DESIGN_LEN])
            .collect();
        let total: f64 = taps.iter().map(|v| v * v).sum();
        let mut tail = 0.0;
        let mut keep = taps.len();
        while keep > lead + 1 {
            let v = taps[keep - 1];
            if tail + v * v > TAIL_ENERGY * total {
                break;
            }
            tail += v * v;
            keep -= 1;
        }
        taps.truncate(keep.min(DESIGN_LEN / 2));
        Self {
            rate_hz: rate,
            taps,
            lead,
            sleeper_roughness_m: sleeper_roughness(green, q_n),
        }
    }

    /// Equivalent sleeper-passing roughness at bay phase `phi` in [0, 1), m.
    pub fn sleeper_roughness_at(&self, phi: f64) -> f64 {
        let n = self.sleeper_roughness_m.len();
        let p = phi.rem_euclid(1.0) * n as f64;
        let i = (p.floor() as usize).min(n - 1);
        let u = p - i as f64;
        self.sleeper_roughness_m[i] * (1.0 - u) + self.sleeper_roughness_m[(i + 1) % n] * u
    }

    /// Filters `x` (sampled at `rate_hz`; zero before and after) and returns the response
    /// at every second sample (the recording rate), the first at input sample 0.
    pub fn apply_decimated(&self, x: &[f64]) -> Vec<f64> {
        let y = convolve(x, &self.taps, self.lead);
        y.into_iter().step_by(2).collect()
    }
}

/// `y[j] = Σ_m h[m] x[j − m + lead]` for every `j` of `x`, by overlap-save FFT blocks.
pub fn convolve(x: &[f64], h: &[f64], lead: usize) -> Vec<f64> {
    let n = x.len();
    let k = h.len();
    let block = BLOCK.max((2 * k).next_power_of_two());
    let step = block - k + 1;
    let mut planner = FftPlanner::<f64>::new();
    let fwd = planner.plan_fft_forward(block);
    let inv = planner.plan_fft_inverse(block);
    let mut hf: Vec<Complex64> = (0..block)
        .map(|i| Complex64::new(if i < k { h[i] } else { 0.0 }, 0.0))
        .collect();
    fwd.process(&mut hf);
    // Causal full convolution c[i] = Σ_m h[m] x[i − m]; y[j] = c[j + lead].
    let total = n + lead;
    let mut y = vec![0.0; n];
    let mut buf = vec![Complex64::new(0.0, 0.0); block];
    let mut start = 0usize; // first output index c[start] of this block
    let scale = 1.0 / block as f64;
    while start < total {
        for (i, b) in buf.iter_mut().enumerate() {
            // Input window x[start − (k − 1) + i].
            let idx = start as i64 - (k as i64 - 1) + i as i64;
            let v = if idx >= 0 && (idx as usize) < n {
                x[idx as usize]
            } else {
                0.0
            };
            *b = Complex64::new(v, 0.0);
        }
        fwd.process(&mut buf);
        for (b, hv) in buf.iter_mut().zip(&hf) {
            *b *= hv;
        }
        inv.process(&mut buf);
        for i in 0..step {
            let c_idx = start + i;
            if c_idx >= total {
                break;
            }
            if c_idx >= lead {
                y[c_idx - lead] = buf[k - 1 + i].re * scale;
            }
        }
        start += step;
    }
    y
}

/// `−Q (u_Q(ξ) − ū_Q)` at [`PHASES`] bay phases (module docs).
fn sleeper_roughness(green: &GreenFunctions, q_n: f64) -> Vec<f64> {
    let tk = green.track();
    let npos = tk.positions();
    let v = green.inputs().speed_m_per_s;
    let dt = green.inputs().dt_s;
    let ls = green.inputs().track.sleeper_spacing_m;
    let u: Vec<f64> = (0..PHASES)
        .map(|p| {
            let x = p as f64 / PHASES as f64 * ls;
            (0..tk.len())
                .map(|m| {
                    let xe = x - v * dt * m as f64;
                    let ph = (xe / ls).rem_euclid(1.0) * npos as f64;
                    let j = (ph.floor() as usize).min(npos - 1);
                    let w = ph - j as f64;
                    (1.0 - w) * tk.kernel(j)[m] + w * tk.kernel((j + 1) % npos)[m]
                })
                .sum::<f64>()
        })
        .collect();
    let mean = u.iter().sum::<f64>() / PHASES as f64;
    u.iter().map(|&ui| -q_n * (ui - mean)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Truth: direct summation of the convolution.
    #[test]
    fn overlap_save_matches_direct_convolution() {
        let x: Vec<f64> = (0..100_000)
            .map(|i| ((i * 7919) % 1000) as f64 / 500.0 - 1.0)
            .collect();
        let h: Vec<f64> = (0..300)
            .map(|i| (-(i as f64) / 40.0).exp() * (i as f64 * 0.3).sin())
            .collect();
        let lead = 5;
        let y = convolve(&x, &h, lead);
        for &j in &[0usize, 3, 4, 5, 299, 32_000, 32_768, 65_535, 99_999] {
            let mut d = 0.0;
            for (m, &hm) in h.iter().enumerate() {
                let i = j as i64 - m as i64 + lead as i64;
                if i >= 0 && (i as usize) < x.len() {
                    d += hm * x[i as usize];
                }
            }
            assert!((y[j] - d).abs() < 1e-9, "j={j}: {} vs {d}", y[j]);
        }
    }

    /// Property: the anti-alias taps read from `resample` sum to one (unit DC gain) and
    /// are symmetric about the lead.
    #[test]
    fn anti_alias_taps_are_symmetric_with_unit_gain() {
        let (t, lead) = anti_alias_taps(20_000.0);
        assert!((t.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        for i in 0..=lead {
            assert!((t[lead - i] - t[lead + i]).abs() < 1e-12);
        }
    }
}
