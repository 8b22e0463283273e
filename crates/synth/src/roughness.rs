//! Random rail roughness along a whole line section, sampled every 0.5 mm.
//!
//! # Synthesis
//!
//! Random-phase spectral synthesis in blocks: in each block of `N` samples every FFT bin
//! whose wavenumber lies in a one-third-octave band gets the same amplitude and a seeded
//! random phase, with the amplitude chosen so that the band's mean square is exactly
//! `(1 µm · 10^{L/20})²` (`L` the band level). Band edges are the geometric means of
//! adjacent centre wavelengths (the outer ones `λ_c·2^{±1/6}`), so the bands tile the
//! range without gaps. Consecutive blocks overlap by [`OVERLAP`] samples and are
//! cross-faded with `cos`/`sin` ramps, which preserves the mean square of independent
//! blocks (`cos² + sin² = 1`) and leaves no seam.
//!
//! The local level then varies along the line: the profile is multiplied by
//! `10^{ΔL(x)/20}`, `ΔL` a seeded random function, raised-cosine interpolated between
//! knots `level_variation_length_m` apart, uniform in `±level_variation_db` at the knots.
//! The envelope varies over hundreds of metres, far longer than the longest band
//! wavelength (0.4 m), so it shifts levels without reshaping the spectrum.

use std::f64::consts::PI;

use num_complex::Complex;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rustfft::FftPlanner;

/// Sample spacing of the synthesised profiles, m.
pub const PROFILE_DX_M: f64 = 0.5e-3;
/// Samples per synthesis block (2^20: 524 m at 0.5 mm).
const BLOCK: usize = 1 << 20;
/// Overlap of consecutive blocks, samples (8.2 m at 0.5 mm: ≫ 0.4 m).
const OVERLAP: usize = 1 << 14;

/// A rail's roughness `z(x)` (m, positive up) sampled at `x0_m + i·dx_m`.
#[derive(Debug, Clone, PartialEq)]
pub struct RoughnessProfile {
    /// First sample position, m.
    pub x0_m: f64,
    /// Spacing, m.
    pub dx_m: f64,
    /// Heights, m (f32: roughness is micrometres, f32 resolves 1e-13 m there).
    pub z_m: Vec<f32>,
}

impl RoughnessProfile {
    /// A flat profile over `[x0, x0 + (n−1)·dx]`.
    pub fn flat(x0_m: f64, dx_m: f64, n: usize) -> Self {
        Self {
            x0_m,
            dx_m,
            z_m: vec![0.0; n],
        }
    }

    /// Height at `x` by cubic (Catmull–Rom) interpolation; 0 outside the profile. Cubic
    /// rather than linear: linear interpolation at 0.5 mm would attenuate the 3.15 mm band
    /// by 0.4 dB and add images.
    pub fn at(&self, x: f64) -> f64 {
        let n = self.z_m.len();
        let s = (x - self.x0_m) / self.dx_m;
        if s.is_nan() || s < 0.0 || s > (n.saturating_sub(1)) as f64 {
            return 0.0;
        }
        let i = s.floor() as usize;
        let u = s - i as f64;
        let g = |k: isize| -> f64 {
            let j = (i as isize + k).clamp(0, n as isize - 1) as usize;
            f64::from(self.z_m[j])
        };
        let (p0, p1, p2, p3) = (g(-1), g(0), g(1), g(2));
        p1 + 0.5
            * u
            * (p2 - p0
                + u * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3 + u * (3.0 * (p1 - p2) + p3 - p0)))
    }
}

/// The contact-patch filter for roughness uniform across the rail head (synth's rails
/// have one roughness line each): the height that a point contact would have to meet to
/// feel what the elastic contact patch feels.
///
/// Linearised about the static contact, a small height change `z(x, y)` under the patch
/// changes the approach by `∫ z·g dA / ∫ g dA`, where `g` is the pressure distribution of
/// a rigid flat punch of the patch's shape (reciprocity: the force's sensitivity to the
/// gap at a point is the punch pressure there), `g ∝ 1/√(1 − x²/a² − y²/b²)`. Integrated
/// across the patch (`|y| ≤ b√(1 − x²/a²)`), `∫ g dy = π b` for every `x`: a height
/// uniform across the rail is averaged with **equal weight over the patch length**
/// `[−a, a]`, `H(k) = sin(k a)/(k a)`. The test
/// `the_contact_filter_is_the_patch_average_and_matches_the_3d_contact` checks it
/// against the 3D half-space contact of `contact` (within 0.01 up to `ka = 2.4`); the
/// Hertz-pressure-weighted average often quoted (`2J₁(ka)/ka`) filters less.
///
/// `a` is the patch's semi-axis along the rail at the static load. Each sample weighs the
/// length of its cell inside `[−a, a]`, so the discrete window is `2a` long; weights are
/// renormalised where the profile ends.
pub fn contact_filter(p: &RoughnessProfile, semi_axis_m: f64) -> RoughnessProfile {
    let half = (semi_axis_m / p.dx_m + 0.5).ceil() as usize;
    let w: Vec<f64> = (0..=half)
        .map(|i| {
            // Length of the cell [(i − ½)dx, (i + ½)dx] inside [−a, a], in cells.
            let lo = (i as f64 - 0.5) * p.dx_m;
            ((semi_axis_m - lo) / p.dx_m).clamp(0.0, 1.0)
        })
        .collect();
    let n = p.z_m.len();
    let z_m = (0..n)
        .map(|i| {
            let (mut acc, mut norm) = (f64::from(p.z_m[i]) * w[0], w[0]);
            for (d, &wd) in w.iter().enumerate().skip(1) {
                if i >= d {
                    acc += wd * f64::from(p.z_m[i - d]);
                    norm += wd;
                }
                if i + d < n {
                    acc += wd * f64::from(p.z_m[i + d]);
                    norm += wd;
                }
            }
            (acc / norm) as f32
        })
        .collect();
    RoughnessProfile { z_m, ..p.clone() }
}

/// Band edges in wavenumber (cycles/m), ascending, for bands given as
/// `(centre wavelength m, level dB)` in decreasing wavelength: `(lo, hi, rms m)`.
pub fn band_edges(bands: &[(f64, f64)]) -> Vec<(f64, f64, f64)> {
    let sixth = 2f64.powf(1.0 / 6.0);
    (0..bands.len())
        .map(|i| {
            let (lambda, level) = bands[i];
            let long = if i == 0 {
                lambda * sixth
            } else {
                (lambda * bands[i - 1].0).sqrt()
            };
            let short = if i + 1 == bands.len() {
                lambda / sixth
            } else {
                (lambda * bands[i + 1].0).sqrt()
            };
            (1.0 / long, 1.0 / short, 1e-6 * 10f64.powf(level / 20.0))
        })
        .collect()
}

/// Level variation along the line: `ΔL(x)` in dB.
#[derive(Debug, Clone, PartialEq)]
pub struct LevelEnvelope {
    knots_db: Vec<f64>,
    spacing_m: f64,
    x0_m: f64,
}

impl LevelEnvelope {
    /// Seeded knots every `spacing_m` from `x0_m` over `length_m`, uniform in `±range_db`.
    pub fn new(seed: u64, x0_m: f64, length_m: f64, spacing_m: f64, range_db: f64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = (length_m / spacing_m).ceil() as usize + 2;
        let knots_db = (0..n)
            .map(|_| {
                if range_db > 0.0 {
                    rng.random_range(-range_db..=range_db)
                } else {
                    0.0
                }
            })
            .collect();
        Self {
            knots_db,
            spacing_m,
            x0_m,
        }
    }

    /// `ΔL(x)`, dB, raised-cosine interpolated between knots.
    pub fn level_db(&self, x: f64) -> f64 {
        let s = ((x - self.x0_m) / self.spacing_m).max(0.0);
        let i = (s.floor() as usize).min(self.knots_db.len() - 2);
        let u = (s - i as f64).min(1.0);
        let w = 0.5 - 0.5 * (PI * u).cos();
        self.knots_db[i] * (1.0 - w) + self.knots_db[i + 1] * w
    }
}

/// Synthesises `n` samples from `x0_m` every [`PROFILE_DX_M`] (see the module docs).
/// `bands`: `(centre wavelength m, level dB re 1 µm)`, decreasing wavelength.
pub fn synthesize(
    bands: &[(f64, f64)],
    seed: u64,
    x0_m: f64,
    n: usize,
    envelope: Option<&LevelEnvelope>,
) -> RoughnessProfile {
    let dx = PROFILE_DX_M;
    let edges = band_edges(bands);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut planner = FftPlanner::<f64>::new();
    let block = BLOCK.min(n.next_power_of_two().max(4 * OVERLAP));
    let ifft = planner.plan_fft_inverse(block);
    let step = block - OVERLAP;
    // Amplitude per bin: a band with m bins holds m sinusoids of amplitude A (mean square
    // A²/2 each), so A = rms·√(2/m); a real signal from bins k and N−k: Z_k = A·N/2·e^{iφ}.
    let df = 1.0 / (block as f64 * dx);
    let bin_amp: Vec<(usize, usize, f64)> = edges
        .iter()
        .map(|&(lo, hi, rms)| {
            let k0 = (lo / df).ceil() as usize;
            let k1 = ((hi / df).ceil() as usize).min(block / 2);
            let m = k1.saturating_sub(k0).max(1);
            (k0, k1, rms * (2.0 / m as f64).sqrt() * block as f64 / 2.0)
        })
        .collect();
    let mut z = vec![0f32; n];
    let mut buf = vec![Complex::new(0.0, 0.0); block];
    let n_blocks = if n <= block {
        1
    } else {
        (n - block).div_ceil(step) + 1
    };
    for b in 0..n_blocks {
        buf.iter_mut().for_each(|c| *c = Complex::new(0.0, 0.0));
        for &(k0, k1, amp) in &bin_amp {
            for k in k0..k1 {
                let c = Complex::from_polar(amp, rng.random_range(0.0..2.0 * PI));
                buf[k] = c;
                buf[block - k] = c.conj();
            }
        }
        ifft.process(&mut buf);
        let start = b * step;
        for (i, c) in buf.iter().enumerate().take(n.saturating_sub(start)) {
            let mut w = 1.0 / block as f64;
            if b > 0 && i < OVERLAP {
                w *= (0.5 * PI * (i as f64 + 0.5) / OVERLAP as f64).sin();
            }
            if b + 1 < n_blocks && i >= step {
                w *= (0.5 * PI * ((i - step) as f64 + 0.5) / OVERLAP as f64).cos();
            }
            z[start + i] += (c.re * w) as f32;
        }
    }
    if let Some(env) = envelope {
        for (i, v) in z.iter_mut().enumerate() {
            let x = x0_m + dx * i as f64;
            *v *= 10f64.powf(env.level_db(x) / 20.0) as f32;
        }
    }
    RoughnessProfile {
        x0_m,
        dx_m: dx,
        z_m: z,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Truth: the exact sine. The interpolant reproduces the samples, and between them a
    /// sine of the shortest band's wavelength (3.15 mm, 6.3 samples) to within 2.5 %.
    #[test]
    fn cubic_interpolation_is_accurate_at_the_shortest_band() {
        let dx = PROFILE_DX_M;
        let k = 2.0 * PI / 3.15e-3;
        let z: Vec<f32> = (0..2000)
            .map(|i| (k * dx * i as f64).sin() as f32)
            .collect();
        let p = RoughnessProfile {
            x0_m: 0.0,
            dx_m: dx,
            z_m: z,
        };
        let mut worst: f64 = 0.0;
        for i in 10..1900 {
            let x = (i as f64 + 0.37) * dx;
            worst = worst.max((p.at(x) - (k * x).sin()).abs());
        }
        // Measured 2.1 % of the amplitude (≤ 0.2 dB) at 3.15 mm; less at longer waves.
        assert!(worst < 0.025, "{worst}");
        assert!((p.at(17.0 * dx) - (k * 17.0 * dx).sin()).abs() < 1e-6);
    }

    /// Property: adjacent bands share their edge; the outer edges are ±1/6 octave.
    #[test]
    fn band_edges_tile_the_range() {
        let e = band_edges(&[(0.1, 0.0), (0.08, 0.0), (0.063, 0.0)]);
        assert!((e[0].1 - e[1].0).abs() < 1e-12 && (e[1].1 - e[2].0).abs() < 1e-12);
        assert!((e[0].0 - 1.0 / (0.1 * 2f64.powf(1.0 / 6.0))).abs() < 1e-12);
        assert!((e[0].2 - 1e-6).abs() < 1e-18);
    }
}
