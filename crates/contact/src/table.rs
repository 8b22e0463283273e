//! Force–approach tables `F(x, δ)` along the track for the time loop.
//!
//! For quasi-static normal contact the force depends only on the wheel
//! position `x` along the rail and the approach `δ` (no history: the bodies are
//! elastic half-spaces, contact inertia is negligible below ~10 kHz), so
//! `F(x, δ)` may be tabulated once per scenario and interpolated at every time
//! step. The table stores `F^{2/3}` and interpolates it linearly in `δ` and `x`:
//! for Hertzian contact `F^{2/3} = C_H^{2/3} δ` is linear in `δ`, so the
//! interpolation in approach is exact there and very close to exact for the
//! non-Hertzian patches of a squat. Outside the tabulated approaches the end
//! segments are extrapolated linearly in `F^{2/3}`; outside the tabulated
//! positions the end columns are used. Forces are clamped at 0 (loss of
//! contact).
//!
//! Tabulation cost: positions where the rail surface is flat over the whole
//! potential contact area, or differs from the smooth rail only where both gaps
//! exceed the largest approach (no contact possible there), share one solved
//! smooth-rail column; all others are solved with
//! warm starts from the neighbouring position at the same approach (or the
//! previous approach at the first position). [`ForceApproachTable::tabulate_passage`]
//! places the positions adaptively: dense only where `F` changes fast along `x`.

use crate::error::{ContactError, InvalidField};
use crate::geometry::ContactGeometry;
use crate::grid::HalfSpaceGrid;
use crate::solver::NormalContactSolver;
use crate::surface::RailSurface;

/// Where and how finely [`ForceApproachTable::tabulate_passage`] tabulates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PassagePlan {
    /// First wheel position along the rail (m).
    pub x_start_m: f64,
    /// Last wheel position along the rail (m).
    pub x_end_m: f64,
    /// Spacing of the first pass of positions where the surface is not flat (m), the
    /// coarsest spacing the table keeps there is half of it (every interval's
    /// midpoint is solved).
    pub spacing_m: f64,
    /// Finest spacing of the adaptive bisection (m); `>= spacing_m` gives the
    /// uniform `spacing_m`.
    pub min_spacing_m: f64,
    /// Relative force tolerance of the bisection (see
    /// [`ForceApproachTable::tabulate_passage`]).
    pub force_tolerance: f64,
    /// Force below which the tolerance is absolute, `force_tolerance · force_floor_n`
    /// (N; the static wheel load is a natural choice: small forces matter as a fraction
    /// of it).
    pub force_floor_n: f64,
    /// Largest force the bisection checks (N): the design force of the table, above which
    /// accuracy is not asked for (the top approaches over a depression reach beyond it).
    pub max_force_n: f64,
    /// Largest tabulated approach (m) beyond each position's first touch
    /// (see [`ForceApproachTable::first_touch_m`]); beyond it the table extrapolates.
    /// The Hertz approach at the largest expected force is enough: the depth of
    /// a depression no longer has to be added.
    pub max_approach_m: f64,
    /// Number of base approach intervals from first touch to first touch +
    /// `max_approach_m`; where `F^{2/3}` bends, intervals are bisected (see
    /// [`ForceApproachTable::tabulate_passage`]) down to an eighth.
    pub n_approaches: usize,
}

impl PassagePlan {
    /// Checks the plan (every offending field named) and returns the first-pass
    /// positions (see [`ForceApproachTable::tabulate_passage`]).
    fn base_positions(
        &self,
        grid: &HalfSpaceGrid,
        surface: &RailSurface,
    ) -> Result<Vec<f64>, ContactError> {
        let PassagePlan {
            x_start_m,
            x_end_m,
            spacing_m,
            min_spacing_m,
            force_tolerance,
            force_floor_n,
            max_force_n,
            max_approach_m,
            n_approaches,
        } = *self;
        let mut errors = Vec::new();
        if !(x_start_m.is_finite() && x_end_m.is_finite() && x_end_m > x_start_m) {
            errors.push(InvalidField::new(
                "x_start_m / x_end_m",
                format!("need finite x_start_m < x_end_m (got {x_start_m}, {x_end_m})"),
            ));
        }
        for (name, v) in [
            ("spacing_m", spacing_m),
            ("min_spacing_m", min_spacing_m),
            ("max_force_n", max_force_n),
            ("force_tolerance", force_tolerance),
            ("max_approach_m", max_approach_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                errors.push(InvalidField::new(
                    name,
                    format!("must be finite and positive (got {v})"),
                ));
            }
        }
        if !(force_floor_n.is_finite() && force_floor_n >= 0.0) {
            errors.push(InvalidField::new(
                "force_floor_n",
                format!("must be finite and >= 0 (got {force_floor_n})"),
            ));
        }
        if n_approaches == 0 {
            errors.push(InvalidField::new("n_approaches", "must be at least 1"));
        }
        let steps = ((x_end_m - x_start_m) / spacing_m).ceil();
        if errors.is_empty() && steps > 1e8 {
            errors.push(InvalidField::new(
                "spacing_m",
                format!("gives {steps} positions; use a coarser spacing"),
            ));
        }
        if errors.is_empty() && (x_end_m - x_start_m) / min_spacing_m > 1e9 {
            errors.push(InvalidField::new(
                "min_spacing_m",
                format!("{min_spacing_m} m is too fine for the passage; use a coarser one"),
            ));
        }
        if !errors.is_empty() {
            return Err(ContactError::InvalidParameters(errors));
        }
        // Half-length of the potential contact area plus one element.
        let reach = 0.5 * grid.nx() as f64 * grid.dx() + grid.dx();
        let n = steps as usize;
        let x_at = |k: usize| (x_start_m + k as f64 * spacing_m).min(x_end_m);
        let rough: Vec<bool> = (0..=n)
            .map(|k| !surface.is_flat_over(x_at(k) - reach, x_at(k) + reach))
            .collect();
        Ok((0..=n)
            .filter(|&k| {
                k == 0
                    || k == n
                    || rough[k]
                    || rough[k - 1]
                    || rough.get(k + 1).copied().unwrap_or(false)
            })
            .map(x_at)
            .collect())
    }
}

/// `F(x, δ)` on a grid of positions and approaches (see module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct ForceApproachTable {
    x_m: Vec<f64>,
    /// Base approaches relative to each column's first touch (m).
    approach_m: Vec<f64>,
    /// Approach nodes of all columns, concatenated (m; each column's base approaches
    /// plus its refinements), and where each column starts (`n_columns + 1` entries).
    nodes_m: Vec<f64>,
    starts: Vec<usize>,
    /// First-touch approach `δ0(x)` of each column (m).
    touch_m: Vec<f64>,
    /// `F^{2/3}` (N^{2/3}) at `nodes_m`.
    f23: Vec<f64>,
    solves: usize,
    iterations: usize,
}

fn check_increasing(name: &str, v: &[f64], min_len: usize, errors: &mut Vec<InvalidField>) {
    if v.len() < min_len {
        errors.push(InvalidField::new(
            name,
            format!("needs at least {min_len} values (got {})", v.len()),
        ));
    }
    if let Some(k) = v.iter().position(|x| !x.is_finite()) {
        errors.push(InvalidField::new(
            format!("{name}[{k}]"),
            format!("is not finite ({})", v[k]),
        ));
    } else if let Some(k) = v.windows(2).position(|w| w[1] <= w[0]) {
        errors.push(InvalidField::new(
            format!("{name}[{}]", k + 1),
            "values must be strictly increasing",
        ));
    }
}

fn check_positions_and_approaches(xs: &[f64], ds: &[f64]) -> Result<(), ContactError> {
    let mut errors = Vec::new();
    check_increasing("x_positions_m", xs, 1, &mut errors);
    check_increasing("approaches_m", ds, 2, &mut errors);
    if errors.is_empty() {
        Ok(())
    } else {
        Err(ContactError::InvalidParameters(errors))
    }
}

/// Whether a position's contact problem equals the smooth rail's at every approach up
/// to `d_max` (m): wherever the gaps differ, both are at least `d_max`. The elastic
/// displacement is compressive (`u ≥ 0`), so a node with `h ≥ δ` cannot touch
/// (`h + u − δ ≥ 0`), and the two problems have the same solution.
fn same_as_smooth(gap: &[f64], smooth: &[f64], d_max: f64) -> bool {
    gap.iter()
        .zip(smooth)
        .all(|(&g, &s)| (g - s).abs() <= 1e-12 || g.min(s) >= d_max)
}

/// One solved position: first touch, `F^{2/3}` per approach node, and the pressures at
/// the base approaches (for warm starts of its neighbours; `None` without contact).
struct Column {
    x: f64,
    touch: f64,
    /// Approach nodes above first touch (m): the base list plus refinements.
    nodes: Vec<f64>,
    f23: Vec<f64>,
    pressures: Vec<Option<Vec<f64>>>,
    /// Shares the smooth-rail column (no solve; no pressures kept).
    flat: bool,
}

/// Solves columns of the table for one solver, geometry, surface and approach list.
///
/// Each column is solved on the smallest sub-rectangle of the grid that holds the
/// overlap region `{h < δ0 + δ_max}` of that position plus two elements: pressure needs
/// `h + u − δ = 0` with `u ≥ 0`, so no element outside that region can carry load, and
/// the restricted problem has the same solution as the full one (at a fraction of the
/// FFT cost over most positions). Sub-rectangle sizes are rounded up to multiples of
/// [`CROP_STEP`] elements so a few planned solvers serve every position.
struct ColumnSolver<'a> {
    solver: &'a mut NormalContactSolver,
    /// Solvers of cropped sizes `(nx, ny)`, planned on first use.
    cropped: Vec<((usize, usize), NormalContactSolver)>,
    geometry: &'a ContactGeometry,
    surface: &'a RailSurface,
    approaches: &'a [f64],
    from_first_touch: bool,
    smooth_gap: Vec<f64>,
    gap: Vec<f64>,
    sub_gap: Vec<f64>,
    sub_warm: Vec<f64>,
    /// The smooth-rail column (nodes, `F^{2/3}`), once solved.
    flat: Option<(Vec<f64>, Vec<f64>)>,
    /// Approach refinement, if any.
    refine: Option<Refinement>,
    solves: usize,
    iterations: usize,
}

/// Adaptive bisection of the approach intervals of a column (see
/// [`ForceApproachTable::tabulate_passage`]).
#[derive(Debug, Clone, Copy)]
struct Refinement {
    tolerance: f64,
    floor_n: f64,
    max_force_n: f64,
    min_interval_m: f64,
}

impl Refinement {
    /// Whether a force error `df` (N) at force `f` (N) is within tolerance (or `f` is
    /// above the design force).
    fn accepts(&self, df: f64, f: f64) -> bool {
        f > self.max_force_n || df.abs() <= self.tolerance * f.max(self.floor_n)
    }
}

/// Cropped grid sizes are multiples of this many elements (fewer distinct FFT plans).
const CROP_STEP: usize = 8;

/// Index range `lo..hi` of length `len` (clamped to `0..n`) centred on `lo0..hi0`.
fn crop_range(lo0: usize, hi0: usize, n: usize) -> (usize, usize) {
    let need = (hi0 - lo0).max(4);
    let len = need.div_ceil(CROP_STEP) * CROP_STEP;
    if len >= n {
        return (0, n);
    }
    let lo = (lo0 + hi0).saturating_sub(len) / 2;
    let lo = lo.min(n - len);
    (lo, lo + len)
}

impl<'a> ColumnSolver<'a> {
    fn new(
        solver: &'a mut NormalContactSolver,
        geometry: &'a ContactGeometry,
        surface: &'a RailSurface,
        approaches: &'a [f64],
        from_first_touch: bool,
        refine: Option<Refinement>,
    ) -> Result<Self, ContactError> {
        let grid = *solver.grid();
        let smooth_gap = geometry.gap(&grid, &RailSurface::smooth(), 0.0)?;
        Ok(Self {
            refine,
            solver,
            cropped: Vec::new(),
            geometry,
            surface,
            approaches,
            from_first_touch,
            gap: vec![0.0; grid.len()],
            sub_gap: Vec::new(),
            sub_warm: Vec::new(),
            smooth_gap,
            flat: None,
            solves: 0,
            iterations: 0,
        })
    }

    /// The column at `x`, warm-started per approach from `warm` (a neighbouring
    /// column's pressures, full grid) or else from the previous approach of this column.
    fn column(
        &mut self,
        x: f64,
        warm: Option<&[Option<Vec<f64>>]>,
    ) -> Result<Column, ContactError> {
        let grid = *self.solver.grid();
        let (nx, ny) = (grid.nx(), grid.ny());
        let half_length = 0.5 * nx as f64 * grid.dx();
        let nd = self.approaches.len();
        let d_last = self.approaches[nd - 1];
        let mut flat = self.surface.is_flat_over(x - half_length, x + half_length);
        if !flat {
            self.geometry
                .gap_into(&grid, self.surface, x, &mut self.gap)?;
            flat = same_as_smooth(&self.gap, &self.smooth_gap, d_last);
        }
        if let (true, Some((nodes, f23))) = (flat, &self.flat) {
            return Ok(Column {
                x,
                touch: 0.0,
                nodes: nodes.clone(),
                f23: f23.clone(),
                pressures: vec![None; nd],
                flat: true,
            });
        }
        if flat {
            self.gap.copy_from_slice(&self.smooth_gap);
        }
        let min_gap = self.gap.iter().copied().fold(f64::INFINITY, f64::min);
        // Flat rail: the smooth bodies touch at δ = 0 (exactly, not at the nearest grid
        // node, so flat columns stay comparable to Hertz).
        let touch = if self.from_first_touch && !flat {
            min_gap
        } else {
            0.0
        };
        // Bounding box of the overlap region at the largest approach, plus two elements.
        let limit = touch + d_last;
        let (mut i0, mut i1, mut j0, mut j1) = (nx, 0, ny, 0);
        for i in 0..nx {
            for j in 0..ny {
                if self.gap[i * ny + j] < limit {
                    i0 = i0.min(i);
                    i1 = i1.max(i + 1);
                    j0 = j0.min(j);
                    j1 = j1.max(j + 1);
                }
            }
        }
        if i0 >= i1 {
            (i0, i1, j0, j1) = (0, 4.min(nx), 0, 4.min(ny));
        }
        let (i0, i1) = crop_range(i0.saturating_sub(2), (i1 + 2).min(nx), nx);
        let (j0, j1) = crop_range(j0.saturating_sub(2), (j1 + 2).min(ny), ny);
        let (sx, sy) = (i1 - i0, j1 - j0);
        let solver: &mut NormalContactSolver = if (sx, sy) == (nx, ny) {
            self.solver
        } else {
            let k = match self.cropped.iter().position(|(size, _)| *size == (sx, sy)) {
                Some(k) => k,
                None => {
                    let sub = crate::grid::GridParams {
                        dx_m: grid.dx(),
                        dy_m: grid.dy(),
                        nx: sx,
                        ny: sy,
                    }
                    .validate()?;
                    let s = NormalContactSolver::new(
                        sub,
                        self.solver.contact_modulus_pa(),
                        self.solver.options(),
                    )?;
                    self.cropped.push(((sx, sy), s));
                    self.cropped.len() - 1
                }
            };
            &mut self.cropped[k].1
        };
        let crop = |full: &[f64], out: &mut Vec<f64>| {
            out.clear();
            for i in i0..i1 {
                out.extend_from_slice(&full[i * ny + j0..i * ny + j1]);
            }
        };
        crop(&self.gap, &mut self.sub_gap);
        let mut f23 = Vec::with_capacity(nd);
        let mut pressures: Vec<Option<Vec<f64>>> = Vec::with_capacity(nd);
        // Sub-grid pressures per node, for warm starts within the column.
        let mut local: Vec<Option<Vec<f64>>> = Vec::with_capacity(nd);
        let on_border = |i: usize, j: usize| i == 0 || j == 0 || i == nx - 1 || j == ny - 1;
        let mut solve = |d: f64,
                         start: Option<&[f64]>,
                         solves: &mut usize,
                         iterations: &mut usize|
         -> Result<(f64, Option<Vec<f64>>), ContactError> {
            let sol = solver.solve_for_approach(&self.sub_gap, d, start)?;
            *solves += 1;
            *iterations += sol.iterations;
            let loaded_border = sol.touches_edge
                && (0..sx).any(|a| {
                    (0..sy).any(|b| sol.pressure_pa[a * sy + b] > 0.0 && on_border(i0 + a, j0 + b))
                });
            if loaded_border {
                return Err(ContactError::PatchTouchesGridEdge {
                    context: format!("wheel at x = {:.2} mm, approach {:.2} µm", x * 1e3, d * 1e6),
                });
            }
            let f = sol.force_n.max(0.0).powf(2.0 / 3.0);
            Ok((f, (sol.force_n > 0.0).then_some(sol.pressure_pa)))
        };
        for (id, &rel) in self.approaches.iter().enumerate() {
            let start = match warm.and_then(|w| w[id].as_deref()) {
                Some(w) => {
                    crop(w, &mut self.sub_warm);
                    Some(self.sub_warm.as_slice())
                }
                None => local.last().and_then(|p| p.as_deref()),
            };
            let (f, p) = solve(touch + rel, start, &mut self.solves, &mut self.iterations)?;
            f23.push(f);
            pressures.push(p.as_ref().map(|p| {
                let mut full = vec![0.0; nx * ny];
                for a in 0..sx {
                    full[(i0 + a) * ny + j0..(i0 + a) * ny + j1]
                        .copy_from_slice(&p[a * sy..(a + 1) * sy]);
                }
                full
            }));
            local.push(p);
        }
        let mut nodes = self.approaches.to_vec();
        if let Some(rf) = self.refine {
            // Bisect approach intervals where F^{2/3} bends (a second spot coming into
            // contact puts a kink in it). Screen: a slope jump ΔS at ξ inside interval k
            // (length h) leaves the linear interpolation off by e = ΔS ξ (h − ξ) / h ≤ h b,
            // with b = ΔS (h − ξ) / h or ΔS ξ / h the slope change seen towards either
            // neighbour; the larger of the two is taken (curved neighbours blur the split).
            // Confirmed by solving the midpoint, which is kept either way.
            let slope = |n: &[f64], f: &[f64], k: usize| (f[k + 1] - f[k]) / (n[k + 1] - n[k]);
            let force_error = |f23: f64, e23: f64| 1.5 * f23.max(0.0).sqrt() * e23;
            let mut k = 0;
            while k + 1 < nodes.len() {
                let h = nodes[k + 1] - nodes[k];
                let s = slope(&nodes, &f23, k);
                let mut bend: f64 = 0.0;
                if k > 0 {
                    bend = bend.max((s - slope(&nodes, &f23, k - 1)).abs());
                }
                if k + 2 < nodes.len() {
                    bend = bend.max((slope(&nodes, &f23, k + 1) - s).abs());
                }
                let e23 = h * bend;
                let f_hi = f23[k + 1];
                if h < 2.0 * rf.min_interval_m || rf.accepts(force_error(f_hi, e23), f_hi.powf(1.5))
                {
                    k += 1;
                    continue;
                }
                let rm = 0.5 * (nodes[k] + nodes[k + 1]);
                let start = local[k].as_deref().or(local[k + 1].as_deref());
                let (fm, pm) = solve(touch + rm, start, &mut self.solves, &mut self.iterations)?;
                let interpolated = 0.5 * (f23[k] + f23[k + 1]);
                let ok = rf.accepts(interpolated.max(0.0).powf(1.5) - fm.powf(1.5), fm.powf(1.5));
                nodes.insert(k + 1, rm);
                f23.insert(k + 1, fm);
                local.insert(k + 1, pm);
                if ok {
                    k += 2;
                }
            }
        }
        if flat {
            self.flat = Some((nodes.clone(), f23.clone()));
        }
        Ok(Column {
            x,
            touch,
            nodes,
            f23,
            // A flat column's pressures are not those of its rough neighbours.
            pressures: if flat { vec![None; nd] } else { pressures },
            flat,
        })
    }
}

/// `(F^{2/3}, dF^{2/3}/dδ)` of a column (`col` over its approach nodes `a`) at `r` above
/// its first touch: linear on the segment containing `r`, the end segments extended.
fn eval_column(a: &[f64], col: &[f64], r: f64) -> (f64, f64) {
    let k = a.partition_point(|&v| v <= r).clamp(1, a.len() - 1) - 1;
    let slope = (col[k + 1] - col[k]) / (a[k + 1] - a[k]);
    (col[k] + slope * (r - a[k]), slope)
}

/// A column as `(x, δ0, approach nodes, F^{2/3})`.
type ColumnRef<'a> = (f64, f64, &'a [f64], &'a [f64]);

impl Column {
    fn as_ref(&self) -> ColumnRef<'_> {
        (self.x, self.touch, &self.nodes, &self.f23)
    }
}

/// `(F^{2/3}, dF^{2/3}/dδ)` between two columns at `x` and absolute approach `δ`: the
/// first touch `δ0` interpolated linearly in `x`, both columns evaluated at the same
/// height `r = δ − δ0(x)` above it, then linear in `x`. Counting from first touch keeps
/// the slope changes of `F^{2/3}(r)` (a second spot coming into contact) out of the
/// interpolation in `x`.
fn eval_between(
    (x0, t0, a0, c0): ColumnRef<'_>,
    (x1, t1, a1, c1): ColumnRef<'_>,
    x: f64,
    delta: f64,
) -> (f64, f64) {
    let w = (x - x0) / (x1 - x0);
    let r = delta - (t0 + w * (t1 - t0));
    let (f0, d0) = eval_column(a0, c0, r);
    let (f1, d1) = eval_column(a1, c1, r);
    (f0 + w * (f1 - f0), d0 + w * (d1 - d0))
}

/// Whether the interpolation of `left`–`right` reproduces the solved midpoint column
/// `mid` at each of its approach nodes within tolerance.
fn midpoint_agrees(left: &Column, right: &Column, mid: &Column, rf: &Refinement) -> bool {
    mid.nodes.iter().zip(&mid.f23).all(|(&r, &m)| {
        let (f, _) = eval_between(left.as_ref(), right.as_ref(), mid.x, mid.touch + r);
        rf.accepts(f.max(0.0).powf(1.5) - m.powf(1.5), m.powf(1.5))
    })
}

impl ForceApproachTable {
    /// Solves the contact at every `x_positions_m[i]` (wheel contact point along
    /// the rail (m), strictly increasing) and `approaches_m[j]` ((m), strictly
    /// increasing, at least 2) with the solver's grid.
    ///
    /// Fails if a patch reaches the grid edge (enlarge the grid) or a solve
    /// does not converge.
    pub fn tabulate(
        solver: &mut NormalContactSolver,
        geometry: &ContactGeometry,
        surface: &RailSurface,
        x_positions_m: &[f64],
        approaches_m: &[f64],
    ) -> Result<Self, ContactError> {
        Self::tabulate_with(
            solver,
            geometry,
            surface,
            x_positions_m,
            approaches_m,
            false,
        )
    }

    /// As [`Self::tabulate`], but the approaches of each non-flat position are
    /// counted from its first-touch approach `δ0(x) = min over the grid of h(ξ, y)`
    /// (the approach at which the wheel first touches the rail there; 0 on flat
    /// rail): column `x` holds `δ0(x) + approaches_m[j]`. Over a depression the
    /// useful range then starts where contact starts, instead of wasting solves
    /// on zero force and a large patch on the rims.
    pub fn tabulate_from_first_touch(
        solver: &mut NormalContactSolver,
        geometry: &ContactGeometry,
        surface: &RailSurface,
        x_positions_m: &[f64],
        approaches_m: &[f64],
    ) -> Result<Self, ContactError> {
        Self::tabulate_with(solver, geometry, surface, x_positions_m, approaches_m, true)
    }

    fn tabulate_with(
        solver: &mut NormalContactSolver,
        geometry: &ContactGeometry,
        surface: &RailSurface,
        x_positions_m: &[f64],
        approaches_m: &[f64],
        from_first_touch: bool,
    ) -> Result<Self, ContactError> {
        check_positions_and_approaches(x_positions_m, approaches_m)?;
        let mut cs = ColumnSolver::new(
            solver,
            geometry,
            surface,
            approaches_m,
            from_first_touch,
            None,
        )?;
        let mut table = Self::empty(approaches_m);
        // Pressures of the previous non-flat position, per approach.
        let mut previous: Option<Vec<Option<Vec<f64>>>> = None;
        for &x in x_positions_m {
            let col = cs.column(x, previous.as_deref())?;
            table.push(&col);
            if !col.flat {
                previous = Some(col.pressures);
            }
        }
        table.solves = cs.solves;
        table.iterations = cs.iterations;
        Ok(table)
    }

    fn empty(approaches_m: &[f64]) -> Self {
        Self {
            x_m: Vec::new(),
            approach_m: approaches_m.to_vec(),
            nodes_m: Vec::new(),
            starts: vec![0],
            touch_m: Vec::new(),
            f23: Vec::new(),
            solves: 0,
            iterations: 0,
        }
    }

    fn push(&mut self, col: &Column) {
        self.x_m.push(col.x);
        self.touch_m.push(col.touch);
        self.nodes_m.extend_from_slice(&col.nodes);
        self.f23.extend_from_slice(&col.f23);
        self.starts.push(self.f23.len());
    }

    /// Tabulates a passage (see [`PassagePlan`]) over `x_start_m..=x_end_m`, approaches
    /// counted from each position's first touch `δ0(x)` up to `δ0(x) + max_approach_m`
    /// ([`Self::tabulate_from_first_touch`]), both axes refined adaptively; the tolerance
    /// is `force_tolerance · max(F, force_floor_n)` on forces up to `max_force_n`.
    ///
    /// Positions: first every `spacing_m` wherever the rail surface is not flat under
    /// the potential contact area (plus one flat neighbour on each side of such a
    /// stretch, and both ends); flat stretches between them are exact (one shared
    /// smooth-rail column). Then each interval is bisected: its midpoint column is
    /// solved and kept, and while the interpolation between the interval's ends misses
    /// the midpoint's solved force at any of its approach nodes by more than the
    /// tolerance, both halves are bisected again, down to `min_spacing_m`. `F(x, δ)`
    /// bends fastest in `x` near a depression's centre, where the contact passes from
    /// one flank to the other; the bisection puts the positions there.
    ///
    /// Approaches: `n_approaches + 1` evenly spaced nodes per column, and intervals where
    /// `F^{2/3}` bends (a second spot coming into contact) bisected while the midpoint
    /// solve misses the linear interpolation by more than the tolerance, down to an
    /// eighth of the base interval (screened by the slope changes, so straight stretches
    /// cost no solve).
    pub fn tabulate_passage(
        solver: &mut NormalContactSolver,
        geometry: &ContactGeometry,
        surface: &RailSurface,
        plan: &PassagePlan,
    ) -> Result<Self, ContactError> {
        let xs = plan.base_positions(solver.grid(), surface)?;
        let ds: Vec<f64> = (0..=plan.n_approaches)
            .map(|k| plan.max_approach_m * k as f64 / plan.n_approaches as f64)
            .collect();
        let refine = Refinement {
            tolerance: plan.force_tolerance,
            floor_n: plan.force_floor_n,
            max_force_n: plan.max_force_n,
            // Finest approach interval: 1/8 of the base interval.
            min_interval_m: plan.max_approach_m / (8 * plan.n_approaches) as f64,
        };
        let mut cs = ColumnSolver::new(solver, geometry, surface, &ds, true, Some(refine))?;
        let mut table = Self::empty(&ds);
        let mut left = cs.column(xs[0], None)?;
        table.push(&left);
        for &x in &xs[1..] {
            let warm = (!left.flat).then_some(left.pressures.as_slice());
            // Pending right ends, nearest last: depth-first bisection, so the columns
            // come out in order and only the pending ones keep their pressures.
            let mut pending = vec![cs.column(x, warm)?];
            while let Some(right) = pending.last() {
                let split = !(left.flat && right.flat)
                    && right.x - left.x >= 2.0 * plan.min_spacing_m * (1.0 - 1e-9);
                let mid = if split {
                    let near = if left.flat { right } else { &left };
                    let warm = (!near.flat).then_some(near.pressures.as_slice());
                    Some(cs.column(0.5 * (left.x + right.x), warm)?)
                } else {
                    None
                };
                let accept = mid
                    .as_ref()
                    .is_none_or(|m| midpoint_agrees(&left, right, m, &refine));
                match (accept, mid) {
                    (false, Some(m)) => pending.push(m),
                    (_, m) => {
                        let Some(right) = pending.pop() else { break };
                        if let Some(m) = m {
                            table.push(&m);
                        }
                        table.push(&right);
                        left = right;
                    }
                }
            }
        }
        table.solves = cs.solves;
        table.iterations = cs.iterations;
        Ok(table)
    }

    /// Tabulated positions (m).
    pub fn x_positions_m(&self) -> &[f64] {
        &self.x_m
    }

    /// Base approaches (m), relative to each column's first touch
    /// ([`Self::first_touch_m`]; absolute for [`Self::tabulate`]); a column may hold
    /// more ([`Self::column_approaches_m`]).
    pub fn approaches_m(&self) -> &[f64] {
        &self.approach_m
    }

    /// First-touch approach `δ0(x)` of each tabulated position (m; 0 on flat
    /// rail and for [`Self::tabulate`]).
    pub fn first_touch_m(&self) -> &[f64] {
        &self.touch_m
    }

    /// Approach nodes of column `ix` above its first touch (m): the base approaches plus
    /// those the adaptive refinement added; `None` past the last column.
    pub fn column_approaches_m(&self, ix: usize) -> Option<&[f64]> {
        (ix + 1 < self.starts.len()).then(|| self.col(ix).2)
    }

    /// Number of contact solves the tabulation needed.
    pub fn solves(&self) -> usize {
        self.solves
    }

    /// Conjugate-gradient iterations summed over all solves.
    pub fn iterations(&self) -> usize {
        self.iterations
    }

    /// Column `ix`.
    fn col(&self, ix: usize) -> ColumnRef<'_> {
        let (a, b) = (self.starts[ix], self.starts[ix + 1]);
        (
            self.x_m[ix],
            self.touch_m[ix],
            &self.nodes_m[a..b],
            &self.f23[a..b],
        )
    }

    /// Interpolated `(F, dF/dδ)` (N, N/m) at wheel position `x` (m) and
    /// approach `δ` (m); `(0, 0)` where the interpolant says no contact.
    pub fn force_and_stiffness(&self, x_m: f64, approach_m: f64) -> (f64, f64) {
        let xs = &self.x_m;
        let last = xs.len() - 1;
        let end = |ix: usize| {
            let (_, t, a, c) = self.col(ix);
            eval_column(a, c, approach_m - t)
        };
        let (f, df) = if xs.len() == 1 || x_m <= xs[0] {
            end(0)
        } else if x_m >= xs[last] {
            end(last)
        } else {
            let k = xs.partition_point(|&v| v <= x_m) - 1;
            eval_between(self.col(k), self.col(k + 1), x_m, approach_m)
        };
        if f > 0.0 && f.is_finite() {
            // F = f^{3/2}, dF/dδ = 1.5 f^{1/2} df/dδ.
            (f * f.sqrt(), 1.5 * f.sqrt() * df.max(0.0))
        } else {
            (0.0, 0.0)
        }
    }

    /// Interpolated contact force `F(x, δ)` (N) (see module docs).
    pub fn force_n(&self, x_m: f64, approach_m: f64) -> f64 {
        self.force_and_stiffness(x_m, approach_m).0
    }
}
