//! Track fitting (section 5 of the seed paper: adapt the track model to the measured
//! receptance, then simulate): pad and ballast stiffness and damping (and the sleeper
//! mass if asked) of the FE track fitted to a measured point receptance by least
//! squares on log-magnitude, and on phase where it is given.
//!
//! The parameters are fitted as logarithms (positive, and scaled alike) within bounds,
//! by Levenberg–Marquardt with a forward-difference Jacobian; a step that would leave
//! the bounds is clipped to them. Uncertainty from the Jacobian at the optimum: the
//! covariance `s² (JᵀJ)⁻¹` with `s² = RSS / (m − n)` (m residuals, n parameters) gives
//! each log-parameter's standard deviation, i.e. the relative one of the parameter.

use num_complex::Complex64;
use serde::{Deserialize, Serialize};

use crate::error::{FieldError, ScenarioError};
use crate::scenario::{RunLimits, Scenario, TrackSpec};
use crate::track::{TrackModel, TrackParams};

/// Fewest rows a measured receptance may have.
pub const MIN_ROWS: usize = 20;
/// Most rows a measured receptance may have (a sweep is a few hundred).
pub const MAX_ROWS: usize = 20_000;

/// One measured frequency: the receptance, or its magnitude alone.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Measured {
    pub frequency_hz: f64,
    /// Magnitude, m/N.
    pub magnitude_m_per_n: f64,
    /// Phase, rad (when measured).
    pub phase_rad: Option<f64>,
}

/// Where the receptance was measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Excitation {
    /// Between two sleepers.
    Midspan,
    /// Above a sleeper.
    Sleeper,
}

impl Excitation {
    /// Bay phase of the excitation (fraction of a bay after a sleeper).
    fn phase(self) -> f64 {
        match self {
            Excitation::Midspan => 0.5,
            Excitation::Sleeper => 0.0,
        }
    }
}

/// A parameter the fit may move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitParam {
    PadStiffness,
    PadDamping,
    BallastStiffness,
    BallastDamping,
    SleeperMass,
}

impl FitParam {
    pub const DEFAULT: [FitParam; 4] = [
        FitParam::PadStiffness,
        FitParam::PadDamping,
        FitParam::BallastStiffness,
        FitParam::BallastDamping,
    ];

    pub fn name(self) -> &'static str {
        match self {
            FitParam::PadStiffness => "pad_stiffness_n_per_m",
            FitParam::PadDamping => "pad_damping_ns_per_m",
            FitParam::BallastStiffness => "ballast_stiffness_n_per_m",
            FitParam::BallastDamping => "ballast_damping_ns_per_m",
            FitParam::SleeperMass => "sleeper_mass_kg",
        }
    }

    fn get(self, p: &TrackParams) -> f64 {
        match self {
            FitParam::PadStiffness => p.pad_stiffness_n_per_m,
            FitParam::PadDamping => p.pad_damping_ns_per_m,
            FitParam::BallastStiffness => p.ballast_stiffness_n_per_m,
            FitParam::BallastDamping => p.ballast_damping_ns_per_m,
            FitParam::SleeperMass => p.sleeper_mass_kg,
        }
    }

    fn set(self, p: &mut TrackParams, v: f64) {
        match self {
            FitParam::PadStiffness => p.pad_stiffness_n_per_m = v,
            FitParam::PadDamping => p.pad_damping_ns_per_m = v,
            FitParam::BallastStiffness => p.ballast_stiffness_n_per_m = v,
            FitParam::BallastDamping => p.ballast_damping_ns_per_m = v,
            FitParam::SleeperMass => p.sleeper_mass_kg = v,
        }
    }

    /// Physically sensible bounds, SI: what a ballasted or slab track may have.
    pub fn bounds(self) -> (f64, f64) {
        match self {
            FitParam::PadStiffness => (10e6, 5e9),
            FitParam::PadDamping => (1e3, 1e6),
            FitParam::BallastStiffness => (10e6, 2e9),
            FitParam::BallastDamping => (1e3, 1e6),
            FitParam::SleeperMass => (20.0, 600.0),
        }
    }
}

/// What to fit, as the API and the job take it (besides the measured rows).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitRequest {
    pub excitation: Excitation,
    /// The parameters to fit (default: pad and ballast stiffness and damping).
    #[serde(default = "default_fit")]
    pub fit: Vec<FitParam>,
    /// The track the fit starts from, and whose other properties it keeps.
    #[serde(default)]
    pub track: TrackSpec,
}

fn default_fit() -> Vec<FitParam> {
    FitParam::DEFAULT.to_vec()
}

impl FitRequest {
    /// The start track in SI, or every finding of its spec (`track.…`) and of the
    /// parameters asked for (`fit[i]`).
    pub fn start(&self) -> Result<TrackParams, Vec<FieldError>> {
        let mut errors = Vec::new();
        for (i, p) in self.fit.iter().enumerate() {
            if self.fit[..i].contains(p) {
                errors.push(FieldError {
                    path: format!("fit[{i}]"),
                    message: format!("{} is already fitted", p.name()),
                });
            }
        }
        if self.fit.is_empty() {
            errors.push(FieldError {
                path: "fit".into(),
                message: "name at least one parameter".into(),
            });
        }
        let scenario = Scenario {
            track: self.track.clone(),
            ..Scenario::default()
        };
        let params = match scenario.validate(&RunLimits::default()) {
            Ok(v) => Some(v.track),
            Err(ScenarioError::Invalid(fields)) => {
                errors.extend(fields.into_iter().filter(|f| f.path.starts_with("track.")));
                None
            }
            Err(e) => {
                errors.push(FieldError {
                    path: "track".into(),
                    message: e.to_string(),
                });
                None
            }
        };
        match params {
            Some(p) if errors.is_empty() => Ok(p),
            _ => Err(errors),
        }
    }
}

/// The start spec with the fitted values of `fitted` (engineering units, as scenarios
/// take them).
pub fn fitted_spec(start: &TrackSpec, fitted: &TrackParams) -> TrackSpec {
    TrackSpec {
        pad_stiffness_mn_per_m: fitted.pad_stiffness_n_per_m / 1e6,
        pad_damping_kns_per_m: fitted.pad_damping_ns_per_m / 1e3,
        sleeper_mass_kg: fitted.sleeper_mass_kg,
        ballast_stiffness_mn_per_m: fitted.ballast_stiffness_n_per_m / 1e6,
        ballast_damping_kns_per_m: fitted.ballast_damping_ns_per_m / 1e3,
        ..start.clone()
    }
}

/// Parses a measured receptance (CSV): `frequency_hz` and either `real_m_per_n,
/// imag_m_per_n` or `magnitude_m_per_n,phase_deg` (phase optional); frequencies
/// strictly increasing, every value finite, magnitudes positive, at least
/// [`MIN_ROWS`] rows. Every finding names its row (`row N`, 1-based after the header)
/// and column.
pub fn parse_receptance_csv(text: &str) -> Result<Vec<Measured>, Vec<FieldError>> {
    let err = |path: String, message: String| FieldError { path, message };
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let Some(header) = lines.next() else {
        return Err(vec![err("header".into(), "the file is empty".into())]);
    };
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let at = |name: &str| cols.iter().position(|c| *c == name);
    let f_col = at("frequency_hz");
    let complex = (at("real_m_per_n"), at("imag_m_per_n"));
    let polar = (at("magnitude_m_per_n"), at("phase_deg"));
    enum Form {
        Complex(usize, usize),
        Polar(usize, Option<usize>),
    }
    let form = match (complex, polar) {
        ((Some(r), Some(i)), (None, None)) => Form::Complex(r, i),
        ((None, None), (Some(m), p)) => Form::Polar(m, p),
        _ => {
            return Err(vec![err(
                "header".into(),
                "columns: frequency_hz and either real_m_per_n,imag_m_per_n or \
                 magnitude_m_per_n[,phase_deg]"
                    .into(),
            )]);
        }
    };
    let Some(f_col) = f_col else {
        return Err(vec![err("header".into(), "no frequency_hz column".into())]);
    };
    let mut out = Vec::new();
    let mut errors = Vec::new();
    for (k, line) in lines.enumerate() {
        let row = k + 1;
        if row > MAX_ROWS {
            errors.push(err(
                format!("row {row}"),
                format!("more than {MAX_ROWS} rows"),
            ));
            break;
        }
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        let num = |c: usize, name: &str| -> Result<f64, FieldError> {
            let v = cells.get(c).copied().unwrap_or("");
            match v.parse::<f64>() {
                Ok(x) if x.is_finite() => Ok(x),
                _ => Err(err(
                    format!("row {row}.{name}"),
                    format!("{v:?} is not a finite number"),
                )),
            }
        };
        let f = num(f_col, "frequency_hz");
        let value = match form {
            Form::Complex(r, i) => num(r, "real_m_per_n").and_then(|re| {
                num(i, "imag_m_per_n").map(|im| {
                    let z = Complex64::new(re, im);
                    (z.norm(), Some(z.arg()))
                })
            }),
            Form::Polar(m, p) => num(m, "magnitude_m_per_n").and_then(|mag| match p {
                Some(p) => num(p, "phase_deg").map(|ph| (mag, Some(ph.to_radians()))),
                None => Ok((mag, None)),
            }),
        };
        match (f, value) {
            (Ok(f), Ok((mag, phase))) => {
                if f <= 0.0 {
                    errors.push(err(
                        format!("row {row}.frequency_hz"),
                        "must be positive".into(),
                    ));
                } else if out.last().is_some_and(|m: &Measured| f <= m.frequency_hz) {
                    errors.push(err(
                        format!("row {row}.frequency_hz"),
                        format!("{f} does not increase on the row before"),
                    ));
                } else if mag <= 0.0 {
                    errors.push(err(
                        format!("row {row}"),
                        "the magnitude must be positive".into(),
                    ));
                } else {
                    out.push(Measured {
                        frequency_hz: f,
                        magnitude_m_per_n: mag,
                        phase_rad: phase,
                    });
                }
            }
            (Err(e), _) | (_, Err(e)) => errors.push(e),
        }
    }
    if errors.is_empty() && out.len() < MIN_ROWS {
        errors.push(err(
            "rows".into(),
            format!("{} rows; a fit needs at least {MIN_ROWS}", out.len()),
        ));
    }
    if errors.is_empty() {
        Ok(out)
    } else {
        Err(errors)
    }
}

/// The model's point receptance at the excitation of `e`, per frequency.
pub fn model_receptance(
    params: &TrackParams,
    e: Excitation,
    frequencies_hz: &[f64],
) -> Option<Vec<Complex64>> {
    let m = TrackModel::new(params);
    let x = m.x_of_phase(e.phase());
    frequencies_hz
        .iter()
        .map(|&f| m.receptance(x, x, f))
        .collect()
}

/// One fitted parameter.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FittedValue {
    pub name: String,
    /// SI.
    pub value: f64,
    /// One standard deviation, relative (from the Jacobian at the optimum).
    pub relative_sd: f64,
    /// Where the fit started.
    pub start: f64,
    /// Whether it ended on a bound (its uncertainty then understates).
    pub at_bound: bool,
}

/// The rms misfit in one frequency band.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BandError {
    pub from_hz: f64,
    pub to_hz: f64,
    pub points: usize,
    /// RMS of 20·log10(|α_fit| / |α_measured|), dB.
    pub rms_magnitude_db: f64,
    /// RMS phase difference where phase was measured, degrees.
    pub rms_phase_deg: Option<f64>,
}

/// The result of a fit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrackFit {
    /// The whole fitted track.
    #[serde(skip)]
    pub params: TrackParams,
    pub fitted: Vec<FittedValue>,
    pub iterations: usize,
    /// RMS over every residual (log-magnitude in nepers and phase in radians).
    pub rms_residual: f64,
    /// Per octave band.
    pub bands: Vec<BandError>,
    /// For plotting: the frequencies and the measured and fitted magnitudes (m/N) and
    /// phases (deg; measured null where not given).
    pub curves: Curves,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Curves {
    pub frequency_hz: Vec<f64>,
    pub measured_magnitude_m_per_n: Vec<f64>,
    pub fitted_magnitude_m_per_n: Vec<f64>,
    pub measured_phase_deg: Vec<Option<f64>>,
    pub fitted_phase_deg: Vec<f64>,
}

/// Why a fit failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    #[error("the track FE system is singular at a measured frequency for the start values")]
    Singular,
    #[error("no parameter to fit")]
    Nothing,
    #[error("stopped")]
    Cancelled,
}

/// The phase difference wrapped to (−π, π].
fn wrap(d: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = d.rem_euclid(t);
    if r > std::f64::consts::PI { r - t } else { r }
}

/// Residuals of `params` against `data`: ln-magnitude ratio per point, then the phase
/// difference per point with a measured phase.
fn residuals(
    params: &TrackParams,
    e: Excitation,
    data: &[Measured],
    f: &[f64],
) -> Option<Vec<f64>> {
    let a = model_receptance(params, e, f)?;
    let mut r: Vec<f64> = a
        .iter()
        .zip(data)
        .map(|(z, m)| (z.norm() / m.magnitude_m_per_n).ln())
        .collect();
    for (z, m) in a.iter().zip(data) {
        if let Some(ph) = m.phase_rad {
            r.push(wrap(z.arg() - ph));
        }
    }
    Some(r)
}

fn sum_sq(r: &[f64]) -> f64 {
    r.iter().map(|x| x * x).sum()
}

/// Solves the small symmetric positive system `a x = b` by Gaussian elimination with
/// partial pivoting; `None` if singular.
fn solve(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Option<Vec<f64>> {
    let n = b.len();
    for c in 0..n {
        let p = (c..n).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() < 1e-300 {
            return None;
        }
        a.swap(c, p);
        b.swap(c, p);
        let pivot_row = a[c].clone();
        for r in c + 1..n {
            let k = a[r][c] / pivot_row[c];
            for (x, p) in a[r][c..].iter_mut().zip(&pivot_row[c..]) {
                *x -= k * p;
            }
            b[r] -= k * b[c];
        }
    }
    let mut x = vec![0.0; n];
    for r in (0..n).rev() {
        let s: f64 = (r + 1..n).map(|j| a[r][j] * x[j]).sum();
        x[r] = (b[r] - s) / a[r][r];
    }
    Some(x)
}

/// Fits `which` parameters of `start` to `data` measured at `e`. `cancel` is asked
/// between iterations.
pub fn fit_track(
    start: &TrackParams,
    e: Excitation,
    data: &[Measured],
    which: &[FitParam],
    cancel: &dyn Fn() -> bool,
) -> Result<TrackFit, FitError> {
    if which.is_empty() {
        return Err(FitError::Nothing);
    }
    let f: Vec<f64> = data.iter().map(|m| m.frequency_hz).collect();
    let bounds: Vec<(f64, f64)> = which
        .iter()
        .map(|p| {
            let (lo, hi) = p.bounds();
            (lo.ln(), hi.ln())
        })
        .collect();
    let params_of = |theta: &[f64]| {
        let mut p = start.clone();
        for (w, t) in which.iter().zip(theta) {
            w.set(&mut p, t.exp());
        }
        p
    };
    let clamp = |theta: &mut [f64]| {
        for (t, (lo, hi)) in theta.iter_mut().zip(&bounds) {
            *t = t.clamp(*lo, *hi);
        }
    };
    let mut theta: Vec<f64> = which.iter().map(|w| w.get(start).ln()).collect();
    clamp(&mut theta);
    let mut r = residuals(&params_of(&theta), e, data, &f).ok_or(FitError::Singular)?;
    let mut cost = sum_sq(&r);
    let n = theta.len();
    let h = 1e-5;
    let jacobian = |theta: &[f64], r: &[f64]| -> Option<Vec<Vec<f64>>> {
        // Column-major: jac[k][i] = ∂r_i/∂θ_k.
        let mut jac = Vec::with_capacity(n);
        for k in 0..n {
            let mut t = theta.to_vec();
            t[k] += h;
            let rk = residuals(&params_of(&t), e, data, &f)?;
            jac.push(
                rk.iter()
                    .zip(r)
                    .map(|(a, b)| (a - b) / h)
                    .collect::<Vec<f64>>(),
            );
        }
        Some(jac)
    };
    let normal = |jac: &[Vec<f64>], r: &[f64]| {
        let jtj: Vec<Vec<f64>> = (0..n)
            .map(|a| {
                (0..n)
                    .map(|b| jac[a].iter().zip(&jac[b]).map(|(x, y)| x * y).sum())
                    .collect()
            })
            .collect();
        let jtr: Vec<f64> = (0..n)
            .map(|a| jac[a].iter().zip(r).map(|(x, y)| x * y).sum())
            .collect();
        (jtj, jtr)
    };
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let mut jac = jacobian(&theta, &r).ok_or(FitError::Singular)?;
    for _ in 0..200 {
        if cancel() {
            return Err(FitError::Cancelled);
        }
        iterations += 1;
        let (jtj, jtr) = normal(&jac, &r);
        let mut improved = false;
        // Marquardt's damping: λ scales the diagonal; raised until a step lowers the cost.
        for _ in 0..30 {
            let mut a = jtj.clone();
            for (i, row) in a.iter_mut().enumerate() {
                row[i] += lambda * jtj[i][i].max(1e-12);
            }
            let Some(step) = solve(a, jtr.iter().map(|x| -x).collect()) else {
                lambda *= 10.0;
                continue;
            };
            let mut next: Vec<f64> = theta.iter().zip(&step).map(|(t, s)| t + s).collect();
            clamp(&mut next);
            match residuals(&params_of(&next), e, data, &f) {
                Some(rn) if sum_sq(&rn) < cost => {
                    let new_cost = sum_sq(&rn);
                    let moved = next
                        .iter()
                        .zip(&theta)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0, f64::max);
                    let rel = (cost - new_cost) / cost.max(1e-300);
                    theta = next;
                    r = rn;
                    cost = new_cost;
                    lambda = (lambda / 3.0).max(1e-12);
                    improved = true;
                    if rel < 1e-12 || moved < 1e-10 {
                        lambda = -1.0; // converged
                    }
                    break;
                }
                _ => lambda *= 4.0,
            }
        }
        if !improved || lambda < 0.0 {
            break;
        }
        jac = jacobian(&theta, &r).ok_or(FitError::Singular)?;
    }
    let jac = jacobian(&theta, &r).ok_or(FitError::Singular)?;
    let (jtj, _) = normal(&jac, &r);
    let m = r.len();
    #[allow(clippy::cast_precision_loss)]
    let s2 = cost / (m.saturating_sub(n).max(1)) as f64;
    let sd: Vec<f64> = (0..n)
        .map(|k| {
            let mut unit = vec![0.0; n];
            unit[k] = 1.0;
            solve(jtj.clone(), unit).map_or(f64::INFINITY, |col| (s2 * col[k]).max(0.0).sqrt())
        })
        .collect();
    let params = params_of(&theta);
    let fitted = which
        .iter()
        .enumerate()
        .map(|(k, w)| FittedValue {
            name: w.name().into(),
            value: w.get(&params),
            relative_sd: sd[k],
            start: w.get(start),
            at_bound: (theta[k] - bounds[k].0).abs() < 1e-9
                || (theta[k] - bounds[k].1).abs() < 1e-9,
        })
        .collect();
    let model = model_receptance(&params, e, &f).ok_or(FitError::Singular)?;
    let curves = Curves {
        frequency_hz: f.clone(),
        measured_magnitude_m_per_n: data.iter().map(|d| d.magnitude_m_per_n).collect(),
        fitted_magnitude_m_per_n: model.iter().map(|z| z.norm()).collect(),
        measured_phase_deg: data
            .iter()
            .map(|d| d.phase_rad.map(f64::to_degrees))
            .collect(),
        fitted_phase_deg: model.iter().map(|z| z.arg().to_degrees()).collect(),
    };
    #[allow(clippy::cast_precision_loss)]
    let rms_residual = (cost / m.max(1) as f64).sqrt();
    Ok(TrackFit {
        bands: octave_bands(&curves),
        params,
        fitted,
        iterations,
        rms_residual,
        curves,
    })
}

/// The misfit per octave band (bands of 2:1 from the lowest frequency).
fn octave_bands(c: &Curves) -> Vec<BandError> {
    let Some(&f0) = c.frequency_hz.first() else {
        return Vec::new();
    };
    let mut out = Vec::new();
    let mut lo = f0;
    let last = c.frequency_hz.last().copied().unwrap_or(f0);
    while lo <= last {
        let hi = lo * 2.0;
        let idx: Vec<usize> = (0..c.frequency_hz.len())
            .filter(|&i| c.frequency_hz[i] >= lo && c.frequency_hz[i] < hi)
            .collect();
        if !idx.is_empty() {
            let db: Vec<f64> = idx
                .iter()
                .map(|&i| {
                    20.0 * (c.fitted_magnitude_m_per_n[i] / c.measured_magnitude_m_per_n[i]).log10()
                })
                .collect();
            let ph: Vec<f64> = idx
                .iter()
                .filter_map(|&i| {
                    c.measured_phase_deg[i]
                        .map(|m| wrap((c.fitted_phase_deg[i] - m).to_radians()).to_degrees())
                })
                .collect();
            let rms = |v: &[f64]| {
                #[allow(clippy::cast_precision_loss)]
                let n = v.len() as f64;
                (v.iter().map(|x| x * x).sum::<f64>() / n).sqrt()
            };
            out.push(BandError {
                from_hz: lo,
                to_hz: hi,
                points: idx.len(),
                rms_magnitude_db: rms(&db),
                rms_phase_deg: (!ph.is_empty()).then(|| rms(&ph)),
            });
        }
        lo = hi;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A receptance computed by the model itself for a track unlike the default one,
    /// 40 frequencies from 50 Hz to 2 kHz; with `noise`, each magnitude times
    /// (1 + noise·u), u uniform in [−1, 1] from a fixed LCG, and the phase unchanged.
    fn synthetic(truth: &TrackParams, noise: f64, with_phase: bool) -> Vec<Measured> {
        let f: Vec<f64> = (0..40)
            .map(|k| 50.0 * (40.0f64).powf(f64::from(k) / 39.0))
            .collect();
        let a = model_receptance(truth, Excitation::Midspan, &f).expect("regular");
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut u = || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            #[allow(clippy::cast_precision_loss)]
            let x = (state >> 11) as f64 / (1u64 << 53) as f64;
            2.0 * x - 1.0
        };
        f.iter()
            .zip(a)
            .map(|(&f, z)| Measured {
                frequency_hz: f,
                magnitude_m_per_n: z.norm() * (1.0 + noise * u()),
                phase_rad: with_phase.then(|| z.arg()),
            })
            .collect()
    }

    fn truth() -> TrackParams {
        TrackParams {
            pad_stiffness_n_per_m: 250e6,
            pad_damping_ns_per_m: 40e3,
            ballast_stiffness_n_per_m: 120e6,
            ballast_damping_ns_per_m: 70e3,
            bays: 40,
            ..TrackParams::default()
        }
    }

    fn start() -> TrackParams {
        TrackParams {
            bays: 40,
            ..TrackParams::default()
        }
    }

    /// Truth: the parameters the receptance was computed with. From the default track
    /// the fit recovers pad and ballast stiffness and damping within 2 % (exact data),
    /// and within 10 % with 5 % multiplicative noise on the magnitudes.
    #[test]
    fn a_fit_recovers_the_track_that_made_the_receptance() {
        let t = truth();
        for (noise, tol) in [(0.0, 0.02), (0.05, 0.10)] {
            let data = synthetic(&t, noise, true);
            let fit = fit_track(
                &start(),
                Excitation::Midspan,
                &data,
                &FitParam::DEFAULT,
                &|| false,
            )
            .expect("fit");
            for v in &fit.fitted {
                let want = match v.name.as_str() {
                    "pad_stiffness_n_per_m" => t.pad_stiffness_n_per_m,
                    "pad_damping_ns_per_m" => t.pad_damping_ns_per_m,
                    "ballast_stiffness_n_per_m" => t.ballast_stiffness_n_per_m,
                    _ => t.ballast_damping_ns_per_m,
                };
                let err = (v.value / want - 1.0).abs();
                assert!(
                    err <= tol,
                    "noise {noise}: {} = {} vs {want} ({err:.4})",
                    v.name,
                    v.value
                );
                assert!(v.relative_sd.is_finite());
            }
            assert!(!fit.bands.is_empty());
            if noise == 0.0 {
                assert!(fit.rms_residual < 1e-3, "{}", fit.rms_residual);
            }
        }
    }

    /// Bad files: every finding names its row and column.
    #[test]
    fn bad_receptance_files_name_their_rows() {
        let mut good = String::from("frequency_hz,magnitude_m_per_n,phase_deg\n");
        for k in 1..=25 {
            good.push_str(&format!("{},{}e-9,-10\n", 10 * k, k));
        }
        assert_eq!(parse_receptance_csv(&good).map(|v| v.len()), Ok(25));
        let bad = good
            .replace("30,3e-9", "5,3e-9")
            .replace("70,7e-9", "70,nan");
        let e = parse_receptance_csv(&bad).expect_err("bad");
        let paths: Vec<&str> = e.iter().map(|f| f.path.as_str()).collect();
        assert_eq!(paths, ["row 3.frequency_hz", "row 7.magnitude_m_per_n"]);
        let short = "frequency_hz,real_m_per_n,imag_m_per_n\n10,1e-9,0\n";
        assert_eq!(
            parse_receptance_csv(short).expect_err("short")[0].path,
            "rows"
        );
        assert_eq!(
            parse_receptance_csv("f,g\n1,2\n").expect_err("header")[0].path,
            "header"
        );
    }
}
