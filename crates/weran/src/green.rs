//! Green's functions of track and wheelset, discretised for the time stepping.
//!
//! # Discretisation of the convolution
//!
//! The contact force is taken as **piecewise linear** between the time samples
//! (`F(t) = Σ_k F_k Λ(t − t_k)` with the hat function `Λ` of half-width `dt`). The
//! displacement at sample `n` is then exactly `u_n = Σ_k h_{n−k} ΔF_k` with the discrete
//! kernel `h_m = (g ∗ Λ)(m·dt)`, i.e. the Green's function smoothed by the hat:
//!
//! * **Track**: `h_m(ξ) = IFFT[ α(x_ξ + v·m·dt, x_ξ; f) · dt · sinc²(π f dt) · T(f) ](m·dt)`,
//!   the transfer receptances of the FE model between the excitation point `x_ξ` (bay phase
//!   `ξ`, at least 10 phases per bay) and every rail node ahead, inverse-transformed node
//!   by node and then read at the moving contact point `x_ξ + v·m·dt` through the element
//!   shape functions (the moving Green's function). `T(f)` is a raised-cosine taper from
//!   `0.7·f_max` to `f_max`, the top of the FE band (a scenario's default: the Nyquist
//!   frequency of its time step, at most 50 kHz, which it is at the default 10 µs; the
//!   mesh's highest wave, ≈ 22 kHz, stays below the taper, from 0.7·f_max, for steps up to
//!   ≈ 16 µs, about the largest the contact allows at the default load and speed). The
//!   excitation point is held at `x_ξ` over the support of
//!   one hat (an O(v·dt) approximation, 0.2 mm at the defaults, symmetric so first-order
//!   accurate). Kernels between phases are interpolated linearly.
//! * **Wheel**: exact recursive modal filters under the same piecewise-linear force
//!   ([`crate::wheelset::ModalFilter`]): no truncation at all.
//!
//! The band limit smears whatever the kernel does at `t = 0` into negative time, where a
//! causal convolution must drop it, and the dropped part is an error at every frequency
//! (a band-limited step loses half its Gibbs ringing). So a causal reference `α_ref`
//! with an exact kernel is split off: its band-limited part is subtracted and its exact
//! first-order-hold kernel ([`sdof_kernel`]) added back; only the residual `α − α_ref` is
//! band-limited, and what leaks is the residual's content in the taper band. The
//! reference is the static stiffness with either a damper (`1/(k_s + iωc)`: above the
//! shear cut-off near 5 kHz the rail tends to the dashpot `2√(κGA·ρA)` of its shear
//! waves) or a damper and a mass (`1/(k_s + iωc − ω²m)`: above the highest wave of the
//! 0.05 m mesh, about 22 kHz, the FE rail is mass-like), fitted through the FE point
//! receptance at `0.85·f_max`; the one that leaves less residual in the taper band is
//! used (`fit_reference`). Why the band reaches 50 kHz: between 5 and 22 kHz the FE
//! receptance carries the sleeper reflections (±35 % about any smooth reference), so a
//! taper there leaks: at 7 kHz the kernel missed the receptance by 2.9 % with
//! f_max = 10 kHz (the former default) and by 6.7 % with 20 kHz. Above 22 kHz the
//! residual of the mass reference is smooth and small: with f_max = 50 kHz the kernel
//! reproduces the receptance over a sleeper within 0.08 % from 4 to 9.5 kHz and 0.26 %
//! from 20 Hz up (at 1067 Hz, where the 160 ms kernel of the test
//! `track_green_function_reproduces_receptance_and_is_causal` truncates the ringing of
//! the pinned-pinned mode). This needs the mesh's highest wave below the taper: it scales
//! with 1/element length, and with 24 elements per bay (0.025 m, waves to about twice
//! the frequency) the kernel misses the receptance by 4.9 % at 6.5 kHz (8 elements per
//! bay: 0.26 %, as with the default 12).
//!
//! Every load and every response the kernels need lies in a window of the rail around the
//! bay; the rest of the track, chains of identical elements and bays, is condensed onto
//! the window's end nodes per frequency
//! ([`crate::track::TrackModel::assemble_condensed_window`], `O(log bays)`), so a
//! frequency costs a band solve of the window only.
//!
//! `h_0 > 0` (the hat of the current sample extends back one step), so the contact
//! equation at each step is implicit in the current force; it is solved by a safeguarded
//! Newton iteration in [`crate::sim`].
//!
//! # Truncation
//!
//! The track kernel is truncated after `track_duration_ms` (default 25 ms, 0.56 m of travel
//! at 80 km/h), by which time the response seen by the moving contact has decayed into the
//! pad and ballast damping; the FFT period (default 100 ms, four times the kernel) keeps
//! wrap-around out of the kept part. The kernel length sets the cost of the hot loop
//! (two axpys of its length per step). The test
//! `truncation_tail_and_run_in_change_peak_force_little` checks that doubling the kept
//! length changes the peak force of the seed squat passage by less than 0.5 % (measured:
//! 20, 25, 30, 40 and 80 ms agree within 0.05 % for 400 and 55 MN/m pads).

use std::fmt::Write as _;
use std::sync::Arc;

use num_complex::Complex64;
use rayon::prelude::*;
use rustfft::FftPlanner;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::WeranError;
use crate::track::{TrackModel, TrackParams};
use crate::wheelset::{ModalFilter, Mode, Wheelset};

/// Numerical settings of the Green's functions, SI.
#[derive(Debug, Clone, PartialEq)]
pub struct GreenSettings {
    /// Excitation positions per sleeper bay (≥ 10).
    pub positions_per_bay: usize,
    /// Top of the FE frequency band, Hz.
    pub max_frequency_hz: f64,
    /// Kept length of the track kernel, s.
    pub track_duration_s: f64,
    /// FFT period (inverse of the frequency spacing), s.
    pub fft_period_s: f64,
}

impl Default for GreenSettings {
    fn default() -> Self {
        Self {
            positions_per_bay: 24,
            max_frequency_hz: 50_000.0,
            track_duration_s: 0.025,
            fft_period_s: 0.100,
        }
    }
}

/// Everything the Green's functions depend on (and nothing else).
#[derive(Debug, Clone, PartialEq)]
pub struct GreenInputs {
    /// Track.
    pub track: TrackParams,
    /// Wheelset in SI modal form.
    pub wheelset: Wheelset,
    /// Speed, m/s.
    pub speed_m_per_s: f64,
    /// Time step, s.
    pub dt_s: f64,
    /// Numerical settings.
    pub settings: GreenSettings,
}

/// Track kernels for the moving contact: `h_m(ξ_j)` per bay phase `ξ_j = j/n`.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackKernels {
    positions: usize,
    len: usize,
    data: Vec<f64>,
    static_compliance: Vec<f64>,
}

impl TrackKernels {
    /// Number of bay phases.
    pub fn positions(&self) -> usize {
        self.positions
    }
    /// Samples per kernel.
    pub fn len(&self) -> usize {
        self.len
    }
    /// Whether the kernels are empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Kernel of phase `j`, m/N per sample of ΔF.
    pub fn kernel(&self, j: usize) -> &[f64] {
        &self.data[j * self.len..(j + 1) * self.len]
    }
    /// Static point compliance at phase `j`, m/N.
    pub fn static_compliance(&self, j: usize) -> f64 {
        self.static_compliance[j]
    }
    /// Bytes the kernels and compliances take in memory.
    pub fn bytes(&self) -> usize {
        std::mem::size_of::<f64>() * (self.data.len() + self.static_compliance.len())
    }
}

/// Pre-computed Green's functions of one track, wheelset, speed and time step.
#[derive(Debug, Clone)]
pub struct GreenFunctions {
    inputs: GreenInputs,
    track: Arc<TrackKernels>,
    wheel: ModalFilter,
}

const FORMAT_MAGIC: &[u8; 8] = b"WERANGF\0";
const FORMAT_VERSION: u32 = 1;

impl GreenFunctions {
    /// Computes the Green's functions (the expensive part: one FE factorisation per
    /// frequency, in parallel on the current rayon pool).
    pub fn compute(inputs: &GreenInputs) -> Result<Self, WeranError> {
        let model = TrackModel::new(&inputs.track);
        let track = track_kernels(&model, &inputs.settings, inputs.dt_s, inputs.speed_m_per_s)?;
        Ok(Self {
            inputs: inputs.clone(),
            track: Arc::new(track),
            wheel: inputs.wheelset.discretise(inputs.dt_s),
        })
    }

    /// Green's functions of a rigid rail (every track kernel zero) with the wheelset of
    /// `inputs`: for validation against the wheel-on-Hertz-spring closed form.
    pub fn compute_rigid_track(inputs: &GreenInputs) -> Self {
        let n = inputs.settings.positions_per_bay;
        Self {
            inputs: inputs.clone(),
            track: Arc::new(TrackKernels {
                positions: n,
                len: 1,
                data: vec![0.0; n],
                static_compliance: vec![0.0; n],
            }),
            wheel: inputs.wheelset.discretise(inputs.dt_s),
        }
    }

    /// The inputs these Green's functions were computed from.
    pub fn inputs(&self) -> &GreenInputs {
        &self.inputs
    }

    /// Track kernels.
    pub fn track(&self) -> &TrackKernels {
        &self.track
    }

    /// Wheel modal filter.
    pub fn wheel(&self) -> &ModalFilter {
        &self.wheel
    }

    /// SHA-256 (hex) of a canonical encoding of exactly the parameters the Green's
    /// functions depend on (floats by their IEEE-754 bit patterns).
    pub fn cache_key(inputs: &GreenInputs) -> String {
        hex::encode(Sha256::digest(canonical_encoding(inputs).as_bytes()))
    }

    /// Versioned binary form: magic, version, header length, JSON header (inputs and
    /// dimensions), little-endian f64 kernels, then a SHA-256 of all preceding bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let header = Header::from_inputs(&self.inputs, &self.track);
        let header = serde_json::to_vec(&header).unwrap_or_default();
        let mut out = Vec::with_capacity(64 + header.len() + 8 * self.track.data.len());
        out.extend_from_slice(FORMAT_MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(header.len() as u64).to_le_bytes());
        out.extend_from_slice(&header);
        for v in self.track.data.iter().chain(&self.track.static_compliance) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        let digest = Sha256::digest(&out);
        out.extend_from_slice(&digest);
        out
    }

    /// Reads [`GreenFunctions::to_bytes`] output, checking magic, version, checksum and
    /// dimensions.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, WeranError> {
        let bad = |m: &str| WeranError::CorruptGreenFunctions(m.to_string());
        if bytes.len() < 8 + 4 + 8 + 32 {
            return Err(bad("too short"));
        }
        let (body, digest) = bytes.split_at(bytes.len() - 32);
        if Sha256::digest(body)[..] != *digest {
            return Err(bad("checksum mismatch"));
        }
        if &body[..8] != FORMAT_MAGIC {
            return Err(bad("not a WERAN Green's function file"));
        }
        let version = u32::from_le_bytes(body[8..12].try_into().map_err(|_| bad("version"))?);
        if version != FORMAT_VERSION {
            return Err(bad(&format!(
                "format version {version}, expected {FORMAT_VERSION}"
            )));
        }
        let hlen = u64::from_le_bytes(body[12..20].try_into().map_err(|_| bad("header"))?);
        let hlen = usize::try_from(hlen).map_err(|_| bad("header length"))?;
        let rest = &body[20..];
        if rest.len() < hlen {
            return Err(bad("truncated header"));
        }
        let header: Header =
            serde_json::from_slice(&rest[..hlen]).map_err(|e| bad(&e.to_string()))?;
        let floats = &rest[hlen..];
        let n_data = header
            .positions
            .checked_mul(header.len)
            .ok_or_else(|| bad("dimensions"))?;
        if floats.len() != 8 * (n_data + header.positions) {
            return Err(bad("data length does not match the header"));
        }
        let vals: Vec<f64> = floats
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect();
        if vals.iter().any(|v| !v.is_finite()) {
            return Err(bad("non-finite kernel value"));
        }
        let inputs = header.to_inputs();
        if header.positions == 0
            || header.len == 0
            || header.positions != inputs.settings.positions_per_bay
        {
            return Err(bad(
                "kernel dimensions do not match the settings in the header",
            ));
        }
        let track = TrackKernels {
            positions: header.positions,
            len: header.len,
            data: vals[..n_data].to_vec(),
            static_compliance: vals[n_data..].to_vec(),
        };
        Ok(Self {
            wheel: inputs.wheelset.discretise(inputs.dt_s),
            inputs,
            track: Arc::new(track),
        })
    }
}

fn canonical_encoding(i: &GreenInputs) -> String {
    let mut s = String::from("weran-green-v1");
    let mut f = |name: &str, v: f64| {
        let _ = write!(s, ";{name}={:016x}", v.to_bits());
    };
    let t = &i.track;
    f("E", t.rail.young_modulus_pa);
    f("G", t.rail.shear_modulus_pa);
    f("rho", t.rail.density_kg_per_m3);
    f("A", t.rail.area_m2);
    f("I", t.rail.second_moment_m4);
    f("kappa", t.rail.shear_coefficient);
    f("kp", t.pad_stiffness_n_per_m);
    f("cp", t.pad_damping_ns_per_m);
    f("ms", t.sleeper_mass_kg);
    f("kb", t.ballast_stiffness_n_per_m);
    f("cb", t.ballast_damping_ns_per_m);
    f("Ls", t.sleeper_spacing_m);
    f("v", i.speed_m_per_s);
    f("dt", i.dt_s);
    f("fmax", i.settings.max_frequency_hz);
    f("Tg", i.settings.track_duration_s);
    f("Tfft", i.settings.fft_period_s);
    for m in &i.wheelset.modes {
        f("w", m.omega);
        f("2zw", m.two_zeta_omega);
        f("pc", m.shape_contact);
        f("pab", m.shape_axle_box);
    }
    let _ = write!(
        s,
        ";bays={};ne={};npos={};modes={}",
        t.bays,
        t.elements_per_bay,
        i.settings.positions_per_bay,
        i.wheelset.modes.len()
    );
    s
}

/// Serialised header; floats as bit patterns so the round trip is exact.
#[derive(Debug, Serialize, Deserialize)]
struct Header {
    track: [u64; 12],
    bays: usize,
    elements_per_bay: usize,
    speed: u64,
    dt: u64,
    positions_per_bay: usize,
    settings: [u64; 3],
    modes: Vec<[u64; 4]>,
    positions: usize,
    len: usize,
}

impl Header {
    fn from_inputs(i: &GreenInputs, k: &TrackKernels) -> Self {
        let t = &i.track;
        let b = f64::to_bits;
        Self {
            track: [
                b(t.rail.young_modulus_pa),
                b(t.rail.shear_modulus_pa),
                b(t.rail.density_kg_per_m3),
                b(t.rail.area_m2),
                b(t.rail.second_moment_m4),
                b(t.rail.shear_coefficient),
                b(t.pad_stiffness_n_per_m),
                b(t.pad_damping_ns_per_m),
                b(t.sleeper_mass_kg),
                b(t.ballast_stiffness_n_per_m),
                b(t.ballast_damping_ns_per_m),
                b(t.sleeper_spacing_m),
            ],
            bays: t.bays,
            elements_per_bay: t.elements_per_bay,
            speed: b(i.speed_m_per_s),
            dt: b(i.dt_s),
            positions_per_bay: i.settings.positions_per_bay,
            settings: [
                b(i.settings.max_frequency_hz),
                b(i.settings.track_duration_s),
                b(i.settings.fft_period_s),
            ],
            modes: i
                .wheelset
                .modes
                .iter()
                .map(|m| {
                    [
                        b(m.omega),
                        b(m.two_zeta_omega),
                        b(m.shape_contact),
                        b(m.shape_axle_box),
                    ]
                })
                .collect(),
            positions: k.positions,
            len: k.len,
        }
    }

    fn to_inputs(&self) -> GreenInputs {
        let f = f64::from_bits;
        let t = &self.track;
        GreenInputs {
            track: TrackParams {
                rail: crate::fe::BeamSection {
                    young_modulus_pa: f(t[0]),
                    shear_modulus_pa: f(t[1]),
                    density_kg_per_m3: f(t[2]),
                    area_m2: f(t[3]),
                    second_moment_m4: f(t[4]),
                    shear_coefficient: f(t[5]),
                },
                pad_stiffness_n_per_m: f(t[6]),
                pad_damping_ns_per_m: f(t[7]),
                sleeper_mass_kg: f(t[8]),
                ballast_stiffness_n_per_m: f(t[9]),
                ballast_damping_ns_per_m: f(t[10]),
                sleeper_spacing_m: f(t[11]),
                bays: self.bays,
                elements_per_bay: self.elements_per_bay,
            },
            wheelset: Wheelset {
                modes: self
                    .modes
                    .iter()
                    .map(|m| Mode {
                        omega: f(m[0]),
                        two_zeta_omega: f(m[1]),
                        shape_contact: f(m[2]),
                        shape_axle_box: f(m[3]),
                    })
                    .collect(),
            },
            speed_m_per_s: f(self.speed),
            dt_s: f(self.dt),
            settings: GreenSettings {
                positions_per_bay: self.positions_per_bay,
                max_frequency_hz: f(self.settings[0]),
                track_duration_s: f(self.settings[1]),
                fft_period_s: f(self.settings[2]),
            },
        }
    }
}

/// `sinc(x) = sin(x)/x`.
fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-8 { 1.0 } else { x.sin() / x }
}

/// Raised-cosine band-edge taper of the FE band.
fn taper(f: f64, f_max: f64) -> f64 {
    let f0 = 0.7 * f_max;
    if f <= f0 {
        1.0
    } else if f >= f_max {
        0.0
    } else {
        0.5 * (1.0 + (std::f64::consts::PI * (f - f0) / (f_max - f0)).cos())
    }
}

/// Moving-contact track kernels (see the module docs); `speed = 0` gives the fixed-point
/// kernels `h_m = (g ∗ Λ)(m·dt)` of the point receptance, used by the validation tests.
pub fn track_kernels(
    model: &TrackModel,
    settings: &GreenSettings,
    dt: f64,
    speed: f64,
) -> Result<TrackKernels, WeranError> {
    let n_pos = settings.positions_per_bay;
    let n_fft = {
        let n = (settings.fft_period_s / dt).round() as usize;
        n + (n % 2)
    };
    let len = ((settings.track_duration_s / dt).round() as usize).clamp(1, n_fft);
    let df = 1.0 / (n_fft as f64 * dt);
    let n_freq = ((settings.max_frequency_hz / df).floor() as usize).min(n_fft / 2 - 1) + 1;
    let ls = model.params().sleeper_spacing_m;
    let x0: Vec<f64> = (0..n_pos)
        .map(|j| model.x_of_phase(j as f64 / n_pos as f64))
        .collect();
    let reach = speed * dt * len as f64;
    let x_end = x0[n_pos - 1] + reach + 1e-9;
    if x_end >= model.length_m() - ls {
        return Err(WeranError::TrackTooShort {
            needed_m: 2.0 * (x_end - model.length_m() / 2.0) + 2.0 * ls,
            have_m: model.length_m(),
        });
    }
    let window = model.dofs_covering(x0[0], x_end);
    let w0 = *window.start();
    let nw = window.clone().count();

    // spectra[k] = responses (n_pos × nw) at frequency k·df, one factorisation per frequency.
    let spectra: Vec<Option<Vec<Complex64>>> = (0..n_freq)
        .into_par_iter()
        .map_init(
            || {
                (
                    model.band_matrix(),
                    vec![Complex64::new(0.0, 0.0); nw * n_pos],
                )
            },
            |(s, b), k| {
                let omega = 2.0 * std::f64::consts::PI * k as f64 * df;
                // The window's dynamic stiffness with the rest of the track condensed onto
                // it; every load and every response needed lies in the window. All phases
                // at once (row-major: b[(dof − w0)·n_pos + j]).
                if !model.assemble_condensed_window(omega, x0[0], x_end, s) || !s.factorize() {
                    return None;
                }
                b.fill(Complex64::new(0.0, 0.0));
                for (j, &x) in x0.iter().enumerate() {
                    for (dof, w) in model.point_weights(x) {
                        b[(dof - w0) * n_pos + j] += w;
                    }
                }
                s.solve_many(b, n_pos, 0, 0);
                let mut out = vec![Complex64::new(0.0, 0.0); n_pos * nw];
                for r in 0..nw {
                    for j in 0..n_pos {
                        out[j * nw + r] = b[r * n_pos + j];
                    }
                }
                Some(out)
            },
        )
        .collect();
    let spectra: Vec<Vec<Complex64>> = spectra
        .into_iter()
        .enumerate()
        .map(|(k, s)| {
            s.ok_or(WeranError::SingularTrack {
                frequency_hz: k as f64 * df,
            })
        })
        .collect::<Result<_, _>>()?;

    let fft = FftPlanner::<f64>::new().plan_fft_inverse(n_fft);
    let weight: Vec<f64> = (0..n_freq)
        .map(|k| {
            let f = k as f64 * df;
            sinc(std::f64::consts::PI * f * dt).powi(2) * taper(f, settings.max_frequency_hz)
                / n_fft as f64
        })
        .collect();

    let k_fit = ((0.85 * settings.max_frequency_hz / df).round() as usize)
        .min(n_freq - 1)
        .max(1);
    let rail = &model.params().rail;
    let c_shear = 2.0
        * (rail.shear_coefficient
            * rail.shear_modulus_pa
            * rail.area_m2
            * rail.density_kg_per_m3
            * rail.area_m2)
            .sqrt();
    let per_pos: Vec<(Vec<f64>, f64)> = (0..n_pos)
        .into_par_iter()
        .map_init(
            || {
                (
                    vec![Complex64::new(0.0, 0.0); n_fft],
                    vec![Complex64::new(0.0, 0.0); fft.get_inplace_scratch_len()],
                )
            },
            |(buf, scratch), j| {
                let point = |k: usize| -> Complex64 {
                    model
                        .point_weights(x0[j])
                        .iter()
                        .map(|&(dof, w)| w * spectra[k][j * nw + dof - w0])
                        .sum()
                };
                // Causal reference (module docs): its band-limited part is replaced below
                // by its exact kernel; only the residual is band-limited.
                let stat = point(0).re;
                let k_ref = 1.0 / stat;
                let (c_ref, m_ref) = fit_reference(
                    &point,
                    k_ref,
                    k_fit,
                    n_freq,
                    df,
                    settings.max_frequency_hz,
                    c_shear,
                );
                let reference = |k: usize| {
                    let w = 2.0 * std::f64::consts::PI * k as f64 * df;
                    1.0 / Complex64::new(k_ref - w * w * m_ref, w * c_ref)
                };
                let mut ifft_real = |spec: &dyn Fn(usize) -> Complex64, out: &mut [f64]| {
                    buf.fill(Complex64::new(0.0, 0.0));
                    for k in 0..n_freq {
                        let v = spec(k) * weight[k];
                        buf[k] = v;
                        if k > 0 {
                            buf[n_fft - k] = v.conj();
                        }
                    }
                    buf[0].im = 0.0;
                    fft.process_with_scratch(buf, scratch);
                    for (o, b) in out.iter_mut().zip(buf.iter()) {
                        *o = b.re;
                    }
                };
                // Nodal kernels of the window dofs, each `len` long.
                let mut nodal = vec![0.0; nw * len];
                for r in 0..nw {
                    ifft_real(
                        &|k| spectra[k][j * nw + r],
                        &mut nodal[r * len..(r + 1) * len],
                    );
                }
                let mut ref_bl = vec![0.0; len];
                ifft_real(&reference, &mut ref_bl);
                let ref_exact = sdof_kernel(k_ref, c_ref, m_ref, dt, len);
                let kernel: Vec<f64> = (0..len)
                    .map(|m| {
                        let x = x0[j] + speed * dt * m as f64;
                        let moving: f64 = model
                            .point_weights(x)
                            .iter()
                            .map(|&(dof, w)| w * nodal[(dof - w0) * len + m])
                            .sum();
                        // The correction lives within a fraction of a millisecond of the
                        // impulse, where the contact has moved by millimetres: applied to the
                        // moving kernel as to the point kernel.
                        moving + ref_exact[m] - ref_bl[m]
                    })
                    .collect();
                (kernel, stat)
            },
        )
        .collect();
    let mut data = Vec::with_capacity(n_pos * len);
    let mut static_compliance = Vec::with_capacity(n_pos);
    for (k, s) in per_pos {
        data.extend_from_slice(&k);
        static_compliance.push(s);
    }
    if data.iter().any(|v| !v.is_finite()) {
        return Err(WeranError::NonFinite {
            what: "track Green's function".into(),
            time_s: 0.0,
        });
    }
    Ok(TrackKernels {
        positions: n_pos,
        len,
        data,
        static_compliance,
    })
}

/// First-order-hold kernel `h_m = (g ∗ Λ)(m·dt)` of the spring–damper receptance
/// `1/(k + iωc)`, whose impulse response is `g(t) = e^{−t/τ}/c`, `τ = c/k`:
/// `h_0 = (1/c)[τ − τ²(1 − e^{−dt/τ})/dt]`, `h_m = (1/c) e^{−m·dt/τ} (2τ²/dt)(cosh(dt/τ) − 1)`.
pub fn spring_damper_kernel(k: f64, c: f64, dt: f64, len: usize) -> Vec<f64> {
    let tau = c / k;
    let r = dt / tau;
    let h0 = (tau - tau * tau * (1.0 - (-r).exp()) / dt) / c;
    let body = 2.0 * tau * tau / dt * (r.cosh() - 1.0) / c;
    (0..len)
        .map(|m| {
            if m == 0 {
                h0
            } else {
                body * (-(m as f64) * r).exp()
            }
        })
        .collect()
}

/// First-order-hold kernel of `1/(k + iωc − ω²m)`: for `m > 0` the exact discretisation
/// of one mode with `ω₀² = k/m`, `2ζω₀ = c/m`, shape `1/√m` ([`ModalFilter`], any
/// damping ratio); `m = 0` is [`spring_damper_kernel`].
pub fn sdof_kernel(k: f64, c: f64, m: f64, dt: f64, len: usize) -> Vec<f64> {
    if m <= 0.0 {
        return spring_damper_kernel(k, c, dt, len);
    }
    let mode = Mode {
        omega: (k / m).sqrt(),
        two_zeta_omega: c / m,
        shape_contact: 1.0 / m.sqrt(),
        shape_axle_box: 0.0,
    };
    Wheelset { modes: vec![mode] }
        .discretise(dt)
        .contact_kernel(len)
}

/// Chooses the causal reference split off the FE point receptance `α` before band-limiting
/// (see the module docs): the spring–damper `1/(k + iωc)`, `c = −1/(ω Im α)` at the fit
/// frequency, or the spring–damper–mass `1/(k + iωc − ω²m)` through the complex `α` at the
/// fit frequency (`k + iωc − ω²m = 1/α`, used only if `m, c > 0`), whichever leaves the
/// smaller residual energy `Σ |α − α_ref|²` in the taper band `[0.7 f_max, f_max]` —
/// the residual there is what the band limit smears into negative time.
fn fit_reference(
    point: &dyn Fn(usize) -> Complex64,
    k_ref: f64,
    k_fit: usize,
    n_freq: usize,
    df: f64,
    f_max: f64,
    c_fallback: f64,
) -> (f64, f64) {
    let w_fit = 2.0 * std::f64::consts::PI * k_fit as f64 * df;
    let a_fit = point(k_fit);
    let c_sd = -1.0 / (w_fit * a_fit.im);
    let c_sd = if c_sd.is_finite() && c_sd > 0.0 {
        c_sd
    } else {
        c_fallback
    };
    let z = 1.0 / a_fit;
    let (c_m, m) = (z.im / w_fit, (k_ref - z.re) / (w_fit * w_fit));
    let candidates = [(c_sd, 0.0), (c_m, m)];
    let k0 = ((0.7 * f_max / df).ceil() as usize).min(n_freq - 1);
    let residual = |(c, m): (f64, f64)| -> f64 {
        (k0..n_freq)
            .map(|k| {
                let w = 2.0 * std::f64::consts::PI * k as f64 * df;
                (point(k) - 1.0 / Complex64::new(k_ref - w * w * m, w * c)).norm_sqr()
            })
            .sum()
    };
    candidates
        .into_iter()
        .filter(|&(c, m)| c.is_finite() && c > 0.0 && m.is_finite() && m >= 0.0)
        .map(|cm| (residual(cm), cm))
        .fold(
            (f64::INFINITY, (c_sd, 0.0)),
            |b, e| if e.0 < b.0 { e } else { b },
        )
        .1
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Truth: the receptance `1/(k + iωc − ω²m)` (closed form) against the transform of the
    /// kernel divided by the hat spectrum `sinc²(π f dt)`, for the heavily overdamped
    /// spring–damper–mass the track reference takes (ζ ≈ 60), and for `m = 0`; within
    /// 0.1 % from 20 Hz to 9.5 kHz (the aliases of the 100 kHz sampling are below 2e-4).
    #[test]
    fn reference_kernels_match_their_receptance() {
        let dt = 1e-5;
        for (k, c, m) in [(2.44e8, 2.5e6, 1.5), (2.44e8, 3.3e5, 0.0)] {
            let h = sdof_kernel(k, c, m, dt, 200_000);
            for f in [20.0, 300.0, 1000.0, 4000.0, 9500.0] {
                let w = 2.0 * std::f64::consts::PI * f;
                let exact = 1.0 / Complex64::new(k - w * w * m, w * c);
                let s: Complex64 = h
                    .iter()
                    .enumerate()
                    .map(|(n, &v)| v * Complex64::from_polar(1.0, -w * dt * n as f64))
                    .sum();
                let got = s / sinc(std::f64::consts::PI * f * dt).powi(2);
                let e = (got - exact).norm() / exact.norm();
                assert!(e < 1e-3, "k {k} c {c} m {m}, {f} Hz: {:.3} %", e * 100.0);
            }
        }
    }
}
