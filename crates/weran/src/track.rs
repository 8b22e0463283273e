//! Finite-element model of a ballasted track with discrete supports (seed paper §3, after
//! its reference \[10\]): a Rayleigh–Timoshenko rail on rail pads, half-sleeper masses and
//! ballast springs on rigid ground, of finite length.
//!
//! Geometry: the rail runs from `x = 0` to `x = N·L_s` (`N` bays of sleeper spacing `L_s`);
//! sleeper `j` supports the rail at `x_j = (j + ½)·L_s`, `j = 0 … N−1`, so each end has half
//! a bay of free overhang. Each bay has an even number of elements so that the supports
//! fall on nodes. Positions in the solver are "bay phases" `ξ ∈ [0, 1)` measured from a
//! sleeper of the central bay in the travel direction.
//!
//! Sign convention: displacements and forces on the rail positive downward; harmonic time
//! dependence `e^{iωt}`, dynamic stiffness `D(ω) = K + iωC − ω²M`.

use num_complex::Complex64;

use crate::fe::{BandMatrix, BeamSection, element_matrices, shape_functions};

/// Validated track parameters, SI units.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackParams {
    /// Rail section and material.
    pub rail: BeamSection,
    /// Rail-pad stiffness `k_p`, N/m.
    pub pad_stiffness_n_per_m: f64,
    /// Rail-pad viscous damping `c_p`, N·s/m.
    pub pad_damping_ns_per_m: f64,
    /// Half-sleeper mass `m_s`, kg.
    pub sleeper_mass_kg: f64,
    /// Ballast stiffness under a half sleeper `k_b`, N/m.
    pub ballast_stiffness_n_per_m: f64,
    /// Ballast viscous damping `c_b`, N·s/m.
    pub ballast_damping_ns_per_m: f64,
    /// Sleeper spacing `L_s`, m.
    pub sleeper_spacing_m: f64,
    /// Number of sleeper bays `N` (finite track length `N·L_s`).
    pub bays: usize,
    /// Rail elements per bay (even).
    pub elements_per_bay: usize,
}

impl Default for TrackParams {
    /// The seed paper's §4 track (k_p = 400 MN/m, c_p = 60 kNs/m, k_b = 200 MN/m,
    /// c_b = 100 kNs/m, 0.6 m spacing) on a 60E2 rail, m_s = 140 kg (half a B70 sleeper).
    fn default() -> Self {
        Self {
            rail: BeamSection {
                young_modulus_pa: 210e9,
                shear_modulus_pa: 81e9,
                density_kg_per_m3: 7850.0,
                area_m2: 76.48e-4,
                second_moment_m4: 3021e-8,
                shear_coefficient: 0.4,
            },
            pad_stiffness_n_per_m: 400e6,
            pad_damping_ns_per_m: 60e3,
            sleeper_mass_kg: 140.0,
            ballast_stiffness_n_per_m: 200e6,
            ballast_damping_ns_per_m: 100e3,
            sleeper_spacing_m: 0.6,
            bays: 70,
            elements_per_bay: 12,
        }
    }
}

/// The assembled FE track: dof numbering and element matrices.
///
/// Dof order is node by node (`w`, `θ`, then the sleeper dof if the node carries a
/// support), which keeps the half-bandwidth at 4.
#[derive(Debug, Clone)]
pub struct TrackModel {
    params: TrackParams,
    element_length: f64,
    phi: f64,
    ke: [[f64; 4]; 4],
    me: [[f64; 4]; 4],
    /// Global index of `w` of each rail node.
    node_base: Vec<usize>,
    /// Global index of the sleeper dof, per node (if supported).
    sleeper_of_node: Vec<Option<usize>>,
    n_dof: usize,
}

const BAND: usize = 4;

impl TrackModel {
    /// Builds the mesh; `params` must have been validated (positive values, even
    /// `elements_per_bay ≥ 2`, `bays ≥ 1`).
    pub fn new(params: &TrackParams) -> Self {
        let ne = params.elements_per_bay;
        let n_nodes = params.bays * ne + 1;
        let l = params.sleeper_spacing_m / ne as f64;
        let (ke, me) = element_matrices(&params.rail, l);
        let mut node_base = Vec::with_capacity(n_nodes);
        let mut sleeper_of_node = vec![None; n_nodes];
        let mut next = 0;
        for (i, sl) in sleeper_of_node.iter_mut().enumerate() {
            node_base.push(next);
            next += 2;
            if i % ne == ne / 2 && i / ne < params.bays {
                *sl = Some(next);
                next += 1;
            }
        }
        Self {
            params: params.clone(),
            element_length: l,
            phi: params.rail.phi(l),
            ke,
            me,
            node_base,
            sleeper_of_node,
            n_dof: next,
        }
    }

    /// The parameters this model was built from.
    pub fn params(&self) -> &TrackParams {
        &self.params
    }

    /// Number of degrees of freedom.
    pub fn dof_count(&self) -> usize {
        self.n_dof
    }

    /// Rail length `N·L_s`, m.
    pub fn length_m(&self) -> f64 {
        self.params.bays as f64 * self.params.sleeper_spacing_m
    }

    /// Element length, m.
    pub fn element_length_m(&self) -> f64 {
        self.element_length
    }

    /// Absolute rail coordinate of bay phase `xi` (fraction of a bay after the sleeper of
    /// the central bay), m.
    pub fn x_of_phase(&self, xi: f64) -> f64 {
        let centre_sleeper = (self.params.bays / 2) as f64 + 0.5;
        (centre_sleeper + xi) * self.params.sleeper_spacing_m
    }

    /// Assembles `D(ω) = K + iωC − ω²M` into `d` (cleared first).
    pub fn assemble(&self, omega: f64, d: &mut BandMatrix) {
        d.clear();
        let w2 = omega * omega;
        let n_el = self.node_base.len() - 1;
        for e in 0..n_el {
            let dofs = self.element_dofs(e);
            for i in 0..4 {
                for j in 0..4 {
                    let v = self.ke[i][j] - w2 * self.me[i][j];
                    d.add(dofs[i], dofs[j], Complex64::new(v, 0.0));
                }
            }
        }
        let p = &self.params;
        let zp = Complex64::new(p.pad_stiffness_n_per_m, omega * p.pad_damping_ns_per_m);
        let zb = Complex64::new(
            p.ballast_stiffness_n_per_m,
            omega * p.ballast_damping_ns_per_m,
        );
        for (node, s) in self.sleeper_of_node.iter().enumerate() {
            if let Some(s) = *s {
                let w = self.node_base[node];
                d.add(w, w, zp);
                d.add(w, s, -zp);
                d.add(s, w, -zp);
                d.add(s, s, zp + zb - w2 * p.sleeper_mass_kg);
            }
        }
    }

    /// A zero band matrix of the right shape for [`TrackModel::assemble`].
    pub fn band_matrix(&self) -> BandMatrix {
        BandMatrix::zeros(self.n_dof, BAND, BAND)
    }

    fn element_dofs(&self, e: usize) -> [usize; 4] {
        let a = self.node_base[e];
        let b = self.node_base[e + 1];
        [a, a + 1, b, b + 1]
    }

    /// Element index and local coordinate `ξ ∈ [0, 1]` of rail coordinate `x` (clamped to
    /// the rail).
    pub fn locate(&self, x: f64) -> (usize, f64) {
        let n_el = self.node_base.len() - 1;
        let s = (x / self.element_length).clamp(0.0, n_el as f64);
        let e = (s.floor() as usize).min(n_el - 1);
        (e, s - e as f64)
    }

    /// Consistent nodal load (or, equally, the interpolation weights of the rail
    /// displacement) of a unit vertical point force at `x`: `(dof, N_w,i(x))` for the four
    /// dofs of the element containing `x`.
    pub fn point_weights(&self, x: f64) -> [(usize, f64); 4] {
        let (e, xi) = self.locate(x);
        let (nw, _, _, _) = shape_functions(xi, self.element_length, self.phi);
        let dofs = self.element_dofs(e);
        std::array::from_fn(|i| (dofs[i], nw[i]))
    }

    /// Indices of `w`/`θ` dofs of the nodes whose elements cover `[x_from, x_to]`.
    pub fn dofs_covering(&self, x_from: f64, x_to: f64) -> std::ops::RangeInclusive<usize> {
        let (e0, _) = self.locate(x_from);
        let (e1, _) = self.locate(x_to);
        let first = self.node_base[e0];
        let last = self.node_base[e1 + 1] + 1;
        first..=last
    }

    /// Assembles into `s` the dynamic stiffness of the window `dofs_covering(x_from, x_to)`
    /// with the rest of the track condensed onto its two end nodes — the Schur complement
    /// `D_WW − D_WO D_OO⁻¹ D_OW`, so that solving `s` for loads inside the window gives
    /// the window rows of `D⁻¹` exactly as the whole track would (dof `i` of `s` is dof
    /// `first + i` of the track, `first` the window's first dof).
    ///
    /// The outer parts are chains of identical elements and, between sleepers, identical
    /// bays; they are condensed by two-port (end-node stiffness) algebra: element by
    /// element over the end overhangs and partial bays, and over the `N` full bays by
    /// repeated squaring of the bay's two-port (`O(log N)` 4 × 4 eliminations). A sleeper
    /// (pad, mass, ballast) enters as the support stiffness
    /// `k_s = z_p z_b' / (z_p + z_b')`, `z_b' = z_b − ω²m_s`, on its node's `w`.
    /// Returns `false` if an elimination meets a singular block.
    pub fn assemble_condensed_window(
        &self,
        omega: f64,
        x_from: f64,
        x_to: f64,
        s: &mut crate::fe::BandMatrix,
    ) -> bool {
        let (e0, _) = self.locate(x_from);
        let (e1, _) = self.locate(x_to);
        let n_last = e1 + 1;
        let first = self.node_base[e0];
        let nw = self.node_base[n_last] + 2 - first;
        s.reset(nw, BAND, BAND);
        let w2 = omega * omega;
        let el: [[Complex64; 4]; 4] = std::array::from_fn(|i| {
            std::array::from_fn(|j| Complex64::new(self.ke[i][j] - w2 * self.me[i][j], 0.0))
        });
        let p = &self.params;
        let zp = Complex64::new(p.pad_stiffness_n_per_m, omega * p.pad_damping_ns_per_m);
        let zb = Complex64::new(
            p.ballast_stiffness_n_per_m,
            omega * p.ballast_damping_ns_per_m,
        ) - w2 * p.sleeper_mass_kg;
        let ks = zp * zb / (zp + zb);
        // Window: its elements and the sleepers whose dof lies inside.
        for e in e0..n_last {
            let dofs = self.element_dofs(e);
            for i in 0..4 {
                for j in 0..4 {
                    s.add(dofs[i] - first, dofs[j] - first, el[i][j]);
                }
            }
        }
        for node in e0..n_last {
            if let Some(sl) = self.sleeper_of_node[node] {
                let (w, sl) = (self.node_base[node] - first, sl - first);
                s.add(w, w, zp);
                s.add(w, sl, -zp);
                s.add(sl, w, -zp);
                s.add(sl, sl, zp + zb);
            }
        }
        let elem = TwoPort::of_element(&el);
        let ne = p.elements_per_bay;
        let first_sleeper = ne / 2;
        let last_sleeper = first_sleeper + (p.bays - 1) * ne;
        let support = |z: &mut M2| z[0][0] += ks;
        let add_node = |s: &mut crate::fe::BandMatrix, w: usize, z: &M2| {
            for (i, row) in z.iter().enumerate() {
                for (j, &v) in row.iter().enumerate() {
                    s.add(w + i, w + j, v);
                }
            }
        };
        let mut with_sleeper = elem;
        with_sleeper.a[0][0] += ks;
        let Some(bay) = (1..ne).try_fold(with_sleeper, |b, _| b.then(&elem)) else {
            return false;
        };
        // Left: free end at node 0, overhang, full bays from the first sleeper, partial bay.
        let mut z: M2 = [[Complex64::new(0.0, 0.0); 2]; 2];
        let overhang = first_sleeper.min(e0);
        for _ in 0..overhang {
            let Some(next) = elem.load_left(&z) else {
                return false;
            };
            z = next;
        }
        if e0 > first_sleeper {
            let full = (e0 - first_sleeper) / ne;
            if full > 0 {
                let Some(next) = bay.power(full).and_then(|b| b.load_left(&z)) else {
                    return false;
                };
                z = next;
            }
            let partial = e0 - first_sleeper - full * ne;
            if partial > 0 {
                support(&mut z);
                for _ in 0..partial {
                    let Some(next) = elem.load_left(&z) else {
                        return false;
                    };
                    z = next;
                }
            }
        }
        add_node(s, self.node_base[e0] - first, &z);
        // Right: free end at the last node, overhang to the last sleeper, full bays down to
        // the first sleeper at or after `n_last`, then single elements.
        let n_end = self.node_base.len() - 1;
        let mut z: M2 = [[Complex64::new(0.0, 0.0); 2]; 2];
        let stop = last_sleeper.max(n_last);
        for _ in stop..n_end {
            let Some(next) = elem.load_right(&z) else {
                return false;
            };
            z = next;
        }
        if n_last < last_sleeper {
            support(&mut z);
            let s_r = first_sleeper + (n_last - first_sleeper).div_ceil(ne) * ne;
            let full = (last_sleeper - s_r) / ne;
            if full > 0 {
                let Some(next) = bay.power(full).and_then(|b| b.load_right(&z)) else {
                    return false;
                };
                z = next;
            }
            for _ in n_last..s_r {
                let Some(next) = elem.load_right(&z) else {
                    return false;
                };
                z = next;
            }
        } else if n_last == last_sleeper {
            support(&mut z);
        }
        add_node(s, self.node_base[n_last] - first, &z);
        true
    }

    /// Receptance `α(x_r, x_e; f)`: rail displacement at `x_r` per unit harmonic force at
    /// `x_e`, m/N, at frequency `f` Hz. `None` if the system is singular.
    pub fn receptance(&self, x_resp: f64, x_exc: f64, f_hz: f64) -> Option<Complex64> {
        let mut d = self.band_matrix();
        self.assemble(2.0 * std::f64::consts::PI * f_hz, &mut d);
        if !d.factorize() {
            return None;
        }
        let mut b = vec![Complex64::new(0.0, 0.0); self.n_dof];
        for (dof, w) in self.point_weights(x_exc) {
            b[dof] += w;
        }
        d.solve(&mut b);
        Some(
            self.point_weights(x_resp)
                .iter()
                .map(|&(dof, w)| b[dof] * w)
                .sum(),
        )
    }
}

/// Smeared-support (Winkler) beam point stiffness for comparison with the discretely
/// supported FE track at ω = 0.
///
/// Support modulus `s = k_eff / L_s` with `k_eff = k_p k_b / (k_p + k_b)`; for an infinite
/// Euler–Bernoulli beam on a Winkler foundation the point stiffness is
/// `K = 8 EI β³` with `β = (s / 4EI)^{1/4}` (Hetényi 1946; Timoshenko's shear flexibility
/// lowers it by a fraction of a percent at these wavelengths, well inside the 20 %
/// tolerance of the spec).
pub fn winkler_point_stiffness(p: &TrackParams) -> f64 {
    let k_eff = p.pad_stiffness_n_per_m * p.ballast_stiffness_n_per_m
        / (p.pad_stiffness_n_per_m + p.ballast_stiffness_n_per_m);
    let s = k_eff / p.sleeper_spacing_m;
    let ei = p.rail.young_modulus_pa * p.rail.second_moment_m4;
    let beta = (s / (4.0 * ei)).powf(0.25);
    8.0 * ei * beta.powi(3)
}

/// 2 × 2 complex block (a node's `w`, `θ`).
type M2 = [[Complex64; 2]; 2];

fn mul2(x: &M2, y: &M2) -> M2 {
    std::array::from_fn(|i| std::array::from_fn(|j| x[i][0] * y[0][j] + x[i][1] * y[1][j]))
}

fn sub2(x: &M2, y: &M2) -> M2 {
    std::array::from_fn(|i| std::array::from_fn(|j| x[i][j] - y[i][j]))
}

fn add2(x: &M2, y: &M2) -> M2 {
    std::array::from_fn(|i| std::array::from_fn(|j| x[i][j] + y[i][j]))
}

/// Inverse of a 2 × 2 block; `None` if singular or not finite.
fn inv2(x: &M2) -> Option<M2> {
    let det = x[0][0] * x[1][1] - x[0][1] * x[1][0];
    let inv = 1.0 / det;
    if !(inv.re.is_finite() && inv.im.is_finite()) || det.norm_sqr() == 0.0 {
        return None;
    }
    Some([
        [x[1][1] * inv, -x[0][1] * inv],
        [-x[1][0] * inv, x[0][0] * inv],
    ])
}

/// Dynamic stiffness of a chain between its end nodes `a` and `b`:
/// `(f_a, f_b) = [[a, b], [c, d]] (u_a, u_b)`.
#[derive(Debug, Clone, Copy)]
struct TwoPort {
    a: M2,
    b: M2,
    c: M2,
    d: M2,
}

impl TwoPort {
    fn of_element(e: &[[Complex64; 4]; 4]) -> Self {
        let blk = |r: usize, c: usize| -> M2 {
            std::array::from_fn(|i| std::array::from_fn(|j| e[r + i][c + j]))
        };
        Self {
            a: blk(0, 0),
            b: blk(0, 2),
            c: blk(2, 0),
            d: blk(2, 2),
        }
    }

    /// `self` (a–b) followed by `next` (b–c), node b eliminated:
    /// `M = (d + next.a)⁻¹`, `[[a − b M c, −b M next.b], [−next.c M c, next.d − next.c M next.b]]`.
    fn then(&self, next: &Self) -> Option<Self> {
        let m = inv2(&add2(&self.d, &next.a))?;
        let bm = mul2(&self.b, &m);
        let cm = mul2(&next.c, &m);
        let neg = |x: M2| -> M2 { std::array::from_fn(|i| std::array::from_fn(|j| -x[i][j])) };
        Some(Self {
            a: sub2(&self.a, &mul2(&bm, &self.c)),
            b: neg(mul2(&bm, &next.b)),
            c: neg(mul2(&cm, &self.c)),
            d: sub2(&next.d, &mul2(&cm, &next.b)),
        })
    }

    /// `n` copies in a row, by repeated squaring.
    fn power(&self, mut n: usize) -> Option<Self> {
        let mut base = *self;
        let mut acc: Option<Self> = None;
        while n > 0 {
            if n & 1 == 1 {
                acc = Some(match acc {
                    None => base,
                    Some(a) => a.then(&base)?,
                });
            }
            n >>= 1;
            if n > 0 {
                base = base.then(&base)?;
            }
        }
        acc
    }

    /// Stiffness at node b of this chain with `z` (everything left of it) at node a:
    /// `d − c (z + a)⁻¹ b`.
    fn load_left(&self, z: &M2) -> Option<M2> {
        let m = inv2(&add2(z, &self.a))?;
        Some(sub2(&self.d, &mul2(&mul2(&self.c, &m), &self.b)))
    }

    /// Stiffness at node a of this chain with `z` (everything right of it) at node b:
    /// `a − b (d + z)⁻¹ c`.
    fn load_right(&self, z: &M2) -> Option<M2> {
        let m = inv2(&add2(&self.d, z))?;
        Some(sub2(&self.a, &mul2(&mul2(&self.b, &m), &self.c)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Truth: the whole-track band solve ([`TrackModel::receptance`]) — the condensed
    /// window gives the same transfer receptances between points inside it (relative
    /// difference < 1e-8), for windows starting on and off a sleeper node, from 0 Hz to
    /// the 50 kHz top of the FE band, on the default track and on one with 8 elements per
    /// bay and 61 bays (other overhang and partial bays).
    #[test]
    fn condensed_window_matches_whole_track_solve() {
        let tracks = [
            TrackParams::default(),
            TrackParams {
                elements_per_bay: 8,
                bays: 61,
                ..TrackParams::default()
            },
        ];
        for p in tracks {
            let tm = TrackModel::new(&p);
            for (from, to) in [(0.0, 1.9), (0.3, 1.07)] {
                let (x_from, x_to) = (tm.x_of_phase(from), tm.x_of_phase(to));
                let first = *tm.dofs_covering(x_from, x_to).start();
                let points = [x_from, 0.5 * (x_from + x_to), x_to - 0.013];
                for f in [0.0, 510.0, 1067.0, 7003.0, 49_000.0] {
                    let mut s = tm.band_matrix();
                    assert!(tm.assemble_condensed_window(
                        2.0 * std::f64::consts::PI * f,
                        x_from,
                        x_to,
                        &mut s
                    ));
                    assert!(s.factorize());
                    for &xe in &points {
                        let mut b = vec![Complex64::new(0.0, 0.0); s.order()];
                        for (dof, w) in tm.point_weights(xe) {
                            b[dof - first] += w;
                        }
                        s.solve(&mut b);
                        for &xr in &points {
                            let got: Complex64 = tm
                                .point_weights(xr)
                                .iter()
                                .map(|&(dof, w)| w * b[dof - first])
                                .sum();
                            let full = tm.receptance(xr, xe, f).expect("regular");
                            assert!(
                                (got - full).norm() < 1e-8 * full.norm(),
                                "{} elements/bay, window {from}..{to}, {f} Hz, {xe} -> {xr}: {got} vs {full}",
                                p.elements_per_bay
                            );
                        }
                    }
                }
            }
        }
    }
}
