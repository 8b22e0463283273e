//! The campaign description (JSON, engineering units with the unit in each field name,
//! every field defaulted; documented in `docs/synthetic-campaigns.md`). Parsing and the
//! validation before any work, naming every offending field, are in `check`.

use bundle::{Orientation, Rail};
use serde::{Deserialize, Serialize};
use weran::scenario::{BandSpec, ContactModelKind, WheelsetSpec};

/// The only campaign format this crate reads.
pub const CAMPAIGN_FORMAT: &str = "squatwatch-campaign/1";

/// A measurement campaign: one line section, its rails, and several runs over it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Campaign {
    /// Must be `squatwatch-campaign/1`.
    pub format: String,
    /// Name, used in bundle folder names and `trip.json` notes.
    pub name: String,
    /// Master seed: the same campaign and seed give the same bytes.
    pub seed: u64,
    /// Line number (Streckennummer).
    pub line: String,
    /// Track number written to `position.csv`.
    pub track: String,
    /// Line kilometre of the section start (the section runs towards increasing km), km.
    pub start_km: f64,
    /// Section length, m.
    pub length_m: f64,
    /// Recording sample rate, Hz.
    pub sample_rate_hz: u32,
    /// Position fix rate, Hz.
    pub fix_rate_hz: f64,
    /// Static wheel load, kN.
    pub static_load_kn: f64,
    /// Contact model of the non-linear windows around defects.
    pub contact: ContactModelKind,
    /// Width of the speed classes of the non-linear windows, km/h (Green's functions are
    /// computed once per class and track section).
    pub speed_class_kmh: f64,
    /// Write the two lateral channels (noise only: the model is vertical).
    pub lateral_channels: bool,
    /// Sensors and recorder.
    pub recorder: RecorderSpec,
    /// Track sections (pad stiffness, sleeper spacing), by start position.
    pub track_sections: Vec<TrackSectionSpec>,
    /// Standard deviation of the individual sleeper spacings around their section's, mm.
    pub sleeper_spacing_jitter_mm: f64,
    /// Random rail roughness, per rail.
    pub roughness: RoughnessSpec,
    /// Squats placed by hand.
    pub squats: Vec<SquatPlacement>,
    /// Squats placed at random (seeded).
    pub random_squats: Option<RandomSquats>,
    /// Insulated rail joints (in both rails).
    pub joints: Vec<JointPlacement>,
    /// Insulated rail joints placed at random (seeded), each in both rails.
    pub random_joints: Option<RandomJoints>,
    /// Welds.
    pub welds: Vec<WeldPlacement>,
    /// Welds placed at random (seeded).
    pub random_welds: Option<RandomWelds>,
    /// The wheelset under every axle (a WERAN scenario's `wheelset`: the SMW-like table by
    /// default, or a mode table of its own).
    pub wheelset: WheelsetSpec,
    /// Each run's wheelset drawn around `wheelset` (`null` = every run has `wheelset`);
    /// see [`crate::wheelsets`].
    pub wheelset_variation: Option<WheelsetVariation>,
    /// Simple straight line geometry for `lat`/`lon`; `null` = no coordinates.
    pub geometry: Option<GeometrySpec>,
    /// The runs, in date order (squats grow from one to the next).
    pub runs: Vec<RunSpec>,
}

impl Default for Campaign {
    fn default() -> Self {
        Self {
            format: CAMPAIGN_FORMAT.to_owned(),
            name: "campaign".to_owned(),
            seed: 1,
            line: "5510".to_owned(),
            track: "1".to_owned(),
            start_km: 12.0,
            length_m: 1000.0,
            sample_rate_hz: 20_000,
            fix_rate_hz: 10.0,
            static_load_kn: 60.0,
            contact: ContactModelKind::Hertz,
            speed_class_kmh: 4.0,
            lateral_channels: false,
            recorder: RecorderSpec::default(),
            track_sections: vec![TrackSectionSpec::default()],
            sleeper_spacing_jitter_mm: 10.0,
            roughness: RoughnessSpec::default(),
            squats: Vec::new(),
            random_squats: None,
            joints: Vec::new(),
            random_joints: None,
            welds: Vec::new(),
            random_welds: None,
            wheelset: WheelsetSpec::default(),
            wheelset_variation: None,
            geometry: None,
            runs: vec![RunSpec::default()],
        }
    }
}

/// WAV sample encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WavEncoding {
    /// PCM 24-bit, `trip.json` scale = full scale.
    Pcm24,
    /// IEEE float 32-bit, scale 1.
    Float32,
}

/// Sensors and recorder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecorderSpec {
    /// WAV encoding.
    pub encoding: WavEncoding,
    /// Full scale of the PCM recorder (clipped beyond), m/s².
    pub full_scale_m_per_s2: f64,
    /// White sensor noise on the vertical channels, rms, m/s².
    pub noise_rms_m_per_s2: f64,
    /// White noise of the lateral channels, rms, m/s².
    pub lateral_noise_rms_m_per_s2: f64,
    /// Largest WAV segment, MiB (a longer recording is split into `aba-001.wav`, …).
    pub max_segment_mib: u64,
}

impl Default for RecorderSpec {
    fn default() -> Self {
        Self {
            encoding: WavEncoding::Pcm24,
            full_scale_m_per_s2: 2000.0,
            noise_rms_m_per_s2: 0.3,
            lateral_noise_rms_m_per_s2: 0.5,
            max_segment_mib: 4000,
        }
    }
}

/// A track section from `start_m` to the next section's start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackSectionSpec {
    /// Start, m from the section start.
    pub start_m: f64,
    /// Rail pad stiffness, MN/m.
    pub pad_stiffness_mn_per_m: f64,
    /// Mean sleeper spacing, m.
    pub sleeper_spacing_m: f64,
}

impl Default for TrackSectionSpec {
    fn default() -> Self {
        Self {
            start_m: 0.0,
            pad_stiffness_mn_per_m: 400.0,
            sleeper_spacing_m: 0.6,
        }
    }
}

/// Random roughness of each rail.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoughnessSpec {
    /// One-third-octave spectrum, dB re 1 µm; `null` = the ISO 3095 limit curve.
    pub spectrum: Option<Vec<BandSpec>>,
    /// Offset added to every band, dB.
    pub offset_db: f64,
    /// Largest departure of the local level from the spectrum along the line, ± dB.
    pub level_variation_db: f64,
    /// Distance over which the level varies, m.
    pub level_variation_length_m: f64,
}

impl Default for RoughnessSpec {
    fn default() -> Self {
        Self {
            spectrum: None,
            offset_db: 0.0,
            level_variation_db: 3.0,
            level_variation_length_m: 150.0,
        }
    }
}

/// A squat at a given place.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SquatPlacement {
    /// Identifier in `defects.csv`; `null` = numbered.
    pub id: Option<String>,
    /// Centre, m from the section start.
    pub position_m: f64,
    /// Rail, seen towards increasing km.
    pub rail: Rail,
    /// Depth in the first run, mm.
    pub depth_mm: f64,
    /// Length along the rail in the first run, mm.
    pub length_mm: f64,
    /// Width across the rail, mm.
    pub width_mm: f64,
    /// Lateral offset of the centre from the running band, mm.
    pub lateral_offset_mm: f64,
    /// Depth added per run, mm.
    pub depth_growth_mm_per_run: f64,
    /// Length added per run, mm.
    pub length_growth_mm_per_run: f64,
}

impl Default for SquatPlacement {
    fn default() -> Self {
        Self {
            id: None,
            position_m: 100.0,
            rail: Rail::Left,
            depth_mm: 0.5,
            length_mm: 40.0,
            width_mm: 35.0,
            lateral_offset_mm: 0.0,
            depth_growth_mm_per_run: 0.0,
            length_growth_mm_per_run: 0.0,
        }
    }
}

/// Squats scattered at random, uniformly along the section and over the rails.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomSquats {
    /// How many.
    pub count: usize,
    /// Depth range, mm.
    pub depth_mm: [f64; 2],
    /// Length range, mm.
    pub length_mm: [f64; 2],
    /// Width as a fraction of the length.
    pub width_ratio: [f64; 2],
    /// Growth range per run, depth mm.
    pub depth_growth_mm_per_run: [f64; 2],
    /// Smallest distance between two random defects on one rail, m.
    pub min_spacing_m: f64,
}

impl Default for RandomSquats {
    fn default() -> Self {
        Self {
            count: 10,
            depth_mm: [0.1, 1.5],
            length_mm: [15.0, 70.0],
            width_ratio: [0.6, 1.0],
            depth_growth_mm_per_run: [0.0, 0.05],
            min_spacing_m: 5.0,
        }
    }
}

/// Insulated joints scattered at random along the section (each in both rails), with
/// their geometry drawn uniformly from the ranges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomJoints {
    /// How many.
    pub count: usize,
    /// Gap width range, mm.
    pub gap_mm: [f64; 2],
    /// Dip angle range of each rail end, mrad.
    pub dip_angle_mrad: [f64; 2],
    /// Dip length range on each side, m.
    pub dip_length_m: [f64; 2],
    /// Smallest distance to any other defect on either rail, m.
    pub min_spacing_m: f64,
}

impl Default for RandomJoints {
    fn default() -> Self {
        Self {
            count: 4,
            gap_mm: [4.0, 8.0],
            dip_angle_mrad: [1.0, 3.0],
            dip_length_m: [0.2, 0.3],
            min_spacing_m: 25.0,
        }
    }
}

/// Welds scattered at random along the section and over the rails: a crown (the harder
/// weld metal standing proud) or a dip (the softer heat-affected zone worn down), a
/// raised cosine in either case.
///
/// A dip shorter than about 100 mm along the running band is a squat's signature: a
/// point contact on the wheel's path cannot tell the two apart, so by default dips are
/// drawn longer than that and crowns, which the sign of the response tells apart, from
/// 20 mm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomWelds {
    /// How many.
    pub count: usize,
    /// Fraction of the welds that are dips (the rest are crowns).
    pub dip_fraction: f64,
    /// Height range of a crown, and depth range of a dip, mm.
    pub height_mm: [f64; 2],
    /// Length range of a crown, mm.
    pub crown_length_mm: [f64; 2],
    /// Length range of a dip, mm.
    pub dip_length_mm: [f64; 2],
    /// Smallest distance to any other defect on the rail, m.
    pub min_spacing_m: f64,
}

impl Default for RandomWelds {
    fn default() -> Self {
        Self {
            count: 8,
            dip_fraction: 0.5,
            height_mm: [0.1, 0.4],
            crown_length_mm: [20.0, 300.0],
            dip_length_mm: [100.0, 400.0],
            min_spacing_m: 25.0,
        }
    }
}

/// Ranges of a run's wheelset around the campaign's (uniform draws, seeded per run).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WheelsetVariation {
    /// Factor on every flexible mode's natural frequency, `[lo, hi]`.
    pub frequency_factor: [f64; 2],
    /// Factor on every flexible mode's damping ratio, `[lo, hi]` (ratios capped at 0.5).
    pub damping_factor: [f64; 2],
    /// Unsprung mass per wheel, kg, `[lo, hi]`.
    pub unsprung_mass_per_wheel_kg: [f64; 2],
}

/// An insulated rail joint in both rails (a dipped joint).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JointPlacement {
    /// Identifier prefix; `null` = numbered.
    pub id: Option<String>,
    /// Centre, m from the section start.
    pub position_m: f64,
    /// Gap width, mm.
    pub gap_mm: f64,
    /// Dip angle of each rail end, mrad.
    pub dip_angle_mrad: f64,
    /// Dip length on each side, m.
    pub dip_length_m: f64,
}

impl Default for JointPlacement {
    fn default() -> Self {
        Self {
            id: None,
            position_m: 500.0,
            gap_mm: 6.0,
            dip_angle_mrad: 3.0,
            dip_length_m: 0.2,
        }
    }
}

/// A weld in one rail.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WeldPlacement {
    /// Identifier; `null` = numbered.
    pub id: Option<String>,
    /// Centre, m from the section start.
    pub position_m: f64,
    /// Rail.
    pub rail: Rail,
    /// Peak height, mm (negative: a dip).
    pub height_mm: f64,
    /// Length, mm.
    pub length_mm: f64,
}

impl Default for WeldPlacement {
    fn default() -> Self {
        Self {
            id: None,
            position_m: 300.0,
            rail: Rail::Left,
            height_mm: 0.15,
            length_mm: 40.0,
        }
    }
}

/// A straight line from a start point with a heading.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeometrySpec {
    /// Latitude of the section start, degrees.
    pub start_lat_deg: f64,
    /// Longitude of the section start, degrees.
    pub start_lon_deg: f64,
    /// Heading towards increasing km, degrees clockwise from north.
    pub heading_deg: f64,
}

impl Default for GeometrySpec {
    fn default() -> Self {
        Self {
            start_lat_deg: 48.1612,
            start_lon_deg: 11.5263,
            heading_deg: 60.0,
        }
    }
}

/// Direction of travel along the line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Travel {
    /// Towards increasing km.
    Increasing,
    /// Towards decreasing km.
    Decreasing,
}

/// One measurement run over the section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSpec {
    /// `trip.json` `recorded_at` (RFC 3339).
    pub recorded_at: String,
    /// Direction of travel.
    pub travel: Travel,
    /// Vehicle orientation.
    pub orientation: Orientation,
    /// Speed around which the profile varies, km/h.
    pub cruise_speed_kmh: f64,
    /// Lowest speed, km/h (no stops: ≥ 40 km/h by default).
    pub min_speed_kmh: f64,
    /// Highest speed, km/h.
    pub max_speed_kmh: f64,
    /// Standard deviation of the target speeds around the cruise speed, km/h.
    pub speed_spread_kmh: f64,
    /// Mean distance between speed changes, m.
    pub speed_change_every_m: f64,
    /// Largest acceleration or deceleration, m/s².
    pub max_acceleration_m_per_s2: f64,
    /// Random chainage error of each fix, rms, m.
    pub odometry_jitter_m: f64,
    /// Odometer scale error (drift), parts per million of distance.
    pub odometry_drift_ppm: f64,
    /// Distance run before the section start and after its end, m.
    pub lead_m: f64,
}

impl Default for RunSpec {
    fn default() -> Self {
        Self {
            recorded_at: "2026-03-14T09:12:00Z".to_owned(),
            travel: Travel::Increasing,
            orientation: Orientation::Forward,
            cruise_speed_kmh: 80.0,
            min_speed_kmh: 40.0,
            max_speed_kmh: 160.0,
            speed_spread_kmh: 12.0,
            speed_change_every_m: 800.0,
            max_acceleration_m_per_s2: 0.5,
            odometry_jitter_m: 0.1,
            odometry_drift_ppm: 0.0,
            lead_m: 20.0,
        }
    }
}

/// Longest section a campaign may describe, m (bounds memory: two rails at 0.5 mm).
pub const MAX_LENGTH_M: f64 = 50_000.0;

mod check;
