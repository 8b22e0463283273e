//! Validation of the half-space contact solver against closed forms,
//! an independent direct summation, and properties (issue 4).

use contact::grid::influence_coefficient;
use contact::{
    ContactGeometry, ForceApproachTable, GridParams, HalfSpaceGrid, HertzParams,
    NormalContactSolver, RailProfile, RailSurface, SolverOptions, SquatParams,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn default_geometry() -> ContactGeometry {
    ContactGeometry::new(HertzParams::default(), RailProfile::Radius).expect("defaults")
}

fn solver(grid: HalfSpaceGrid, geo: &ContactGeometry) -> NormalContactSolver {
    NormalContactSolver::new(grid, geo.contact_modulus_pa(), SolverOptions::default())
        .expect("valid solver")
}

// Truth: Hertz closed form (contact::hertz, itself checked against sphere-on-flat
// and Timoshenko's table). Issue 4 tolerances: force–approach 2 %, semi-axes 5 %,
// peak pressure 3 %, over 20–150 kN, on the default 0.25 mm grid.
#[test]
fn smooth_wheel_on_rail_matches_hertz() {
    let geo = default_geometry();
    let hertz = geo.hertz().clone();
    let grid = geo.grid_for_force(150e3, 0.25e-3, 1.3).expect("grid");
    let mut s = solver(grid, &geo);
    let gap = geo.gap(&grid, &RailSurface::smooth(), 0.0).expect("gap");
    for force in [20e3, 50e3, 100e3, 150e3] {
        let sol = s.solve_for_force(&gap, force, None).expect("solve");
        assert!(!sol.touches_edge);
        let d_h = hertz.approach_m(force);
        let (a, b) = hertz.semi_axes_m(force);
        let p0 = hertz.peak_pressure_pa(force);
        assert!((sol.force_n / force - 1.0).abs() < 1e-9, "load constraint");
        assert!(
            (sol.approach_m / d_h - 1.0).abs() < 0.02,
            "approach {force}"
        );
        // Approach control as well: F(δ_Hertz) within 2 %.
        let by_d = s.solve_for_approach(&gap, d_h, None).expect("solve");
        assert!((by_d.force_n / force - 1.0).abs() < 0.02, "force {force}");
        assert!(
            (sol.patch_length_m / (2.0 * a) - 1.0).abs() < 0.05,
            "length {force}"
        );
        assert!(
            (sol.patch_width_m / (2.0 * b) - 1.0).abs() < 0.05,
            "width {force}"
        );
        assert!(
            (sol.peak_pressure_pa / p0 - 1.0).abs() < 0.03,
            "peak {force}"
        );
        // Symmetric patch: centroid at the first-touch point.
        let (cx, cy) = sol.centroid_m(&grid);
        assert!(cx.abs() < 1e-3 * grid.dx() && cy.abs() < 1e-3 * grid.dy());
    }
}

// Truth: Hertz closed form for other profiles: a worn (concave, R = -0.5 m)
// tread, whose patch is wider than long, and a 0.3 m transverse wheel radius.
#[test]
fn other_profiles_match_hertz() {
    for wheel_transverse_radius_m in [-0.5, 0.3] {
        let geo = ContactGeometry::new(
            HertzParams {
                wheel_transverse_radius_m,
                ..HertzParams::default()
            },
            RailProfile::Radius,
        )
        .expect("geometry");
        let hertz = geo.hertz().clone();
        let force = 100e3;
        let grid = geo.grid_for_force(force, 0.25e-3, 1.3).expect("grid");
        let mut s = solver(grid, &geo);
        let gap = geo.gap(&grid, &RailSurface::smooth(), 0.0).expect("gap");
        let sol = s.solve_for_force(&gap, force, None).expect("solve");
        let (a, b) = hertz.semi_axes_m(force);
        assert!(!sol.touches_edge);
        assert!((sol.approach_m / hertz.approach_m(force) - 1.0).abs() < 0.02);
        assert!((sol.patch_length_m / (2.0 * a) - 1.0).abs() < 0.05);
        assert!((sol.patch_width_m / (2.0 * b) - 1.0).abs() < 0.05);
        assert!((sol.peak_pressure_pa / hertz.peak_pressure_pa(force) - 1.0).abs() < 0.03);
    }
}

// Truth: convergence under grid refinement towards the Hertz force at the
// Hertz approach; the error must shrink by a factor > 1.4 per halving
// (observed order printed with --nocapture).
#[test]
fn converges_under_refinement() {
    let geo = default_geometry();
    let force = 100e3;
    let d = geo.hertz().approach_m(force);
    let mut errors = Vec::new();
    for element in [0.5e-3, 0.25e-3, 0.125e-3] {
        let grid = geo.grid_for_force(force, element, 1.25).expect("grid");
        let mut s = NormalContactSolver::new(
            grid,
            geo.contact_modulus_pa(),
            SolverOptions {
                tolerance: 1e-9,
                ..SolverOptions::default()
            },
        )
        .expect("solver");
        let gap = geo.gap(&grid, &RailSurface::smooth(), 0.0).expect("gap");
        let sol = s.solve_for_approach(&gap, d, None).expect("solve");
        errors.push((sol.force_n / force - 1.0).abs());
    }
    for w in errors.windows(2) {
        let order = (w[0] / w[1]).log2();
        eprintln!(
            "force error {:.3e} -> {:.3e}: observed order {order:.2}",
            w[0], w[1]
        );
        assert!(w[0] / w[1] > 1.4, "errors {errors:?}");
    }
}

// Truth: independent implementation — the FFT product equals the direct
// O(n²) summation of Love coefficients (so the zero padding leaves no periodic
// wrap-around), and it is linear (superposition).
#[test]
fn fft_product_equals_direct_summation() {
    let grid = GridParams {
        dx_m: 0.3e-3,
        dy_m: 0.2e-3,
        nx: 13,
        ny: 10,
    }
    .validate()
    .expect("grid");
    let e_star = 1.1e11;
    let mut s = NormalContactSolver::new(grid, e_star, SolverOptions::default()).expect("solver");
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let p1: Vec<f64> = (0..grid.len())
        .map(|_| rng.random_range(0.0..1e9))
        .collect();
    let p2: Vec<f64> = (0..grid.len())
        .map(|_| rng.random_range(0.0..1e9))
        .collect();
    let u1 = s.displacement(&p1).expect("u1");
    let (nx, ny) = (grid.nx(), grid.ny());
    let mut scale = 0.0_f64;
    for i in 0..nx {
        for j in 0..ny {
            let mut direct = 0.0;
            for k in 0..nx {
                for l in 0..ny {
                    let c = influence_coefficient(
                        (i as f64 - k as f64) * grid.dx(),
                        (j as f64 - l as f64) * grid.dy(),
                        grid.dx(),
                        grid.dy(),
                        e_star,
                    );
                    direct += c * p1[k * ny + l];
                }
            }
            scale = scale.max(direct.abs());
            assert!((u1[i * ny + j] - direct).abs() < 1e-10 * direct.abs());
        }
    }
    let u2 = s.displacement(&p2).expect("u2");
    let sum: Vec<f64> = p1.iter().zip(&p2).map(|(a, b)| a + b).collect();
    let u12 = s.displacement(&sum).expect("u12");
    for k in 0..grid.len() {
        assert!((u12[k] - u1[k] - u2[k]).abs() < 1e-12 * scale);
    }
}

// Truth: rigid flat circular punch on a half-space (Boussinesq; Johnson 1985
// eq. 3.36): F = 2 E* a δ, a known non-Hertzian case with singular edge
// pressure. 2 % tolerance for the staircase boundary of 40 elements across.
#[test]
fn flat_punch_force_matches_closed_form() {
    let (radius, element) = (5e-3, 0.25e-3);
    let grid = HalfSpaceGrid::covering(2.4 * radius, 2.4 * radius, element).expect("grid");
    let e_star = 1.14e11;
    let mut s = NormalContactSolver::new(grid, e_star, SolverOptions::default()).expect("solver");
    let mut gap = vec![0.0; grid.len()];
    for i in 0..grid.nx() {
        for j in 0..grid.ny() {
            let r = grid.x_of(i).hypot(grid.y_of(j));
            gap[i * grid.ny() + j] = if r <= radius { 0.0 } else { 1.0 };
        }
    }
    let delta = 10e-6;
    let sol = s.solve_for_approach(&gap, delta, None).expect("solve");
    let truth = 2.0 * e_star * radius * delta;
    assert!(
        (sol.force_n / truth - 1.0).abs() < 0.02,
        "{} vs {truth}",
        sol.force_n
    );
    // Pressure rises towards the rim (p ∝ 1/sqrt(a² - r²)).
    let centre = sol.pressure_pa[(grid.nx() / 2) * grid.ny() + grid.ny() / 2];
    assert!(sol.peak_pressure_pa > 2.0 * centre);
}

// Truth (property): a squat centred under the wheel on the running band gives
// a pressure field mirror-symmetric in x and in y.
#[test]
fn centred_squat_gives_symmetric_pressure() {
    let geo = default_geometry();
    let grid = geo.grid_for_force(150e3, 0.25e-3, 1.4).expect("grid");
    let squat = SquatParams {
        depth_m: 0.05e-3,
        half_length_m: 6e-3,
        half_width_m: 4e-3,
        centre_x_m: 0.2,
        lateral_offset_m: 0.0,
    }
    .validate()
    .expect("squat");
    let surface = RailSurface::smooth().with(squat);
    let gap = geo.gap(&grid, &surface, 0.2).expect("gap");
    let mut s = solver(grid, &geo);
    let sol = s.solve_for_force(&gap, 100e3, None).expect("solve");
    let (nx, ny) = (grid.nx(), grid.ny());
    for i in 0..nx {
        for j in 0..ny {
            let p = sol.pressure_pa[i * ny + j];
            let mirror_y = sol.pressure_pa[i * ny + (ny - 1 - j)];
            let mirror_x = sol.pressure_pa[(nx - 1 - i) * ny + j];
            assert!((p - mirror_y).abs() < 1e-4 * sol.peak_pressure_pa);
            assert!((p - mirror_x).abs() < 1e-4 * sol.peak_pressure_pa);
        }
    }
}

// Truth (properties): force and approach control are inverse to each other;
// a warm start converges to the same solution as a cold start.
#[test]
fn force_and_approach_control_agree_and_warm_start_is_consistent() {
    let geo = default_geometry();
    let grid = geo.grid_for_force(120e3, 0.25e-3, 1.4).expect("grid");
    let squat = SquatParams {
        depth_m: 0.2e-3,
        half_length_m: 10e-3,
        half_width_m: 8e-3,
        centre_x_m: 0.0,
        lateral_offset_m: 2e-3,
    }
    .validate()
    .expect("squat");
    let gap = geo
        .gap(&grid, &RailSurface::smooth().with(squat), 4e-3)
        .expect("gap");
    let mut s = solver(grid, &geo);
    let by_force = s.solve_for_force(&gap, 80e3, None).expect("force");
    let by_approach = s
        .solve_for_approach(&gap, by_force.approach_m, None)
        .expect("approach");
    assert!((by_approach.force_n / 80e3 - 1.0).abs() < 1e-4);
    let near = s
        .solve_for_approach(&gap, 0.97 * by_force.approach_m, None)
        .expect("near");
    let warm = s
        .solve_for_approach(&gap, by_force.approach_m, Some(&near.pressure_pa))
        .expect("warm");
    assert!((warm.force_n / by_approach.force_n - 1.0).abs() < 1e-5);
}

// Truth (physics): at the same approach a depression removes support, so
// F(squat) < F(smooth); a wider squat of the same depth removes more, so it
// carries less; a squat laterally far outside the patch has no effect.
#[test]
fn squat_width_and_offset_matter_as_expected() {
    let geo = default_geometry();
    let grid = geo.grid_for_force(150e3, 0.25e-3, 1.4).expect("grid");
    let d = geo.hertz().approach_m(100e3);
    let mut s = solver(grid, &geo);
    let mut force_with = |half_width: f64, offset: f64| {
        let squat = SquatParams {
            depth_m: 0.03e-3,
            half_length_m: 10e-3,
            half_width_m: half_width,
            centre_x_m: 0.0,
            lateral_offset_m: offset,
        }
        .validate()
        .expect("squat");
        let gap = geo
            .gap(&grid, &RailSurface::smooth().with(squat), 0.0)
            .expect("gap");
        s.solve_for_approach(&gap, d, None).expect("solve").force_n
    };
    let narrow = force_with(3e-3, 0.0);
    let wide = force_with(12e-3, 0.0);
    let far = force_with(3e-3, 40e-3);
    let smooth_gap = geo.gap(&grid, &RailSurface::smooth(), 0.0).expect("gap");
    let smooth = s
        .solve_for_approach(&smooth_gap, d, None)
        .expect("solve")
        .force_n;
    assert!(wide < narrow && narrow < smooth, "{wide} {narrow} {smooth}");
    assert!((far / smooth - 1.0).abs() < 1e-9);
}

// Truth: direct solves and the definition of first touch — with approaches counted
// from each position's first touch, (a) the offset is the smallest gap over the grid
// (0 on flat rail), (b) at every node the table returns the direct solve at
// δ0(x) + δ_j within 1e-4, and (c) a position whose squat lies only where the gap
// exceeds the largest approach shares the smooth column without a solve, yet equals
// the direct solve there.
#[test]
fn first_touch_table_matches_direct_solves_at_nodes() {
    let geo = default_geometry();
    let grid = geo.grid_for_force(150e3, 0.5e-3, 2.5).expect("grid");
    let squat = SquatParams {
        depth_m: 0.3e-3,
        half_length_m: 10e-3,
        half_width_m: 10e-3,
        centre_x_m: 0.1,
        lateral_offset_m: 0.0,
    }
    .validate()
    .expect("squat");
    let surface = RailSurface::smooth().with(squat);
    // 0.0: flat; far: the squat only under the grid's last 2 mm (beyond the overlap
    // region at the largest approach); 0.1 ± 3 mm: in the squat.
    let half = 0.5 * grid.nx() as f64 * grid.dx();
    let far = 0.1 - 10e-3 - half + 2e-3;
    let xs = [0.0, far, 0.097, 0.1, 0.103];
    let dmax = geo.hertz().approach_m(60e3);
    let ds: Vec<f64> = (0..=4).map(|k| dmax * f64::from(k) / 4.0).collect();
    let mut s = solver(grid, &geo);
    let table = ForceApproachTable::tabulate_from_first_touch(&mut s, &geo, &surface, &xs, &ds)
        .expect("table");
    // The flat and the far position share one column: four solved columns.
    assert_eq!(table.solves(), 4 * ds.len());
    for (i, &x) in xs.iter().enumerate() {
        let gap = geo.gap(&grid, &surface, x).expect("gap");
        let min_gap = gap.iter().copied().fold(f64::INFINITY, f64::min);
        let d0 = table.first_touch_m()[i];
        if i >= 2 {
            assert!((d0 - min_gap).abs() < 1e-12, "x = {x}: {d0} vs {min_gap}");
            assert!(
                d0 > 1e-5,
                "x = {x}: the squat lowers the first touch ({d0})"
            );
        } else {
            assert!(d0.abs() < 1e-15, "x = {x}: {d0}");
        }
        for &d in &ds[1..] {
            let f = s
                .solve_for_approach(&gap, d0 + d, None)
                .expect("solve")
                .force_n;
            let t = table.force_n(x, d0 + d);
            assert!(
                (t / f - 1.0).abs() < 1e-4,
                "x = {x}, δ {d}: table {t} direct {f}"
            );
        }
    }
}

// Truth: (a) at table nodes the table returns the direct solve; (b) on the
// smooth rail F^{2/3} is linear in δ (Hertz), so between nodes the table
// matches Hertz to the solver's 2 % Hertz accuracy and a direct solve to 0.1 %;
// (c) over a squat, with positions 1 mm apart, mid-cell values agree with
// direct solves within 3 % + 500 N (0.5 % of a 100 kN wheel load: the
// absolute part covers the nearly unloaded flanks where F is small).
#[test]
fn table_interpolates_direct_solves() {
    let geo = default_geometry();
    let grid = geo.grid_for_force(200e3, 0.5e-3, 1.5).expect("grid");
    let squat = SquatParams {
        depth_m: 0.1e-3,
        half_length_m: 15e-3,
        half_width_m: 15e-3,
        centre_x_m: 0.1,
        lateral_offset_m: 0.0,
    }
    .validate()
    .expect("squat");
    let surface = RailSurface::smooth().with(squat);
    let xs: Vec<f64> = (0..=60).map(|k| 0.07 + 0.001 * f64::from(k)).collect();
    let dmax = geo.hertz().approach_m(200e3);
    let ds: Vec<f64> = (0..=16).map(|k| dmax * f64::from(k) / 16.0).collect();
    let mut s = solver(grid, &geo);
    let table = ForceApproachTable::tabulate(&mut s, &geo, &surface, &xs, &ds).expect("table");
    // Two flat positions at the ends share one column.
    assert!(table.solves() < xs.len() * ds.len());
    let mut direct = |x: f64, d: f64| {
        let gap = geo.gap(&grid, &surface, x).expect("gap");
        s.solve_for_approach(&gap, d, None).expect("solve").force_n
    };
    let (x3, d5) = (xs[3], ds[5]);
    let node = direct(x3, d5);
    assert!((table.force_n(x3, d5) / node - 1.0).abs() < 1e-5);
    // Smooth rail region (x = 0.07 m: squat starts at 0.085 m, grid half-length < 15 mm).
    let d_mid = 0.5 * (ds[8] + ds[9]);
    let f_table = table.force_n(0.07, d_mid);
    let f_direct = direct(0.07, d_mid);
    assert!((f_table / f_direct - 1.0).abs() < 1e-3);
    assert!((f_table / geo.hertz().force_n(d_mid) - 1.0).abs() < 0.02);
    // Over the squat, between positions and approaches.
    for (x, d) in [
        (0.0905, d_mid),
        (0.1, 0.5 * (ds[12] + ds[13])),
        (0.1075, 0.5 * (ds[4] + ds[5])),
    ] {
        let t = table.force_n(x, d);
        let f = direct(x, d);
        eprintln!("x={x} d={d:.3e}: table {t:.1} N, direct {f:.1} N");
        assert!(
            (t - f).abs() < 0.03 * f + 500.0,
            "x={x} d={d}: table {t} direct {f}"
        );
    }
    // Stiffness is the derivative of the interpolant.
    let d_hi = 0.5 * (ds[12] + ds[13]);
    let (f0, k0) = table.force_and_stiffness(0.1, d_hi);
    let h = 1e-4 * d_hi;
    let fd = (table.force_n(0.1, d_hi + h) - table.force_n(0.1, d_hi - h)) / (2.0 * h);
    assert!(f0 > 0.0 && (k0 / fd - 1.0).abs() < 1e-3);
}

// Truth (properties): a passage plan tabulates densely only where the squat is
// under the potential contact area (bracketed by one flat position each side,
// plus the ends), and flat stretches return the smooth-rail solve.
#[test]
fn passage_plan_tabulates_only_near_defects() {
    let geo = default_geometry();
    let grid = geo.grid_for_force(150e3, 0.5e-3, 2.5).expect("grid");
    let squat = SquatParams {
        depth_m: 0.3e-3,
        half_length_m: 10e-3,
        half_width_m: 10e-3,
        centre_x_m: 0.5,
        lateral_offset_m: 0.0,
    }
    .validate()
    .expect("squat");
    let surface = RailSurface::smooth().with(squat);
    // Approaches count from each position's first touch: 80 kN of Hertz approach keeps
    // the rim patches (both rims bridged) inside this grid.
    let d_max = geo.hertz().approach_m(80e3);
    let plan = contact::PassagePlan {
        x_start_m: 0.0,
        x_end_m: 1.0,
        spacing_m: 2e-3,
        // Uniform spacing (no bisection).
        min_spacing_m: 2e-3,
        force_tolerance: 0.01,
        force_floor_n: 0.0,
        max_force_n: 80e3,
        max_approach_m: d_max,
        n_approaches: 6,
    };
    let mut s = solver(grid, &geo);
    let table = ForceApproachTable::tabulate_passage(&mut s, &geo, &surface, &plan).expect("table");
    let xs = table.x_positions_m();
    let reach = 0.5 * grid.nx() as f64 * grid.dx() + grid.dx();
    let dense = xs[1..xs.len() - 1].to_vec();
    assert!((xs[0]).abs() < 1e-12 && (xs[xs.len() - 1] - 1.0).abs() < 1e-12);
    for &x in &dense {
        assert!(
            (x - 0.5).abs() <= 10e-3 + reach + 2.0 * plan.spacing_m + 1e-9,
            "x = {x}"
        );
    }
    let expected = (2.0 * (10e-3 + reach) / plan.spacing_m).floor() as usize;
    assert!(
        dense.len() >= expected && dense.len() <= expected + 4,
        "{}",
        dense.len()
    );
    let smooth_gap = geo.gap(&grid, &RailSurface::smooth(), 0.0).expect("gap");
    let d = 0.5 * (table.approaches_m()[3] + table.approaches_m()[4]);
    let at_quarter = table.force_n(0.25, d);
    let lo = s
        .solve_for_approach(&smooth_gap, table.approaches_m()[3], None)
        .expect("lo")
        .force_n;
    let hi = s
        .solve_for_approach(&smooth_gap, table.approaches_m()[4], None)
        .expect("hi")
        .force_n;
    // Flat stretch: the F^{2/3}-interpolant of smooth-rail solves.
    let truth = (0.5 * (lo.powf(2.0 / 3.0) + hi.powf(2.0 / 3.0))).powf(1.5);
    assert!((at_quarter / truth - 1.0).abs() < 1e-4);
}

// Truth (property): validation names every offending input.
#[test]
fn bad_inputs_are_reported_not_panicking() {
    let geo = default_geometry();
    let grid = geo.grid_for_force(100e3, 0.5e-3, 1.3).expect("grid");
    let mut s = solver(grid, &geo);
    assert!(s.solve_for_approach(&[0.0; 3], 1e-5, None).is_err());
    let mut gap = geo.gap(&grid, &RailSurface::smooth(), 0.0).expect("gap");
    gap[7] = f64::NAN;
    let e = s.solve_for_approach(&gap, 1e-5, None).expect_err("NaN gap");
    assert!(e.to_string().contains("gap_m"));
    assert!(s.solve_for_force(&gap, -1.0, None).is_err());
    // No contact: zero force, not an error.
    let gap = geo.gap(&grid, &RailSurface::smooth(), 0.0).expect("gap");
    let sol = s.solve_for_approach(&gap, -1e-6, None).expect("separated");
    assert!(sol.force_n.abs() < f64::MIN_POSITIVE && sol.contact_area_m2.abs() < f64::MIN_POSITIVE);
    let e =
        ForceApproachTable::tabulate(&mut s, &geo, &RailSurface::smooth(), &[0.0, 0.0], &[1e-6])
            .expect_err("bad table");
    let msg = e.to_string();
    assert!(
        msg.contains("x_positions_m[1]") && msg.contains("approaches_m"),
        "{msg}"
    );
}

mod case_file {
    use contact::{ContactCase, ContactError, run_case};

    const DOC: &str = include_str!("../../../docs/contact-case.md");

    fn json_blocks() -> Vec<&'static str> {
        DOC.split("```json")
            .skip(1)
            .filter_map(|b| b.split("```").next())
            .collect()
    }

    // Truth: the documented example parses and solves; the force matches the
    // prescribed 100 kN and the approach exceeds the smooth-rail Hertz approach
    // (the wheel sinks into the squat).
    #[test]
    fn documented_example_parses_and_runs() {
        let blocks = json_blocks();
        assert!(
            !blocks.is_empty(),
            "docs/contact-case.md has a json example"
        );
        for block in blocks {
            let case = ContactCase::from_json_str(block).expect("example parses");
            let result = run_case(&case).expect("example solves");
            assert!((result.force_kn - 100.0).abs() < 1e-6);
            assert!(result.approach_um > result.hertz.approach_um);
            let json = serde_json::to_value(&result).expect("serialises");
            for key in [
                "force_kn",
                "approach_um",
                "peak_pressure_mpa",
                "patch_length_mm",
                "patch_width_mm",
                "contact_area_mm2",
                "iterations",
            ] {
                assert!(json.get(key).is_some(), "{key}");
            }
        }
    }

    // Truth: Hertz closed form for the smallest case (smooth rail, defaults).
    #[test]
    fn minimal_case_matches_hertz() {
        let case = ContactCase::from_json_str(r#"{"force_kn": 100}"#).expect("parses");
        let r = run_case(&case).expect("solves");
        assert!((r.approach_um / r.hertz.approach_um - 1.0).abs() < 0.02);
        assert!((r.peak_pressure_mpa / r.hertz.peak_pressure_mpa - 1.0).abs() < 0.03);
        let area = std::f64::consts::PI * r.hertz.patch_length_mm * r.hertz.patch_width_mm / 4.0;
        assert!((r.contact_area_mm2 / area - 1.0).abs() < 0.05);
    }

    #[test]
    fn all_bad_case_fields_are_named() {
        let case = ContactCase::from_json_str(
            r#"{"force_kn": -1, "approach_um": 5, "element_size_mm": 0.8,
                "squats": [{"depth_mm": -0.5, "length_mm": 30}],
                "roughness_lines": {"csv": "-3,3\n0,abc\n"}}"#,
        )
        .expect("parses");
        let Err(ContactError::InvalidParameters(fields)) = run_case(&case) else {
            panic!("expected invalid parameters");
        };
        let names: Vec<&str> = fields.iter().map(|f| f.field.as_str()).collect();
        for key in [
            "force_kn / approach_um",
            "element_size_mm",
            "squats[0].depth_mm",
            "roughness_lines",
        ] {
            assert!(names.contains(&key), "{key} missing in {names:?}");
        }
        let csv = fields
            .iter()
            .find(|f| f.field == "roughness_lines")
            .expect("csv error");
        assert!(csv.reason.contains("line 2, column 2"), "{}", csv.reason);
        // Unknown keys are rejected by name (typos must not be silently ignored).
        let e = ContactCase::from_json_str(r#"{"force_kN": 100}"#).expect_err("unknown");
        assert!(e.to_string().contains("force_kN"));
    }
}

// Truth: the plan's documented constraints — every bad field of a passage plan is named
// before any solve (and nothing panics or returns NaN).
#[test]
fn passage_plan_names_every_bad_field() {
    let geo = default_geometry();
    let grid = geo.grid_for_force(60e3, 0.5e-3, 1.5).expect("grid");
    let mut s = solver(grid, &geo);
    let plan = contact::PassagePlan {
        x_start_m: 0.0,
        x_end_m: 1.0,
        spacing_m: 1e-3,
        min_spacing_m: 0.0,
        force_tolerance: f64::NAN,
        force_floor_n: -1.0,
        max_force_n: 0.0,
        max_approach_m: 1e-4,
        n_approaches: 0,
    };
    let Err(contact::ContactError::InvalidParameters(fields)) =
        ForceApproachTable::tabulate_passage(&mut s, &geo, &RailSurface::smooth(), &plan)
    else {
        panic!("expected invalid parameters");
    };
    let names: Vec<&str> = fields.iter().map(|f| f.field.as_str()).collect();
    for name in [
        "min_spacing_m",
        "force_tolerance",
        "force_floor_n",
        "max_force_n",
        "n_approaches",
    ] {
        assert!(names.contains(&name), "{name} not in {names:?}");
    }
}
