//! The simulated line section: track sections, the sleeper layout, both rails' roughness
//! and the defects, in the section coordinate `s` (m from the section start, increasing
//! with km). Built once per campaign; every run drives over the same line.

use bundle::Rail;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use weran::scenario::{RunLimits, Scenario};
use weran::surface::{ISO3095_LIMIT, wheel_filter};
use weran::track::TrackParams;

use crate::campaign::Campaign;
use crate::roughness::{LevelEnvelope, PROFILE_DX_M, RoughnessProfile, contact_filter, synthesize};
use crate::{SynthError, stream_seed};

/// Margin of the line model beyond the farthest axle position, m.
const MARGIN_M: f64 = 10.0;

/// One track section, SI.
#[derive(Debug, Clone, PartialEq)]
pub struct Section {
    /// Start, m.
    pub start_m: f64,
    /// Track parameters (pad stiffness and mean sleeper spacing from the campaign, the
    /// rest the seed paper's defaults).
    pub track: TrackParams,
}

/// A defect's geometry, SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Squat (seed Eq. 1).
    Squat {
        /// Depth, m.
        depth_m: f64,
        /// Length along the rail, m.
        length_m: f64,
        /// Width across, m.
        width_m: f64,
        /// Lateral offset of the centre, m.
        lateral_m: f64,
    },
    /// Dipped insulated joint.
    Joint {
        /// Gap, m.
        gap_m: f64,
        /// Dip angle, rad.
        dip_angle_rad: f64,
        /// Dip length each side, m.
        dip_length_m: f64,
    },
    /// Weld hump (height > 0) or dip.
    Weld {
        /// Peak height, m.
        height_m: f64,
        /// Length, m.
        length_m: f64,
    },
}

impl Shape {
    /// Length of rail the shape occupies, m.
    pub fn extent_m(&self) -> f64 {
        match *self {
            Shape::Squat { length_m, .. } | Shape::Weld { length_m, .. } => length_m,
            Shape::Joint { dip_length_m, .. } => 2.0 * dip_length_m,
        }
    }
}

/// A defect on one rail with its growth per run.
#[derive(Debug, Clone, PartialEq)]
pub struct Defect {
    /// Identifier in `defects.csv`.
    pub id: String,
    /// Centre, m.
    pub position_m: f64,
    /// Rail.
    pub rail: Rail,
    /// Geometry in the first run.
    pub shape: Shape,
    /// Squat depth added per run, m.
    pub depth_growth_m: f64,
    /// Squat length added per run, m.
    pub length_growth_m: f64,
}

impl Defect {
    /// Geometry in run `k` (0-based).
    pub fn shape_in_run(&self, k: usize) -> Shape {
        match self.shape {
            Shape::Squat {
                depth_m,
                length_m,
                width_m,
                lateral_m,
            } => Shape::Squat {
                depth_m: depth_m + k as f64 * self.depth_growth_m,
                length_m: length_m + k as f64 * self.length_growth_m,
                width_m,
                lateral_m,
            },
            other => other,
        }
    }
}

/// The line: sections, sleepers, rails, defects.
#[derive(Debug, Clone)]
pub struct Line {
    /// Section length, m.
    pub length_m: f64,
    /// Track sections by start.
    pub sections: Vec<Section>,
    /// Sleeper positions, ascending, m.
    pub sleepers_m: Vec<f64>,
    /// Roughness of the left and right rail (the ground truth).
    pub roughness: [RoughnessProfile; 2],
    /// The same after the contact-patch filter (`roughness::contact_filter` at the static
    /// load's Hertz patch): what the Hertz passages take, whose point contact does not
    /// average over the patch itself. The 3D contact takes the ground truth.
    pub contact_roughness: [RoughnessProfile; 2],
    /// The contact-filtered roughness after the geometric wheel filter (what a point
    /// contact on the wheel-centre path meets): the input of the linear model, as the
    /// Hertz passages filter theirs.
    pub effective_roughness: [RoughnessProfile; 2],
    /// The Hertz patch's semi-axis along the rail at the static load, m.
    pub contact_semi_axis_m: f64,
    /// Defects, sorted by position.
    pub defects: Vec<Defect>,
}

/// The Hertz semi-axis along the rail of the default wheel and rail at `static_load_kn`.
fn contact_semi_axis_m(static_load_kn: f64) -> Result<f64, SynthError> {
    let sc = Scenario {
        static_load_kn,
        ..Scenario::default()
    }
    .validate(&RunLimits::default())
    .map_err(|e| SynthError::Model(format!("the default contact at {static_load_kn} kN: {e}")))?;
    Ok(sc.hertz.semi_axes_m(sc.static_load_n).0)
}

/// Index of a rail in [`Line::roughness`].
pub fn rail_index(r: Rail) -> usize {
    match r {
        Rail::Left => 0,
        Rail::Right => 1,
    }
}

impl Line {
    /// Builds the line of a validated campaign.
    pub fn build(c: &Campaign) -> Result<Self, SynthError> {
        let lead = c.runs.iter().map(|r| r.lead_m).fold(0.0, f64::max) + 2.0;
        let (s0, s1) = (-lead - MARGIN_M, c.length_m + lead + MARGIN_M);
        let sections: Vec<Section> = c
            .track_sections
            .iter()
            .map(|t| Section {
                start_m: t.start_m,
                track: TrackParams {
                    pad_stiffness_n_per_m: t.pad_stiffness_mn_per_m * 1e6,
                    sleeper_spacing_m: t.sleeper_spacing_m,
                    ..TrackParams::default()
                },
            })
            .collect();
        // Sleepers: each bay its section's spacing plus a seeded jitter (clamped at 3σ).
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(c.seed, "sleepers", 0));
        let sigma = c.sleeper_spacing_jitter_mm * 1e-3;
        let mut sleepers_m = vec![s0];
        let mut x = s0;
        while x < s1 {
            let ls = section_at(&sections, x).track.sleeper_spacing_m;
            let j = (gauss(&mut rng) * sigma).clamp(-3.0 * sigma, 3.0 * sigma);
            x += ls + j;
            sleepers_m.push(x);
        }
        let bands: Vec<(f64, f64)> = match &c.roughness.spectrum {
            Some(b) => b
                .iter()
                .map(|b| (b.wavelength_mm * 1e-3, b.level_db + c.roughness.offset_db))
                .collect(),
            None => ISO3095_LIMIT
                .iter()
                .map(|&(l, db)| (l, db + c.roughness.offset_db))
                .collect(),
        };
        let n = ((s1 - s0) / PROFILE_DX_M).ceil() as usize + 1;
        let roughness = [0u64, 1].map(|r| {
            let env = LevelEnvelope::new(
                stream_seed(c.seed, "roughness-level", r),
                s0,
                s1 - s0,
                c.roughness.level_variation_length_m,
                c.roughness.level_variation_db,
            );
            synthesize(
                &bands,
                stream_seed(c.seed, "roughness", r),
                s0,
                n,
                Some(&env),
            )
        });
        let radius = c.wheelset.radius_m;
        let contact_semi_axis_m = contact_semi_axis_m(c.static_load_kn)?;
        let contact_roughness =
            [0, 1].map(|r: usize| contact_filter(&roughness[r], contact_semi_axis_m));
        let effective_roughness = [0, 1].map(|r: usize| {
            let p = &contact_roughness[r];
            let z: Vec<f64> = p.z_m.iter().map(|&v| f64::from(v)).collect();
            RoughnessProfile {
                z_m: wheel_filter(&z, p.dx_m, radius)
                    .into_iter()
                    .map(|v| v as f32)
                    .collect(),
                ..p.clone()
            }
        });
        Ok(Self {
            length_m: c.length_m,
            sections,
            sleepers_m,
            roughness,
            contact_roughness,
            effective_roughness,
            contact_semi_axis_m,
            defects: place_defects(c)?,
        })
    }

    /// Index of the section containing `s`.
    pub fn section_index(&self, s: f64) -> usize {
        self.sections
            .partition_point(|t| t.start_m <= s)
            .saturating_sub(1)
    }

    /// Bay phase at `s` seen in the direction of travel: fraction of the bay from the
    /// sleeper the wheel passed last (`forward`: towards increasing s).
    pub fn bay_phase(&self, s: f64, forward: bool) -> f64 {
        let k = self
            .sleepers_m
            .partition_point(|&x| x <= s)
            .clamp(1, self.sleepers_m.len() - 1);
        let (a, b) = (self.sleepers_m[k - 1], self.sleepers_m[k]);
        let phi = ((s - a) / (b - a)).clamp(0.0, 1.0);
        if forward { phi } else { 1.0 - phi }
    }
}

fn section_at(sections: &[Section], s: f64) -> &Section {
    let i = sections
        .partition_point(|t| t.start_m <= s)
        .saturating_sub(1);
    &sections[i]
}

/// A standard normal variate (Box–Muller).
pub fn gauss(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

fn place_defects(c: &Campaign) -> Result<Vec<Defect>, SynthError> {
    let mut out = Vec::new();
    for (i, s) in c.squats.iter().enumerate() {
        out.push(Defect {
            id: s.id.clone().unwrap_or_else(|| format!("S{:03}", i + 1)),
            position_m: s.position_m,
            rail: s.rail,
            shape: Shape::Squat {
                depth_m: s.depth_mm * 1e-3,
                length_m: s.length_mm * 1e-3,
                width_m: s.width_mm * 1e-3,
                lateral_m: s.lateral_offset_mm * 1e-3,
            },
            depth_growth_m: s.depth_growth_mm_per_run * 1e-3,
            length_growth_m: s.length_growth_mm_per_run * 1e-3,
        });
    }
    for (i, j) in c.joints.iter().enumerate() {
        let id = j.id.clone().unwrap_or_else(|| format!("J{:03}", i + 1));
        for (rail, suffix) in [(Rail::Left, "L"), (Rail::Right, "R")] {
            out.push(Defect {
                id: format!("{id}{suffix}"),
                position_m: j.position_m,
                rail,
                shape: Shape::Joint {
                    gap_m: j.gap_mm * 1e-3,
                    dip_angle_rad: j.dip_angle_mrad * 1e-3,
                    dip_length_m: j.dip_length_m,
                },
                depth_growth_m: 0.0,
                length_growth_m: 0.0,
            });
        }
    }
    for (i, w) in c.welds.iter().enumerate() {
        out.push(Defect {
            id: w.id.clone().unwrap_or_else(|| format!("W{:03}", i + 1)),
            position_m: w.position_m,
            rail: w.rail,
            shape: Shape::Weld {
                height_m: w.height_mm * 1e-3,
                length_m: w.length_mm * 1e-3,
            },
            depth_growth_m: 0.0,
            length_growth_m: 0.0,
        });
    }
    // Random defects: joints first (they cut both rails), then welds, then squats, each
    // from its own seeded stream, so adding one kind leaves the others' draws alone.
    if let Some(rj) = &c.random_joints {
        place_random(
            &mut out,
            c,
            "random_joints",
            rj.count,
            rj.min_spacing_m,
            |rng, pos, n| {
                let (gap, angle, dip) = (
                    uniform(rng, rj.gap_mm) * 1e-3,
                    uniform(rng, rj.dip_angle_mrad) * 1e-3,
                    uniform(rng, rj.dip_length_m),
                );
                [(Rail::Left, "L"), (Rail::Right, "R")]
                    .map(|(rail, suffix)| Defect {
                        id: format!("RJ{n:03}{suffix}"),
                        position_m: pos,
                        rail,
                        shape: Shape::Joint {
                            gap_m: gap,
                            dip_angle_rad: angle,
                            dip_length_m: dip,
                        },
                        depth_growth_m: 0.0,
                        length_growth_m: 0.0,
                    })
                    .to_vec()
            },
        )?;
    }
    if let Some(rw) = &c.random_welds {
        place_random(
            &mut out,
            c,
            "random_welds",
            rw.count,
            rw.min_spacing_m,
            |rng, pos, n| {
                let rail = random_rail(rng);
                let dip = rng.random_bool(rw.dip_fraction);
                let height = uniform(rng, rw.height_mm) * 1e-3;
                let length = if dip {
                    uniform(rng, rw.dip_length_mm)
                } else {
                    uniform(rng, rw.crown_length_mm)
                } * 1e-3;
                vec![Defect {
                    id: format!("RW{n:03}"),
                    position_m: pos,
                    rail,
                    shape: Shape::Weld {
                        height_m: if dip { -height } else { height },
                        length_m: length,
                    },
                    depth_growth_m: 0.0,
                    length_growth_m: 0.0,
                }]
            },
        )?;
    }
    if let Some(rq) = &c.random_squats {
        place_random(
            &mut out,
            c,
            "random_squats",
            rq.count,
            rq.min_spacing_m,
            |rng, pos, n| {
                let rail = random_rail(rng);
                let depth = uniform(rng, rq.depth_mm) * 1e-3;
                let length = uniform(rng, rq.length_mm) * 1e-3;
                let width = (length * uniform(rng, rq.width_ratio)).clamp(5e-3, 80e-3);
                let growth = uniform(rng, rq.depth_growth_mm_per_run) * 1e-3;
                vec![Defect {
                    id: format!("R{n:03}"),
                    position_m: pos,
                    rail,
                    shape: Shape::Squat {
                        depth_m: depth,
                        length_m: length,
                        width_m: width,
                        lateral_m: 0.0,
                    },
                    depth_growth_m: growth,
                    length_growth_m: 0.0,
                }]
            },
        )?;
    }
    out.sort_by(|a, b| a.position_m.total_cmp(&b.position_m).then(a.id.cmp(&b.id)));
    Ok(out)
}

/// A draw from `[r[0], r[1]]` (`r[0]` when the range is empty).
fn uniform(rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
    if r[1] > r[0] {
        rng.random_range(r[0]..=r[1])
    } else {
        r[0]
    }
}

fn random_rail(rng: &mut ChaCha8Rng) -> Rail {
    if rng.random_bool(0.5) {
        Rail::Left
    } else {
        Rail::Right
    }
}

/// Places `count` defects made by `make(rng, position, number)` at uniform random
/// positions, kept clear of the section ends by one spacing and of the defects already
/// in `out` on the same rails by `min_spacing_m`. The draws come from the stream named
/// after `path` (`random_welds` → `random-welds`); `path.count` is named when they do
/// not fit in `100·count + 100` draws.
fn place_random(
    out: &mut Vec<Defect>,
    c: &Campaign,
    path: &str,
    count: usize,
    min_spacing_m: f64,
    mut make: impl FnMut(&mut ChaCha8Rng, f64, usize) -> Vec<Defect>,
) -> Result<(), SynthError> {
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(c.seed, &path.replace('_', "-"), 0));
    let mut placed = 0;
    let mut tries = 0;
    while placed < count && tries < 100 * count + 100 {
        tries += 1;
        let pos = rng.random_range(min_spacing_m..=(c.length_m - min_spacing_m).max(min_spacing_m));
        let candidate = make(&mut rng, pos, placed + 1);
        let clear = candidate.iter().all(|d| {
            !out.iter()
                .any(|o| o.rail == d.rail && (o.position_m - pos).abs() < min_spacing_m)
        });
        if clear {
            placed += 1;
            out.extend(candidate);
        }
    }
    if placed < count {
        return Err(SynthError::Invalid(vec![crate::FieldError {
            path: format!("{path}.count"),
            message: format!(
                "only {placed} of {count} {} fit {min_spacing_m} m apart between the other defects",
                path.trim_start_matches("random_")
            ),
        }]));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::campaign::{RandomJoints, RandomSquats, RandomWelds};

    /// Property: random defects come in the numbers asked, inside their ranges, a joint
    /// in both rails at one place, every pair on a rail at least its spacing apart, and
    /// the same draws from the same seed.
    #[test]
    fn random_defects_keep_their_ranges_and_spacing() {
        let c = Campaign {
            length_m: 2000.0,
            random_joints: Some(RandomJoints {
                count: 6,
                ..RandomJoints::default()
            }),
            random_welds: Some(RandomWelds {
                count: 20,
                ..RandomWelds::default()
            }),
            random_squats: Some(RandomSquats {
                count: 30,
                min_spacing_m: 20.0,
                ..RandomSquats::default()
            }),
            ..Campaign::default()
        };
        c.validate().expect("valid");
        let d = place_defects(&c).expect("placed");
        assert_eq!(d, place_defects(&c).expect("placed"), "not reproducible");
        let rj = c.random_joints.as_ref().expect("joints");
        let rw = c.random_welds.as_ref().expect("welds");
        let inside = |v: f64, r: [f64; 2]| v >= r[0] - 1e-12 && v <= r[1] + 1e-12;
        let (mut joints, mut welds, mut squats, mut dips) = (0, 0, 0, 0);
        for x in &d {
            match x.shape {
                Shape::Joint {
                    gap_m,
                    dip_angle_rad,
                    dip_length_m,
                } => {
                    joints += 1;
                    assert!(inside(gap_m * 1e3, rj.gap_mm));
                    assert!(inside(dip_angle_rad * 1e3, rj.dip_angle_mrad));
                    assert!(inside(dip_length_m, rj.dip_length_m));
                    let other = d
                        .iter()
                        .filter(|o| (o.position_m - x.position_m).abs() < 1e-12 && o.rail != x.rail)
                        .count();
                    assert_eq!(other, 1, "joint {} not in both rails", x.id);
                }
                Shape::Weld { height_m, length_m } => {
                    welds += 1;
                    assert!(inside(height_m.abs() * 1e3, rw.height_mm));
                    let lengths = if height_m < 0.0 {
                        dips += 1;
                        rw.dip_length_mm
                    } else {
                        rw.crown_length_mm
                    };
                    assert!(inside(length_m * 1e3, lengths), "{}", x.id);
                }
                Shape::Squat { .. } => squats += 1,
            }
        }
        assert_eq!((joints, welds, squats), (12, 20, 30));
        assert!(
            (3..=17).contains(&dips),
            "{dips} dips of 20 at a fraction of 0.5"
        );
        for (i, a) in d.iter().enumerate() {
            for b in &d[i + 1..] {
                let gap = (a.position_m - b.position_m).abs();
                assert!(
                    a.rail != b.rail || gap >= 20.0,
                    "{} and {} {gap:.1} m apart",
                    a.id,
                    b.id
                );
            }
        }
    }
}
