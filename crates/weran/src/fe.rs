//! Finite-element building blocks: the Rayleigh–Timoshenko beam element and a banded
//! complex linear solver.
//!
//! The beam element uses the interdependent interpolation of Friedman & Kosmatka (1993,
//! "An improved two-node Timoshenko beam finite element", Computers & Structures 47),
//! whose shape functions solve the homogeneous static Timoshenko equations exactly: the
//! stiffness matrix is exact for a static load, and the consistent mass matrix (translation
//! `ρA` plus rotary inertia `ρI`) is integrated from the same shape functions by Gauss
//! quadrature. Degrees of freedom per node: vertical displacement `w` (m, positive
//! downward) and cross-section rotation `θ` (rad); shear strain `γ = w' − θ`.

use num_complex::Complex64;

/// Rail cross-section and material (SI).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeamSection {
    /// Young's modulus E, Pa.
    pub young_modulus_pa: f64,
    /// Shear modulus G, Pa.
    pub shear_modulus_pa: f64,
    /// Density ρ, kg/m³.
    pub density_kg_per_m3: f64,
    /// Cross-section area A, m².
    pub area_m2: f64,
    /// Second moment of area I, m⁴.
    pub second_moment_m4: f64,
    /// Shear coefficient κ (dimensionless).
    pub shear_coefficient: f64,
}

impl BeamSection {
    /// Shear-flexibility parameter `Φ = 12 EI / (κ G A L²)` of an element of length `l`.
    pub fn phi(&self, l: f64) -> f64 {
        12.0 * self.young_modulus_pa * self.second_moment_m4
            / (self.shear_coefficient * self.shear_modulus_pa * self.area_m2 * l * l)
    }
}

/// Shape functions at `ξ = x/L ∈ [0, 1]` of an element of length `l` with shear parameter
/// `phi`: returns `(N_w, N_w', N_θ, N_θ')` for the dof order `[w1, θ1, w2, θ2]`
/// (derivatives with respect to x).
pub fn shape_functions(xi: f64, l: f64, phi: f64) -> ([f64; 4], [f64; 4], [f64; 4], [f64; 4]) {
    let d = 1.0 / (1.0 + phi);
    let (x2, x3) = (xi * xi, xi * xi * xi);
    let nw = [
        d * (2.0 * x3 - 3.0 * x2 - phi * xi + 1.0 + phi),
        d * l * (x3 - (2.0 + phi / 2.0) * x2 + (1.0 + phi / 2.0) * xi),
        d * (-2.0 * x3 + 3.0 * x2 + phi * xi),
        d * l * (x3 - (1.0 - phi / 2.0) * x2 - (phi / 2.0) * xi),
    ];
    let dnw = [
        d * (6.0 * x2 - 6.0 * xi - phi) / l,
        d * (3.0 * x2 - 2.0 * (2.0 + phi / 2.0) * xi + (1.0 + phi / 2.0)),
        d * (-6.0 * x2 + 6.0 * xi + phi) / l,
        d * (3.0 * x2 - 2.0 * (1.0 - phi / 2.0) * xi - phi / 2.0),
    ];
    let nt = [
        d * 6.0 * (x2 - xi) / l,
        d * (3.0 * x2 - (4.0 + phi) * xi + 1.0 + phi),
        -d * 6.0 * (x2 - xi) / l,
        d * (3.0 * x2 - (2.0 - phi) * xi),
    ];
    let dnt = [
        d * 6.0 * (2.0 * xi - 1.0) / (l * l),
        d * (6.0 * xi - (4.0 + phi)) / l,
        -d * 6.0 * (2.0 * xi - 1.0) / (l * l),
        d * (6.0 * xi - (2.0 - phi)) / l,
    ];
    (nw, dnw, nt, dnt)
}

/// 5-point Gauss–Legendre rule on [0, 1] (exact for polynomials up to degree 9).
const GAUSS5: [(f64, f64); 5] = [
    (0.046_910_077_030_668, 0.118_463_442_528_095),
    (0.230_765_344_947_158, 0.239_314_335_249_683),
    (0.5, 0.284_444_444_444_444),
    (0.769_234_655_052_842, 0.239_314_335_249_683),
    (0.953_089_922_969_332, 0.118_463_442_528_095),
];

/// Element stiffness and consistent mass matrices (4×4, dof order `[w1, θ1, w2, θ2]`).
///
/// `K = ∫ EI N_θ'ᵀN_θ' + κGA (N_w' − N_θ)ᵀ(N_w' − N_θ) dx`,
/// `M = ∫ ρA N_wᵀN_w + ρI N_θᵀN_θ dx` (rotary inertia: the "Rayleigh" part).
pub fn element_matrices(s: &BeamSection, l: f64) -> ([[f64; 4]; 4], [[f64; 4]; 4]) {
    let phi = s.phi(l);
    let ei = s.young_modulus_pa * s.second_moment_m4;
    let kga = s.shear_coefficient * s.shear_modulus_pa * s.area_m2;
    let rho_a = s.density_kg_per_m3 * s.area_m2;
    let rho_i = s.density_kg_per_m3 * s.second_moment_m4;
    let mut k = [[0.0; 4]; 4];
    let mut m = [[0.0; 4]; 4];
    for &(xi, wq) in &GAUSS5 {
        let (nw, dnw, nt, dnt) = shape_functions(xi, l, phi);
        let gam: [f64; 4] = std::array::from_fn(|i| dnw[i] - nt[i]);
        for i in 0..4 {
            for j in 0..4 {
                k[i][j] += wq * l * (ei * dnt[i] * dnt[j] + kga * gam[i] * gam[j]);
                m[i][j] += wq * l * (rho_a * nw[i] * nw[j] + rho_i * nt[i] * nt[j]);
            }
        }
    }
    (k, m)
}

/// A square complex band matrix with `kl` sub- and `ku` super-diagonals, factorised in
/// place by Gaussian elimination with partial (row) pivoting. Row `i` stores the columns
/// `i − kl ..= i + ku + kl` (the extra `kl` hold pivoting fill-in).
#[derive(Debug, Clone)]
pub struct BandMatrix {
    n: usize,
    kl: usize,
    ku: usize,
    width: usize,
    data: Vec<Complex64>,
    pivots: Vec<usize>,
}

impl BandMatrix {
    /// A zero `n × n` band matrix.
    pub fn zeros(n: usize, kl: usize, ku: usize) -> Self {
        let width = 2 * kl + ku + 1;
        Self {
            n,
            kl,
            ku,
            width,
            data: vec![Complex64::new(0.0, 0.0); n * width],
            pivots: vec![0; n],
        }
    }

    /// Order of the matrix.
    pub fn order(&self) -> usize {
        self.n
    }

    /// Resets every entry to zero (keeps the allocation).
    pub fn clear(&mut self) {
        self.data.fill(Complex64::new(0.0, 0.0));
    }

    fn slot(&self, i: usize, j: usize) -> usize {
        // Callers stay inside the band; debug builds check it.
        debug_assert!(j + self.kl >= i && j <= i + self.ku + self.kl);
        i * self.width + (j + self.kl - i)
    }

    /// Adds `v` to entry (i, j); (i, j) must lie within the declared band.
    pub fn add(&mut self, i: usize, j: usize, v: Complex64) {
        let s = self.slot(i, j);
        self.data[s] += v;
    }

    /// LU factorisation with partial pivoting. Returns `false` if a pivot is exactly
    /// zero or non-finite (singular matrix).
    pub fn factorize(&mut self) -> bool {
        let n = self.n;
        for k in 0..n {
            let last = (k + self.kl).min(n - 1);
            let mut p = k;
            let mut best = self.data[self.slot(k, k)].norm_sqr();
            for r in k + 1..=last {
                let v = self.data[self.slot(r, k)].norm_sqr();
                if v > best {
                    best = v;
                    p = r;
                }
            }
            if best == 0.0 || !best.is_finite() {
                return false;
            }
            self.pivots[k] = p;
            let jmax = (k + self.ku + self.kl).min(n - 1);
            if p != k {
                // Columns k..=jmax of rows k and p, contiguous in each row.
                let len = jmax - k + 1;
                let (a, b) = (self.slot(k, k), self.slot(p, k));
                let (head, tail) = self.data.split_at_mut(b);
                head[a..a + len].swap_with_slice(&mut tail[..len]);
            }
            let inv = 1.0 / self.data[self.slot(k, k)];
            // Row k's columns k+1..=jmax and row r's same columns are contiguous in the
            // row-wise band storage: one slice axpy per eliminated row.
            let len = jmax - k;
            let (pivot_rows, below) = self.data.split_at_mut((k + 1) * self.width);
            let start_k = k * self.width + self.kl + 1;
            let pivot = &pivot_rows[start_k..start_k + len];
            for r in k + 1..=last {
                let base = (r - k - 1) * self.width + (k + self.kl - r);
                let f = below[base] * inv;
                below[base] = f;
                if f.norm_sqr() == 0.0 {
                    continue;
                }
                for (x, &a) in below[base + 1..base + 1 + len].iter_mut().zip(pivot) {
                    *x -= f * a;
                }
            }
        }
        true
    }

    /// Makes this an `n × n` zero matrix with `kl`/`ku` diagonals, keeping the allocation.
    pub(crate) fn reset(&mut self, n: usize, kl: usize, ku: usize) {
        self.n = n;
        self.kl = kl;
        self.ku = ku;
        self.width = 2 * kl + ku + 1;
        self.data.clear();
        self.data.resize(n * self.width, Complex64::new(0.0, 0.0));
        self.pivots.clear();
        self.pivots.resize(n, 0);
    }

    /// Solves `A X = B` in place for `nrhs` right-hand sides after
    /// [`BandMatrix::factorize`], `B` stored row by row (`b[i·nrhs + j]` = row `i` of
    /// column `j`), computing only the rows `keep_from..n` of `X`.
    ///
    /// Every column of `B` must be zero above row `first_nonzero`: the forward sweep starts
    /// `kl` rows above it (a pivot swap reaches `kl` rows down), the backward sweep stops at
    /// `keep_from` (rows below `keep_from` in `X` need only the rows below them). Rows of
    /// the result above `keep_from` are left undefined. The columns are swept together so
    /// that each factor entry is loaded once for all of them.
    pub fn solve_many(
        &self,
        b: &mut [Complex64],
        nrhs: usize,
        first_nonzero: usize,
        keep_from: usize,
    ) {
        let n = self.n;
        debug_assert_eq!(b.len(), n * nrhs);
        for k in first_nonzero.saturating_sub(self.kl)..n {
            let p = self.pivots[k];
            if p != k {
                let (lo, hi) = b.split_at_mut(p * nrhs);
                lo[k * nrhs..(k + 1) * nrhs].swap_with_slice(&mut hi[..nrhs]);
            }
            let last = (k + self.kl).min(n - 1);
            let (head, tail) = b.split_at_mut((k + 1) * nrhs);
            let bk = &head[k * nrhs..];
            for r in k + 1..=last {
                let l = self.data[self.slot(r, k)];
                if l.norm_sqr() == 0.0 {
                    continue;
                }
                let row = &mut tail[(r - k - 1) * nrhs..(r - k) * nrhs];
                for (x, &y) in row.iter_mut().zip(bk) {
                    *x -= l * y;
                }
            }
        }
        for k in (keep_from..n).rev() {
            let jmax = (k + self.ku + self.kl).min(n - 1);
            let (head, tail) = b.split_at_mut((k + 1) * nrhs);
            let bk = &mut head[k * nrhs..];
            for j in k + 1..=jmax {
                let u = self.data[self.slot(k, j)];
                let row = &tail[(j - k - 1) * nrhs..(j - k) * nrhs];
                for (x, &y) in bk.iter_mut().zip(row) {
                    *x -= u * y;
                }
            }
            let inv = 1.0 / self.data[self.slot(k, k)];
            for x in bk.iter_mut() {
                *x *= inv;
            }
        }
    }

    /// Solves `A x = b` in place after [`BandMatrix::factorize`].
    pub fn solve(&self, b: &mut [Complex64]) {
        let n = self.n;
        for k in 0..n {
            let p = self.pivots[k];
            if p != k {
                b.swap(k, p);
            }
            let last = (k + self.kl).min(n - 1);
            let bk = b[k];
            for (r, br) in b.iter_mut().enumerate().take(last + 1).skip(k + 1) {
                *br -= self.data[self.slot(r, k)] * bk;
            }
        }
        for k in (0..n).rev() {
            let jmax = (k + self.ku + self.kl).min(n - 1);
            let mut acc = b[k];
            for (j, bj) in b.iter().enumerate().take(jmax + 1).skip(k + 1) {
                acc -= self.data[self.slot(k, j)] * bj;
            }
            b[k] = acc / self.data[self.slot(k, k)];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rail() -> BeamSection {
        BeamSection {
            young_modulus_pa: 210e9,
            shear_modulus_pa: 81e9,
            density_kg_per_m3: 7850.0,
            area_m2: 76.48e-4,
            second_moment_m4: 3021e-8,
            shear_coefficient: 0.4,
        }
    }

    /// Truth: the closed-form exact Timoshenko element stiffness (Przemieniecki 1968;
    /// Friedman & Kosmatka 1993), `EI/((1+Φ)L³)·[[12, 6L, −12, 6L], [6L, (4+Φ)L², −6L,
    /// (2−Φ)L²], …]`, independent of the quadrature used here.
    #[test]
    fn stiffness_matches_closed_form() {
        let s = rail();
        let l = 0.05;
        let phi = s.phi(l);
        let c = s.young_modulus_pa * s.second_moment_m4 / ((1.0 + phi) * l * l * l);
        let exact = [
            [12.0, 6.0 * l, -12.0, 6.0 * l],
            [6.0 * l, (4.0 + phi) * l * l, -6.0 * l, (2.0 - phi) * l * l],
            [-12.0, -6.0 * l, 12.0, -6.0 * l],
            [6.0 * l, (2.0 - phi) * l * l, -6.0 * l, (4.0 + phi) * l * l],
        ];
        let (k, m) = element_matrices(&s, l);
        for i in 0..4 {
            for j in 0..4 {
                let e = c * exact[i][j];
                assert!(
                    (k[i][j] - e).abs() <= 1e-9 * c * l * l + 1e-9 * e.abs(),
                    "K[{i}][{j}]"
                );
            }
        }
        // Property: the consistent mass matrix carries the element's total mass for a
        // rigid translation w = 1 (θ = 0): sum over the w-rows/columns = ρ A L.
        let total = m[0][0] + m[0][2] + m[2][0] + m[2][2];
        let exact_mass = s.density_kg_per_m3 * s.area_m2 * l;
        assert!((total - exact_mass).abs() < 1e-9 * exact_mass);
    }

    /// Truth: a dense reference solution by explicit multiplication (the residual of the
    /// band solve), on a seeded random non-symmetric complex band matrix that needs
    /// pivoting (small diagonal).
    #[test]
    fn band_solver_residual() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (n, kl, ku) = (40, 3, 2);
        let mut dense = vec![vec![Complex64::new(0.0, 0.0); n]; n];
        let mut a = BandMatrix::zeros(n, kl, ku);
        for (i, row) in dense.iter_mut().enumerate() {
            let lo = i.saturating_sub(kl);
            let hi = (i + ku).min(n - 1);
            for (j, cell) in row.iter_mut().enumerate().take(hi + 1).skip(lo) {
                let mut v =
                    Complex64::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                if i == j {
                    v *= 1e-3;
                }
                *cell = v;
                a.add(i, j, v);
            }
        }
        let b: Vec<Complex64> = (0..n)
            .map(|_| Complex64::new(rng.random_range(-1.0..1.0), 0.0))
            .collect();
        let mut x = b.clone();
        assert!(a.factorize());
        a.solve(&mut x);
        for i in 0..n {
            let r: Complex64 = (0..n).map(|j| dense[i][j] * x[j]).sum::<Complex64>() - b[i];
            assert!(r.norm() < 1e-9, "row {i} residual {}", r.norm());
        }
    }

    /// Truth: the single-column band solve (checked against its residual above) — the
    /// multi-column solve gives the same rows from `keep_from` on, for right-hand sides
    /// zero above `first_nonzero`, on a seeded random non-symmetric band matrix with
    /// `kl ≠ ku` that needs pivoting.
    #[test]
    fn many_rhs_solve_matches_single_solves() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (n, kl, ku, nrhs) = (60, 3, 2, 3);
        let mut a = BandMatrix::zeros(n, kl, ku);
        for i in 0..n {
            for j in i.saturating_sub(kl)..=(i + ku).min(n - 1) {
                let mut v =
                    Complex64::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                if i == j {
                    v *= 1e-3;
                }
                a.add(i, j, v);
            }
        }
        let (first_nonzero, keep_from) = (25, 20);
        let mut b = vec![Complex64::new(0.0, 0.0); n * nrhs];
        for v in &mut b[first_nonzero * nrhs..] {
            *v = Complex64::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        }
        assert!(a.factorize());
        let mut many = b.clone();
        a.solve_many(&mut many, nrhs, first_nonzero, keep_from);
        for c in 0..nrhs {
            let mut x: Vec<Complex64> = (0..n).map(|r| b[r * nrhs + c]).collect();
            a.solve(&mut x);
            let scale = x.iter().fold(0.0f64, |m, v| m.max(v.norm()));
            for r in keep_from..n {
                let e = (many[r * nrhs + c] - x[r]).norm();
                assert!(e < 1e-9 * scale, "row {r} rhs {c}: {e}");
            }
        }
    }
}
