//! Non-linear WERAN passages over the defects, placed into the linear signal.
//!
//! Defects on one rail closer than a window are simulated together. Each window is one
//! WERAN passage at the speed class of the crossing (the Green's functions depend on the
//! speed), over a track with the section's pads and mean sleeper spacing, the defect at
//! its true phase in its bay. The simulation's time axis is tied to the run's: sample m
//! of the passage is sample `k0 + m` of the recording. The rail surface of the passage is
//! the run's roughness *as the axle actually met it*, `z(s_axle(t(x)))`, so that the
//! roughness response inside the window is in phase with the linear signal around it;
//! the defects sit at the positions where the wheel meets them at the true crossing
//! times. The window is blended in with raised-cosine ramps.

use std::ops::ControlFlow;

use weran::GreenFunctions;
use weran::scenario::{
    ContactModelKind, RunLimits, Scenario, SurfaceSpec, ValidScenario, WheelsetSpec,
};
use weran::surface::{InsulatedJoint, MeasuredLines, Squat, Surface, Weld};

use crate::SynthError;
use crate::line::{Defect, Line, Shape, rail_index};
use crate::motion::Motion;

/// Window before the first defect of a cluster, m.
const BEFORE_M: f64 = 0.6;
/// Window after the last defect of a cluster (the impact rings on), m.
const AFTER_M: f64 = 1.0;
/// Run-in of each passage from static equilibrium, m.
const RUN_IN_M: f64 = 0.5;
/// Blend ramp at each end of a window, m.
const RAMP_M: f64 = 0.25;
/// Sampling of the roughness line handed to the passage, m.
const LINE_DX_M: f64 = 1e-4;

/// One passage to simulate: defects of one rail under one axle.
#[derive(Debug, Clone)]
pub struct Window {
    /// Vertical channel (index into the run's channels).
    pub channel: usize,
    /// Axle offset, m.
    pub offset_m: f64,
    /// Defect indices into [`Line::defects`].
    pub defects: Vec<usize>,
    /// Crossing time of the window's reference defect (the first), s.
    pub t_ref_s: f64,
    /// Track section of the reference defect.
    pub section: usize,
    /// Speed class, km/h.
    pub speed_kmh: f64,
}

/// Groups the defects of `rail` met by the axle at `offset_m` into windows.
pub fn plan_windows(
    line: &Line,
    motion: &Motion,
    rail: bundle::Rail,
    channel: usize,
    offset_m: f64,
    speed_class_kmh: f64,
) -> Vec<Window> {
    let mut hits: Vec<(f64, usize)> = line
        .defects
        .iter()
        .enumerate()
        .filter(|(_, d)| d.rail == rail)
        .filter_map(|(i, d)| motion.time_axle_at(d.position_m, offset_m).map(|t| (t, i)))
        .collect();
    hits.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out: Vec<Window> = Vec::new();
    for (t, i) in hits {
        let d = &line.defects[i];
        if let Some(w) = out.last_mut() {
            let last = &line.defects[*w.defects.last().unwrap_or(&i)];
            let gap = (d.position_m - last.position_m).abs()
                - 0.5 * (d.shape.extent_m() + last.shape.extent_m());
            if gap < BEFORE_M + AFTER_M {
                w.defects.push(i);
                continue;
            }
        }
        let v_kmh = motion.speed_at(t) * 3.6;
        out.push(Window {
            channel,
            offset_m,
            defects: vec![i],
            t_ref_s: t,
            section: line.section_index(d.position_m),
            speed_kmh: (v_kmh / speed_class_kmh).round().max(1.0) * speed_class_kmh,
        });
    }
    out
}

/// Longest wheel flight a passage may have, ms.
const MAX_FLIGHT_MS: f64 = 30.0;

/// What a window takes from the campaign's vehicle.
#[derive(Debug, Clone)]
pub struct Vehicle {
    /// Static wheel load, kN.
    pub static_load_kn: f64,
    /// Contact model of the passages.
    pub contact: ContactModelKind,
    /// The wheelset.
    pub wheelset: WheelsetSpec,
}

impl Vehicle {
    /// The campaign's in run `k` (its wheelset: [`crate::wheelsets::run_wheelset`]).
    pub fn of_run(c: &crate::campaign::Campaign, k: usize) -> Self {
        Self {
            static_load_kn: c.static_load_kn,
            contact: c.contact,
            wheelset: crate::wheelsets::run_wheelset(c, k),
        }
    }
}

/// The WERAN scenario of a window (surface set separately): the campaign's load,
/// contact and wheelset, the section's track, the class speed; the run covers
/// `[x_out, x_end]`.
pub fn window_scenario(
    line: &Line,
    w: &Window,
    vehicle: &Vehicle,
    x_out_m: f64,
    x_end_m: f64,
) -> Result<ValidScenario, SynthError> {
    let t = &line.sections[w.section].track;
    let mut sc = Scenario {
        speed_kmh: w.speed_kmh,
        static_load_kn: vehicle.static_load_kn,
        wheelset: vehicle.wheelset.clone(),
        ..Scenario::default()
    };
    sc.track.pad_stiffness_mn_per_m = t.pad_stiffness_n_per_m / 1e6;
    sc.track.sleeper_spacing_m = t.sleeper_spacing_m;
    sc.contact.model = vehicle.contact;
    sc.surface = SurfaceSpec {
        squats: Vec::new(),
        ..SurfaceSpec::default()
    };
    sc.run.start_m = x_out_m;
    sc.run.end_m = x_end_m;
    sc.run.run_in_m = RUN_IN_M;
    // A wheel can fly over a dipped joint at speed (a 3 mrad dip at 124 km/h: 5 ms);
    // the solver models the flight, and a campaign is not a place to refuse it.
    sc.run.max_loss_of_contact_ms = MAX_FLIGHT_MS;
    sc.validate(&RunLimits::default())
        .map_err(|e| SynthError::Model(format!("window scenario: {e}")))
}

/// A simulated window: ABA at the recording rate from run sample `k0`, and its blend
/// weights.
#[derive(Debug, Clone)]
pub struct Placed {
    /// Channel.
    pub channel: usize,
    /// First run sample.
    pub k0: i64,
    /// ABA, m/s².
    pub aba_m_per_s2: Vec<f64>,
    /// Blend weight per sample (raised-cosine ramps at both ends).
    pub weight: Vec<f64>,
}

/// Geometry of a window in the passage's coordinate `x` (m along the wheel's travel).
#[derive(Debug, Clone, Copy)]
pub struct WindowFrame {
    /// Output start, m.
    pub x_out_m: f64,
    /// Output end, m.
    pub x_end_m: f64,
    /// Passage speed, m/s.
    pub v_m_per_s: f64,
    /// Run sample at `x_out_m`.
    pub k0: i64,
    /// Recording rate, Hz.
    pub rate_hz: f64,
}

impl WindowFrame {
    /// Run time at which the passage's wheel is at `x`, s.
    pub fn time_at(&self, x: f64) -> f64 {
        self.k0 as f64 / self.rate_hz + (x - self.x_out_m) / self.v_m_per_s
    }
    /// Passage position at run time `t`, m.
    pub fn x_at(&self, t: f64) -> f64 {
        self.x_out_m + (t - self.k0 as f64 / self.rate_hz) * self.v_m_per_s
    }
}

/// Frames a window: the reference defect at its true bay phase (in the direction of
/// travel) in the passage's periodic track, the run sample grid aligned.
pub fn frame(
    line: &Line,
    motion: &Motion,
    w: &Window,
    run_index: usize,
    rate_hz: f64,
) -> WindowFrame {
    let forward = motion.travel_sign > 0.0;
    let first = &line.defects[w.defects[0]];
    let last = &line.defects[*w.defects.last().unwrap_or(&w.defects[0])];
    let ls = line.sections[w.section].track.sleeper_spacing_m;
    let x_ref = line.bay_phase(first.position_m, forward) * ls;
    let span = (last.position_m - first.position_m).abs();
    let half0 = 0.5 * first.shape_in_run(run_index).extent_m();
    let half1 = 0.5 * last.shape_in_run(run_index).extent_m();
    let v = w.speed_kmh / 3.6;
    let x_out = x_ref - half0 - BEFORE_M;
    let x_end = x_ref + span + half1 + AFTER_M;
    let k0 = ((w.t_ref_s - (x_ref - x_out) / v) * rate_hz).round() as i64;
    WindowFrame {
        x_out_m: x_out,
        x_end_m: x_end,
        v_m_per_s: v,
        k0,
        rate_hz,
    }
}

/// Runs one window's passage (see the module docs) and returns it placed.
#[allow(clippy::too_many_arguments)]
pub fn simulate_window(
    line: &Line,
    motion: &Motion,
    w: &Window,
    fr: &WindowFrame,
    sc: &mut ValidScenario,
    green: &GreenFunctions,
    run_index: usize,
    cancel: &(dyn Fn() -> bool + Sync),
) -> Result<Placed, SynthError> {
    let rail = line.defects[w.defects[0]].rail;
    // The 3D contact averages over its own patch; the Hertz point contact takes the
    // roughness the patch has already averaged (as the linear response around it does).
    let rough = match sc.contact_model {
        weran::contact3d::ContactModel::Hertz => &line.contact_roughness[rail_index(rail)],
        _ => &line.roughness[rail_index(rail)],
    };
    // Roughness as met by the axle, on the passage's axis.
    let (xa, xb) = (sc.x_start_m - 0.06, sc.x_end_m + 0.06);
    let n = ((xb - xa) / LINE_DX_M).ceil() as usize + 1;
    let heights: Vec<f64> = (0..n)
        .map(|i| {
            let x = xa + LINE_DX_M * i as f64;
            rough.at(motion.axle_at(fr.time_at(x), w.offset_m))
        })
        .collect();
    let mut surface = Surface {
        measured: vec![MeasuredLines {
            start_x_m: xa,
            spacing_m: LINE_DX_M,
            lateral_m: vec![0.0],
            heights_m: vec![heights],
        }],
        ..Surface::default()
    };
    for &i in &w.defects {
        let d: &Defect = &line.defects[i];
        let t = motion
            .time_axle_at(d.position_m, w.offset_m)
            .ok_or_else(|| SynthError::Model(format!("defect {} is not reached", d.id)))?;
        let xc = fr.x_at(t);
        match d.shape_in_run(run_index) {
            Shape::Squat {
                depth_m,
                length_m,
                width_m,
                lateral_m,
            } => surface.squats.push(Squat {
                depth_m,
                half_length_m: 0.5 * length_m,
                half_width_m: 0.5 * width_m,
                centre_x_m: xc,
                centre_y_m: lateral_m,
            }),
            Shape::Joint {
                gap_m,
                dip_angle_rad,
                dip_length_m,
            } => surface.joints.push(InsulatedJoint {
                gap_m,
                dip_angle_rad,
                dip_length_m,
                centre_x_m: xc,
            }),
            Shape::Weld { height_m, length_m } => surface.welds.push(Weld {
                height_m,
                length_m,
                centre_x_m: xc,
            }),
        }
    }
    sc.surface = surface;
    let progress = |_: f64| {
        if cancel() {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    };
    let sim = weran::sim::simulate_with(sc, green, &progress).map_err(|e| match e {
        weran::WeranError::Cancelled { .. } => SynthError::Cancelled,
        other => SynthError::Model(format!(
            "passage over {} ({} km/h): {other}",
            w.defects
                .iter()
                .map(|&i| line.defects[i].id.as_str())
                .collect::<Vec<_>>()
                .join(", "),
            w.speed_kmh
        )),
    })?;
    let aba = sim.recorded.aba_m_per_s2;
    let ramp = ((RAMP_M / fr.v_m_per_s) * fr.rate_hz).round().max(1.0) as usize;
    let len = aba.len();
    let weight = (0..len)
        .map(|m| {
            let e = m.min(len - 1 - m);
            if e >= ramp {
                1.0
            } else {
                0.5 - 0.5 * (std::f64::consts::PI * e as f64 / ramp as f64).cos()
            }
        })
        .collect();
    Ok(Placed {
        channel: w.channel,
        k0: fr.k0,
        aba_m_per_s2: aba,
        weight,
    })
}

/// Blends a placed window into a channel: `y ← y + w (y_nl − y)`.
pub fn blend(y: &mut [f64], p: &Placed) {
    for (m, (&a, &w)) in p.aba_m_per_s2.iter().zip(&p.weight).enumerate() {
        let k = p.k0 + m as i64;
        if k >= 0 && (k as usize) < y.len() {
            let v = &mut y[k as usize];
            *v += w * (a - *v);
        }
    }
}
