//! Modal wheelset model (spec "Wheelset model"): the rigid-body bounce of one wheel's share
//! of the wheelset on the primary suspension to a fixed bogie, plus a table of flexible
//! modes with mass-normalised shapes at the contact point (radial) and the axle-box point.
//!
//! Sign convention: modal coordinates, displacements and the contact force on the wheel
//! are positive **upward** (the rail pushes the wheel up). The wheel displacement at the
//! contact used in the interpenetration, which the spec counts positive downward, is the
//! negative of the modal sum: `u_w = u_w0 − Σ φ_c,j q_j`.
//!
//! Each mode obeys `q̈ + 2ζω q̇ + ω² q = φ_c ΔF(t)` with `ΔF = F − Q`; contact receptance
//! `α_c(ω) = Σ φ_c² / (ω_j² − ω² + 2iζ_jω_jω)`, transfer receptance contact → axle box
//! `α_ab(ω) = Σ φ_c φ_ab / (…)`, the axle-box acceleration `a = Σ φ_ab q̈_j` (positive up).

use nalgebra::Matrix4;
use num_complex::Complex64;
use serde::{Deserialize, Serialize};

/// The JSON mode-table format (also the format of `data/smw_like_wheelset.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeTable {
    /// Human-readable name.
    #[serde(default)]
    pub name: String,
    /// Where the values come from.
    #[serde(default)]
    pub sources: Vec<String>,
    /// What is approximate or assumed.
    #[serde(default)]
    pub notes: Vec<String>,
    /// Mass of one wheel's share of the wheelset (half the wheelset), kg.
    pub unsprung_mass_per_wheel_kg: f64,
    /// Primary suspension stiffness per wheel, MN/m.
    pub primary_stiffness_mn_per_m: f64,
    /// Primary suspension damping per wheel, kNs/m.
    pub primary_damping_kns_per_m: f64,
    /// Flexible modes.
    pub modes: Vec<ModeRow>,
}

/// One flexible mode of the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeRow {
    /// Free text.
    #[serde(default)]
    pub description: String,
    /// Undamped natural frequency, Hz.
    pub frequency_hz: f64,
    /// Modal viscous damping ratio ζ.
    pub damping_ratio: f64,
    /// Mass-normalised radial mode shape at the contact, 1/√kg.
    pub shape_contact_per_sqrt_kg: f64,
    /// Mass-normalised vertical mode shape at the axle-box point, 1/√kg.
    pub shape_axle_box_per_sqrt_kg: f64,
}

/// The default SMW-like table, with its sources in the file.
pub const DEFAULT_TABLE_JSON: &str = include_str!("../data/smw_like_wheelset.json");

impl ModeTable {
    /// The shipped SMW-like table.
    pub fn smw_like() -> Self {
        // The embedded file is fixed at compile time and parsed by the unit test
        // `default_table_is_valid`, so this cannot fail at run time.
        serde_json::from_str(DEFAULT_TABLE_JSON).expect("embedded mode table parses")
    }

    /// A rigid wheel: unsprung mass only, no suspension, no flexible modes.
    pub fn rigid(mass_kg: f64) -> Self {
        Self {
            name: "rigid wheel".into(),
            sources: vec![],
            notes: vec![],
            unsprung_mass_per_wheel_kg: mass_kg,
            primary_stiffness_mn_per_m: 0.0,
            primary_damping_kns_per_m: 0.0,
            modes: vec![],
        }
    }

    /// Checks every value; returns `(json path suffix, message)` per problem.
    pub fn problems(&self) -> Vec<(String, String)> {
        let mut out = Vec::new();
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        if !pos(self.unsprung_mass_per_wheel_kg) {
            out.push((
                "unsprung_mass_per_wheel_kg".into(),
                "must be finite and > 0".into(),
            ));
        }
        if !nonneg(self.primary_stiffness_mn_per_m) {
            out.push((
                "primary_stiffness_mn_per_m".into(),
                "must be finite and >= 0".into(),
            ));
        }
        if !nonneg(self.primary_damping_kns_per_m) {
            out.push((
                "primary_damping_kns_per_m".into(),
                "must be finite and >= 0".into(),
            ));
        }
        for (i, m) in self.modes.iter().enumerate() {
            if !pos(m.frequency_hz) {
                out.push((
                    format!("modes[{i}].frequency_hz"),
                    "must be finite and > 0".into(),
                ));
            }
            if !(m.damping_ratio.is_finite() && m.damping_ratio > 0.0 && m.damping_ratio < 1.0) {
                out.push((
                    format!("modes[{i}].damping_ratio"),
                    "must be in (0, 1)".into(),
                ));
            }
            if !m.shape_contact_per_sqrt_kg.is_finite() {
                out.push((
                    format!("modes[{i}].shape_contact_per_sqrt_kg"),
                    "must be finite".into(),
                ));
            }
            if !m.shape_axle_box_per_sqrt_kg.is_finite() {
                out.push((
                    format!("modes[{i}].shape_axle_box_per_sqrt_kg"),
                    "must be finite".into(),
                ));
            }
        }
        out
    }

    /// Converts a table without [`ModeTable::problems`] to SI modes.
    pub fn to_wheelset(&self) -> Wheelset {
        let m = self.unsprung_mass_per_wheel_kg;
        let k = self.primary_stiffness_mn_per_m * 1e6;
        let c = self.primary_damping_kns_per_m * 1e3;
        let phi = 1.0 / m.sqrt();
        let mut modes = vec![Mode {
            omega: (k / m).sqrt(),
            // 2ζω = c/m; store ζω directly through `two_zeta_omega`.
            two_zeta_omega: c / m,
            shape_contact: phi,
            shape_axle_box: phi,
        }];
        modes.extend(self.modes.iter().map(|r| {
            let w = 2.0 * std::f64::consts::PI * r.frequency_hz;
            Mode {
                omega: w,
                two_zeta_omega: 2.0 * r.damping_ratio * w,
                shape_contact: r.shape_contact_per_sqrt_kg,
                shape_axle_box: r.shape_axle_box_per_sqrt_kg,
            }
        }));
        Wheelset { modes }
    }
}

/// One mode in SI form (the rigid-body mode is mode 0; it may have ω = 0 for a free mass).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mode {
    /// Undamped natural angular frequency ω, rad/s.
    pub omega: f64,
    /// `2ζω`, 1/s.
    pub two_zeta_omega: f64,
    /// Contact shape φ_c, 1/√kg.
    pub shape_contact: f64,
    /// Axle-box shape φ_ab, 1/√kg.
    pub shape_axle_box: f64,
}

/// Validated modal wheelset.
#[derive(Debug, Clone, PartialEq)]
pub struct Wheelset {
    /// Rigid-body mode first, then the flexible modes.
    pub modes: Vec<Mode>,
}

impl Wheelset {
    /// Contact point receptance (upward displacement per upward force), m/N.
    pub fn contact_receptance(&self, f_hz: f64) -> Complex64 {
        self.sum(f_hz, |m| m.shape_contact * m.shape_contact)
    }

    /// Transfer receptance contact → axle box, m/N.
    pub fn axle_box_receptance(&self, f_hz: f64) -> Complex64 {
        self.sum(f_hz, |m| m.shape_contact * m.shape_axle_box)
    }

    /// Transfer accelerance contact → axle box `A(ω) = −ω² α_ab(ω)`, (m/s²)/N.
    pub fn axle_box_accelerance(&self, f_hz: f64) -> Complex64 {
        let w = 2.0 * std::f64::consts::PI * f_hz;
        -w * w * self.axle_box_receptance(f_hz)
    }

    /// Instantaneous feed-through of the contact force into the axle-box acceleration,
    /// `Σ φ_c φ_ab` over all modes (rigid body included), 1/kg: the limit of
    /// [`Wheelset::axle_box_accelerance`] as ω → ∞, and the weight of the `δ(t)` in the
    /// acceleration impulse response (`q̈ = φ_c ΔF − …`). For a complete modal set it is
    /// the inverse mass matrix between the contact and the axle-box point (`M⁻¹ = Φ Φᵀ`),
    /// zero for two distinct points: a physical table has it ≈ 0, a rigid wheel has `1/m`.
    pub fn axle_box_feed_through(&self) -> f64 {
        self.modes
            .iter()
            .map(|m| m.shape_contact * m.shape_axle_box)
            .sum()
    }

    fn sum(&self, f_hz: f64, num: impl Fn(&Mode) -> f64) -> Complex64 {
        let w = 2.0 * std::f64::consts::PI * f_hz;
        self.modes
            .iter()
            .map(|m| num(m) / Complex64::new(m.omega * m.omega - w * w, m.two_zeta_omega * w))
            .sum()
    }

    /// Exact discretisation of every mode for a force that is piecewise linear between
    /// samples `dt` apart (first-order hold): see [`ModalFilter`].
    pub fn discretise(&self, dt: f64) -> ModalFilter {
        ModalFilter::new(&self.modes, dt)
    }
}

/// Recursive modal filters, exact for a modal sum under a piecewise-linear force.
///
/// Per mode, state `s = (q, q̇)`, `ṡ = A s + b ΔF` with `A = [[0, 1], [−ω², −2ζω]]`,
/// `b = (0, φ_c)`. For `ΔF` linear on `[t_n, t_{n+1}]`,
/// `s_{n+1} = Φ s_n + Γ₀ ΔF_n + Γ₁ ΔF_{n+1}`, with `Φ = e^{A dt}` and Γ from the van Loan
/// block exponential of `[[A, b, 0], [0, 0, 1], [0, 0, 0]]·dt`.
#[derive(Debug, Clone, PartialEq)]
pub struct ModalFilter {
    /// Time step, s.
    pub dt: f64,
    coeffs: Vec<ModeCoeffs>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct ModeCoeffs {
    phi: [[f64; 2]; 2],
    g0: [f64; 2],
    g1: [f64; 2],
    omega2: f64,
    two_zeta_omega: f64,
    shape_contact: f64,
    shape_axle_box: f64,
}

/// State of a [`ModalFilter`] (per-mode `(q, q̇)`).
#[derive(Debug, Clone, PartialEq)]
pub struct ModalState {
    s: Vec<[f64; 2]>,
}

impl ModalFilter {
    fn new(modes: &[Mode], dt: f64) -> Self {
        let coeffs = modes
            .iter()
            .map(|m| {
                let z = Matrix4::new(
                    0.0,
                    1.0,
                    0.0,
                    0.0,
                    -m.omega * m.omega,
                    -m.two_zeta_omega,
                    m.shape_contact,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                    1.0,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                ) * dt;
                let e = z.exp();
                // Columns: 2 = response to F (held), 3 = response to dF/dt·dt scaling.
                let ga = [e[(0, 2)], e[(1, 2)]];
                let gb = [e[(0, 3)] / dt, e[(1, 3)] / dt];
                ModeCoeffs {
                    phi: [[e[(0, 0)], e[(0, 1)]], [e[(1, 0)], e[(1, 1)]]],
                    g0: [ga[0] - gb[0], ga[1] - gb[1]],
                    g1: gb,
                    omega2: m.omega * m.omega,
                    two_zeta_omega: m.two_zeta_omega,
                    shape_contact: m.shape_contact,
                    shape_axle_box: m.shape_axle_box,
                }
            })
            .collect();
        Self { dt, coeffs }
    }

    /// Zero state (static equilibrium: `ΔF = 0`).
    pub fn zero_state(&self) -> ModalState {
        ModalState {
            s: vec![[0.0; 2]; self.coeffs.len()],
        }
    }

    /// Instantaneous contact compliance `c_w = Σ φ_c Γ₁[0]` (m/N): the part of the new
    /// upward contact displacement proportional to the new force `ΔF_{n+1}`.
    pub fn instantaneous_compliance(&self) -> f64 {
        self.coeffs.iter().map(|c| c.shape_contact * c.g1[0]).sum()
    }

    /// Upward contact displacement at step n+1 from the state at n and `ΔF_n`, excluding
    /// the `ΔF_{n+1}` term (add `instantaneous_compliance() · ΔF_{n+1}`).
    pub fn predict_contact(&self, st: &ModalState, df_n: f64) -> f64 {
        self.coeffs
            .iter()
            .zip(&st.s)
            .map(|(c, s)| {
                c.shape_contact * (c.phi[0][0] * s[0] + c.phi[0][1] * s[1] + c.g0[0] * df_n)
            })
            .sum()
    }

    /// Advances the state from n to n+1 with the forces `ΔF_n`, `ΔF_{n+1}`.
    pub fn advance(&self, st: &mut ModalState, df_n: f64, df_n1: f64) {
        for (c, s) in self.coeffs.iter().zip(st.s.iter_mut()) {
            let q = c.phi[0][0] * s[0] + c.phi[0][1] * s[1] + c.g0[0] * df_n + c.g1[0] * df_n1;
            let v = c.phi[1][0] * s[0] + c.phi[1][1] * s[1] + c.g0[1] * df_n + c.g1[1] * df_n1;
            *s = [q, v];
        }
    }

    /// Upward contact displacement `Σ φ_c q` of a state, m.
    pub fn contact_displacement(&self, st: &ModalState) -> f64 {
        self.coeffs
            .iter()
            .zip(&st.s)
            .map(|(c, s)| c.shape_contact * s[0])
            .sum()
    }

    /// Upward axle-box acceleration `Σ φ_ab q̈` with `q̈ = φ_c ΔF − 2ζω q̇ − ω² q`, m/s².
    pub fn axle_box_acceleration(&self, st: &ModalState, df: f64) -> f64 {
        self.coeffs
            .iter()
            .zip(&st.s)
            .map(|(c, s)| {
                c.shape_axle_box
                    * (c.shape_contact * df - c.two_zeta_omega * s[1] - c.omega2 * s[0])
            })
            .sum()
    }

    /// Sampled axle-box acceleration (m/s², up) after a unit first-order-hold force sample
    /// at n = 0 (the discrete transfer kernel contact → axle-box acceleration).
    pub fn axle_box_kernel(&self, len: usize) -> Vec<f64> {
        let mut st = self.zero_state();
        let mut out = Vec::with_capacity(len);
        self.advance(&mut st, 0.0, 1.0);
        out.push(self.axle_box_acceleration(&st, 1.0));
        for k in 1..len {
            let df_n = if k == 1 { 1.0 } else { 0.0 };
            self.advance(&mut st, df_n, 0.0);
            out.push(self.axle_box_acceleration(&st, 0.0));
        }
        out
    }

    /// Sampled impulse response of the contact displacement under the same
    /// first-order-hold discretisation: `h_m` such that `u_n = Σ_k h_{n−k} ΔF_k`.
    pub fn contact_kernel(&self, len: usize) -> Vec<f64> {
        let mut st = self.zero_state();
        let mut out = Vec::with_capacity(len);
        out.push(self.instantaneous_compliance());
        // Unit force at sample 0 only: ΔF_0 = 1, ΔF_k = 0 otherwise.
        self.advance(&mut st, 0.0, 1.0);
        for k in 1..len {
            let df_n = if k == 1 { 1.0 } else { 0.0 };
            self.advance(&mut st, df_n, 0.0);
            out.push(self.contact_displacement(&st));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Property: the shipped table parses, validates and names its sources.
    #[test]
    fn default_table_is_valid() {
        let t: ModeTable = serde_json::from_str(DEFAULT_TABLE_JSON).expect("shipped table parses");
        assert!(t.problems().is_empty(), "{:?}", t.problems());
        assert!(t.sources.iter().any(|s| s.contains("Thompson")));
        assert!(!t.modes.is_empty());
    }

    /// Truth: the closed-form response of an undamped mass to a constant force, u = F t²/(2m),
    /// which a first-order-hold discretisation reproduces exactly for a ramp-free force.
    #[test]
    fn free_mass_under_constant_force_is_exact() {
        let w = ModeTable::rigid(900.0).to_wheelset();
        let dt = 1e-5;
        let f = w.discretise(dt);
        let mut st = f.zero_state();
        let mut prev = 1000.0;
        // Force already on at t = 0 (ΔF_{-1} = ΔF_0 = 1 kN): constant force.
        for _ in 0..1000 {
            f.advance(&mut st, prev, 1000.0);
            prev = 1000.0;
        }
        let t = 1000.0 * dt;
        let exact = 1000.0 * t * t / (2.0 * 900.0);
        let u = f.contact_displacement(&st);
        assert!((u - exact).abs() < 1e-9 * exact, "{u} vs {exact}");
    }
}
