//! A simulated passage (a study case's ABA) as a labelled trip, so studies train the
//! classifier as campaigns and uploaded trips do (`docs/detection.md`, "Datasets").
//!
//! The case is one vertical channel of a vehicle running at the scenario's speed along
//! the scenario's track: sample `k` is at `t = k/fs` and over `x = run.start_m + v·t`
//! (the solver's series), and `x` is the chainage. Its ground truth is the scenario's
//! surface: each squat (at `(bay + position_in_bay)·L_s`), weld and insulated joint.
//! Its roughness is the scenario's; sensor noise (white, seeded per case) is added
//! as the dataset says.
//!
//! **Groups.** The line is named after the study and the scenario's surface
//! (`study-{id}-{hash}`): cases that differ only in speed, load, track or wheelset run
//! over one physical surface, so their passages share a group and stay in one fold.

use bundle::trajectory::{SmoothingParams, rail_side};
use bundle::{Axis, Channel, Defect, DefectKind, Fix, Orientation, Severity, Side, TripJson};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::DetectError;
use crate::channel::ChannelParams;
use crate::dataset::LabelledTrip;
use crate::features::half_span_s;
use crate::layout::TripLayout;

/// Spacing of the passage's position fixes, s (10 Hz, as the SMW's log).
const FIX_STEP_S: f64 = 0.1;
/// Allowance beyond the patch's reach for its rounding to whole samples, s.
const REACH_SLACK_S: f64 = 0.01;

/// One study case's recorded ABA and the scenario it was simulated from.
#[derive(Debug, Clone, Copy)]
pub struct SimulatedPassage<'a> {
    /// The study.
    pub study_id: i64,
    /// The case's index in its study.
    pub case_index: u32,
    /// The case's scenario (checked: it ran).
    pub scenario: &'a weran::Scenario,
    /// The recording rate of `aba_m_per_s2`, Hz.
    pub sample_rate_hz: f64,
    /// The ABA at the recording rate, m/s² (up), from `t = 0` at `run.start_m`.
    pub aba_m_per_s2: &'a [f32],
}

/// White sensor noise added to a simulated passage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorNoise {
    /// Rms, m/s².
    pub rms_m_per_s2: f64,
    /// Seed; each case draws its own stream from it.
    pub seed: u64,
}

/// A defect of a scenario's surface: kind, centre on the track (m), and for a squat
/// its depth, length and width (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceDefect {
    pub kind: DefectKind,
    pub x_m: f64,
    pub squat_size_m: Option<(f64, f64, f64)>,
}

/// Every squat, weld and insulated joint of `scenario`'s surface, in that order.
pub fn surface_defects(scenario: &weran::Scenario) -> Vec<SurfaceDefect> {
    let s = &scenario.surface;
    let spacing = scenario.track.sleeper_spacing_m;
    #[allow(clippy::cast_precision_loss)]
    let squats = s.squats.iter().map(|q| SurfaceDefect {
        kind: DefectKind::Squat,
        x_m: (q.bay as f64 + q.position_in_bay) * spacing,
        squat_size_m: Some((q.depth_mm / 1e3, q.length_mm / 1e3, q.width_mm / 1e3)),
    });
    let welds = s.welds.iter().map(|w| SurfaceDefect {
        kind: DefectKind::Weld,
        x_m: w.position_m,
        squat_size_m: None,
    });
    let joints = s.joints.iter().map(|j| SurfaceDefect {
        kind: DefectKind::InsulatedJoint,
        x_m: j.position_m,
        squat_size_m: None,
    });
    squats.chain(welds).chain(joints).collect()
}

/// Signal a passage needs on each side of its defect's centre at `speed_m_per_s`, s:
/// the patch's half span around a peak that may lie up to the passage radius away.
pub fn passage_context_s(speed_m_per_s: f64, params: &ChannelParams) -> f64 {
    half_span_s() + params.passage_radius_m / speed_m_per_s + REACH_SLACK_S
}

/// Why `scenario`'s passage would give no labelled patch: no defect on its surface, or
/// a defect with too little of the run on either side. Empty when every defect gives
/// one.
pub fn context_issues(scenario: &weran::Scenario, params: &ChannelParams) -> Vec<String> {
    let defects = surface_defects(scenario);
    if defects.is_empty() {
        return vec!["its surface has no squat, weld or joint: nothing to label".into()];
    }
    let v = scenario.speed_kmh / 3.6;
    let need_m = passage_context_s(v, params) * v;
    let (a, b) = (scenario.run.start_m, scenario.run.end_m);
    defects
        .iter()
        .filter(|d| d.x_m - a < need_m || b - d.x_m < need_m)
        .map(|d| {
            format!(
                "the {} at x = {:.3} m needs {need_m:.1} m of run on each side at {:.0} km/h \
                 (run.start_m <= {:.1}, run.end_m >= {:.1}); the run is {a} .. {b} m",
                d.kind.name(),
                d.x_m,
                scenario.speed_kmh,
                d.x_m - need_m,
                d.x_m + need_m,
            )
        })
        .collect()
}

/// The line of `study_id`'s cases over `scenario`'s surface (module docs).
fn line_of(study_id: i64, scenario: &weran::Scenario) -> Result<String, DetectError> {
    let surface = serde_json::to_vec(&scenario.surface)
        .map_err(|e| DetectError::Dataset(format!("study {study_id}: surface: {e}")))?;
    let hash = crate::dataset::stable_hash(&[b"surface", &surface]);
    Ok(format!("study-{study_id}-{hash:016x}"))
}

/// `p` as a labelled trip with one vertical channel, and that channel's samples with
/// `noise` added. Refused when a defect lacks the context a patch needs.
pub fn labelled_trip(
    p: &SimulatedPassage<'_>,
    noise: SensorNoise,
    params: &ChannelParams,
) -> Result<(LabelledTrip, Vec<f32>), DetectError> {
    let sc = p.scenario;
    let case = format!("study {} case {}", p.study_id, p.case_index);
    if let Some(issue) = context_issues(sc, params).first() {
        return Err(DetectError::Dataset(format!("{case}: {issue}")));
    }
    let fs = p.sample_rate_hz;
    if !(fs.is_finite() && fs > 0.0) || p.aba_m_per_s2.is_empty() {
        return Err(DetectError::Dataset(format!("{case}: no recorded ABA")));
    }
    #[allow(clippy::cast_precision_loss)]
    let duration_s = p.aba_m_per_s2.len() as f64 / fs;
    let v = sc.speed_kmh / 3.6;
    let line = line_of(p.study_id, sc)?;
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let n_fixes = (duration_s / FIX_STEP_S).ceil() as u64 + 1;
    #[allow(clippy::cast_precision_loss)]
    let fixes: Vec<Fix> = (0..n_fixes)
        .map(|i| {
            let t_s = i as f64 * FIX_STEP_S;
            Fix {
                t_s,
                line: line.clone(),
                chainage_m: sc.run.start_m + v * t_s,
                speed_m_s: v,
                track: None,
                lat_deg: None,
                lon_deg: None,
            }
        })
        .collect();
    let side = Side::Left;
    let trip = TripJson {
        format: bundle::FORMAT.into(),
        vehicle: "WERAN".into(),
        recorded_at: String::new(),
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        sample_rate_hz: fs.round() as u32,
        orientation: Orientation::Forward,
        channels: vec![Channel {
            name: "aba_v".into(),
            axle: 1,
            side,
            axis: Axis::Vertical,
            offset_m: 0.0,
            unit: "m/s^2".into(),
            scale: 1.0,
        }],
        notes: None,
    };
    // The fixes run towards increasing chainage with the forward end leading.
    let rail = rail_side(side, true);
    let defects = surface_defects(sc)
        .into_iter()
        .enumerate()
        .map(|(i, d)| Defect {
            id: format!("case{}-{i}", p.case_index),
            line: line.clone(),
            chainage_m: d.x_m,
            rail,
            kind: d.kind,
            severity: d
                .squat_size_m
                .map(|(depth, length, _)| Severity::of_squat(depth, length)),
            depth_m: d.squat_size_m.map(|s| s.0),
            length_m: d.squat_size_m.map(|s| s.1),
            width_m: d.squat_size_m.map(|s| s.2),
        })
        .collect();
    let layout = TripLayout::new(&trip, &fixes, duration_s, SmoothingParams::default())?;
    let mut rng = ChaCha8Rng::seed_from_u64(synth::stream_seed(
        noise.seed,
        &format!("study {} sensor noise", p.study_id),
        u64::from(p.case_index),
    ));
    let sigma = noise.rms_m_per_s2;
    #[allow(clippy::cast_possible_truncation)]
    let x = p
        .aba_m_per_s2
        .iter()
        .map(|&a| (f64::from(a) + sigma * synth::line::gauss(&mut rng)) as f32)
        .collect();
    Ok((LabelledTrip::generated(layout, defects, fs), x))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Class;
    use crate::candidates::ScreenParams;
    use crate::dataset::{TrainingSet, defect_group};

    const FS: f64 = 20_000.0;

    /// A squat in bay 4 at mid-bay (x = 2.7 m), run from −30 to 45 m at `speed_kmh`.
    fn scenario(speed_kmh: f64, depth_mm: f64) -> weran::Scenario {
        let mut sc: weran::Scenario = serde_json::from_value(serde_json::json!({
            "speed_kmh": speed_kmh,
            "run": {"start_m": -30.0, "end_m": 45.0},
            "surface": {"squats": [{"depth_mm": depth_mm, "length_mm": 40, "width_mm": 30,
                                    "bay": 4, "position_in_bay": 0.5}],
                        "welds": [{"height_mm": 0.2, "length_mm": 40, "position_m": 12.0}]}
        }))
        .expect("scenario");
        sc.surface.joints.clear();
        sc
    }

    /// The ABA of the run: quiet, with a decaying 800 Hz burst of 300 m/s² where the
    /// wheel is over the squat.
    fn aba(sc: &weran::Scenario) -> Vec<f32> {
        let v = sc.speed_kmh / 3.6;
        let n = ((sc.run.end_m - sc.run.start_m) / v * FS) as usize;
        let t_d = (2.7 - sc.run.start_m) / v;
        (0..n)
            .map(|k| {
                let t = k as f64 / FS - t_d;
                if t < 0.0 {
                    0.0
                } else {
                    (300.0 * (-t / 0.004).exp() * (2.0 * std::f64::consts::PI * 800.0 * t).sin())
                        as f32
                }
            })
            .collect()
    }

    fn passage<'a>(sc: &'a weran::Scenario, x: &'a [f32], case: u32) -> SimulatedPassage<'a> {
        SimulatedPassage {
            study_id: 7,
            case_index: case,
            scenario: sc,
            sample_rate_hz: FS,
            aba_m_per_s2: x,
        }
    }

    const NOISE: SensorNoise = SensorNoise {
        rms_m_per_s2: 0.3,
        seed: 11,
    };

    /// Truth: x = (bay + position_in_bay)·L_s, and the weld's and joint's positions.
    #[test]
    fn the_surface_defects_are_where_the_scenario_puts_them() {
        let mut sc = scenario(80.0, 0.5);
        sc.surface.joints = vec![weran::scenario::JointSpec {
            position_m: -3.0,
            ..Default::default()
        }];
        let d = surface_defects(&sc);
        assert_eq!(d.len(), 3);
        assert_eq!(d[0].kind, DefectKind::Squat);
        assert!((d[0].x_m - 2.7).abs() < 1e-12, "{}", d[0].x_m);
        assert_eq!(d[0].squat_size_m, Some((0.5e-3, 40e-3, 30e-3)));
        assert_eq!((d[1].kind, d[1].x_m), (DefectKind::Weld, 12.0));
        assert_eq!((d[2].kind, d[2].x_m), (DefectKind::InsulatedJoint, -3.0));
    }

    /// Truth: t = (x − run.start_m)/v for the passage over each defect, the chainage
    /// start + v·t under the axle, the severity of the spec's definition.
    #[test]
    fn a_passage_is_placed_on_its_track_at_its_speed() {
        let sc = scenario(100.0, 0.5);
        let x = aba(&sc);
        let params = ChannelParams::default();
        let (trip, _) = labelled_trip(&passage(&sc, &x, 0), NOISE, &params).expect("trip");
        let v = 100.0 / 3.6;
        let passages = trip.layout.passages(0, &trip.defects);
        assert_eq!(passages.len(), 2, "{passages:?}");
        for p in &passages {
            let want = (trip.defects[p.defect].chainage_m + 30.0) / v;
            assert!((p.t_s - want).abs() < 1e-3, "{} vs {want}", p.t_s);
            assert!((p.speed_m_per_s - v).abs() < 1e-9);
        }
        for t in [0.5, 1.0, 2.0] {
            let place = trip.layout.place(0, t).expect("on the line");
            assert!(
                (place.chainage_m - (-30.0 + v * t)).abs() < 1e-6,
                "{place:?}"
            );
            assert_eq!(place.rail, trip.defects[0].rail);
        }
        assert_eq!(trip.defects[0].severity, Some(Severity::Moderate));
        assert_eq!(trip.defects[1].severity, None);
    }

    /// Truth: the noise's rms (its estimate's standard error is σ/√(2N), 0.4 % here),
    /// a seeded stream per case.
    #[test]
    fn sensor_noise_has_its_rms_and_a_stream_per_case() {
        let sc = scenario(80.0, 0.5);
        let x = aba(&sc);
        let params = ChannelParams::default();
        let (_, a) = labelled_trip(&passage(&sc, &x, 0), NOISE, &params).expect("trip");
        let diff: Vec<f64> = a
            .iter()
            .zip(&x)
            .map(|(n, c)| f64::from(*n) - f64::from(*c))
            .collect();
        #[allow(clippy::cast_precision_loss)]
        let rms = (diff.iter().map(|d| d * d).sum::<f64>() / diff.len() as f64).sqrt();
        assert!((rms / 0.3 - 1.0).abs() < 0.02, "rms {rms}");
        let (_, again) = labelled_trip(&passage(&sc, &x, 0), NOISE, &params).expect("trip");
        assert!(a == again, "reproducible");
        let (_, other) = labelled_trip(&passage(&sc, &x, 1), NOISE, &params).expect("trip");
        assert!(a != other, "another case draws another stream");
    }

    /// Truth: the patch's reach (`passage_context_s`). A run too short on either side is
    /// refused naming the defect, a surface without defects too; the long run is not.
    #[test]
    fn a_passage_without_the_context_of_a_patch_is_refused() {
        let params = ChannelParams::default();
        let mut sc = scenario(80.0, 0.5);
        assert!(context_issues(&sc, &params).is_empty());
        let need_m = passage_context_s(80.0 / 3.6, &params) * 80.0 / 3.6;
        assert!(need_m > 20.0 && need_m < 30.0, "{need_m}");
        sc.run.end_m = 12.0 + need_m - 0.5;
        let issues = context_issues(&sc, &params);
        assert_eq!(issues.len(), 1, "{issues:?}");
        assert!(issues[0].contains("weld at x = 12.000"), "{issues:?}");
        let x = aba(&sc);
        let err = labelled_trip(&passage(&sc, &x, 3), NOISE, &params).expect_err("short");
        assert!(err.to_string().contains("study 7 case 3"), "{err}");
        sc.surface.squats.clear();
        sc.surface.welds.clear();
        assert!(context_issues(&sc, &params)[0].contains("nothing to label"));
    }

    /// A case's squat is one `squat` row; cases over one surface at other speeds share
    /// its group, another surface has its own.
    #[test]
    fn a_cases_squat_is_a_labelled_squat_patch_grouped_by_its_surface() {
        let params = ChannelParams::default();
        let sc = scenario(80.0, 0.5);
        let x = aba(&sc);
        let mut set = TrainingSet::new();
        set.add_simulated_passage(
            &passage(&sc, &x, 0),
            NOISE,
            ScreenParams::default(),
            &params,
        )
        .expect("added");
        assert_eq!(set.rows_per_class()[Class::Squat.index()], 1);
        let group = |sc: &weran::Scenario| {
            let x = aba(sc);
            let (trip, _) = labelled_trip(&passage(sc, &x, 0), NOISE, &params).expect("trip");
            defect_group(&trip.defects[0])
        };
        assert_eq!(group(&sc), group(&scenario(100.0, 0.5)));
        assert_ne!(group(&sc), group(&scenario(80.0, 0.9)));
    }
}
