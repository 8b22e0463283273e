//! The 3D non-Hertzian contact in the time loop (spec, "Contact models", model 2).
//!
//! **Why tabulation is exact for quasi-static normal contact.** The normal problem of two
//! elastic half-spaces has no memory: for a given undeformed gap `h(ξ, y)` under the wheel
//! at track position `x` and a given rigid approach `δ`, the pressure distribution — and so
//! the force — is the unique solution of a static complementarity problem (Polonsky–Keer,
//! `contact::NormalContactSolver`). Contact inertia matters only far above the 10 kHz band.
//! Hence `F = F(x, δ)` is a function of two scalars that does not depend on the path by
//! which the time loop reaches `(x, δ)`, and may be tabulated once per scenario before
//! the loop; the only approximation is the interpolation between tabulated points
//! (`F^{2/3}` linear in `δ`, exact for Hertz, and in `x`), which the table bounds by
//! placing positions and approaches adaptively (`contact::ForceApproachTable::tabulate_passage`:
//! bisection until the midpoint's direct solve agrees within `table_force_tolerance` of
//! `max(F, Q)`).
//!
//! Where the rail is smooth under the whole potential contact area (no surface component
//! overlaps it), the 3D solution is the Hertz solution of the same radii and material, so
//! the law uses Hertz' closed form there. The grid discretisation makes the numerical
//! smooth-rail stiffness differ from Hertz' by a small factor (~1 % at 0.5 mm elements);
//! the table is scaled by the least-squares factor that maps its own smooth-rail column
//! onto Hertz, so that table and closed form meet without a jump at the seams
//! (`tests/validation.rs`: `kalker_3d_law_is_continuous_at_the_seams`).
//!
//! The grid (potential contact area) is sized from the geometry, not guessed: the contact
//! area lies inside the overlap region `{h(ξ, y) < δ}` (positive pressure needs a positive
//! elastic displacement `δ − h`), so the grid is the bounding box of that region at the
//! largest tabulated approach over all tabulated positions, plus two elements. Inside a
//! squat that box covers both rims the wheel may bridge.
//!
//! Each position's approaches are counted from its own first touch `δ0(x) = min h`
//! (`ForceApproachTable::tabulate_from_first_touch`) up to `δ0(x) + δ_H(F_max)`, with
//! `δ_H` Hertz' approach at the design force. A single approach list from 0 to
//! `δ_H(F_max)` plus the squat depth (the former scheme) gave a very large overlap on the
//! smooth rims of the tabulated stretch, hence a large grid; first-touch offsets bound the
//! grid by the patch at `F_max` plus the squat's footprint (bench: 7.6 s → see
//! `docs/weran-scenario.md`).

use contact::{
    ContactGeometry, ForceApproachTable, HalfSpaceGrid, HertzContact, NormalContactSolver,
    PassagePlan, RailProfile, RailSurface, SolverOptions,
};

use crate::contact_law::ContactLaw;
use crate::error::WeranError;
use crate::scenario::ValidScenario;

/// Checked numerics of the 3D contact (SI).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kalker3dSettings {
    /// Square element size, m.
    pub element_m: f64,
    /// First-pass spacing of the tabulated positions over non-smooth rail, m
    /// (`contact::PassagePlan::spacing_m`).
    pub spacing_m: f64,
    /// Finest spacing of the adaptive bisection, m.
    pub min_spacing_m: f64,
    /// Relative force tolerance of the bisection, of `max(F, Q)`.
    pub force_tolerance: f64,
    /// Approach intervals of the table.
    pub approach_intervals: usize,
    /// Force the table and grid are sized for, N.
    pub max_force_n: f64,
}

/// The contact model of a validated scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ContactModel {
    /// Hertz on the wheel-filtered centre line.
    Hertz,
    /// 3D half-space contact, tabulated.
    Kalker3d(Kalker3dSettings),
}

/// `F(x, δ)` from the 3D contact over non-smooth rail, Hertz elsewhere (module docs).
#[derive(Debug, Clone)]
pub struct Kalker3dLaw {
    table: ForceApproachTable,
    hertz: HertzContact,
    /// Positions (m) between which the table is used: the smooth neighbours of the
    /// non-smooth stretches (Hertz outside).
    table_range_m: (f64, f64),
    /// Force factor mapping the table's smooth-rail column onto Hertz.
    scale: f64,
    grid: HalfSpaceGrid,
}

/// Stopping tolerance of the table's solves (relative pressure change per iteration).
/// 3e-3 instead of the solver's 1e-6: the interpolation, not the solves, dominates the
/// table's error (with uniform 1 mm positions: worst 0.806 % at 1e-4, 0.830 % at 3e-3
/// against direct 1e-6 solves at approach midpoints), and 3e-3 saves 48 % of the
/// iterations of 1e-4. `tests/contact3d.rs`: `table_matches_direct_solves_between_positions`
/// bounds table and tolerance together against direct 1e-6 solves.
pub const TABLE_TOLERANCE: f64 = 3e-3;

fn err(e: impl std::fmt::Display) -> WeranError {
    WeranError::Contact3d(e.to_string())
}

/// Least-squares slope through the origin of `F^{2/3}` against `δ` over `(δ_j, F_j)`.
fn f23_slope(ds: &[f64], fs: &[f64]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (&d, &f) in ds.iter().zip(fs) {
        num += d * f.max(0.0).powf(2.0 / 3.0);
        den += d * d;
    }
    num / den
}

impl Kalker3dLaw {
    /// Builds the law for a scenario: surface → [`RailSurface`], grid from the overlap
    /// region, passage table over `[x_start − 5 cm, x_end + 5 cm]`.
    pub fn build(sc: &ValidScenario, s: &Kalker3dSettings) -> Result<Self, WeranError> {
        let (x0, x1) = (sc.x_start_m - 0.05, sc.x_end_m + 0.05);
        let surface = sc.surface.to_rail_surface(x0, x1, 1e-4).map_err(err)?;
        let geometry =
            ContactGeometry::new(sc.contact_params.clone(), RailProfile::Radius).map_err(err)?;
        let hertz = geometry.hertz().clone();
        // Approaches above each position's first touch: Hertz at the design force. The
        // deepest depression only widens the candidate window the grid is cut from.
        let depth = deepest(&sc.surface, &surface, x0, x1);
        let max_approach = hertz.approach_m(s.max_force_n);
        let grid = size_grid(&geometry, &surface, s, max_approach, depth, x0, x1)?;
        let mut solver = NormalContactSolver::new(
            grid,
            geometry.contact_modulus_pa(),
            SolverOptions {
                tolerance: TABLE_TOLERANCE,
                ..SolverOptions::default()
            },
        )
        .map_err(err)?;
        let plan = PassagePlan {
            x_start_m: x0,
            x_end_m: x1,
            spacing_m: s.spacing_m,
            min_spacing_m: s.min_spacing_m,
            force_tolerance: s.force_tolerance,
            // Small forces count as a fraction of the static load.
            force_floor_n: sc.static_load_n,
            max_force_n: s.max_force_n,
            max_approach_m: max_approach,
            n_approaches: s.approach_intervals,
        };
        let table = ForceApproachTable::tabulate_passage(&mut solver, &geometry, &surface, &plan)
            .map_err(err)?;
        // The smooth-rail column of this grid, for the seam factor.
        let ds = table.approaches_m().to_vec();
        let smooth = ForceApproachTable::tabulate(
            &mut solver,
            &geometry,
            &RailSurface::smooth(),
            &[0.0],
            &ds,
        )
        .map_err(err)?;
        let fs: Vec<f64> = ds.iter().map(|&d| smooth.force_n(0.0, d)).collect();
        let hs: Vec<f64> = ds.iter().map(|&d| hertz.force_n(d)).collect();
        let scale = (f23_slope(&ds, &hs) / f23_slope(&ds, &fs)).powf(1.5);
        let reach = 0.5 * grid.nx() as f64 * grid.dx() + grid.dx();
        let xs = table.x_positions_m();
        let rough = |x: f64| !surface.is_flat_over(x - reach, x + reach);
        let first = xs.iter().position(|&x| rough(x));
        let last = xs.iter().rposition(|&x| rough(x));
        let table_range_m = match (first, last) {
            (Some(a), Some(b)) => (
                if a == 0 { f64::NEG_INFINITY } else { xs[a - 1] },
                if b + 1 == xs.len() {
                    f64::INFINITY
                } else {
                    xs[b + 1]
                },
            ),
            _ => (f64::INFINITY, f64::NEG_INFINITY),
        };
        Ok(Self {
            table,
            hertz,
            table_range_m,
            scale,
            grid,
        })
    }

    /// From parts: use `table` (times `scale`) on `table_range_m`, Hertz elsewhere. With
    /// an infinite range and `scale = 1` the law is the raw 3D table everywhere.
    pub fn from_parts(
        table: ForceApproachTable,
        hertz: HertzContact,
        table_range_m: (f64, f64),
        scale: f64,
        grid: HalfSpaceGrid,
    ) -> Self {
        Self {
            table,
            hertz,
            table_range_m,
            scale,
            grid,
        }
    }

    /// The table.
    pub fn table(&self) -> &ForceApproachTable {
        &self.table
    }

    /// The smooth-rail Hertz contact of the same geometry.
    pub fn hertz(&self) -> &HertzContact {
        &self.hertz
    }

    /// Where the table is used (m).
    pub fn table_range_m(&self) -> (f64, f64) {
        self.table_range_m
    }

    /// Force factor of the table (Hertz / numerical smooth-rail stiffness).
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// The potential contact area.
    pub fn grid(&self) -> &HalfSpaceGrid {
        &self.grid
    }
}

/// Deepest depression (m, ≥ 0) of the surface over `[x0, x1]` on a 0.5 mm lattice across
/// ±40 mm (squats are evaluated at their centres exactly).
fn deepest(surface: &crate::surface::Surface, rs: &RailSurface, x0: f64, x1: f64) -> f64 {
    let mut d: f64 = 0.0;
    for s in &surface.squats {
        d = d.max(s.depth_m);
    }
    if !surface.measured.is_empty()
        || !surface.welds.is_empty()
        || !surface.joints.is_empty()
        || surface.random.is_some()
    {
        let n = ((x1 - x0) / 5e-4).ceil() as usize;
        for i in 0..=n {
            let x = x0 + 5e-4 * i as f64;
            if rs.is_flat_over(x, x) {
                continue;
            }
            for j in -80..=80 {
                d = d.max(-rs.height_m(x, 5e-4 * f64::from(j)));
            }
        }
    }
    d
}

/// Grid: bounding box of the overlap region `{h < δ0(x) + δ_max}` over the tabulated
/// positions (`δ0(x) = min h`, the first-touch approach), symmetric about the wheel's
/// lowest point, plus two elements (module docs). `depth` (m) is the deepest depression,
/// which widens the candidate window.
fn size_grid(
    geometry: &ContactGeometry,
    surface: &RailSurface,
    s: &Kalker3dSettings,
    max_approach: f64,
    depth: f64,
    x0: f64,
    x1: f64,
) -> Result<HalfSpaceGrid, WeranError> {
    let p = geometry.params();
    let inv = |r: f64| if r.is_finite() { 1.0 / r } else { 0.0 };
    let r_x = 1.0 / (inv(p.wheel_radius_m) + inv(p.rail_longitudinal_radius_m));
    let r_y_inv = inv(p.wheel_transverse_radius_m) + inv(p.rail_transverse_radius_m);
    // Candidate window: where the smooth bodies' sag stays below δ_max + deepest pit.
    let reach = |r: f64| (2.0 * r * 2.0 * (max_approach + depth)).sqrt() + 4.0 * s.element_m;
    let half_l = reach(r_x).min(0.2);
    let half_w = if r_y_inv > 0.0 {
        reach(1.0 / r_y_inv).min(0.04)
    } else {
        0.04
    };
    let cand = HalfSpaceGrid::covering(2.0 * half_l, 2.0 * half_w, s.element_m).map_err(err)?;
    let mut gap = vec![0.0; cand.len()];
    let (mut bx, mut by) = (0.0_f64, 0.0_f64);
    let mut scan = |x: f64| -> Result<(), WeranError> {
        geometry
            .gap_into(&cand, surface, x, &mut gap)
            .map_err(err)?;
        let touch = gap.iter().copied().fold(f64::INFINITY, f64::min);
        for i in 0..cand.nx() {
            for j in 0..cand.ny() {
                if gap[i * cand.ny() + j] < touch + max_approach {
                    bx = bx.max(cand.x_of(i).abs());
                    by = by.max(cand.y_of(j).abs());
                }
            }
        }
        Ok(())
    };
    // The smooth rail, and non-smooth positions at most 1 mm apart (the bisection puts
    // positions anywhere in between; the two-element margin covers that).
    scan(x0)?;
    let step = s.spacing_m.min(1e-3);
    let n = ((x1 - x0) / step).ceil() as usize;
    for k in 0..=n {
        let x = x0 + step * k as f64;
        if !surface.is_flat_over(x - half_l, x + half_l) {
            scan(x)?;
        }
    }
    HalfSpaceGrid::covering(
        2.0 * (bx + 2.0 * s.element_m),
        2.0 * (by + 2.0 * s.element_m),
        s.element_m,
    )
    .map_err(err)
}

impl ContactLaw for Kalker3dLaw {
    fn force_n(&self, approach_m: f64, x_m: f64) -> f64 {
        let (a, b) = self.table_range_m;
        if x_m >= a && x_m <= b {
            self.scale * self.table.force_n(x_m, approach_m)
        } else {
            self.hertz.force_n(approach_m)
        }
    }

    fn approach_m(&self, force_n: f64, x_m: f64) -> f64 {
        let (a, b) = self.table_range_m;
        if !(x_m >= a && x_m <= b) {
            return self.hertz.approach_m(force_n);
        }
        // Bisection on the monotone law, bracketed from the Hertz approach.
        let (mut lo, mut hi) = (-0.05, self.hertz.approach_m(force_n).max(1e-6));
        let mut guard = 0;
        while self.force_n(hi, x_m) < force_n && guard < 60 {
            hi *= 2.0;
            guard += 1;
        }
        for _ in 0..100 {
            let mid = 0.5 * (lo + hi);
            if self.force_n(mid, x_m) < force_n {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 * (lo + hi)
    }

    fn surface_height_m(&self, _x_m: f64) -> f64 {
        0.0
    }
}
