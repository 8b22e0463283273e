//! The campaign description (JSON, engineering units with the unit in each field name,
//! every field defaulted; documented in `docs/synthetic-campaigns.md`) and its validation
//! before any work, naming every offending field.

use bundle::{Orientation, Rail};
use serde::{Deserialize, Serialize};
use weran::FieldError;
use weran::scenario::{BandSpec, ContactModelKind, RunLimits, Scenario, WheelsetSpec};

use crate::SynthError;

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

#[derive(Default)]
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
    /// Finite and in `[lo, hi]`.
    fn range(&mut self, path: impl Into<String>, v: f64, lo: f64, hi: f64) -> bool {
        let ok = v.is_finite() && v >= lo && v <= hi;
        if !ok {
            self.push(path, format!("{v} is not finite or outside [{lo}, {hi}]"));
        }
        ok
    }
    /// Finite and in `(lo, hi]`.
    fn positive(&mut self, path: impl Into<String>, v: f64, lo: f64, hi: f64) -> bool {
        let ok = v.is_finite() && v > lo && v <= hi;
        if !ok {
            self.push(path, format!("{v} is not finite or outside ({lo}, {hi}]"));
        }
        ok
    }
    fn pair(&mut self, path: &str, v: [f64; 2], lo: f64, hi: f64) {
        let a = self.range(format!("{path}[0]"), v[0], lo, hi);
        let b = self.range(format!("{path}[1]"), v[1], lo, hi);
        if a && b && v[0] > v[1] {
            self.push(
                path,
                format!("lower bound {} exceeds upper bound {}", v[0], v[1]),
            );
        }
    }
}

fn rfc3339_like(s: &str) -> bool {
    let b = s.as_bytes();
    b.len() >= 20
        && b[4] == b'-'
        && b[7] == b'-'
        && b[10] == b'T'
        && b[13] == b':'
        && b[16] == b':'
        && (s.ends_with('Z') || b[b.len() - 6] == b'+' || b[b.len() - 6] == b'-')
        && [0..4, 5..7, 8..10, 11..13, 14..16, 17..19]
            .iter()
            .all(|r| b[r.clone()].iter().all(u8::is_ascii_digit))
}

impl Campaign {
    /// Parses campaign JSON; errors name the JSON path where parsing stopped.
    pub fn from_json_str(s: &str) -> Result<Self, SynthError> {
        let de = &mut serde_json::Deserializer::from_str(s);
        serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            SynthError::Json {
                path,
                line: inner.line(),
                column: inner.column(),
                message: inner.to_string(),
            }
        })
    }

    /// Every offending field, or `Ok`.
    pub fn validate(&self) -> Result<(), SynthError> {
        let mut c = Checker::default();
        if self.format != CAMPAIGN_FORMAT {
            c.push(
                "format",
                format!(
                    "unknown format {:?}, expected {CAMPAIGN_FORMAT:?}",
                    self.format
                ),
            );
        }
        if self.name.is_empty()
            || !self
                .name
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || matches!(ch, '-' | '_' | '.'))
        {
            c.push(
                "name",
                "must be non-empty ASCII letters, digits, '-', '_' or '.'",
            );
        }
        if self.line.trim().is_empty() || self.line.contains(',') {
            c.push("line", "must be non-empty and contain no comma");
        }
        if self.track.contains(',') {
            c.push("track", "must contain no comma");
        }
        c.range("start_km", self.start_km, 0.0, 10_000.0);
        let length_ok = c.positive("length_m", self.length_m, 0.0, MAX_LENGTH_M);
        if ![
            8_000, 10_000, 16_000, 20_000, 25_000, 40_000, 44_100, 48_000,
        ]
        .contains(&self.sample_rate_hz)
        {
            c.push(
                "sample_rate_hz",
                format!(
                    "{} is not one of 8000, 10000, 16000, 20000, 25000, 40000, 44100, 48000",
                    self.sample_rate_hz
                ),
            );
        }
        c.range("fix_rate_hz", self.fix_rate_hz, 10.0, 100.0);
        c.positive("static_load_kn", self.static_load_kn, 0.0, 200.0);
        c.range("speed_class_kmh", self.speed_class_kmh, 0.5, 20.0);
        let r = &self.recorder;
        c.positive(
            "recorder.full_scale_m_per_s2",
            r.full_scale_m_per_s2,
            0.0,
            1e5,
        );
        c.range(
            "recorder.noise_rms_m_per_s2",
            r.noise_rms_m_per_s2,
            0.0,
            1e3,
        );
        c.range(
            "recorder.lateral_noise_rms_m_per_s2",
            r.lateral_noise_rms_m_per_s2,
            0.0,
            1e3,
        );
        if !(1..=4000).contains(&r.max_segment_mib) {
            c.push(
                "recorder.max_segment_mib",
                format!("{} is outside [1, 4000]", r.max_segment_mib),
            );
        }
        if self.track_sections.is_empty() {
            c.push("track_sections", "needs at least one section");
        }
        let mut prev = f64::NEG_INFINITY;
        for (i, t) in self.track_sections.iter().enumerate() {
            let p = format!("track_sections[{i}]");
            if c.range(format!("{p}.start_m"), t.start_m, 0.0, MAX_LENGTH_M) {
                if i == 0 && t.start_m != 0.0 {
                    c.push(format!("{p}.start_m"), "the first section must start at 0");
                }
                if t.start_m <= prev {
                    c.push(
                        format!("{p}.start_m"),
                        "sections must start in increasing order",
                    );
                }
                prev = t.start_m;
            }
            c.range(
                format!("{p}.pad_stiffness_mn_per_m"),
                t.pad_stiffness_mn_per_m,
                20.0,
                3000.0,
            );
            c.range(
                format!("{p}.sleeper_spacing_m"),
                t.sleeper_spacing_m,
                0.5,
                0.75,
            );
        }
        c.range(
            "sleeper_spacing_jitter_mm",
            self.sleeper_spacing_jitter_mm,
            0.0,
            30.0,
        );
        let rs = &self.roughness;
        if let Some(bands) = &rs.spectrum {
            if bands.is_empty() {
                c.push(
                    "roughness.spectrum",
                    "needs at least one band (or null for ISO 3095)",
                );
            }
            let mut prev = f64::INFINITY;
            for (i, b) in bands.iter().enumerate() {
                let p = format!("roughness.spectrum[{i}]");
                if c.range(format!("{p}.wavelength_mm"), b.wavelength_mm, 3.0, 1000.0) {
                    if b.wavelength_mm >= prev / 1.2 {
                        c.push(
                            format!("{p}.wavelength_mm"),
                            "bands must be one-third octaves in decreasing wavelength",
                        );
                    }
                    prev = b.wavelength_mm;
                }
                c.range(format!("{p}.level_db"), b.level_db, -60.0, 40.0);
            }
        }
        c.range("roughness.offset_db", rs.offset_db, -40.0, 30.0);
        c.range(
            "roughness.level_variation_db",
            rs.level_variation_db,
            0.0,
            20.0,
        );
        c.range(
            "roughness.level_variation_length_m",
            rs.level_variation_length_m,
            10.0,
            1e4,
        );
        // A defect's centre: within [0, MAX_LENGTH_M] and on the section.
        let on_section = |c: &mut Checker, p: &str, v: f64| {
            let path = format!("{p}.position_m");
            if c.range(path.clone(), v, 0.0, MAX_LENGTH_M) && length_ok && v > self.length_m {
                c.push(path, "beyond the section's length_m");
            }
        };
        for (i, s) in self.squats.iter().enumerate() {
            let p = format!("squats[{i}]");
            on_section(&mut c, &p, s.position_m);
            c.positive(format!("{p}.depth_mm"), s.depth_mm, 0.0, 5.0);
            c.range(format!("{p}.length_mm"), s.length_mm, 5.0, 200.0);
            c.range(format!("{p}.width_mm"), s.width_mm, 5.0, 80.0);
            c.range(
                format!("{p}.lateral_offset_mm"),
                s.lateral_offset_mm,
                -40.0,
                40.0,
            );
            c.range(
                format!("{p}.depth_growth_mm_per_run"),
                s.depth_growth_mm_per_run,
                0.0,
                1.0,
            );
            c.range(
                format!("{p}.length_growth_mm_per_run"),
                s.length_growth_mm_per_run,
                0.0,
                20.0,
            );
        }
        if let Some(rq) = &self.random_squats {
            if rq.count > 10_000 {
                c.push(
                    "random_squats.count",
                    format!("{} is more than 10000", rq.count),
                );
            }
            c.pair("random_squats.depth_mm", rq.depth_mm, 0.01, 5.0);
            c.pair("random_squats.length_mm", rq.length_mm, 5.0, 200.0);
            c.pair("random_squats.width_ratio", rq.width_ratio, 0.1, 2.0);
            c.pair(
                "random_squats.depth_growth_mm_per_run",
                rq.depth_growth_mm_per_run,
                0.0,
                1.0,
            );
            c.range("random_squats.min_spacing_m", rq.min_spacing_m, 2.0, 1e4);
            if length_ok
                && rq.min_spacing_m.is_finite()
                && rq.min_spacing_m > 0.0
                && rq.count as f64 * rq.min_spacing_m > self.length_m
            {
                c.push(
                    "random_squats.count",
                    format!(
                        "{} squats {} m apart do not fit in one rail of {} m",
                        rq.count, rq.min_spacing_m, self.length_m
                    ),
                );
            }
        }
        for (i, j) in self.joints.iter().enumerate() {
            let p = format!("joints[{i}]");
            on_section(&mut c, &p, j.position_m);
            c.range(format!("{p}.gap_mm"), j.gap_mm, 0.0, 20.0);
            c.range(format!("{p}.dip_angle_mrad"), j.dip_angle_mrad, 0.0, 20.0);
            c.positive(format!("{p}.dip_length_m"), j.dip_length_m, 0.0, 1.0);
        }
        for (i, w) in self.welds.iter().enumerate() {
            let p = format!("welds[{i}]");
            on_section(&mut c, &p, w.position_m);
            if !(w.height_mm.is_finite() && w.height_mm != 0.0 && w.height_mm.abs() <= 2.0) {
                c.push(
                    format!("{p}.height_mm"),
                    format!("{} is not finite, zero or beyond ±2", w.height_mm),
                );
            }
            c.range(format!("{p}.length_mm"), w.length_mm, 5.0, 500.0);
        }
        let fits = |c: &mut Checker, path: &str, count: usize, spacing_m: f64, rails: f64| {
            if count > 10_000 {
                c.push(
                    format!("{path}.count"),
                    format!("{count} is more than 10000"),
                );
            } else if length_ok
                && spacing_m.is_finite()
                && spacing_m > 0.0
                && count as f64 * spacing_m > rails * self.length_m
            {
                c.push(
                    format!("{path}.count"),
                    format!(
                        "{count} defects {spacing_m} m apart do not fit in {} m of rail",
                        rails * self.length_m
                    ),
                );
            }
        };
        if let Some(rj) = &self.random_joints {
            fits(&mut c, "random_joints", rj.count, rj.min_spacing_m, 1.0);
            c.pair("random_joints.gap_mm", rj.gap_mm, 0.0, 20.0);
            c.pair("random_joints.dip_angle_mrad", rj.dip_angle_mrad, 0.0, 20.0);
            c.pair("random_joints.dip_length_m", rj.dip_length_m, 0.01, 1.0);
            c.range("random_joints.min_spacing_m", rj.min_spacing_m, 2.0, 1e4);
        }
        if let Some(rw) = &self.random_welds {
            fits(&mut c, "random_welds", rw.count, rw.min_spacing_m, 2.0);
            c.range("random_welds.dip_fraction", rw.dip_fraction, 0.0, 1.0);
            c.pair("random_welds.height_mm", rw.height_mm, 0.01, 2.0);
            c.pair(
                "random_welds.crown_length_mm",
                rw.crown_length_mm,
                5.0,
                500.0,
            );
            c.pair("random_welds.dip_length_mm", rw.dip_length_mm, 5.0, 500.0);
            c.range("random_welds.min_spacing_m", rw.min_spacing_m, 2.0, 1e4);
        }
        // The wheelset as WERAN checks it, its fields named as in the campaign.
        let probe = Scenario {
            wheelset: self.wheelset.clone(),
            ..Scenario::default()
        };
        if let Err(weran::ScenarioError::Invalid(errors)) = probe.validate(&RunLimits::default()) {
            for e in errors
                .into_iter()
                .filter(|e| e.path.starts_with("wheelset"))
            {
                c.push(e.path, e.message);
            }
        }
        if let Some(g) = &self.geometry {
            c.range("geometry.start_lat_deg", g.start_lat_deg, -85.0, 85.0);
            c.range("geometry.start_lon_deg", g.start_lon_deg, -180.0, 180.0);
            c.range("geometry.heading_deg", g.heading_deg, -360.0, 360.0);
        }
        if self.runs.is_empty() {
            c.push("runs", "needs at least one run");
        }
        for (i, r) in self.runs.iter().enumerate() {
            let p = format!("runs[{i}]");
            if !rfc3339_like(&r.recorded_at) {
                c.push(
                    format!("{p}.recorded_at"),
                    format!("{:?} is not an RFC 3339 date-time", r.recorded_at),
                );
            }
            let lo = c.range(format!("{p}.min_speed_kmh"), r.min_speed_kmh, 20.0, 250.0);
            let hi = c.range(format!("{p}.max_speed_kmh"), r.max_speed_kmh, 20.0, 250.0);
            if lo && hi && r.min_speed_kmh > r.max_speed_kmh {
                c.push(format!("{p}.min_speed_kmh"), "exceeds max_speed_kmh");
            }
            if c.range(
                format!("{p}.cruise_speed_kmh"),
                r.cruise_speed_kmh,
                20.0,
                250.0,
            ) && lo
                && hi
                && !(r.min_speed_kmh..=r.max_speed_kmh).contains(&r.cruise_speed_kmh)
            {
                c.push(
                    format!("{p}.cruise_speed_kmh"),
                    "outside [min_speed_kmh, max_speed_kmh]",
                );
            }
            c.range(
                format!("{p}.speed_spread_kmh"),
                r.speed_spread_kmh,
                0.0,
                100.0,
            );
            c.range(
                format!("{p}.speed_change_every_m"),
                r.speed_change_every_m,
                50.0,
                1e5,
            );
            c.positive(
                format!("{p}.max_acceleration_m_per_s2"),
                r.max_acceleration_m_per_s2,
                0.0,
                3.0,
            );
            c.range(
                format!("{p}.odometry_jitter_m"),
                r.odometry_jitter_m,
                0.0,
                5.0,
            );
            c.range(
                format!("{p}.odometry_drift_ppm"),
                r.odometry_drift_ppm,
                -1e5,
                1e5,
            );
            c.range(format!("{p}.lead_m"), r.lead_m, 5.0, 1000.0);
        }
        if c.errors.is_empty() {
            Ok(())
        } else {
            Err(SynthError::Invalid(c.errors))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Property: the default campaign is valid, and a campaign with several bad fields
    /// is rejected naming each of them.
    #[test]
    fn every_bad_field_is_named() {
        assert!(Campaign::default().validate().is_ok());
        let mut c = Campaign {
            length_m: -1.0,
            ..Campaign::default()
        };
        c.runs[0].cruise_speed_kmh = f64::NAN;
        c.recorder.noise_rms_m_per_s2 = -1.0;
        c.squats.push(SquatPlacement {
            depth_mm: 0.0,
            ..SquatPlacement::default()
        });
        c.track_sections.push(TrackSectionSpec {
            start_m: 0.0,
            ..TrackSectionSpec::default()
        });
        c.welds.push(WeldPlacement {
            position_m: 5000.0,
            ..WeldPlacement::default()
        });
        c.random_joints = Some(RandomJoints {
            dip_angle_mrad: [3.0, 1.0],
            ..RandomJoints::default()
        });
        c.random_welds = Some(RandomWelds {
            dip_fraction: 1.5,
            crown_length_mm: [20.0, 900.0],
            ..RandomWelds::default()
        });
        c.wheelset.model = weran::scenario::WheelsetModel::Table;
        let Err(SynthError::Invalid(errors)) = c.validate() else {
            panic!("accepted a bad campaign");
        };
        let paths: Vec<&str> = errors.iter().map(|e| e.path.as_str()).collect();
        for p in [
            "length_m",
            "runs[0].cruise_speed_kmh",
            "recorder.noise_rms_m_per_s2",
            "squats[0].depth_mm",
            "track_sections[1].start_m",
            "random_joints.dip_angle_mrad",
            "random_welds.dip_fraction",
            "random_welds.crown_length_mm[1]",
            "wheelset.table",
        ] {
            assert!(paths.contains(&p), "{p} not named in {paths:?}");
        }
        // With a valid length, a weld beyond it is named, and random defects that
        // cannot fit.
        c.length_m = 1000.0;
        c.random_joints = Some(RandomJoints {
            count: 41,
            ..RandomJoints::default()
        });
        let Err(SynthError::Invalid(errors)) = c.validate() else {
            panic!("accepted a bad campaign");
        };
        let paths: Vec<&str> = errors.iter().map(|e| e.path.as_str()).collect();
        for p in [
            "welds[0].position_m",
            "runs[0].cruise_speed_kmh",
            "random_joints.count",
        ] {
            assert!(paths.contains(&p), "{p} not named in {paths:?}");
        }
    }

    /// Property: unknown fields are refused with their JSON path.
    #[test]
    fn unknown_fields_are_refused_with_their_path() {
        let e = Campaign::from_json_str(r#"{"runs": [{"speed_kmh": 80}]}"#).expect_err("refused");
        let SynthError::Json { path, .. } = e else {
            panic!("not a JSON error: {e}");
        };
        assert!(path.starts_with("runs[0]"), "{path}");
    }
}
