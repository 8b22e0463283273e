//! The vehicle's motion over a run: a speed profile that is not constant (cruise targets
//! drawn around the cruise speed, reached with a bounded acceleration, never stopping),
//! integrated to distance; axle positions; the position log with odometry errors.

use bundle::trajectory::{KmDirection, forward_end_towards_increasing_km};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::campaign::{Campaign, RunSpec, Travel};
use crate::line::gauss;

/// Integration step of the speed profile, s.
const DT_S: f64 = 1e-3;
/// Gain of the speed controller, 1/s (reaches a new target within a few seconds).
const SPEED_GAIN_PER_S: f64 = 0.25;

/// Distance travelled and speed, sampled every [`DT_S`].
#[derive(Debug, Clone)]
pub struct Motion {
    d_m: Vec<f64>,
    v_m_per_s: Vec<f64>,
    /// Reference-point chainage at distance 0, m.
    pub s_start_m: f64,
    /// +1 towards increasing s, −1 towards decreasing.
    pub travel_sign: f64,
    /// Whether the vehicle's forward end points towards increasing km.
    pub forward_end_towards_increasing_km: bool,
    /// Time at which the whole distance is covered, s.
    pub duration_s: f64,
}

impl Motion {
    /// The motion of `run` over `length_m + 2·lead`, seeded.
    pub fn generate(run: &RunSpec, length_m: f64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let distance = length_m + 2.0 * run.lead_m;
        let (lo, hi) = (run.min_speed_kmh / 3.6, run.max_speed_kmh / 3.6);
        let cruise = run.cruise_speed_kmh / 3.6;
        let target_at =
            |rng: &mut ChaCha8Rng| (cruise + gauss(rng) * run.speed_spread_kmh / 3.6).clamp(lo, hi);
        let next_change = |rng: &mut ChaCha8Rng, d: f64| {
            // Exponential gaps with the given mean.
            let u: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
            d - run.speed_change_every_m * u.ln()
        };
        let mut v = cruise.clamp(lo, hi);
        let mut target = v;
        let mut change_at = next_change(&mut rng, 0.0);
        let mut d = 0.0;
        let mut d_m = vec![0.0];
        let mut v_m_per_s = vec![v];
        while d < distance {
            if d >= change_at {
                target = target_at(&mut rng);
                change_at = next_change(&mut rng, d);
            }
            let a = (SPEED_GAIN_PER_S * (target - v)).clamp(
                -run.max_acceleration_m_per_s2,
                run.max_acceleration_m_per_s2,
            );
            let v1 = (v + a * DT_S).clamp(lo, hi);
            d += 0.5 * (v + v1) * DT_S;
            v = v1;
            d_m.push(d);
            v_m_per_s.push(v);
        }
        let n = d_m.len();
        // Exact time at which `distance` is reached within the last step.
        let (d0, d1) = (d_m[n - 2], d_m[n - 1]);
        let duration_s = ((n - 2) as f64 + (distance - d0) / (d1 - d0)) * DT_S;
        let (s_start_m, travel_sign) = match run.travel {
            Travel::Increasing => (-run.lead_m, 1.0),
            Travel::Decreasing => (length_m + run.lead_m, -1.0),
        };
        let km_dir = match run.travel {
            Travel::Increasing => KmDirection::Increasing,
            Travel::Decreasing => KmDirection::Decreasing,
        };
        Self {
            d_m,
            v_m_per_s,
            s_start_m,
            travel_sign,
            forward_end_towards_increasing_km: forward_end_towards_increasing_km(
                km_dir,
                run.orientation,
            ),
            duration_s,
        }
    }

    fn index(&self, t: f64) -> (usize, f64) {
        let s = (t / DT_S).max(0.0);
        let i = (s.floor() as usize).min(self.d_m.len() - 2);
        // u > 1 only past the end (extrapolation by at most a fix interval).
        (i, s - i as f64)
    }

    /// Distance travelled at `t`, m (quadratic within a step: the speed is linear there).
    pub fn distance_at(&self, t: f64) -> f64 {
        let (i, u) = self.index(t);
        let (v0, v1) = (self.v_m_per_s[i], self.v_m_per_s[i + 1]);
        self.d_m[i] + DT_S * u * (v0 + 0.5 * u * (v1 - v0))
    }

    /// Speed at `t`, m/s.
    pub fn speed_at(&self, t: f64) -> f64 {
        let (i, u) = self.index(t);
        let u = u.min(1.0);
        self.v_m_per_s[i] * (1.0 - u) + self.v_m_per_s[i + 1] * u
    }

    /// Reference-point chainage at `t`, m.
    pub fn reference_at(&self, t: f64) -> f64 {
        self.s_start_m + self.travel_sign * self.distance_at(t)
    }

    /// Sign of an axle offset along increasing s (the forward end's direction).
    pub fn offset_sign(&self) -> f64 {
        if self.forward_end_towards_increasing_km {
            1.0
        } else {
            -1.0
        }
    }

    /// Chainage of an axle `offset_m` from the reference point (positive towards the
    /// forward end), m.
    pub fn axle_at(&self, t: f64, offset_m: f64) -> f64 {
        self.reference_at(t) + self.offset_sign() * offset_m
    }

    /// Time at which the axle at `offset_m` is at chainage `s`, s (`None` if never).
    pub fn time_axle_at(&self, s: f64, offset_m: f64) -> Option<f64> {
        let d = (s - self.offset_sign() * offset_m - self.s_start_m) * self.travel_sign;
        let n = self.d_m.len();
        if !(0.0..=self.d_m[n - 1]).contains(&d) {
            return None;
        }
        let i = self.d_m.partition_point(|&x| x <= d).clamp(1, n - 1) - 1;
        // Invert the quadratic of `distance_at` within step i by Newton (monotone, v > 0).
        let mut u = (d - self.d_m[i]) / (self.d_m[i + 1] - self.d_m[i]);
        for _ in 0..4 {
            let t = (i as f64 + u) * DT_S;
            u -= (self.distance_at(t) - d) / (self.speed_at(t) * DT_S);
        }
        Some((i as f64 + u.clamp(0.0, 1.0)) * DT_S)
    }
}

/// `position.csv` of a run: fixes from t = 0 to the end at the campaign's rate; km of
/// the reference point with the odometer's scale error (drift) and a random jitter;
/// the odometer speed with the same scale error; lat/lon (GPS: no drift) if the campaign
/// has a geometry.
pub fn position_csv(c: &Campaign, run: &RunSpec, m: &Motion, seed: u64) -> String {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let scale = 1.0 + run.odometry_drift_ppm * 1e-6;
    let n = (m.duration_s * c.fix_rate_hz).ceil() as usize;
    let mut out = String::with_capacity(64 * (n + 2));
    out.push_str("t_s,line,km,speed_kmh,track,lat,lon\n");
    for i in 0..=n {
        let t = i as f64 / c.fix_rate_hz;
        let d = m.distance_at(t);
        let s_true = m.s_start_m + m.travel_sign * d;
        let s_log =
            m.s_start_m + m.travel_sign * d * scale + gauss(&mut rng) * run.odometry_jitter_m;
        let km = c.start_km + s_log / 1000.0;
        let speed_kmh = m.speed_at(t) * 3.6 * scale;
        let (lat, lon) = match &c.geometry {
            Some(g) => {
                let h = g.heading_deg.to_radians();
                let r_earth = 6_371_000.0;
                let lat = g.start_lat_deg + (s_true * h.cos() / r_earth).to_degrees();
                let lon = g.start_lon_deg
                    + (s_true * h.sin() / (r_earth * g.start_lat_deg.to_radians().cos()))
                        .to_degrees();
                (format!("{lat:.7}"), format!("{lon:.7}"))
            }
            None => (String::new(), String::new()),
        };
        out.push_str(&format!(
            "{t:.3},{},{km:.6},{speed_kmh:.2},{},{lat},{lon}\n",
            c.line, c.track
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Properties: speeds stay within [min, max]; acceleration within the bound; the
    /// distance is the integral of the speed; the axle-time inversion is exact.
    #[test]
    fn speed_profile_respects_its_bounds_and_inverts() {
        let run = RunSpec {
            speed_spread_kmh: 40.0,
            speed_change_every_m: 200.0,
            ..RunSpec::default()
        };
        let m = Motion::generate(&run, 3000.0, 9);
        let (lo, hi) = (run.min_speed_kmh / 3.6, run.max_speed_kmh / 3.6);
        let mut vmin = f64::INFINITY;
        let mut vmax: f64 = 0.0;
        for w in m.v_m_per_s.windows(2) {
            assert!(w[1] >= lo - 1e-12 && w[1] <= hi + 1e-12);
            assert!(((w[1] - w[0]) / DT_S).abs() <= run.max_acceleration_m_per_s2 + 1e-9);
            vmin = vmin.min(w[1]);
            vmax = vmax.max(w[1]);
        }
        assert!(vmax - vmin > 3.0, "speed is not varying: {vmin}..{vmax}");
        assert!((m.distance_at(m.duration_s) - 3040.0).abs() < 1e-6);
        for s in [0.0, 17.3, 1234.5, 2999.0] {
            let t = m.time_axle_at(s, 1.25).expect("reached");
            assert!((m.axle_at(t, 1.25) - s).abs() < 1e-9, "{s}");
        }
    }
}
