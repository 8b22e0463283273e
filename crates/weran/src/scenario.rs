//! The scenario format (JSON, engineering units with the unit in each field name, every
//! field defaulted to the seed paper's values; documented in `docs/weran-scenario.md`)
//! and its validation into [`ValidScenario`] (SI units) before any work.

use serde::{Deserialize, Serialize};

use crate::contact3d::{ContactModel, Kalker3dSettings};
use crate::error::{FieldError, ScenarioError};
use crate::fe::BeamSection;
use crate::green::{GreenInputs, GreenSettings};
use crate::surface::{
    ISO3095_LIMIT, InsulatedJoint, MeasuredLines, RandomRoughness, Squat, Surface, Weld,
};
use crate::track::TrackParams;
use crate::wheelset::{ModeTable, Wheelset};

/// A complete WERAN run description. `{}` is the seed paper's reference case: a squat
/// 0.5 mm deep and 50 mm in diameter at a quarter of the bay, 80 km/h, 400 MN/m pads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    /// Train speed, km/h.
    pub speed_kmh: f64,
    /// Static wheel load Q, kN.
    pub static_load_kn: f64,
    /// Time step, µs.
    pub time_step_us: f64,
    /// Track.
    pub track: TrackSpec,
    /// Wheelset.
    pub wheelset: WheelsetSpec,
    /// Contact.
    pub contact: ContactSpec,
    /// Rail surface.
    pub surface: SurfaceSpec,
    /// Simulated stretch.
    pub run: RunSpec,
    /// Green's function numerics.
    pub green: GreenSpec,
    /// Outputs.
    pub output: OutputSpec,
}

impl Scenario {
    /// The seed paper's reference case as the paper simulates it: [`Scenario::default`]
    /// with the 3D contact ([`ContactSpec::paper_faithful`]); in JSON
    /// `{"contact": {"model": "kalker_3d"}}`.
    pub fn paper_faithful() -> Self {
        Self {
            contact: ContactSpec::paper_faithful(),
            ..Self::default()
        }
    }
}

impl Default for Scenario {
    fn default() -> Self {
        Self {
            speed_kmh: 80.0,
            static_load_kn: 60.0,
            time_step_us: 10.0,
            track: TrackSpec::default(),
            wheelset: WheelsetSpec::default(),
            contact: ContactSpec::default(),
            surface: SurfaceSpec::default(),
            run: RunSpec::default(),
            green: GreenSpec::default(),
            output: OutputSpec::default(),
        }
    }
}

/// Rail section and material (60E2 defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RailSpec {
    /// E, GPa.
    pub young_modulus_gpa: f64,
    /// G, GPa.
    pub shear_modulus_gpa: f64,
    /// ρ, kg/m³.
    pub density_kg_per_m3: f64,
    /// A, cm².
    pub area_cm2: f64,
    /// I, cm⁴.
    pub second_moment_cm4: f64,
    /// Shear coefficient κ.
    pub shear_coefficient: f64,
}

impl Default for RailSpec {
    fn default() -> Self {
        Self {
            young_modulus_gpa: 210.0,
            shear_modulus_gpa: 81.0,
            density_kg_per_m3: 7850.0,
            area_cm2: 76.48,
            second_moment_cm4: 3021.0,
            shear_coefficient: 0.4,
        }
    }
}

/// Ballasted track with discrete supports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackSpec {
    /// Rail.
    pub rail: RailSpec,
    /// k_p, MN/m.
    pub pad_stiffness_mn_per_m: f64,
    /// c_p, kNs/m.
    pub pad_damping_kns_per_m: f64,
    /// m_s (half sleeper), kg.
    pub sleeper_mass_kg: f64,
    /// k_b, MN/m.
    pub ballast_stiffness_mn_per_m: f64,
    /// c_b, kNs/m.
    pub ballast_damping_kns_per_m: f64,
    /// Sleeper spacing, m.
    pub sleeper_spacing_m: f64,
    /// Number of bays of the finite FE track.
    pub bays: usize,
    /// Rail elements per bay (even).
    pub elements_per_bay: usize,
}

impl Default for TrackSpec {
    fn default() -> Self {
        let d = TrackParams::default();
        Self {
            rail: RailSpec::default(),
            pad_stiffness_mn_per_m: d.pad_stiffness_n_per_m / 1e6,
            pad_damping_kns_per_m: d.pad_damping_ns_per_m / 1e3,
            sleeper_mass_kg: d.sleeper_mass_kg,
            ballast_stiffness_mn_per_m: d.ballast_stiffness_n_per_m / 1e6,
            ballast_damping_kns_per_m: d.ballast_damping_ns_per_m / 1e3,
            sleeper_spacing_m: d.sleeper_spacing_m,
            bays: d.bays,
            elements_per_bay: d.elements_per_bay,
        }
    }
}

/// Which wheelset model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WheelsetModel {
    /// The shipped SMW-like mode table (`data/smw_like_wheelset.json`).
    SmwLike,
    /// Unsprung mass only (`rigid_mass_kg`), no suspension: for validation.
    Rigid,
    /// The user's table in `table`.
    Table,
}

/// Wheelset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WheelsetSpec {
    /// Model.
    pub model: WheelsetModel,
    /// Wheel rolling radius, m (0.469 reprofiled; 0.475 new).
    pub radius_m: f64,
    /// Mass of the rigid wheel, kg.
    pub rigid_mass_kg: f64,
    /// Mode table for `model = "table"`.
    pub table: Option<ModeTable>,
}

impl Default for WheelsetSpec {
    fn default() -> Self {
        Self {
            model: WheelsetModel::SmwLike,
            radius_m: 0.469,
            rigid_mass_kg: 900.0,
            table: None,
        }
    }
}

/// Contact model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContactModelKind {
    /// Hertz point contact on the wheel-centre path with the geometric wheel filter.
    Hertz,
    /// 3D non-Hertzian half-space contact (Kalker / Polonsky–Keer), tabulated along the
    /// passage ([`crate::contact3d`]).
    #[serde(rename = "kalker_3d")]
    Kalker3d,
}

/// Numerics of the 3D contact (used when `model` is `"kalker_3d"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Kalker3dSpec {
    /// Square element size of the potential contact area, mm (≤ 0.5, the spec's limit).
    pub element_size_mm: f64,
    /// First-pass spacing of the tabulated wheel positions over non-smooth rail, mm;
    /// intervals are then bisected adaptively (`contact::PassagePlan`).
    pub table_spacing_mm: f64,
    /// Finest spacing of the adaptive bisection, mm.
    pub table_min_spacing_mm: f64,
    /// Bisection tolerance: an interval is split while the interpolated force at its
    /// midpoint misses the direct solve by more than this fraction of `max(F, Q)`.
    pub table_force_tolerance: f64,
    /// Approach intervals of the table (`F^{2/3}` is interpolated linearly in between).
    pub approach_intervals: usize,
    /// Largest force the table and the grid are sized for, kN (beyond: extrapolated).
    pub max_force_kn: f64,
}

impl Default for Kalker3dSpec {
    fn default() -> Self {
        Self {
            element_size_mm: 0.5,
            table_spacing_mm: 4.0,
            table_min_spacing_mm: 0.03125,
            table_force_tolerance: 0.01,
            approach_intervals: 6,
            max_force_kn: 150.0,
        }
    }
}

/// Contact geometry and material (Hertz).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactSpec {
    /// Model.
    pub model: ContactModelKind,
    /// Transverse wheel profile radius, m; `null` = straight across (default).
    pub wheel_transverse_radius_m: Option<f64>,
    /// Rail head transverse radius, m.
    pub rail_transverse_radius_m: f64,
    /// Rail longitudinal radius, m; `null` = straight (default).
    pub rail_longitudinal_radius_m: Option<f64>,
    /// Young's modulus of wheel and rail, GPa.
    pub young_modulus_gpa: f64,
    /// Poisson's ratio.
    pub poisson_ratio: f64,
    /// 3D contact numerics.
    pub kalker_3d: Kalker3dSpec,
}

impl ContactSpec {
    /// The paper-faithful contact: the 3D half-space contact (`"model": "kalker_3d"`) with
    /// every other field at its default — what the seed paper's WERAN uses. Not the
    /// default, which stays Hertz: a 3D passage costs about 1 s of table against ~20 ms for
    /// the Hertz loop, and random roughness makes every position of a run tabulated
    /// (`docs/weran-scenario.md`, "The 3D contact").
    pub fn paper_faithful() -> Self {
        Self {
            model: ContactModelKind::Kalker3d,
            ..Self::default()
        }
    }
}

impl Default for ContactSpec {
    fn default() -> Self {
        Self {
            model: ContactModelKind::Hertz,
            wheel_transverse_radius_m: None,
            rail_transverse_radius_m: 0.3,
            rail_longitudinal_radius_m: None,
            young_modulus_gpa: 210.0,
            poisson_ratio: 0.28,
            kalker_3d: Kalker3dSpec::default(),
        }
    }
}

/// A squat (seed Eq. 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SquatSpec {
    /// Depth h, mm.
    pub depth_mm: f64,
    /// Length 2a along the rail, mm.
    pub length_mm: f64,
    /// Width 2b across the rail, mm.
    pub width_mm: f64,
    /// Bay index of the centre (bay 0 starts at the sleeper at x = 0).
    pub bay: i64,
    /// Centre position in the bay, fraction of the sleeper spacing from its sleeper.
    pub position_in_bay: f64,
    /// Lateral offset of the centre from the running-band centre, mm.
    pub lateral_offset_mm: f64,
}

impl Default for SquatSpec {
    fn default() -> Self {
        Self {
            depth_mm: 0.5,
            length_mm: 50.0,
            width_mm: 50.0,
            bay: 0,
            position_in_bay: 0.25,
            lateral_offset_mm: 0.0,
        }
    }
}

/// A weld (raised-cosine hump or dip).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WeldSpec {
    /// Peak height, mm (negative: dip).
    pub height_mm: f64,
    /// Length, mm.
    pub length_mm: f64,
    /// Centre along the track, m.
    pub position_m: f64,
}

impl Default for WeldSpec {
    fn default() -> Self {
        Self {
            height_mm: 0.2,
            length_mm: 40.0,
            position_m: 0.3,
        }
    }
}

/// A dipped insulated rail joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JointSpec {
    /// Gap width, mm.
    pub gap_mm: f64,
    /// Dip angle of each rail end, mrad.
    pub dip_angle_mrad: f64,
    /// Dip length on each side, m.
    pub dip_length_m: f64,
    /// Joint centre along the track, m.
    pub position_m: f64,
}

impl Default for JointSpec {
    fn default() -> Self {
        Self {
            gap_mm: 6.0,
            dip_angle_mrad: 3.0,
            dip_length_m: 0.2,
            position_m: 0.3,
        }
    }
}

/// One one-third-octave band of a roughness spectrum.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BandSpec {
    /// Band centre wavelength, mm.
    pub wavelength_mm: f64,
    /// Level, dB re 1 µm.
    pub level_db: f64,
}

/// Seeded random roughness.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomRoughnessSpec {
    /// Random seed.
    pub seed: u64,
    /// Offset added to every band level, dB.
    pub offset_db: f64,
    /// Spectrum; `null` = the ISO 3095 limit curve (3.15 mm to 0.4 m).
    pub spectrum: Option<Vec<BandSpec>>,
}

impl Default for RandomRoughnessSpec {
    fn default() -> Self {
        Self {
            seed: 1,
            offset_db: 0.0,
            spectrum: None,
        }
    }
}

/// Measured parallel roughness lines.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MeasuredLinesSpec {
    /// Track position of the first sample, m.
    pub start_m: f64,
    /// Longitudinal spacing, mm.
    pub spacing_mm: f64,
    /// Lateral position of each line, mm (ascending; 0 = running-band centre).
    pub lateral_offsets_mm: Vec<f64>,
    /// Heights per line, µm.
    pub heights_um: Vec<Vec<f64>>,
}

impl Default for MeasuredLinesSpec {
    fn default() -> Self {
        Self {
            start_m: -0.6,
            spacing_mm: 0.5,
            lateral_offsets_mm: vec![0.0],
            heights_um: vec![],
        }
    }
}

/// Rail surface: a superposition of features.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SurfaceSpec {
    /// Squats; default: the seed paper's reference squat.
    pub squats: Vec<SquatSpec>,
    /// Welds.
    pub welds: Vec<WeldSpec>,
    /// Insulated joints.
    pub joints: Vec<JointSpec>,
    /// Random roughness (`null` = none).
    pub random_roughness: Option<RandomRoughnessSpec>,
    /// Measured roughness lines.
    pub measured_lines: Vec<MeasuredLinesSpec>,
}

impl Default for SurfaceSpec {
    fn default() -> Self {
        Self {
            squats: vec![SquatSpec::default()],
            welds: vec![],
            joints: vec![],
            random_roughness: None,
            measured_lines: vec![],
        }
    }
}

/// The simulated stretch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSpec {
    /// Start of the region of interest (output), m.
    pub start_m: f64,
    /// End of the region of interest, m.
    pub end_m: f64,
    /// Run-in before `start_m` from static equilibrium (not output), m.
    pub run_in_m: f64,
    /// Longest allowed continuous loss of contact, ms.
    pub max_loss_of_contact_ms: f64,
    /// Contact force beyond which the run counts as diverged, kN.
    pub max_force_kn: f64,
}

impl Default for RunSpec {
    fn default() -> Self {
        Self {
            start_m: -0.6,
            end_m: 0.9,
            run_in_m: 0.5,
            max_loss_of_contact_ms: 5.0,
            max_force_kn: 2000.0,
        }
    }
}

/// Green's function numerics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GreenSpec {
    /// Excitation positions per bay (≥ 10).
    pub positions_per_bay: usize,
    /// Top of the FE band, Hz; `None` (`null` or absent) = the Nyquist frequency of the
    /// time step, `min(50 kHz, 1/(2 dt))` (see [`GreenSpec::band_top_hz`]).
    pub max_frequency_hz: Option<f64>,
    /// Kept length of the track kernel, ms.
    pub track_duration_ms: f64,
    /// FFT period, ms.
    pub fft_period_ms: f64,
}

impl GreenSpec {
    /// The FE band top for time step `dt_s` (s), Hz: the given value, or the Nyquist
    /// frequency `1/(2 dt)` capped at [`GreenSettings::default`]'s 50 kHz (the band the
    /// track kernels are validated with, [`crate::green`]).
    pub fn band_top_hz(&self, dt_s: f64) -> f64 {
        self.max_frequency_hz
            .unwrap_or_else(|| GreenSettings::default().max_frequency_hz.min(0.5 / dt_s))
    }
}

impl Default for GreenSpec {
    fn default() -> Self {
        let d = GreenSettings::default();
        Self {
            positions_per_bay: d.positions_per_bay,
            max_frequency_hz: None,
            track_duration_ms: d.track_duration_s * 1e3,
            fft_period_ms: d.fft_period_s * 1e3,
        }
    }
}

/// STFT settings (periodic Hann window, one-sided PSD, constant detrend). When the
/// object is given, all three fields are required.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StftSpec {
    /// Window length, samples.
    pub window_len: usize,
    /// Hop, samples.
    pub hop: usize,
    /// FFT length, samples.
    pub fft_len: usize,
}

/// Outputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutputSpec {
    /// Recording sample rate of the output series, Hz.
    pub sample_rate_hz: f64,
    /// ABA spectrum (Welch average over the region of interest).
    pub spectrum: StftSpec,
    /// ABA spectrogram.
    pub spectrogram: StftSpec,
}

impl Default for OutputSpec {
    fn default() -> Self {
        Self {
            sample_rate_hz: 20_000.0,
            spectrum: StftSpec {
                window_len: 512,
                hop: 128,
                fft_len: 1024,
            },
            spectrogram: StftSpec {
                window_len: 128,
                hop: 16,
                fft_len: 256,
            },
        }
    }
}

/// Limits set by the operator, not by the scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct RunLimits {
    /// Most time steps a run may take.
    pub max_steps: usize,
    /// Most bays of the FE track.
    pub max_bays: usize,
}

impl Default for RunLimits {
    fn default() -> Self {
        Self {
            max_steps: 2_000_000,
            max_bays: 400,
        }
    }
}

/// Smallest number of bays (spec: at least 60, end reflections validated).
pub const MIN_BAYS: usize = 60;

/// A validated scenario in SI units.
#[derive(Debug, Clone)]
pub struct ValidScenario {
    /// The scenario as given.
    pub source: Scenario,
    /// Speed, m/s.
    pub speed_m_per_s: f64,
    /// Static load Q, N.
    pub static_load_n: f64,
    /// Time step, s.
    pub dt_s: f64,
    /// Track.
    pub track: TrackParams,
    /// Wheelset (SI modes).
    pub wheelset: Wheelset,
    /// Wheel radius, m.
    pub wheel_radius_m: f64,
    /// Hertz contact.
    pub hertz: contact::HertzContact,
    /// Wheel/rail radii and material (SI), for the 3D contact geometry.
    pub contact_params: contact::HertzParams,
    /// Contact model.
    pub contact_model: ContactModel,
    /// Surface.
    pub surface: Surface,
    /// First simulated position (start of run-in), m.
    pub x_start_m: f64,
    /// Start of output, m.
    pub x_output_m: f64,
    /// End, m.
    pub x_end_m: f64,
    /// Number of time steps.
    pub steps: usize,
    /// Allowed loss of contact, s.
    pub max_loss_of_contact_s: f64,
    /// Divergence bound, N.
    pub max_force_n: f64,
    /// Green's function numerics.
    pub green: GreenSettings,
    /// Output sample rate, Hz.
    pub sample_rate_hz: f64,
    /// Spectrum STFT.
    pub spectrum: signal::StftParams,
    /// Spectrogram STFT.
    pub spectrogram: signal::StftParams,
}

impl ValidScenario {
    /// The inputs of this scenario's Green's functions.
    pub fn green_inputs(&self) -> GreenInputs {
        GreenInputs {
            track: self.track.clone(),
            wheelset: self.wheelset.clone(),
            speed_m_per_s: self.speed_m_per_s,
            dt_s: self.dt_s,
            settings: self.green.clone(),
        }
    }
}

/// Largest time step the contact allows, s: the smaller of
/// * `τ_c / 10`, with `τ_c = c_r / k_H(2Q)` the time constant of the linearised Hertz
///   spring `k_H = 1.5 C_H^{2/3} F^{1/3}` (at twice the static load) against the rail's
///   high-frequency point impedance, the shear-wave dashpot `c_r = 2√(κGA·ρA)` of a
///   Timoshenko beam; ten steps per time constant resolve the contact dynamics;
/// * `a(Q) / (4 v)`: a quarter of the Hertz contact half-length per step, so the rail
///   surface is sampled finely relative to the patch.
pub fn max_time_step_s(hertz: &contact::HertzContact, rail: &BeamSection, q: f64, v: f64) -> f64 {
    let kga = rail.shear_coefficient * rail.shear_modulus_pa * rail.area_m2;
    let rho_a = rail.density_kg_per_m3 * rail.area_m2;
    let c_r = 2.0 * (kga * rho_a).sqrt();
    let k_h = hertz.linear_stiffness_n_per_m(2.0 * q);
    let (a, _) = hertz.semi_axes_m(q);
    (0.1 * c_r / k_h).min(a / (4.0 * v))
}

struct Checker {
    errors: Vec<FieldError>,
}

impl Checker {
    fn push(&mut self, path: impl Into<String>, message: impl Into<String>) {
        self.errors.push(FieldError {
            path: path.into(),
            message: message.into(),
        });
    }
    /// Finite and within `[lo, hi]` (with `lo_open`: `> lo`).
    fn range(&mut self, path: &str, v: f64, lo: f64, lo_open: bool, hi: f64) -> bool {
        let ok = v.is_finite() && (if lo_open { v > lo } else { v >= lo }) && v <= hi;
        if !ok {
            let b = if lo_open { "(" } else { "[" };
            self.push(path, format!("{v} is not finite or outside {b}{lo}, {hi}]"));
        }
        ok
    }
    fn finite(&mut self, path: &str, v: f64) -> bool {
        if !v.is_finite() {
            self.push(path, format!("{v} is not finite"));
        }
        v.is_finite()
    }
    fn count(&mut self, path: &str, v: usize, lo: usize, hi: usize) -> bool {
        let ok = (lo..=hi).contains(&v);
        if !ok {
            self.push(path, format!("{v} is outside [{lo}, {hi}]"));
        }
        ok
    }
}

impl Scenario {
    /// Parses scenario JSON; errors give the JSON path where parsing stopped.
    pub fn from_json_str(s: &str) -> Result<Self, ScenarioError> {
        let de = &mut serde_json::Deserializer::from_str(s);
        serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            ScenarioError::Json {
                path,
                line: inner.line(),
                column: inner.column(),
                message: inner.to_string(),
            }
        })
    }

    /// Validates every field (collecting all problems) and converts to SI.
    pub fn validate(&self, limits: &RunLimits) -> Result<ValidScenario, ScenarioError> {
        let mut c = Checker { errors: Vec::new() };
        let big = f64::MAX;
        c.range("speed_kmh", self.speed_kmh, 0.0, true, 400.0);
        c.range("static_load_kn", self.static_load_kn, 0.0, true, 500.0);
        c.range("time_step_us", self.time_step_us, 0.1, false, 1000.0);

        let t = &self.track;
        let r = &t.rail;
        c.range(
            "track.rail.young_modulus_gpa",
            r.young_modulus_gpa,
            0.0,
            true,
            1000.0,
        );
        c.range(
            "track.rail.shear_modulus_gpa",
            r.shear_modulus_gpa,
            0.0,
            true,
            1000.0,
        );
        c.range(
            "track.rail.density_kg_per_m3",
            r.density_kg_per_m3,
            0.0,
            true,
            50_000.0,
        );
        c.range("track.rail.area_cm2", r.area_cm2, 0.0, true, 1000.0);
        c.range(
            "track.rail.second_moment_cm4",
            r.second_moment_cm4,
            0.0,
            true,
            100_000.0,
        );
        c.range(
            "track.rail.shear_coefficient",
            r.shear_coefficient,
            0.0,
            true,
            1.0,
        );
        c.range(
            "track.pad_stiffness_mn_per_m",
            t.pad_stiffness_mn_per_m,
            0.0,
            true,
            1e5,
        );
        c.range(
            "track.pad_damping_kns_per_m",
            t.pad_damping_kns_per_m,
            0.0,
            false,
            1e5,
        );
        c.range("track.sleeper_mass_kg", t.sleeper_mass_kg, 0.0, true, 1e4);
        c.range(
            "track.ballast_stiffness_mn_per_m",
            t.ballast_stiffness_mn_per_m,
            0.0,
            true,
            1e5,
        );
        c.range(
            "track.ballast_damping_kns_per_m",
            t.ballast_damping_kns_per_m,
            0.0,
            false,
            1e5,
        );
        c.range(
            "track.sleeper_spacing_m",
            t.sleeper_spacing_m,
            0.1,
            false,
            5.0,
        );
        c.count("track.bays", t.bays, MIN_BAYS, limits.max_bays);
        if !(6..=64).contains(&t.elements_per_bay) || t.elements_per_bay % 2 == 1 {
            c.push(
                "track.elements_per_bay",
                format!("{} must be even and in [6, 64]", t.elements_per_bay),
            );
        }

        let w = &self.wheelset;
        c.range("wheelset.radius_m", w.radius_m, 0.1, false, 2.0);
        let table = match w.model {
            WheelsetModel::SmwLike => Some(ModeTable::smw_like()),
            WheelsetModel::Rigid => c
                .range("wheelset.rigid_mass_kg", w.rigid_mass_kg, 0.0, true, 1e5)
                .then(|| ModeTable::rigid(w.rigid_mass_kg)),
            WheelsetModel::Table => match &w.table {
                None => {
                    c.push("wheelset.table", "required when model is \"table\"");
                    None
                }
                Some(tab) => {
                    let p = tab.problems();
                    for (path, msg) in &p {
                        c.push(format!("wheelset.table.{path}"), msg.clone());
                    }
                    p.is_empty().then(|| tab.clone())
                }
            },
        };

        if w.model != WheelsetModel::Table && w.table.is_some() {
            c.push(
                "wheelset.table",
                "given, but wheelset.model is not \"table\"",
            );
        }
        let ct = &self.contact;
        let radius = |c: &mut Checker, path: &str, v: Option<f64>, allow_neg: bool| -> f64 {
            match v {
                None => f64::INFINITY,
                Some(v) => {
                    if !v.is_finite() || v == 0.0 || (!allow_neg && v < 0.0) {
                        c.push(
                            path,
                            format!(
                                "{v} must be finite and {}",
                                if allow_neg { "non-zero" } else { "> 0" }
                            ),
                        );
                    }
                    v
                }
            }
        };
        let wy = radius(
            &mut c,
            "contact.wheel_transverse_radius_m",
            ct.wheel_transverse_radius_m,
            true,
        );
        let rx = radius(
            &mut c,
            "contact.rail_longitudinal_radius_m",
            ct.rail_longitudinal_radius_m,
            false,
        );
        c.range(
            "contact.rail_transverse_radius_m",
            ct.rail_transverse_radius_m,
            0.0,
            true,
            100.0,
        );
        c.range(
            "contact.young_modulus_gpa",
            ct.young_modulus_gpa,
            0.0,
            true,
            1000.0,
        );
        c.range("contact.poisson_ratio", ct.poisson_ratio, 0.0, false, 0.499);
        let k3 = &ct.kalker_3d;
        c.range(
            "contact.kalker_3d.element_size_mm",
            k3.element_size_mm,
            0.0,
            true,
            contact::grid::MAX_ELEMENT_SIZE_M * 1e3,
        );
        c.range(
            "contact.kalker_3d.table_spacing_mm",
            k3.table_spacing_mm,
            0.0,
            true,
            10.0,
        );
        c.range(
            "contact.kalker_3d.table_min_spacing_mm",
            k3.table_min_spacing_mm,
            1e-3,
            false,
            10.0,
        );
        c.range(
            "contact.kalker_3d.table_force_tolerance",
            k3.table_force_tolerance,
            1e-5,
            false,
            0.5,
        );
        if !(2..=200).contains(&k3.approach_intervals) {
            c.push(
                "contact.kalker_3d.approach_intervals",
                format!("{} must be within 2 … 200", k3.approach_intervals),
            );
        }
        c.range(
            "contact.kalker_3d.max_force_kn",
            k3.max_force_kn,
            0.0,
            true,
            2000.0,
        );
        let contact_model = match ct.model {
            ContactModelKind::Hertz => ContactModel::Hertz,
            ContactModelKind::Kalker3d => ContactModel::Kalker3d(Kalker3dSettings {
                element_m: k3.element_size_mm * 1e-3,
                spacing_m: k3.table_spacing_mm * 1e-3,
                min_spacing_m: k3.table_min_spacing_mm * 1e-3,
                force_tolerance: k3.table_force_tolerance,
                approach_intervals: k3.approach_intervals,
                max_force_n: k3.max_force_kn * 1e3,
            }),
        };

        // Surface.
        let ls = t.sleeper_spacing_m;
        let mut surface = Surface::default();
        for (i, s) in self.surface.squats.iter().enumerate() {
            let p = format!("surface.squats[{i}]");
            let ok = c.range(&format!("{p}.depth_mm"), s.depth_mm, 0.0, true, 20.0)
                & c.range(&format!("{p}.length_mm"), s.length_mm, 0.0, true, 1000.0)
                & c.range(&format!("{p}.width_mm"), s.width_mm, 0.0, true, 200.0)
                & c.range(
                    &format!("{p}.position_in_bay"),
                    s.position_in_bay,
                    0.0,
                    false,
                    1.0,
                )
                & c.range(
                    &format!("{p}.lateral_offset_mm"),
                    s.lateral_offset_mm,
                    -100.0,
                    false,
                    100.0,
                );
            if ok {
                surface.squats.push(Squat {
                    depth_m: s.depth_mm * 1e-3,
                    half_length_m: 0.5 * s.length_mm * 1e-3,
                    half_width_m: 0.5 * s.width_mm * 1e-3,
                    centre_x_m: (s.bay as f64 + s.position_in_bay) * ls,
                    centre_y_m: s.lateral_offset_mm * 1e-3,
                });
            }
        }
        for (i, s) in self.surface.welds.iter().enumerate() {
            let p = format!("surface.welds[{i}]");
            let ok = c.range(&format!("{p}.height_mm"), s.height_mm, -20.0, false, 20.0)
                & c.range(&format!("{p}.length_mm"), s.length_mm, 0.0, true, 2000.0)
                & c.finite(&format!("{p}.position_m"), s.position_m);
            if ok {
                surface.welds.push(Weld {
                    height_m: s.height_mm * 1e-3,
                    length_m: s.length_mm * 1e-3,
                    centre_x_m: s.position_m,
                });
            }
        }
        for (i, s) in self.surface.joints.iter().enumerate() {
            let p = format!("surface.joints[{i}]");
            let ok = c.range(&format!("{p}.gap_mm"), s.gap_mm, 0.0, false, 50.0)
                & c.range(
                    &format!("{p}.dip_angle_mrad"),
                    s.dip_angle_mrad,
                    0.0,
                    false,
                    50.0,
                )
                & c.range(
                    &format!("{p}.dip_length_m"),
                    s.dip_length_m,
                    0.0,
                    false,
                    2.0,
                )
                & c.finite(&format!("{p}.position_m"), s.position_m);
            if ok {
                surface.joints.push(InsulatedJoint {
                    gap_m: s.gap_mm * 1e-3,
                    dip_angle_rad: s.dip_angle_mrad * 1e-3,
                    dip_length_m: s.dip_length_m,
                    centre_x_m: s.position_m,
                });
            }
        }
        if let Some(rr) = &self.surface.random_roughness {
            let ok_off = c.range(
                "surface.random_roughness.offset_db",
                rr.offset_db,
                -100.0,
                false,
                60.0,
            );
            let bands: Vec<(f64, f64)> = match &rr.spectrum {
                None => ISO3095_LIMIT.to_vec(),
                Some(b) => {
                    if b.is_empty() {
                        c.push(
                            "surface.random_roughness.spectrum",
                            "must have at least one band (or be null)",
                        );
                    }
                    b.iter()
                        .enumerate()
                        .filter_map(|(i, band)| {
                            let p = format!("surface.random_roughness.spectrum[{i}]");
                            let ok = c.range(
                                &format!("{p}.wavelength_mm"),
                                band.wavelength_mm,
                                0.1,
                                false,
                                10_000.0,
                            ) & c.range(
                                &format!("{p}.level_db"),
                                band.level_db,
                                -100.0,
                                false,
                                80.0,
                            );
                            ok.then_some((band.wavelength_mm * 1e-3, band.level_db))
                        })
                        .collect()
                }
            };
            if ok_off {
                let shifted: Vec<(f64, f64)> = bands
                    .iter()
                    .map(|&(l, db)| (l, db + rr.offset_db))
                    .collect();
                surface.random = Some(RandomRoughness::new(&shifted, rr.seed));
            }
        }
        for (i, m) in self.surface.measured_lines.iter().enumerate() {
            let p = format!("surface.measured_lines[{i}]");
            let mut ok = c.finite(&format!("{p}.start_m"), m.start_m)
                & c.range(&format!("{p}.spacing_mm"), m.spacing_mm, 0.0, true, 100.0);
            if m.lateral_offsets_mm.is_empty() || m.lateral_offsets_mm.len() != m.heights_um.len() {
                c.push(format!("{p}.heights_um"), format!(
                    "{} lines given for {} lateral offsets (need the same number, at least one)",
                    m.heights_um.len(),
                    m.lateral_offsets_mm.len()
                ));
                ok = false;
            }
            for (j, y) in m.lateral_offsets_mm.iter().enumerate() {
                ok &= c.finite(&format!("{p}.lateral_offsets_mm[{j}]"), *y);
                if j > 0 && y.is_finite() && *y <= m.lateral_offsets_mm[j - 1] {
                    c.push(
                        format!("{p}.lateral_offsets_mm[{j}]"),
                        "must be strictly ascending",
                    );
                    ok = false;
                }
            }
            let n0 = m.heights_um.first().map_or(0, Vec::len);
            for (j, line) in m.heights_um.iter().enumerate() {
                if line.len() < 2 || line.len() != n0 {
                    c.push(
                        format!("{p}.heights_um[{j}]"),
                        format!(
                            "has {} samples; every line needs the same number, at least 2",
                            line.len()
                        ),
                    );
                    ok = false;
                }
                if let Some(k) = line.iter().position(|v| !v.is_finite() || v.abs() > 1e5) {
                    c.push(
                        format!("{p}.heights_um[{j}][{k}]"),
                        "must be finite and within ±100 mm",
                    );
                    ok = false;
                }
            }
            if ok {
                surface.measured.push(MeasuredLines {
                    start_x_m: m.start_m,
                    spacing_m: m.spacing_mm * 1e-3,
                    lateral_m: m.lateral_offsets_mm.iter().map(|y| y * 1e-3).collect(),
                    heights_m: m
                        .heights_um
                        .iter()
                        .map(|l| l.iter().map(|h| h * 1e-6).collect())
                        .collect(),
                });
            }
        }

        let ru = &self.run;
        let ok_x = c.finite("run.start_m", ru.start_m) & c.finite("run.end_m", ru.end_m);
        if ok_x && ru.end_m <= ru.start_m {
            c.push(
                "run.end_m",
                format!(
                    "{} must be greater than run.start_m ({})",
                    ru.end_m, ru.start_m
                ),
            );
        }
        c.range("run.run_in_m", ru.run_in_m, 0.0, false, 1000.0);
        c.range(
            "run.max_loss_of_contact_ms",
            ru.max_loss_of_contact_ms,
            0.0,
            false,
            1e4,
        );
        c.range(
            "run.max_force_kn",
            ru.max_force_kn,
            self.static_load_kn.max(0.0),
            true,
            big,
        );

        let g = &self.green;
        c.count("green.positions_per_bay", g.positions_per_bay, 10, 200);
        if let Some(f) = g.max_frequency_hz {
            c.range("green.max_frequency_hz", f, 1000.0, false, 50_000.0);
        }
        c.range(
            "green.track_duration_ms",
            g.track_duration_ms,
            1.0,
            false,
            1000.0,
        );
        if c.range("green.fft_period_ms", g.fft_period_ms, 2.0, false, 4000.0)
            && g.track_duration_ms.is_finite()
            && g.fft_period_ms < 2.0 * g.track_duration_ms
        {
            c.push(
                "green.fft_period_ms",
                format!(
                    "{} must be at least twice green.track_duration_ms",
                    g.fft_period_ms
                ),
            );
        }

        let o = &self.output;
        c.range("output.sample_rate_hz", o.sample_rate_hz, 100.0, false, 1e6);

        // Cross-field checks need the individual fields to be valid.
        if !c.errors.is_empty() {
            return Err(ScenarioError::Invalid(c.errors));
        }
        let v = self.speed_kmh / 3.6;
        let dt = self.time_step_us * 1e-6;
        let q = self.static_load_kn * 1e3;
        let track = TrackParams {
            rail: BeamSection {
                young_modulus_pa: r.young_modulus_gpa * 1e9,
                shear_modulus_pa: r.shear_modulus_gpa * 1e9,
                density_kg_per_m3: r.density_kg_per_m3,
                area_m2: r.area_cm2 * 1e-4,
                second_moment_m4: r.second_moment_cm4 * 1e-8,
                shear_coefficient: r.shear_coefficient,
            },
            pad_stiffness_n_per_m: t.pad_stiffness_mn_per_m * 1e6,
            pad_damping_ns_per_m: t.pad_damping_kns_per_m * 1e3,
            sleeper_mass_kg: t.sleeper_mass_kg,
            ballast_stiffness_n_per_m: t.ballast_stiffness_mn_per_m * 1e6,
            ballast_damping_ns_per_m: t.ballast_damping_kns_per_m * 1e3,
            sleeper_spacing_m: ls,
            bays: t.bays,
            elements_per_bay: t.elements_per_bay,
        };
        let hp = contact::HertzParams {
            wheel_radius_m: w.radius_m,
            wheel_transverse_radius_m: wy,
            rail_longitudinal_radius_m: rx,
            rail_transverse_radius_m: ct.rail_transverse_radius_m,
            young_modulus_pa: ct.young_modulus_gpa * 1e9,
            poisson_ratio: ct.poisson_ratio,
        };
        let hertz = match hp.clone().validate() {
            Ok(h) => Some(h),
            Err(e) => {
                c.push("contact", e.to_string());
                None
            }
        };
        if let Some(h) = &hertz {
            let dt_max = max_time_step_s(h, &track.rail, q, v);
            if dt > dt_max {
                c.push(
                    "time_step_us",
                    format!(
                        "{} µs is larger than the contact allows ({:.2} µs at this speed and load)",
                        self.time_step_us,
                        dt_max * 1e6
                    ),
                );
            }
        }
        if let Some(f) = g.max_frequency_hz.filter(|&f| 1.0 / (2.0 * dt) < f) {
            c.push(
                "green.max_frequency_hz",
                format!("{f} Hz is above the Nyquist frequency of the time step"),
            );
        }
        if o.sample_rate_hz > 1.0 / dt {
            c.push(
                "output.sample_rate_hz",
                "must not exceed the simulation rate 1/time_step",
            );
        }
        // The moving Green's function must stay well inside the finite track.
        let reach = v * g.track_duration_ms * 1e-3 + 2.0 * ls;
        let half = (t.bays / 2) as f64 * ls;
        if reach > half - 5.0 * ls {
            c.push("track.bays", format!(
                "{} bays are too few for the Green's function reach of {reach:.2} m at this speed (need {} bays)",
                t.bays,
                (2.0 * (reach / ls + 6.0)).ceil()
            ));
        }
        let x_start = ru.start_m - ru.run_in_m;
        let steps_f = (ru.end_m - x_start) / (v * dt);
        let steps = steps_f.ceil() as usize + 1;
        if !steps_f.is_finite() || steps > limits.max_steps {
            c.push(
                "run.end_m",
                format!(
                    "the run needs {steps} time steps, more than the configured maximum of {}",
                    limits.max_steps
                ),
            );
        }
        let n_out = ((ru.end_m - ru.start_m) / v * o.sample_rate_hz).floor() as usize;
        let mk = |c: &mut Checker, path: &str, s: &StftSpec| -> Option<signal::StftParams> {
            let p = signal::StftParams {
                window: signal::Window::HannPeriodic,
                window_len: s.window_len,
                hop: s.hop,
                fft_len: s.fft_len,
                sample_rate_hz: o.sample_rate_hz,
                scaling: signal::Scaling::Density,
                detrend: signal::Detrend::Constant,
            };
            let errs = signal::Stft::<f64>::validate_all(&p);
            for e in &errs {
                c.push(path, e.to_string());
            }
            if s.window_len > n_out {
                c.push(format!("{path}.window_len"), format!(
                    "{} samples is longer than the output ({n_out} samples between run.start_m and run.end_m)",
                    s.window_len
                ));
            }
            errs.is_empty().then_some(p)
        };
        let spectrum = mk(&mut c, "output.spectrum", &o.spectrum);
        let spectrogram = mk(&mut c, "output.spectrogram", &o.spectrogram);
        let (Some(hertz), Some(table), Some(spectrum), Some(spectrogram), true) =
            (hertz, table, spectrum, spectrogram, c.errors.is_empty())
        else {
            return Err(ScenarioError::Invalid(c.errors));
        };
        Ok(ValidScenario {
            source: self.clone(),
            speed_m_per_s: v,
            static_load_n: q,
            dt_s: dt,
            track,
            wheelset: table.to_wheelset(),
            wheel_radius_m: w.radius_m,
            hertz,
            contact_params: hp,
            contact_model,
            surface,
            x_start_m: x_start,
            x_output_m: ru.start_m,
            x_end_m: ru.end_m,
            steps,
            max_loss_of_contact_s: ru.max_loss_of_contact_ms * 1e-3,
            max_force_n: ru.max_force_kn * 1e3,
            green: GreenSettings {
                positions_per_bay: g.positions_per_bay,
                max_frequency_hz: g.band_top_hz(dt),
                track_duration_s: g.track_duration_ms * 1e-3,
                fft_period_s: g.fft_period_ms * 1e-3,
            },
            sample_rate_hz: o.sample_rate_hz,
            spectrum,
            spectrogram,
        })
    }
}
