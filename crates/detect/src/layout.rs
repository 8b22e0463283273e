//! A trip's channels on the line: speed, the place under an axle at a time, and
//! when an axle passes a known defect (`shared/spec/detection.md`, step 1).
//!
//! Positions come from the smoothed trajectory of `bundle::trajectory` (a
//! speed-consistent fit over ±2 s of fixes), moved by the channel's axle offset
//! along the vehicle's heading; the rail is the one under the channel's side
//! (`bundle::trajectory::rail_side`). The speed is the odometer's, interpolated
//! linearly between fixes.

use bundle::trajectory::{SmoothingParams, Trajectory, rail_side};
use bundle::{Axis, Channel, Defect, Fix, Orientation, Rail, TripJson};
use serde::Serialize;

use crate::DetectError;

/// Step of the search for passages and of distances, s: crossings are refined by
/// interpolation, and a step (2.2 m at 160 km/h) never holds two crossings of one
/// defect.
const PASSAGE_STEP_S: f64 = 0.05;

/// Where a channel's axle is on the line.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Place {
    /// Line number.
    pub line: String,
    /// Track, if logged.
    pub track: Option<String>,
    /// Chainage of the axle, m.
    pub chainage_m: f64,
    /// Rail under the channel's side.
    pub rail: Rail,
}

/// One channel passing one known defect.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Passage {
    /// Index of the channel in `trip.json`.
    pub channel: usize,
    /// Index of the defect in the ground truth.
    pub defect: usize,
    /// When the axle is over the defect's centre, s after the first sample.
    pub t_s: f64,
    /// Vehicle speed then, m/s.
    pub speed_m_per_s: f64,
}

/// A trip's geometry: channels, heading and trajectory.
#[derive(Debug, Clone)]
pub struct TripLayout {
    channels: Vec<Channel>,
    orientation: Orientation,
    trajectory: Trajectory,
    fix_t: Vec<f64>,
    fix_speed: Vec<f64>,
    duration_s: f64,
}

impl TripLayout {
    /// The layout of a validated trip (`fixes` strictly increasing in time) recorded
    /// for `duration_s`.
    pub fn new(
        trip: &TripJson,
        fixes: &[Fix],
        duration_s: f64,
        smoothing: SmoothingParams,
    ) -> Result<Self, DetectError> {
        let trajectory =
            Trajectory::new(fixes, smoothing).map_err(|e| DetectError::InvalidParam {
                field: "position.csv",
                reason: e.to_string(),
            })?;
        Ok(Self {
            channels: trip.channels.clone(),
            orientation: trip.orientation,
            trajectory,
            fix_t: fixes.iter().map(|f| f.t_s).collect(),
            fix_speed: fixes.iter().map(|f| f.speed_m_s).collect(),
            duration_s,
        })
    }

    /// The channels of `trip.json`.
    pub fn channels(&self) -> &[Channel] {
        &self.channels
    }

    /// Indices of the vertical channels: the ones the detector reads.
    pub fn vertical_channels(&self) -> Vec<usize> {
        (0..self.channels.len())
            .filter(|&i| self.channels[i].axis == Axis::Vertical)
            .collect()
    }

    /// Recording duration, s.
    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// Where positions are known, s: from the first to the last fix, within the
    /// recording (no extrapolation: a candidate there could not be placed reliably).
    pub fn covered_s(&self) -> (f64, f64) {
        let first = self.fix_t.first().copied().unwrap_or(0.0).max(0.0);
        let last = self
            .fix_t
            .last()
            .copied()
            .unwrap_or(0.0)
            .min(self.duration_s);
        (first, last.max(first))
    }

    /// Odometer speed at `t_s`, m/s; `None` outside [`TripLayout::covered_s`].
    pub fn speed_at(&self, t_s: f64) -> Option<f64> {
        let (a, b) = self.covered_s();
        if !(t_s >= a && t_s <= b) {
            return None;
        }
        let k = self.fix_t.partition_point(|&t| t <= t_s);
        if k == 0 {
            return self.fix_speed.first().copied();
        }
        if k >= self.fix_t.len() {
            return self.fix_speed.last().copied();
        }
        let (t0, t1) = (self.fix_t[k - 1], self.fix_t[k]);
        let u = (t_s - t0) / (t1 - t0);
        Some(self.fix_speed[k - 1] + u * (self.fix_speed[k] - self.fix_speed[k - 1]))
    }

    /// The place under channel `channel`'s axle at `t_s`, if known.
    pub fn place(&self, channel: usize, t_s: f64) -> Option<Place> {
        let ch = self.channels.get(channel)?;
        let (a, b) = self.covered_s();
        if !(t_s >= a && t_s <= b) {
            return None;
        }
        let p = self
            .trajectory
            .axle_position_at(t_s, ch.offset_m, self.orientation)?;
        Some(Place {
            line: p.line,
            track: p.track,
            chainage_m: p.chainage_m,
            rail: rail_side(ch.side, p.forward_end_towards_increasing_km),
        })
    }

    /// Every time channel `channel`'s axle passes over a defect of `defects` on its
    /// rail: crossings of `chainage(t) = defect` found on a 50 ms grid and refined
    /// by linear interpolation.
    pub fn passages(&self, channel: usize, defects: &[Defect]) -> Vec<Passage> {
        let (a, b) = self.covered_s();
        let mut out = Vec::new();
        let mut prev: Option<(f64, Place)> = None;
        let mut t = a;
        while t <= b {
            let cur = self.place(channel, t);
            if let (Some((t0, p0)), Some(p1)) = (&prev, &cur)
                && p0.line == p1.line
            {
                for (di, d) in defects.iter().enumerate() {
                    let (s0, s1) = (p0.chainage_m - d.chainage_m, p1.chainage_m - d.chainage_m);
                    let crosses = (s0 <= 0.0 && s1 > 0.0) || (s0 >= 0.0 && s1 < 0.0);
                    if !crosses || d.line != p1.line {
                        continue;
                    }
                    let tc = t0 + (t - t0) * s0 / (s0 - s1);
                    // The rail under the channel at the crossing.
                    let Some(pc) = self.place(channel, tc) else {
                        continue;
                    };
                    if pc.rail != d.rail {
                        continue;
                    }
                    if let Some(v) = self.speed_at(tc) {
                        out.push(Passage {
                            channel,
                            defect: di,
                            t_s: tc,
                            speed_m_per_s: v,
                        });
                    }
                }
            }
            prev = cur.map(|p| (t, p));
            t += PASSAGE_STEP_S;
        }
        out.sort_by(|x, y| x.t_s.total_cmp(&y.t_s));
        out
    }

    /// Rail length passed by channel `channel` in `[t0, t1]`, m (for false alarms per km).
    pub fn distance_m(&self, channel: usize, t0: f64, t1: f64) -> f64 {
        let mut d = 0.0;
        let mut t = t0;
        let mut prev = self.place(channel, t).map(|p| p.chainage_m);
        while t < t1 {
            t = (t + PASSAGE_STEP_S).min(t1);
            let cur = self.place(channel, t).map(|p| p.chainage_m);
            if let (Some(a), Some(b)) = (prev, cur) {
                d += (b - a).abs();
            }
            prev = cur;
        }
        d
    }
}
