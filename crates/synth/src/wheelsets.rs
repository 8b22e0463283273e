//! The wheelset of each run: the campaign's, or, with a `wheelset_variation`, a seeded
//! draw around it. Training data drawn over many wheelsets keep a classifier from
//! learning one wheelset's resonances (real wheelsets differ by wear, reprofiling and
//! make; an independent simulator's differs too).
//!
//! A draw scales every flexible mode's natural frequency by `f` and its damping ratio by
//! `d`, and sets the unsprung mass per wheel to `m`; `f`, `d` and `m` are uniform in the
//! variation's ranges, from the stream `("wheelset", run)` of the campaign's seed. The
//! mass-normalised mode shapes are kept, so a mode's term `φ²/(ω_n² − ω² + 2iζω_nω)` of
//! the receptance keeps its residue and moves its resonance: a stiffer or softer
//! wheelset body. Wheel radius and primary suspension stay.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use weran::scenario::{WheelsetModel, WheelsetSpec};
use weran::wheelset::ModeTable;

use crate::campaign::{Campaign, WheelsetVariation};
use crate::stream_seed;

/// Largest damping ratio a draw may give (the table's check needs `ζ < 1`; beyond ½ a
/// mode no longer rings and has no business in a mode table).
const MAX_DAMPING_RATIO: f64 = 0.5;

/// One run's draw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WheelsetDraw {
    /// Factor on every flexible mode's natural frequency.
    pub frequency_factor: f64,
    /// Factor on every flexible mode's damping ratio (capped at ½).
    pub damping_factor: f64,
    /// Unsprung mass per wheel, kg.
    pub unsprung_mass_per_wheel_kg: f64,
}

impl WheelsetVariation {
    /// The draw of run `k` of a campaign seeded `seed`.
    pub fn draw(&self, seed: u64, k: usize) -> WheelsetDraw {
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, "wheelset", k as u64));
        let mut within = |[lo, hi]: [f64; 2]| lo + (hi - lo) * rng.random::<f64>();
        WheelsetDraw {
            frequency_factor: within(self.frequency_factor),
            damping_factor: within(self.damping_factor),
            unsprung_mass_per_wheel_kg: within(self.unsprung_mass_per_wheel_kg),
        }
    }
}

impl WheelsetDraw {
    /// `base` with this draw applied; `None` for a wheelset without a mode table (a
    /// rigid wheel, or a `table` model missing its table: the campaign check refuses
    /// both with a variation).
    pub fn apply(&self, base: &WheelsetSpec) -> Option<WheelsetSpec> {
        let mut table = match base.model {
            WheelsetModel::SmwLike => ModeTable::smw_like(),
            WheelsetModel::Table => base.table.clone()?,
            WheelsetModel::Rigid => return None,
        };
        table.name = format!(
            "{}, modes ×{:.3}, damping ×{:.3}, {:.0} kg",
            table.name, self.frequency_factor, self.damping_factor, self.unsprung_mass_per_wheel_kg
        );
        table.unsprung_mass_per_wheel_kg = self.unsprung_mass_per_wheel_kg;
        for m in &mut table.modes {
            m.frequency_hz *= self.frequency_factor;
            m.damping_ratio = (m.damping_ratio * self.damping_factor).min(MAX_DAMPING_RATIO);
        }
        Some(WheelsetSpec {
            model: WheelsetModel::Table,
            table: Some(table),
            ..base.clone()
        })
    }
}

/// The wheelset under every axle in run `k`.
pub fn run_wheelset(c: &Campaign, k: usize) -> WheelsetSpec {
    c.wheelset_variation
        .as_ref()
        .and_then(|v| v.draw(c.seed, k).apply(&c.wheelset))
        .unwrap_or_else(|| c.wheelset.clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn variation() -> WheelsetVariation {
        WheelsetVariation {
            frequency_factor: [0.9, 1.1],
            damping_factor: [0.6, 1.6],
            unsprung_mass_per_wheel_kg: [800.0, 1000.0],
        }
    }

    #[test]
    fn draws_stay_in_their_ranges_differ_by_run_and_repeat_by_seed() {
        let v = variation();
        let draws: Vec<WheelsetDraw> = (0..200).map(|k| v.draw(7, k)).collect();
        for d in &draws {
            assert!((0.9..=1.1).contains(&d.frequency_factor));
            assert!((0.6..=1.6).contains(&d.damping_factor));
            assert!((800.0..=1000.0).contains(&d.unsprung_mass_per_wheel_kg));
        }
        // Uniform draws cover their range: the extremes of 200 lie within 5 % of the ends
        // (probability of failing below 1e-4 per end).
        let lo = draws
            .iter()
            .map(|d| d.frequency_factor)
            .fold(f64::INFINITY, f64::min);
        let hi = draws.iter().map(|d| d.frequency_factor).fold(0.0, f64::max);
        assert!(lo < 0.91 && hi > 1.09, "{lo} {hi}");
        assert_ne!(draws[0], draws[1]);
        assert_eq!(v.draw(7, 3), draws[3]);
        assert_ne!(v.draw(8, 3), draws[3]);
    }

    #[test]
    fn a_draw_moves_every_resonance_by_its_factor() {
        let base = WheelsetSpec::default();
        let d = WheelsetDraw {
            frequency_factor: 1.07,
            damping_factor: 1.3,
            unsprung_mass_per_wheel_kg: 950.0,
        };
        let drawn = d.apply(&base).expect("the SMW-like table varies");
        let (a, b) = (ModeTable::smw_like(), drawn.table.clone().expect("a table"));
        assert_eq!(drawn.model, WheelsetModel::Table);
        assert_eq!(drawn.radius_m.to_bits(), base.radius_m.to_bits());
        assert_eq!(b.unsprung_mass_per_wheel_kg.to_bits(), 950f64.to_bits());
        assert_eq!(a.modes.len(), b.modes.len());
        for (ma, mb) in a.modes.iter().zip(&b.modes) {
            assert!((mb.frequency_hz / ma.frequency_hz - 1.07).abs() < 1e-12);
            let want = (ma.damping_ratio * 1.3).min(MAX_DAMPING_RATIO);
            assert!((mb.damping_ratio - want).abs() < 1e-15);
            assert_eq!(
                mb.shape_contact_per_sqrt_kg.to_bits(),
                ma.shape_contact_per_sqrt_kg.to_bits()
            );
        }
        assert!(b.problems().is_empty(), "{:?}", b.problems());
        // Closed form: with the mass kept and the damping factor 1, the frequency factor
        // `f` maps the receptance onto itself, `α_b(f ω) = α_a(ω) / f²` (every term of
        // the mass line and the modes scales so); only the primary suspension does not
        // scale, its damping `c/m ≈ 11 s⁻¹` against `ω ≥ 1 257 s⁻¹` here: under 1 %, where
        // a resonance in the wrong place would miss by a factor.
        let frequency_only = WheelsetDraw {
            frequency_factor: 1.07,
            damping_factor: 1.0,
            unsprung_mass_per_wheel_kg: a.unsprung_mass_per_wheel_kg,
        };
        let scaled = frequency_only
            .apply(&base)
            .and_then(|s| s.table)
            .expect("a table");
        let (wa, wb) = (a.to_wheelset(), scaled.to_wheelset());
        for i in 0..=100 {
            let f_hz = 200.0 * 20f64.powf(f64::from(i) / 100.0);
            let want = wa.contact_receptance(f_hz) / (1.07 * 1.07);
            let got = wb.contact_receptance(1.07 * f_hz);
            assert!(
                (got - want).norm() <= 1e-2 * want.norm(),
                "{f_hz} Hz: {got} against {want}"
            );
        }
    }

    #[test]
    fn a_rigid_wheel_has_no_modes_to_vary() {
        let rigid = WheelsetSpec {
            model: WheelsetModel::Rigid,
            ..WheelsetSpec::default()
        };
        assert_eq!(variation().draw(1, 0).apply(&rigid), None);
    }

    #[test]
    fn without_a_variation_every_run_has_the_campaigns_wheelset() {
        let c = Campaign::default();
        assert_eq!(run_wheelset(&c, 0), c.wheelset);
        let varied = Campaign {
            wheelset_variation: Some(variation()),
            ..Campaign::default()
        };
        assert_ne!(run_wheelset(&varied, 0), run_wheelset(&varied, 1));
    }
}
