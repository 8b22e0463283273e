//! The time loop: static equilibrium, run-in, implicit contact step, convolution of the
//! force history with the Green's functions, outputs at the recording sample rate.

use std::io::Write;
use std::ops::ControlFlow;

use serde::Serialize;

use crate::WeranError;
use crate::contact_law::{ContactLaw, HertzLaw};
use crate::contact3d::{ContactModel, Kalker3dLaw};
use crate::green::GreenFunctions;
use crate::scenario::ValidScenario;
use crate::surface::{Profile, wheel_filter};

/// Full-rate results of one passage (SI), and the outputs at the recording rate.
#[derive(Debug, Clone)]
pub struct Simulation {
    /// Time step, s.
    pub dt_s: f64,
    /// Speed, m/s.
    pub speed_m_per_s: f64,
    /// Static load, N.
    pub static_load_n: f64,
    /// Track position of each full-rate sample of the region of interest, m.
    pub x_m: Vec<f64>,
    /// Contact force, N.
    pub force_n: Vec<f64>,
    /// Wheel displacement at the contact, m, positive down.
    pub wheel_displacement_m: Vec<f64>,
    /// Rail displacement at the contact, m, positive down.
    pub rail_displacement_m: Vec<f64>,
    /// Effective (wheel-filtered) surface height under the wheel, m.
    pub surface_m: Vec<f64>,
    /// Axle-box acceleration at the simulation rate, m/s², positive up.
    pub aba_m_per_s2: Vec<f64>,
    /// The recorded outputs.
    pub recorded: Recorded,
    /// Total time without contact, s.
    pub loss_of_contact_s: f64,
    /// ABA spectrum (Welch, one-sided PSD, (m/s²)²/Hz).
    pub spectrum: signal::PowerSpectrum,
    /// ABA spectrogram (one-sided PSD, frame-major).
    pub spectrogram: signal::Spectrogram<f64>,
}

/// Series at the recording sample rate (anti-alias low-passed, then resampled).
#[derive(Debug, Clone, Default)]
pub struct Recorded {
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
    /// Time from the start of the region of interest, s.
    pub t_s: Vec<f64>,
    /// Position, m.
    pub x_m: Vec<f64>,
    /// Contact force, N.
    pub force_n: Vec<f64>,
    /// Wheel displacement, m (down).
    pub wheel_displacement_m: Vec<f64>,
    /// Rail displacement, m (down).
    pub rail_displacement_m: Vec<f64>,
    /// ABA, m/s² (up).
    pub aba_m_per_s2: Vec<f64>,
}

/// Key figures of a passage (engineering units, as the CLI writes them).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    /// Static load, kN.
    pub static_load_kn: f64,
    /// Largest contact force, kN.
    pub peak_contact_force_kn: f64,
    /// Where, m.
    pub peak_contact_force_x_m: f64,
    /// Smallest contact force, kN.
    pub min_contact_force_kn: f64,
    /// Where, m.
    pub min_contact_force_x_m: f64,
    /// Largest |ABA| at the recording rate, m/s².
    pub peak_aba_m_per_s2: f64,
    /// Where, m.
    pub peak_aba_x_m: f64,
    /// Whether the wheel lost contact.
    pub loss_of_contact: bool,
    /// Total loss-of-contact time, ms.
    pub loss_of_contact_ms: f64,
    /// Frequency of the largest ABA spectrum bin above 20 Hz, Hz.
    pub peak_frequency_hz: f64,
    /// Time steps in the region of interest.
    pub steps: usize,
    /// Simulation time step, µs.
    pub time_step_us: f64,
    /// Recording sample rate, Hz.
    pub sample_rate_hz: f64,
}

/// Runs one passage. See [`simulate_with`] for a progress/cancellation hook.
pub fn simulate(sc: &ValidScenario, green: &GreenFunctions) -> Result<Simulation, WeranError> {
    simulate_with(sc, green, &|_| ControlFlow::Continue(()))
}

/// Steps between two calls of the progress hook.
const PROGRESS_EVERY: usize = 2000;

/// Runs one passage, calling `progress(fraction_done)` every few thousand steps; returning
/// `ControlFlow::Break(())` stops the run with [`WeranError::Cancelled`].
///
/// Wheel: `u_w = u_w0 − Σ_k h^w_{n−k} (F_k − Q)` (modal filters). Rail: the full force
/// history, `u_r = Σ_k h_{n−k}(x_k) F_k`, so that the static load moving over the discrete
/// supports gives the sleeper-passing modulation (with `F − Q` as in the spec's formula the
/// constant load would not see the supports at all); the difference is the constant
/// `Q·Σ h`, absorbed in the start-up equilibrium.
///
/// Per step `n` (position `x_n = x_start + v n dt`):
/// 1. predictions of the wheel (modal filters) and rail (history buffer) displacements
///    from all earlier forces, and the instantaneous compliances `c_w`, `c_r = h_0(x_n)`;
/// 2. solve `F = law(δ(F), x_n)`, `δ(F) = δ_pred − (c_w + c_r)(F − Q)`, a monotone scalar
///    equation: safeguarded Newton/bisection on `[0, law(δ_pred + (c_w+c_r)Q)]`;
/// 3. scatter `F_n · h_m(x_n)` into the rail history buffer for `m ≥ 1` (the hot loop,
///    two contiguous axpys per step over the kernel length) and advance the modal filters.
pub fn simulate_with(
    sc: &ValidScenario,
    green: &GreenFunctions,
    progress: &dyn Fn(f64) -> ControlFlow<()>,
) -> Result<Simulation, WeranError> {
    let expected = GreenFunctions::cache_key(&sc.green_inputs());
    let got = GreenFunctions::cache_key(green.inputs());
    if expected != got {
        return Err(WeranError::GreenMismatch { expected, got });
    }
    match &sc.contact_model {
        ContactModel::Hertz => run_loop(sc, green, &hertz_law(sc), progress),
        ContactModel::Kalker3d(settings) => {
            let law = Kalker3dLaw::build(sc, settings)?;
            run_loop(sc, green, &law, progress)
        }
    }
}

/// The Hertz law of a scenario: the centre line sampled at `min(v·dt, 0.1 mm)` over the
/// run (plus a wheel-radius margin), wheel-filtered.
pub fn hertz_law(sc: &ValidScenario) -> HertzLaw {
    let dx = (sc.speed_m_per_s * sc.dt_s).min(1e-4);
    let margin = 0.05;
    let x0 = sc.x_start_m - margin;
    let n = ((sc.x_end_m + margin - x0) / dx).ceil() as usize + 1;
    let z = sc.surface.centre_line(x0, dx, n);
    let z_eff = wheel_filter(&z, dx, sc.wheel_radius_m);
    HertzLaw::new(sc.hertz.clone(), Profile { x0, dx, z: z_eff })
}

/// The time loop with any contact law (the 3D contact plugs in here).
pub fn run_loop(
    sc: &ValidScenario,
    green: &GreenFunctions,
    law: &dyn ContactLaw,
    progress: &dyn Fn(f64) -> ControlFlow<()>,
) -> Result<Simulation, WeranError> {
    let dt = sc.dt_s;
    let v = sc.speed_m_per_s;
    let q = sc.static_load_n;
    let ls = sc.track.sleeper_spacing_m;
    let tk = green.track();
    let wheel = green.wheel();
    let npos = tk.positions();
    let len = tk.len();
    let n_steps = sc.steps;
    let x_at = |n: usize| sc.x_start_m + v * dt * n as f64;
    let phase = |x: f64| {
        let p = (x / ls).rem_euclid(1.0) * npos as f64;
        let j = (p.floor() as usize).min(npos - 1);
        (j, (j + 1) % npos, p - j as f64)
    };

    // Rail: the full force is convolved (`u_r = Σ h_m(x_{n−m}) F_{n−m}`), so that the
    // moving static load excites the sleeper-passing modulation; the history buffer is
    // pre-filled with a kernel length of constant load Q before x_start (the wheel has
    // been rolling at Q), which is the static equilibrium of the moving load.
    let c_w = wheel.instantaneous_compliance();
    let mut state = wheel.zero_state();
    // The hot loop runs in f32 (twice the SIMD width of f64 on the baseline x86-64 target):
    // the kernels and the history hold rail displacements of order 0.3 mm with a relative
    // resolution of 6e-8, i.e. 2e-11 m, and the accumulated rounding of a 4000-term sum
    // stays near 1e-9 m — about 1 N of Hertz force at 60 kN. The instantaneous term and
    // the contact solve stay in f64.
    let k32: Vec<Vec<f32>> = (0..npos)
        .map(|j| tk.kernel(j).iter().map(|&v| v as f32).collect())
        .collect();
    let mut hist = vec![0.0f32; len];
    let scatter = |hist: &mut [f32], slot: usize, f: f64, k0: &[f32], k1: &[f32], w: f64| {
        let (a, b) = ((f * (1.0 - w)) as f32, (f * w) as f32);
        let split = len - slot; // hist[slot + m] for m < split, then hist[m − split]
        let (head, tail) = hist.split_at_mut(slot);
        axpy2(&mut tail[1..], &k0[1..split], &k1[1..split], a, b);
        axpy2(&mut head[..len - split], &k0[split..], &k1[split..], a, b);
    };
    for k in 0..len {
        let x = sc.x_start_m - v * dt * (len - k) as f64;
        hist[k] = 0.0;
        let (j0, j1, w) = phase(x);
        scatter(&mut hist, k, q, &k32[j0], &k32[j1], w);
    }
    // Static equilibrium at x_start: ΔF = 0 in the wheel, δ_rigid = δ(Q).
    let delta_static = law.approach_m(q, x_at(0));
    let (j0, j1, w0) = phase(x_at(0));
    let c_r0 = (1.0 - w0) * tk.kernel(j0)[0] + w0 * tk.kernel(j1)[0];
    let u_r_start = f64::from(hist[0]) + c_r0 * q;
    let u_w0 = delta_static + u_r_start;
    // Reported displacements are shifted so that the rail starts at its static deflection
    // Q·α(x_start, 0) (the truncated kernels drop a slowly varying tail of it).
    let static_r = q * ((1.0 - w0) * tk.static_compliance(j0) + w0 * tk.static_compliance(j1));
    let offset = static_r - u_r_start;

    let mut df_prev = 0.0;
    let n_out0 = ((sc.x_output_m - sc.x_start_m) / (v * dt)).round().max(0.0) as usize;
    let n_keep = n_steps.saturating_sub(n_out0);
    let mut out = Series::with_capacity(n_keep);
    let mut loss_run = 0usize;
    let mut loss_total = 0usize;
    let mut loss_start_x = 0.0;
    let allowed_loss_steps = (sc.max_loss_of_contact_s / dt).floor() as usize;

    for n in 0..n_steps {
        if n % PROGRESS_EVERY == 0 {
            let frac = n as f64 / n_steps as f64;
            if progress(frac).is_break() {
                return Err(WeranError::Cancelled {
                    fraction_done: frac,
                });
            }
        }
        let x = x_at(n);
        let t = n as f64 * dt;
        let slot = n % len;
        let u_r_hist = f64::from(hist[slot]);
        hist[slot] = 0.0;
        let (j0, j1, w) = phase(x);
        let k0 = tk.kernel(j0);
        let k1 = tk.kernel(j1);
        let c_r = (1.0 - w) * k0[0] + w * k1[0];
        let u_w_up = wheel.predict_contact(&state, df_prev);
        // δ_rigid(F) = (u_w0 − u_w_up − c_w (F − Q)) − (u_r_hist + c_r F)
        //            = δ_pred − (c_w + c_r)(F − Q)
        let delta_pred = (u_w0 - u_w_up) - (u_r_hist + c_r * q);
        let c = c_w + c_r;
        let f = solve_contact(law, delta_pred, c, q, x)
            .ok_or(WeranError::ContactNotConverged { time_s: t })?;
        if !f.is_finite() {
            return Err(WeranError::NonFinite {
                what: "contact force".into(),
                time_s: t,
            });
        }
        if f > sc.max_force_n {
            return Err(WeranError::Diverged {
                time_s: t,
                force_n: f,
                limit_n: sc.max_force_n,
            });
        }
        if f <= 0.0 {
            if loss_run == 0 {
                loss_start_x = x;
            }
            loss_run += 1;
            loss_total += 1;
            if loss_run > allowed_loss_steps {
                return Err(WeranError::LossOfContact {
                    duration_ms: loss_run as f64 * dt * 1e3,
                    x_m: loss_start_x,
                    allowed_ms: sc.max_loss_of_contact_s * 1e3,
                });
            }
        } else {
            loss_run = 0;
            // Hot loop: scatter this step's force into the future rail displacements.
            scatter(&mut hist, slot, f, &k32[j0], &k32[j1], w);
        }
        let df = f - q;
        wheel.advance(&mut state, df_prev, df);
        df_prev = df;
        if n >= n_out0 {
            let u_w = u_w0 - wheel.contact_displacement(&state) + offset;
            let u_r = u_r_hist + c_r * f + offset;
            let aba = wheel.axle_box_acceleration(&state, df);
            if !(u_w.is_finite() && u_r.is_finite() && aba.is_finite()) {
                return Err(WeranError::NonFinite {
                    what: "displacement or acceleration".into(),
                    time_s: t,
                });
            }
            out.push(x, f, u_w, u_r, law.surface_height_m(x), aba);
        }
    }
    let _ = progress(1.0);
    finish(sc, out, loss_total as f64 * dt)
}

/// `x += a·p + b·r` element-wise (auto-vectorised).
#[inline]
fn axpy2(x: &mut [f32], p: &[f32], r: &[f32], a: f32, b: f32) {
    for ((xi, pi), ri) in x.iter_mut().zip(p).zip(r) {
        *xi += a * pi + b * ri;
    }
}

/// Solves `F = law(δ_pred − c (F − Q), x)` for `F ≥ 0`. The right side is non-increasing
/// in F, so the root is unique; bracket `[0, law(δ_pred + cQ)]`, secant steps kept inside
/// the bracket, bisection otherwise.
fn solve_contact(law: &dyn ContactLaw, delta_pred: f64, c: f64, q: f64, x: f64) -> Option<f64> {
    let g = |f: f64| f - law.force_n(delta_pred - c * (f - q), x);
    let hi0 = law.force_n(delta_pred + c * q, x);
    if hi0 <= 0.0 {
        return Some(0.0);
    }
    if c <= 0.0 {
        return Some(law.force_n(delta_pred, x));
    }
    let (mut lo, mut hi) = (0.0, hi0);
    let (mut glo, mut ghi) = (g(lo), g(hi));
    if glo >= 0.0 {
        return Some(0.0);
    }
    let tol = 1e-9 * q.max(1.0);
    for _ in 0..200 {
        let mut f = lo - glo * (hi - lo) / (ghi - glo);
        if !(f > lo && f < hi) {
            f = 0.5 * (lo + hi);
        }
        let gf = g(f);
        if gf.abs() <= tol || hi - lo <= tol {
            return Some(f);
        }
        if gf < 0.0 {
            lo = f;
            glo = gf;
        } else {
            hi = f;
            ghi = gf;
        }
        // Illinois-style safeguard: halve the stale end's residual to avoid stagnation.
        if gf < 0.0 {
            ghi *= 0.5;
        } else {
            glo *= 0.5;
        }
    }
    None
}

#[derive(Debug, Default)]
struct Series {
    x: Vec<f64>,
    f: Vec<f64>,
    uw: Vec<f64>,
    ur: Vec<f64>,
    z: Vec<f64>,
    a: Vec<f64>,
}

impl Series {
    fn with_capacity(n: usize) -> Self {
        Self {
            x: Vec::with_capacity(n),
            f: Vec::with_capacity(n),
            uw: Vec::with_capacity(n),
            ur: Vec::with_capacity(n),
            z: Vec::with_capacity(n),
            a: Vec::with_capacity(n),
        }
    }
    fn push(&mut self, x: f64, f: f64, uw: f64, ur: f64, z: f64, a: f64) {
        self.x.push(x);
        self.f.push(f);
        self.uw.push(uw);
        self.ur.push(ur);
        self.z.push(z);
        self.a.push(a);
    }
}

fn finish(sc: &ValidScenario, s: Series, loss_s: f64) -> Result<Simulation, WeranError> {
    let fs_sim = 1.0 / sc.dt_s;
    let fs = sc.sample_rate_hz;
    let rec = |y: &[f64]| resample(y, fs_sim, fs);
    let aba_rec = rec(&s.a);
    let n_rec = aba_rec.len();
    let recorded = Recorded {
        sample_rate_hz: fs,
        t_s: (0..n_rec).map(|m| m as f64 / fs).collect(),
        x_m: (0..n_rec)
            .map(|m| sc.x_output_m + sc.speed_m_per_s * m as f64 / fs)
            .collect(),
        force_n: rec(&s.f),
        wheel_displacement_m: rec(&s.uw),
        rail_displacement_m: rec(&s.ur),
        aba_m_per_s2: aba_rec,
    };
    let sig = |e: signal::SignalError| WeranError::Signal(e.to_string());
    let spectrum = signal::Stft::<f64>::new(sc.spectrum)
        .map_err(sig)?
        .welch(&recorded.aba_m_per_s2)
        .map_err(sig)?;
    let spectrogram = signal::Stft::<f64>::new(sc.spectrogram)
        .map_err(sig)?
        .spectrogram(&recorded.aba_m_per_s2)
        .map_err(sig)?;
    Ok(Simulation {
        dt_s: sc.dt_s,
        speed_m_per_s: sc.speed_m_per_s,
        static_load_n: sc.static_load_n,
        x_m: s.x,
        force_n: s.f,
        wheel_displacement_m: s.uw,
        rail_displacement_m: s.ur,
        surface_m: s.z,
        aba_m_per_s2: s.a,
        recorded,
        loss_of_contact_s: loss_s,
        spectrum,
        spectrogram,
    })
}

/// Band-limited resampling of one series; see [`resample_many`].
pub fn resample(y: &[f64], fs_in: f64, fs_out: f64) -> Vec<f64> {
    resample_many(&[y], fs_in, fs_out).pop().unwrap_or_default()
}

/// Half-length of the anti-alias window, s.
const AA_HALF_S: f64 = 0.5e-3;

/// Band-limited resampling of several series of equal length to the recording rate:
/// each output sample at `t_m = m/fs_out` is `Σ_n y_n h(t_m − n/fs_in) / Σ_n h(…)` with the
/// Hann-windowed sinc low-pass `h(u) = sin(2π f_c u)/(π u) · w(u)` (u in input samples),
/// cut-off `f_c = 0.45·fs_out` — the recorder's anti-alias filter — and window half-length
/// 0.5 ms. Normalising by the local tap sum keeps unit DC gain, also at the ends where the
/// window is cut. The taps are computed once per output instant and shared by the series.
pub fn resample_many(ys: &[&[f64]], fs_in: f64, fs_out: f64) -> Vec<Vec<f64>> {
    let len = ys.first().map_or(0, |y| y.len());
    if len == 0 {
        return ys.iter().map(|_| Vec::new()).collect();
    }
    let n_out = ((len - 1) as f64 * fs_out / fs_in).floor() as usize + 1;
    let mut out: Vec<Vec<f64>> = ys.iter().map(|_| Vec::with_capacity(n_out)).collect();
    if fs_out >= fs_in || len == 1 {
        for m in 0..n_out {
            let s = m as f64 * fs_in / fs_out;
            let i = (s.floor() as usize).min(len.saturating_sub(2));
            let w = s - i as f64;
            for (o, y) in out.iter_mut().zip(ys) {
                o.push(if len == 1 {
                    y[0]
                } else {
                    y[i] * (1.0 - w) + y[i + 1] * w
                });
            }
        }
        return out;
    }
    let fc = 0.45 * fs_out / fs_in; // cycles per input sample
    let half = ((AA_HALF_S * fs_in).round() as usize).max(4);
    let pi = std::f64::consts::PI;
    let mut taps = Vec::with_capacity(2 * half + 1);
    for m in 0..n_out {
        let s = m as f64 * fs_in / fs_out;
        let c = s.round() as usize;
        let lo = c.saturating_sub(half);
        let hi = (c + half).min(len - 1);
        taps.clear();
        let mut gain = 0.0;
        for n in lo..=hi {
            let u = s - n as f64;
            let sinc = if u.abs() < 1e-12 {
                2.0 * fc
            } else {
                (2.0 * pi * fc * u).sin() / (pi * u)
            };
            let h = sinc * (0.5 + 0.5 * (pi * u / (half as f64 + 1.0)).cos());
            taps.push(h);
            gain += h;
        }
        for (o, y) in out.iter_mut().zip(ys) {
            let acc: f64 = taps.iter().zip(&y[lo..=hi]).map(|(h, v)| h * v).sum();
            o.push(acc / gain);
        }
    }
    out
}

impl Simulation {
    /// Key figures.
    pub fn summary(&self) -> Summary {
        let arg = |v: &[f64], better: fn(f64, f64) -> bool| {
            let mut best = 0;
            for (i, &x) in v.iter().enumerate() {
                if better(x, v[best]) {
                    best = i;
                }
            }
            best
        };
        let imax = arg(&self.force_n, |a, b| a > b);
        let imin = arg(&self.force_n, |a, b| a < b);
        let ra = &self.recorded.aba_m_per_s2;
        let iaba = arg(ra, |a, b| a.abs() > b.abs());
        let sp = &self.spectrum;
        let kmin = (0..sp.values.len())
            .find(|&k| sp.bin_hz(k) >= 20.0)
            .unwrap_or(0);
        let kpk = (kmin..sp.values.len())
            .fold(kmin, |b, k| if sp.values[k] > sp.values[b] { k } else { b });
        let get = |v: &[f64], i: usize| v.get(i).copied().unwrap_or(0.0);
        Summary {
            static_load_kn: self.static_load_n * 1e-3,
            peak_contact_force_kn: get(&self.force_n, imax) * 1e-3,
            peak_contact_force_x_m: get(&self.x_m, imax),
            min_contact_force_kn: get(&self.force_n, imin) * 1e-3,
            min_contact_force_x_m: get(&self.x_m, imin),
            peak_aba_m_per_s2: get(ra, iaba).abs(),
            peak_aba_x_m: get(&self.recorded.x_m, iaba),
            loss_of_contact: self.loss_of_contact_s > 0.0,
            loss_of_contact_ms: self.loss_of_contact_s * 1e3,
            peak_frequency_hz: sp.bin_hz(kpk),
            steps: self.force_n.len(),
            time_step_us: self.dt_s * 1e6,
            sample_rate_hz: self.recorded.sample_rate_hz,
        }
    }

    /// Writes the recorded series as CSV:
    /// `t_s,x_m,contact_force_kn,wheel_displacement_um,rail_displacement_um,aba_m_per_s2`.
    pub fn write_series_csv(&self, mut w: impl Write) -> Result<(), WeranError> {
        let io = |e: std::io::Error| WeranError::Io(e.to_string());
        let r = &self.recorded;
        w.write_all(crate::stored::SERIES_CSV_HEADER.as_bytes())
            .map_err(io)?;
        let columns = crate::stored::SeriesColumn::ALL.map(|c| c.of(r));
        for i in 0..r.t_s.len() {
            let si = columns.map(|c| c[i]);
            crate::stored::write_series_csv_row(&mut w, si).map_err(io)?;
        }
        Ok(())
    }

    /// Writes the ABA spectrum as CSV: `frequency_hz,psd_m2_per_s4_per_hz`.
    pub fn write_spectrum_csv(&self, mut w: impl Write) -> Result<(), WeranError> {
        let io = |e: std::io::Error| WeranError::Io(e.to_string());
        w.write_all(crate::stored::SPECTRUM_CSV_HEADER.as_bytes())
            .map_err(io)?;
        for (k, &v) in self.spectrum.values.iter().enumerate() {
            crate::stored::write_spectrum_csv_row(&mut w, self.spectrum.bin_hz(k), v)
                .map_err(io)?;
        }
        Ok(())
    }

    /// Writes the ABA spectrogram as long-format CSV:
    /// `t_s,x_m,frequency_hz,psd_m2_per_s4_per_hz` (frame centre time from the start of the
    /// region of interest, and its track position).
    pub fn write_spectrogram_csv(&self, mut w: impl Write) -> Result<(), WeranError> {
        let io = |e: std::io::Error| WeranError::Io(e.to_string());
        let s = &self.spectrogram;
        writeln!(w, "t_s,x_m,frequency_hz,psd_m2_per_s4_per_hz").map_err(io)?;
        let x0 = self.recorded.x_m.first().copied().unwrap_or(0.0);
        for i in 0..s.n_frames {
            let t = s.frame_centre_s(i);
            for (k, v) in s.frame(i).iter().enumerate() {
                writeln!(
                    w,
                    "{:.6},{:.6},{},{:.6e}",
                    t,
                    x0 + self.speed_m_per_s * t,
                    s.bin_hz(k),
                    v
                )
                .map_err(io)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Truth: a sine well inside the pass band is reproduced at the output instants
    /// (closed form) within 1 % away from the edges; a constant stays constant.
    #[test]
    fn resample_keeps_pass_band() {
        let (fs_in, fs_out, f) = (100_000.0, 20_000.0, 1000.0);
        let y: Vec<f64> = (0..10_000)
            .map(|n| (2.0 * std::f64::consts::PI * f * n as f64 / fs_in).sin())
            .collect();
        let r = resample(&y, fs_in, fs_out);
        for (m, v) in r.iter().enumerate().skip(100).take(r.len() - 200) {
            let exact = (2.0 * std::f64::consts::PI * f * m as f64 / fs_out).sin();
            assert!((v - exact).abs() < 0.01, "sample {m}: {v} vs {exact}");
        }
        let c = resample(&[3.0; 500], fs_in, fs_out);
        assert!(c.iter().all(|v| (v - 3.0).abs() < 1e-12));
    }
}
