//! Normal contact of two elastic half-spaces of the same material on a
//! rectangular grid: Polonsky & Keer's constrained conjugate gradients with
//! FFT-accelerated (zero-padded, aperiodic) influence products.
//!
//! Problem (Kalker's variational form): given the undeformed gap `h_k` (m)
//! between the surfaces at element centres (approach measured from first
//! touch of the smooth rail, see [`crate::geometry`]) and the approach `δ`,
//! find element pressures `p_k >= 0` (Pa) such that the deformed gap
//!
//! `g_k = h_k - δ + Σ_l C_{k-l} p_l`
//!
//! satisfies `g_k >= 0`, `p_k g_k = 0`. `C` is the Love influence
//! coefficient ([`crate::grid::influence_coefficient`]). This minimises the
//! convex complementary energy `½ pᵀCp + pᵀ(h - δ)` over `p >= 0`. Force
//! control (given `F = Σ p_k dx dy`) adds the load as a constraint and returns
//! `δ` as its Lagrange multiplier (the mean of `h + Cp` over the contact).
//!
//! Source: I. A. Polonsky, L. M. Keer, "A new numerical method for solving
//! rough contact problems based on the multi-level multi-summation and
//! conjugate gradient techniques", Wear 231 (1999) 206–219; the product `Cp`
//! is a linear (not circular) convolution done by FFT on a grid zero-padded to
//! at least `(2nx - 1) × (2ny - 1)` (Liu, Wang & Liu, Wear 243 (2000) 101–111), so there is no
//! periodic wrap-around.
//!
//! FFT convention: rustfft's unnormalised forward/inverse transforms; the
//! inverse's `1/(px py)` is folded into the transformed kernel.

use std::fmt;
use std::sync::Arc;

use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

use crate::error::{ContactError, InvalidField};
use crate::grid::{HalfSpaceGrid, influence_coefficient};

/// Iteration control for [`NormalContactSolver`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverOptions {
    /// Stop when the relative pressure change `Σ|Δp| / Σp` of one iteration
    /// falls below this (Polonsky–Keer's criterion). Default 1e-6, which
    /// leaves a force error below 1e-6 on Hertz grids.
    pub tolerance: f64,
    /// Fail with [`ContactError::NotConverged`] after this many iterations.
    pub max_iterations: usize,
}

impl Default for SolverOptions {
    fn default() -> Self {
        Self {
            tolerance: 1e-6,
            max_iterations: 2000,
        }
    }
}

/// Result of one normal contact solve (SI units).
#[derive(Debug, Clone, PartialEq)]
pub struct ContactSolution {
    /// Total normal force `F = Σ p dx dy` (N).
    pub force_n: f64,
    /// Approach `δ` (m) (given, or found for force control).
    pub approach_m: f64,
    /// Element pressures (Pa), row-major `i·ny + j` (see [`HalfSpaceGrid`]).
    pub pressure_pa: Vec<f64>,
    /// Area of the loaded elements (m²).
    pub contact_area_m2: f64,
    /// Extent of the loaded elements along the track (m) (whole elements).
    pub patch_length_m: f64,
    /// Extent of the loaded elements across the track (m) (whole elements).
    pub patch_width_m: f64,
    /// Largest element pressure (Pa).
    pub peak_pressure_pa: f64,
    /// Conjugate-gradient iterations used.
    pub iterations: usize,
    /// True if an element on the border of the grid carries pressure: the
    /// potential contact area was too small and the result is not trustworthy.
    pub touches_edge: bool,
}

impl ContactSolution {
    /// Element-centre position of the pressure centroid relative to the grid
    /// centre `(x, y)` (m); `(0, 0)` without contact.
    pub fn centroid_m(&self, grid: &HalfSpaceGrid) -> (f64, f64) {
        let (mut sx, mut sy, mut s) = (0.0, 0.0, 0.0);
        for i in 0..grid.nx() {
            for j in 0..grid.ny() {
                let p = self.pressure_pa[i * grid.ny() + j];
                sx += p * grid.x_of(i);
                sy += p * grid.y_of(j);
                s += p;
            }
        }
        if s > 0.0 {
            (sx / s, sy / s)
        } else {
            (0.0, 0.0)
        }
    }
}

/// FFT plans, the transformed influence kernel and scratch for `C p`.
///
/// Real-to-complex transforms along y (`py/2 + 1` bins), complex transforms
/// along x. The kernel is even in x and y, so its transform is real.
struct Convolver {
    nx: usize,
    ny: usize,
    /// Padded lengths (>= 2n - 1, even, FFT-friendly).
    px: usize,
    /// Spectral bins along y, `py/2 + 1`.
    nh: usize,
    /// Real transformed kernel, `[j][i]` layout, `nh × px`, including `1/(px py)`.
    kernel_hat: Vec<f64>,
    /// Spatial kernel `C(di, dj)`, `(2nx-1) × (2ny-1)`, offset `(nx-1, ny-1)` at
    /// `(0, 0)`, for sparse updates of `C p`.
    kernel_space: Vec<f64>,
    row_fwd: Arc<dyn RealToComplex<f64>>,
    row_inv: Arc<dyn ComplexToReal<f64>>,
    col_fwd: Arc<dyn Fft<f64>>,
    col_inv: Arc<dyn Fft<f64>>,
    /// One real row, length py.
    row: Vec<f64>,
    /// One half spectrum, length nh.
    spec: Vec<Complex<f64>>,
    /// Transposed spectra `[j][i]`, `nh × px`.
    cols: Vec<Complex<f64>>,
    scratch: Vec<Complex<f64>>,
    /// Output rows `apply` computes (the others are set to 0), length nx.
    rows_out: Vec<bool>,
}

impl Convolver {
    fn new(grid: &HalfSpaceGrid, e_star: f64) -> Self {
        let (nx, ny) = (grid.nx(), grid.ny());
        let (px, py) = (padded_len(nx), padded_len(ny));
        let nh = py / 2 + 1;
        let mut real_planner = RealFftPlanner::<f64>::new();
        let row_fwd = real_planner.plan_fft_forward(py);
        let row_inv = real_planner.plan_fft_inverse(py);
        let mut planner = FftPlanner::new();
        let col_fwd = planner.plan_fft_forward(px);
        let col_inv = planner.plan_fft_inverse(px);
        let scratch_len = [
            row_fwd.get_scratch_len(),
            row_inv.get_scratch_len(),
            col_fwd.get_inplace_scratch_len(),
            col_inv.get_inplace_scratch_len(),
        ]
        .into_iter()
        .max()
        .unwrap_or(0);
        let zero = Complex::new(0.0, 0.0);
        let mut conv = Self {
            nx,
            ny,
            px,
            nh,
            kernel_hat: vec![0.0; nh * px],
            kernel_space: vec![0.0; (2 * nx - 1) * (2 * ny - 1)],
            row_fwd,
            row_inv,
            col_fwd,
            col_inv,
            row: vec![0.0; py],
            spec: vec![zero; nh],
            cols: vec![zero; nh * px],
            scratch: vec![zero; scratch_len],
            rows_out: vec![true; nx],
        };
        // Kernel in wrap-around order: offset d in -(n-1)..=(n-1) at index d mod p;
        // indices n..=p-n stay 0 (never reached by a product of two n-long arrays).
        let (dx, dy) = (grid.dx(), grid.dy());
        let norm = 1.0 / (px * py) as f64;
        let (nxi, nyi) = (nx as isize, ny as isize);
        for ii in 0..px {
            let di = if ii < nx {
                ii as isize
            } else if ii > px - nx {
                ii as isize - px as isize
            } else {
                // Unused offsets: the whole row is zero.
                conv.row.fill(0.0);
                conv.forward_row_into_cols(ii);
                continue;
            };
            debug_assert!(di.abs() < nxi);
            conv.row.fill(0.0);
            let space_row = (di + nxi - 1) as usize * (2 * ny - 1);
            for dj in -(nyi - 1)..nyi {
                let jj = dj.rem_euclid(py as isize) as usize;
                let c = influence_coefficient(di as f64 * dx, dj as f64 * dy, dx, dy, e_star);
                conv.kernel_space[space_row + (dj + nyi - 1) as usize] = c;
                conv.row[jj] = norm * c;
            }
            conv.forward_row_into_cols(ii);
        }
        conv.col_fwd
            .process_with_scratch(&mut conv.cols, &mut conv.scratch);
        for (k, c) in conv.kernel_hat.iter_mut().zip(&conv.cols) {
            *k = c.re;
        }
        conv
    }

    /// Real FFT of `self.row` into column `i` of the transposed spectra.
    fn forward_row_into_cols(&mut self, i: usize) {
        // Lengths are fixed at construction, so the transform cannot fail.
        let _ = self
            .row_fwd
            .process_with_scratch(&mut self.row, &mut self.spec, &mut self.scratch);
        for (j, s) in self.spec.iter().enumerate() {
            self.cols[j * self.px + i] = *s;
        }
    }

    /// `u += C e_k · amount`: the displacement of a pressure `amount` on the
    /// single element `k` added by direct summation (O(n), for sparse updates).
    fn add_point(&self, k: usize, amount: f64, u: &mut [f64]) {
        let (nx, ny) = (self.nx, self.ny);
        let (ki, kj) = (k / ny, k % ny);
        let width = 2 * ny - 1;
        for i in 0..nx {
            // Offset di = i - ki, dj = j - kj: row (di + nx - 1), columns from (ny - 1 - kj).
            let row = (i + nx - 1 - ki) * width + (ny - 1 - kj);
            let kernel = &self.kernel_space[row..row + ny];
            for (dst, c) in u[i * ny..(i + 1) * ny].iter_mut().zip(kernel) {
                *dst += amount * c;
            }
        }
    }

    /// `out = C * input` (aperiodic), both `nx·ny` row-major.
    fn apply(&mut self, input: &[f64], out: &mut [f64]) {
        let (nx, ny, px, nh) = (self.nx, self.ny, self.px, self.nh);
        let zero = Complex::new(0.0, 0.0);
        for i in 0..nx {
            let src = &input[i * ny..(i + 1) * ny];
            if src.iter().all(|&v| v == 0.0) {
                // CG directions vanish off the contact set: most rows are zero, and so
                // are their transforms.
                for j in 0..nh {
                    self.cols[j * px + i] = zero;
                }
                continue;
            }
            self.row[..ny].copy_from_slice(src);
            self.row[ny..].fill(0.0);
            self.forward_row_into_cols(i);
        }
        // Rows i >= nx of the padded input are zero.
        for j in 0..nh {
            self.cols[j * px + nx..(j + 1) * px].fill(zero);
        }
        self.col_fwd
            .process_with_scratch(&mut self.cols, &mut self.scratch);
        for (c, k) in self.cols.iter_mut().zip(&self.kernel_hat) {
            *c *= *k;
        }
        self.col_inv
            .process_with_scratch(&mut self.cols, &mut self.scratch);
        // Only output rows i < nx are needed, and of those the selected ones.
        for i in 0..nx {
            if !self.rows_out[i] {
                out[i * ny..(i + 1) * ny].fill(0.0);
                continue;
            }
            for (j, s) in self.spec.iter_mut().enumerate() {
                *s = self.cols[j * px + i];
            }
            // Hermitian symmetry makes these exactly real; drop rounding noise.
            self.spec[0].im = 0.0;
            self.spec[nh - 1].im = 0.0;
            let _ =
                self.row_inv
                    .process_with_scratch(&mut self.spec, &mut self.row, &mut self.scratch);
            out[i * ny..(i + 1) * ny].copy_from_slice(&self.row[..ny]);
        }
    }
}

/// Smallest FFT-friendly even length `2^a 3^b >= 2n - 1` (zero padding for an
/// aperiodic product of two n-long sequences; small prime factors keep the
/// transforms fast).
fn padded_len(n: usize) -> usize {
    let need = 2 * n - 1;
    let mut best = need.next_power_of_two();
    let mut three = 1usize;
    while three < best {
        // Even lengths only (the real transform's Nyquist bin is then real).
        let mut m = 2 * three;
        while m < need {
            m *= 2;
        }
        best = best.min(m);
        three *= 3;
    }
    best
}

/// The window `[r0, r0 + wx) × [c0, c0 + wy)` of a grid with `ny` columns that a solve
/// runs on, its values compacted row-major to the front of the full-grid vectors.
#[derive(Debug, Clone, Copy)]
struct Window {
    r0: usize,
    c0: usize,
    wx: usize,
    wy: usize,
    ny: usize,
}

impl Window {
    /// Moves the compacted window values back to their full-grid places, zero
    /// elsewhere (in reverse order: every destination is at or after its source).
    fn expand(&self, v: &mut [f64]) {
        let Window { r0, c0, wx, wy, ny } = *self;
        for a in (0..wx).rev() {
            for b in (0..wy).rev() {
                v[(r0 + a) * ny + c0 + b] = v[a * wy + b];
            }
        }
        for (k, x) in v.iter_mut().enumerate() {
            let (i, j) = (k / ny, k % ny);
            if !(r0..r0 + wx).contains(&i) || !(c0..c0 + wy).contains(&j) {
                *x = 0.0;
            }
        }
    }
}

/// Start and length of the smallest run of `WINDOW_STEP`-multiple length (or all) that
/// holds every `true` of `need`, centred on them and inside `0..need.len()`.
fn window_of(need: &[bool]) -> (usize, usize) {
    let n = need.len();
    let first = need.iter().position(|&b| b).unwrap_or(0);
    let last = need.iter().rposition(|&b| b).unwrap_or(n - 1);
    let len = (last + 1 - first).max(WINDOW_STEP).div_ceil(WINDOW_STEP) * WINDOW_STEP;
    if len >= n {
        (0, n)
    } else {
        (
            ((first + last + 1).saturating_sub(len) / 2).min(n - len),
            len,
        )
    }
}

/// What the solve holds fixed.
#[derive(Debug, Clone, Copy)]
enum Target {
    Approach(f64),
    Force(f64),
}

/// Half-space normal contact solver: plans its FFTs and allocates its scratch
/// once for a grid, then solves many gaps (plan once, solve many).
pub struct NormalContactSolver {
    grid: HalfSpaceGrid,
    e_star: f64,
    options: SolverOptions,
    conv: Convolver,
    /// Convolvers for windows of fewer rows (see `solve`), planned on first use.
    windows: Vec<Convolver>,
    /// Rows and columns of the full grid that need `u = C p` in the current solve.
    rows_need: Vec<bool>,
    cols_need: Vec<bool>,
    h: Vec<f64>,
    p: Vec<f64>,
    p_old: Vec<f64>,
    u: Vec<f64>,
    g: Vec<f64>,
    t: Vec<f64>,
    r: Vec<f64>,
    /// Pressure changes off the CG step (clipping, re-entry): `(element, Δp)`.
    changes: Vec<(usize, f64)>,
}

/// Up to this many off-step pressure changes, `C p` is updated by direct
/// summation (n operations each) instead of a full FFT product (some hundred
/// times dearer on the bench grids, so 64 is still well below break-even).
const MAX_SPARSE_UPDATES: usize = 64;

/// Solve windows are whole multiples of this many rows (fewer FFT plans).
const WINDOW_STEP: usize = 8;

impl fmt::Debug for NormalContactSolver {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("NormalContactSolver")
            .field("grid", &self.grid)
            .field("contact_modulus_pa", &self.e_star)
            .field("options", &self.options)
            .finish_non_exhaustive()
    }
}

impl NormalContactSolver {
    /// Plans the FFTs for `grid` with contact modulus
    /// `E* = [(1-ν₁²)/E₁ + (1-ν₂²)/E₂]⁻¹` (Pa) (same steel: `E / (2(1-ν²))`).
    pub fn new(
        grid: HalfSpaceGrid,
        contact_modulus_pa: f64,
        options: SolverOptions,
    ) -> Result<Self, ContactError> {
        let mut errors = Vec::new();
        if !(contact_modulus_pa.is_finite() && contact_modulus_pa > 0.0) {
            errors.push(InvalidField::new(
                "contact_modulus_pa",
                format!("must be finite and positive (got {contact_modulus_pa})"),
            ));
        }
        if !(options.tolerance.is_finite() && options.tolerance > 0.0 && options.tolerance < 1.0) {
            errors.push(InvalidField::new(
                "tolerance",
                format!("must be in (0, 1) (got {})", options.tolerance),
            ));
        }
        if options.max_iterations == 0 {
            errors.push(InvalidField::new("max_iterations", "must be positive"));
        }
        if !errors.is_empty() {
            return Err(ContactError::InvalidParameters(errors));
        }
        let n = grid.len();
        Ok(Self {
            conv: Convolver::new(&grid, contact_modulus_pa),
            windows: Vec::new(),
            rows_need: vec![true; grid.nx()],
            cols_need: vec![true; grid.ny()],
            grid,
            e_star: contact_modulus_pa,
            options,
            h: vec![0.0; n],
            p: vec![0.0; n],
            p_old: vec![0.0; n],
            u: vec![0.0; n],
            g: vec![0.0; n],
            t: vec![0.0; n],
            r: vec![0.0; n],
            changes: Vec::new(),
        })
    }

    /// The grid this solver was planned for.
    pub fn grid(&self) -> &HalfSpaceGrid {
        &self.grid
    }

    /// Iteration control.
    pub fn options(&self) -> SolverOptions {
        self.options
    }

    /// Contact modulus `E*` (Pa).
    pub fn contact_modulus_pa(&self) -> f64 {
        self.e_star
    }

    /// Combined surface displacement `C p` (m) for element pressures `p` (Pa)
    /// (FFT, aperiodic). Exposed for tests and diagnostics.
    pub fn displacement(&mut self, pressure_pa: &[f64]) -> Result<Vec<f64>, ContactError> {
        self.check_len("pressure_pa", pressure_pa.len())?;
        let mut out = vec![0.0; self.grid.len()];
        self.conv.rows_out.fill(true);
        self.conv.apply(pressure_pa, &mut out);
        Ok(out)
    }

    /// Solves for the pressures at a prescribed approach `δ` (m).
    ///
    /// `gap_m`: undeformed gap at the element centres (m), row-major.
    /// `warm_start`: pressures of a nearby solution (previous time step,
    /// neighbouring position or approach) to start from; it is rescaled
    /// optimally before iterating. Returns zero force if the surfaces do not
    /// touch (`gap > δ` everywhere).
    pub fn solve_for_approach(
        &mut self,
        gap_m: &[f64],
        approach_m: f64,
        warm_start: Option<&[f64]>,
    ) -> Result<ContactSolution, ContactError> {
        if !approach_m.is_finite() {
            return Err(ContactError::InvalidParameters(vec![InvalidField::new(
                "approach_m",
                format!("must be finite (got {approach_m})"),
            )]));
        }
        self.solve(gap_m, Target::Approach(approach_m), warm_start)
    }

    /// Solves for the pressures and the approach at a prescribed total normal
    /// force `F` (N) > 0 (Polonsky–Keer load control).
    pub fn solve_for_force(
        &mut self,
        gap_m: &[f64],
        force_n: f64,
        warm_start: Option<&[f64]>,
    ) -> Result<ContactSolution, ContactError> {
        if !(force_n.is_finite() && force_n > 0.0) {
            return Err(ContactError::ForceTarget {
                force_n,
                reason: "the force must be finite and positive".into(),
            });
        }
        self.solve(gap_m, Target::Force(force_n), warm_start)
    }

    fn check_len(&self, name: &str, len: usize) -> Result<(), ContactError> {
        if len == self.grid.len() {
            Ok(())
        } else {
            Err(ContactError::InvalidParameters(vec![InvalidField::new(
                name,
                format!(
                    "has {len} values, the grid has {} x {} = {}",
                    self.grid.nx(),
                    self.grid.ny(),
                    self.grid.len()
                ),
            )]))
        }
    }

    fn solve(
        &mut self,
        gap_m: &[f64],
        target: Target,
        warm_start: Option<&[f64]>,
    ) -> Result<ContactSolution, ContactError> {
        self.check_len("gap_m", gap_m.len())?;
        if let Some(k) = gap_m.iter().position(|v| !v.is_finite()) {
            return Err(ContactError::InvalidParameters(vec![InvalidField::new(
                "gap_m",
                format!("element {k} is not finite ({})", gap_m[k]),
            )]));
        }
        if let Some(w) = warm_start {
            self.check_len("warm_start", w.len())?;
        }
        let area = self.grid.element_area();
        let n = self.grid.len();
        let force_control = matches!(target, Target::Force(_));
        // Effective gap h - δ (approach control) or h (force control: δ is the multiplier).
        match target {
            Target::Approach(delta) => {
                for (he, &h) in self.h.iter_mut().zip(gap_m) {
                    *he = h - delta;
                }
            }
            Target::Force(_) => self.h.copy_from_slice(gap_m),
        }

        // Initial pressures.
        let warm_usable = warm_start.is_some_and(|w| w.iter().any(|&v| v > 0.0));
        if let (true, Some(w)) = (warm_usable, warm_start) {
            for (p, &v) in self.p.iter_mut().zip(w) {
                *p = if v.is_finite() { v.max(0.0) } else { 0.0 };
            }
        } else {
            match target {
                Target::Approach(_) => {
                    for (p, &h) in self.p.iter_mut().zip(&self.h) {
                        *p = (-h).max(0.0);
                    }
                }
                Target::Force(_) => {
                    // Rigid overlap at the 15 % quantile of the gap: a patch of the
                    // right order of size; its amplitude is fixed by the load below.
                    let mut sorted = self.h.clone();
                    sorted.sort_by(f64::total_cmp);
                    let level = sorted[(n * 15) / 100];
                    for (p, &h) in self.p.iter_mut().zip(&self.h) {
                        *p = (level - h).max(0.0);
                    }
                }
            }
        }
        if self.p.iter().all(|&v| v <= 0.0) {
            // Approach control with no overlap: the bodies do not touch.
            if let Target::Approach(delta) = target {
                return Ok(self.solution(delta, 0));
            }
            // Degenerate gap (constant): start from uniform pressure.
            self.p.fill(1.0);
        }
        // Approach control: only rows that hold an element with h - δ < 0 or p > 0 need
        // `u = C p`; elsewhere p = 0 and g = h - δ + u >= 0 (u >= 0), so no element there
        // can enter the contact set, and its u is never read. Skipping their inverse
        // transforms (u set to 0, still g >= 0) leaves the iteration unchanged. (Force
        // control does not know δ in advance: all rows.)
        // Those elements alone then make up the problem: it is solved on the smallest
        // window of rows and columns that holds them (multiples of WINDOW_STEP, so few
        // plans), whose zero-padded transforms are shorter.
        let (nx, ny) = (self.grid.nx(), self.grid.ny());
        for (i, need) in self.rows_need.iter_mut().enumerate() {
            let (h, p) = (&self.h[i * ny..(i + 1) * ny], &self.p[i * ny..(i + 1) * ny]);
            *need = force_control || h.iter().zip(p).any(|(&h, &p)| h < 0.0 || p > 0.0);
        }
        // Columns likewise (a window of whole columns of those rows).
        self.cols_need.fill(force_control);
        for (i, &need) in self.rows_need.iter().enumerate() {
            if need && !force_control {
                let (h, p) = (&self.h[i * ny..(i + 1) * ny], &self.p[i * ny..(i + 1) * ny]);
                for ((c, &h), &p) in self.cols_need.iter_mut().zip(h).zip(p) {
                    *c |= h < 0.0 || p > 0.0;
                }
            }
        }
        let (r0, wx) = window_of(&self.rows_need);
        let (c0, wy) = window_of(&self.cols_need);
        // Displacement per unit pressure of an element on itself [m/Pa].
        let self_compliance =
            influence_coefficient(0.0, 0.0, self.grid.dx(), self.grid.dy(), self.e_star);
        let (max_iterations, tolerance) = (self.options.max_iterations, self.options.tolerance);
        let window = match self.windows.iter().position(|c| (c.nx, c.ny) == (wx, wy)) {
            _ if (wx, wy) == (nx, ny) => None,
            Some(k) => Some(k),
            None => {
                let sub = crate::grid::GridParams {
                    dx_m: self.grid.dx(),
                    dy_m: self.grid.dy(),
                    nx: wx,
                    ny: wy,
                }
                .validate()?;
                self.windows.push(Convolver::new(&sub, self.e_star));
                Some(self.windows.len() - 1)
            }
        };
        // Compact h and p of the window to the front (row-major, wy per row); every
        // destination index is at most its source index, so in place, in order.
        for a in 0..wx {
            for b in 0..wy {
                let (dst, src) = (a * wy + b, (r0 + a) * ny + c0 + b);
                self.h[dst] = self.h[src];
                self.p[dst] = self.p[src];
            }
        }
        let win = Window { r0, c0, wx, wy, ny };
        let Self {
            conv: full_conv,
            windows,
            rows_need,
            h: hs,
            p: ps,
            p_old: pos,
            u: us,
            g: gs,
            t: ts,
            r: rs,
            changes,
            ..
        } = self;
        let conv: &mut Convolver = match window {
            Some(k) => &mut windows[k],
            None => full_conv,
        };
        conv.rows_out.copy_from_slice(&rows_need[r0..r0 + wx]);
        let n = wx * wy;
        let (hs, ps, pos) = (&mut hs[..n], &mut ps[..n], &mut pos[..n]);
        let (us, gs, ts, rs) = (&mut us[..n], &mut gs[..n], &mut ts[..n], &mut rs[..n]);
        // Optimal initial amplitude: for approach control minimise the energy
        // along p (α = -pᵀh / pᵀCp); for force control match the load.
        conv.apply(ps, us);
        let alpha = match target {
            Target::Approach(_) => {
                let num: f64 = ps.iter().zip(hs.iter()).map(|(p, h)| p * h).sum();
                let den: f64 = ps.iter().zip(us.iter()).map(|(p, u)| p * u).sum();
                if den > 0.0 && num < 0.0 {
                    -num / den
                } else {
                    1.0
                }
            }
            Target::Force(w) => w / (ps.iter().sum::<f64>() * area),
        };
        for (p, u) in ps.iter_mut().zip(us.iter_mut()) {
            *p *= alpha;
            *u *= alpha;
        }

        let mut g_old = 1.0_f64;
        let mut reset = true;
        let mut mean_gap = 0.0_f64;
        let mut residual = f64::INFINITY;
        // `u = C p` is kept current without a convolution: a CG step moves
        // pressures along t (u -= τ C t), and the few elements clipped or
        // re-entering are added by direct summation; many such changes need a
        // fresh product, and a periodic refresh bounds round-off drift.
        let mut u_current = true;
        let mut since_refresh = 0usize;
        for iteration in 1..=max_iterations {
            if !u_current || since_refresh >= 20 {
                conv.apply(ps, us);
                since_refresh = 0;
            }
            since_refresh += 1;
            // Deformed gap, its mean and squared norm over the current contact set.
            let (mut n_c, mut sum_g, mut g_norm) = (0usize, 0.0, 0.0);
            // Zipped slices (no bounds checks in the hot loops).
            for (((gk, &u), &h), &p) in gs.iter_mut().zip(us.iter()).zip(hs.iter()).zip(ps.iter()) {
                let g = u + h;
                *gk = g;
                if p > 0.0 {
                    n_c += 1;
                    sum_g += g;
                    g_norm += g * g;
                }
            }
            if n_c == 0 {
                // Everything separated: only possible in approach control.
                if let Target::Approach(delta) = target {
                    self.p.fill(0.0);
                    return Ok(self.solution(delta, iteration));
                }
            }
            if force_control && n_c > 0 {
                mean_gap = sum_g / n_c as f64;
                g_norm = 0.0;
                for k in 0..n {
                    gs[k] -= mean_gap;
                    if ps[k] > 0.0 {
                        g_norm += gs[k] * gs[k];
                    }
                }
            }
            // Conjugate direction on the contact set (steepest descent after a reset).
            let beta = if reset || g_old <= 0.0 {
                0.0
            } else {
                g_norm / g_old
            };
            let mut num = 0.0;
            for ((tk, &g), &p) in ts.iter_mut().zip(gs.iter()).zip(ps.iter()) {
                *tk = if p > 0.0 {
                    let t = g + beta * *tk;
                    num += g * t;
                    t
                } else {
                    0.0
                };
            }
            g_old = g_norm;
            conv.apply(ts, rs);
            // Force control projects C t onto zero mean over the contact set.
            let mean_r = if force_control {
                let mut sum_r = 0.0;
                for k in 0..n {
                    if ps[k] > 0.0 {
                        sum_r += rs[k];
                    }
                }
                sum_r / n_c.max(1) as f64
            } else {
                0.0
            };
            let mut den = 0.0;
            for ((&r, &t), &p) in rs.iter().zip(ts.iter()).zip(ps.iter()) {
                if p > 0.0 {
                    den += (r - mean_r) * t;
                }
            }
            let tau = if den > 0.0 { num / den } else { 0.0 };
            // Step, projection onto p >= 0, and re-entry of overlapping points; the
            // displacement follows the step (u -= τ C t; stale, and refreshed, if too many
            // off-step changes), and the pressure change is summed on the way.
            reset = false;
            changes.clear();
            let (mut change, mut total) = (0.0, 0.0);
            for (u, &r) in us.iter_mut().zip(rs.iter()) {
                *u -= tau * r;
            }
            pos.copy_from_slice(ps);
            for (k, ((pk, &t), &g)) in ps.iter_mut().zip(ts.iter()).zip(gs.iter()).enumerate() {
                let old = *pk;
                if old > 0.0 {
                    let next = old - tau * t;
                    if next < 0.0 {
                        changes.push((k, -next));
                    }
                    *pk = next.max(0.0);
                } else if g < 0.0 {
                    // Overlap outside the contact set: add it (PK step 9), restart CG.
                    *pk = -tau.max(0.0) * g;
                    if *pk <= 0.0 {
                        // τ = 0 (e.g. empty set): seed with the overlap itself, scaled by
                        // a typical element compliance.
                        *pk = -g / self_compliance;
                    }
                    changes.push((k, *pk));
                    reset = true;
                }
                change += (*pk - old).abs();
                total += *pk;
            }
            u_current = changes.len() <= MAX_SPARSE_UPDATES;
            if u_current {
                for &(k, dp) in changes.iter() {
                    conv.add_point(k, dp, us);
                }
            }
            if let Target::Force(w) = target {
                // Load control rescales p (and u = C p) to the target force.
                if total > 0.0 {
                    let scale = w / (total * area);
                    for p in ps.iter_mut() {
                        *p *= scale;
                    }
                    if u_current {
                        for u in us.iter_mut() {
                            *u *= scale;
                        }
                    }
                }
                change = 0.0;
                total = 0.0;
                for k in 0..n {
                    change += (ps[k] - pos[k]).abs();
                    total += ps[k];
                }
            }
            residual = if total > 0.0 { change / total } else { 0.0 };
            if residual < tolerance {
                let approach = match target {
                    Target::Approach(delta) => delta,
                    Target::Force(_) => mean_gap,
                };
                win.expand(&mut self.p);
                return Ok(self.solution(approach, iteration));
            }
        }
        Err(ContactError::NotConverged {
            iterations: self.options.max_iterations,
            residual,
        })
    }

    fn solution(&self, approach_m: f64, iterations: usize) -> ContactSolution {
        let (nx, ny) = (self.grid.nx(), self.grid.ny());
        let (mut i_min, mut i_max, mut j_min, mut j_max) = (usize::MAX, 0, usize::MAX, 0);
        let (mut count, mut peak, mut sum) = (0usize, 0.0_f64, 0.0);
        for i in 0..nx {
            for j in 0..ny {
                let p = self.p[i * ny + j];
                if p > 0.0 {
                    count += 1;
                    sum += p;
                    peak = peak.max(p);
                    i_min = i_min.min(i);
                    i_max = i_max.max(i);
                    j_min = j_min.min(j);
                    j_max = j_max.max(j);
                }
            }
        }
        let (length, width, touches_edge) = if count > 0 {
            (
                (i_max - i_min + 1) as f64 * self.grid.dx(),
                (j_max - j_min + 1) as f64 * self.grid.dy(),
                i_min == 0 || j_min == 0 || i_max == nx - 1 || j_max == ny - 1,
            )
        } else {
            (0.0, 0.0, false)
        };
        ContactSolution {
            force_n: sum * self.grid.element_area(),
            approach_m,
            pressure_pa: self.p.clone(),
            contact_area_m2: count as f64 * self.grid.element_area(),
            patch_length_m: length,
            patch_width_m: width,
            peak_pressure_pa: peak,
            iterations,
            touches_edge,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::GridParams;

    // Truth: two implementations of the same product — FFT (`apply`) and direct
    // summation element by element (`add_point`) — agree; and the padded
    // lengths are even, >= 2n - 1 and 3-smooth.
    #[test]
    // `is_multiple_of` needs Rust 1.87; the workspace MSRV is 1.85.
    #[allow(clippy::manual_is_multiple_of)]
    fn sparse_point_updates_match_fft_product() {
        let grid = GridParams {
            dx_m: 0.5e-3,
            dy_m: 0.25e-3,
            nx: 9,
            ny: 14,
        }
        .validate()
        .expect("grid");
        let mut conv = Convolver::new(&grid, 1.0e11);
        let p: Vec<f64> = (0..grid.len())
            .map(|k| ((k * 37 % 11) as f64) * 1e8)
            .collect();
        let mut by_fft = vec![0.0; grid.len()];
        conv.apply(&p, &mut by_fft);
        let mut by_points = vec![0.0; grid.len()];
        for (k, &pk) in p.iter().enumerate() {
            conv.add_point(k, pk, &mut by_points);
        }
        let scale = by_fft.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        for (a, b) in by_fft.iter().zip(&by_points) {
            assert!((a - b).abs() < 1e-12 * scale);
        }
        for n in [4, 9, 14, 33, 64, 100] {
            let m = padded_len(n);
            let mut r = m;
            while r % 2 == 0 {
                r /= 2;
            }
            while r % 3 == 0 {
                r /= 3;
            }
            assert!(m % 2 == 0 && m >= 2 * n - 1 && r == 1, "n = {n}: {m}");
        }
    }

    // Truth: approach control solves on a window of the grid, force control on the whole
    // grid (see `solve`); on a sphere-on-plane gap touching a few central elements both
    // must give the same pressures and approach within the solver tolerance.
    #[test]
    fn window_solve_matches_full_grid_force_solve() {
        let grid = GridParams {
            dx_m: 0.5e-3,
            dy_m: 0.5e-3,
            nx: 48,
            ny: 20,
        }
        .validate()
        .expect("grid");
        let gap: Vec<f64> = (0..grid.len())
            .map(|k| {
                let (x, y) = (grid.x_of(k / grid.ny()), grid.y_of(k % grid.ny()));
                (x * x + y * y) / (2.0 * 0.05)
            })
            .collect();
        let options = SolverOptions {
            tolerance: 1e-10,
            ..SolverOptions::default()
        };
        let mut solver = NormalContactSolver::new(grid, 1.15e11, options).expect("solver");
        let by_approach = solver
            .solve_for_approach(&gap, 20e-6, None)
            .expect("approach");
        assert!(
            solver
                .windows
                .iter()
                .any(|c| c.nx < grid.nx() && c.ny < grid.ny()),
            "no window used"
        );
        let by_force = solver
            .solve_for_force(&gap, by_approach.force_n, None)
            .expect("force");
        assert!((by_force.approach_m / 20e-6 - 1.0).abs() < 1e-6);
        let peak = by_approach.peak_pressure_pa;
        for (a, b) in by_approach.pressure_pa.iter().zip(&by_force.pressure_pa) {
            assert!((a - b).abs() < 1e-6 * peak, "{a} vs {b}");
        }
    }
}
