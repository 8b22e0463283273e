//! Parsing a campaign file and checking it before any work, naming every offending
//! field by its JSON path.

use weran::FieldError;
use weran::scenario::{RunLimits, Scenario};

use super::{CAMPAIGN_FORMAT, Campaign, MAX_LENGTH_M};
use crate::SynthError;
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
        if let Some(v) = &self.wheelset_variation {
            c.pair(
                "wheelset_variation.frequency_factor",
                v.frequency_factor,
                0.5,
                2.0,
            );
            c.pair(
                "wheelset_variation.damping_factor",
                v.damping_factor,
                0.1,
                5.0,
            );
            c.pair(
                "wheelset_variation.unsprung_mass_per_wheel_kg",
                v.unsprung_mass_per_wheel_kg,
                100.0,
                5000.0,
            );
            if self.wheelset.model == weran::scenario::WheelsetModel::Rigid {
                c.push(
                    "wheelset_variation",
                    "a rigid wheel has no modes to vary: give wheelset.model \"smw_like\" or \"table\"",
                );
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
    use crate::SynthError;
    use crate::campaign::*;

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
        c.wheelset_variation = Some(crate::campaign::WheelsetVariation {
            frequency_factor: [1.2, 0.9],
            damping_factor: [0.5, 9.0],
            unsprung_mass_per_wheel_kg: [f64::NAN, 1000.0],
        });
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
            "wheelset_variation.frequency_factor",
            "wheelset_variation.damping_factor[1]",
            "wheelset_variation.unsprung_mass_per_wheel_kg[0]",
        ] {
            assert!(paths.contains(&p), "{p} not named in {paths:?}");
        }
        let rigid = Campaign {
            wheelset: weran::scenario::WheelsetSpec {
                model: weran::scenario::WheelsetModel::Rigid,
                ..Default::default()
            },
            wheelset_variation: Some(crate::campaign::WheelsetVariation {
                frequency_factor: [0.9, 1.1],
                damping_factor: [1.0, 1.0],
                unsprung_mass_per_wheel_kg: [900.0, 900.0],
            }),
            ..Campaign::default()
        };
        let Err(SynthError::Invalid(errors)) = rigid.validate() else {
            panic!("accepted a rigid wheel with a variation");
        };
        assert_eq!(errors.len(), 1, "{errors:?}");
        assert_eq!(errors[0].path, "wheelset_variation");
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
