//! Benchmark: `cargo run --release -p contact --example contact_bench`.
//!
//! Prints measured figures beside the issue-4 targets:
//! * one 64 × 64 (0.25 mm) contact solve, cold and warm-started (<= 5 ms warm);
//! * a full 3D-contact squat passage proxy (2 m at 80 km/h, dt = 10 µs): the
//!   force–approach tabulation the passage needs plus the interpolations of the
//!   time loop (<= 1 s on one core), with the table's accuracy against direct
//!   solves at off-node points.

use std::time::{Duration, Instant};

use contact::{
    ContactError, ContactGeometry, ForceApproachTable, GridParams, HertzParams,
    NormalContactSolver, PassagePlan, RailProfile, RailSurface, SolverOptions, SquatParams,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn main() -> Result<(), ContactError> {
    let geo = ContactGeometry::new(HertzParams::default(), RailProfile::Radius)?;
    let q = 100e3;

    // --- One solve on a 64 x 64 grid, 0.25 mm elements, Hertz at 100 kN.
    let grid = GridParams {
        dx_m: 0.25e-3,
        dy_m: 0.25e-3,
        nx: 64,
        ny: 64,
    }
    .validate()?;
    let mut solver =
        NormalContactSolver::new(grid, geo.contact_modulus_pa(), SolverOptions::default())?;
    let gap = geo.gap(&grid, &RailSurface::smooth(), 0.0)?;
    let d0 = geo.hertz().approach_m(q);
    let mut cold_times = Vec::new();
    let mut cold_iterations = 0;
    for _ in 0..21 {
        let t = Instant::now();
        let s = solver.solve_for_approach(&gap, d0, None)?;
        cold_times.push(t.elapsed());
        cold_iterations = s.iterations;
    }
    // Warm starts as in a time loop: the approach oscillates by ±5 % over 200 steps
    // (a 500 Hz oscillation at dt = 10 µs), each step starting from the previous one.
    let mut previous = solver.solve_for_approach(&gap, d0, None)?;
    let steps = 400;
    let mut warm_iterations = 0;
    let t = Instant::now();
    for k in 1..=steps {
        let phase = 2.0 * std::f64::consts::PI * f64::from(k) / 200.0;
        let d = d0 * (1.0 + 0.05 * phase.sin());
        previous = solver.solve_for_approach(&gap, d, Some(&previous.pressure_pa))?;
        warm_iterations += previous.iterations;
    }
    let warm = t.elapsed() / steps;
    println!("contact bench (release, one thread)");
    println!(
        "  64x64 solve, 0.25 mm, cold : {:8.3} ms  ({cold_iterations} iterations)   target: report",
        median(cold_times).as_secs_f64() * 1e3
    );
    println!(
        "  64x64 solve, 0.25 mm, warm : {:8.3} ms  ({:.1} iterations)   target: <= 5 ms",
        warm.as_secs_f64() * 1e3,
        f64::from(u32::try_from(warm_iterations).unwrap_or(u32::MAX)) / f64::from(steps)
    );

    // --- Accuracy against Hertz (issue-4 tolerances: 2 % / 5 % / 3 %).
    println!("  smooth wheel on rail vs Hertz, 0.25 mm elements (force control):");
    let hgrid = geo.grid_for_force(150e3, 0.25e-3, 1.3)?;
    let mut hsolver =
        NormalContactSolver::new(hgrid, geo.contact_modulus_pa(), SolverOptions::default())?;
    let hgap = geo.gap(&hgrid, &RailSurface::smooth(), 0.0)?;
    for force in [20e3, 50e3, 100e3, 150e3] {
        let s = hsolver.solve_for_force(&hgap, force, None)?;
        let h = geo.hertz();
        let (a, b) = h.semi_axes_m(force);
        println!(
            "    {:5.0} kN: approach {:+.3} %, length {:+.2} %, width {:+.2} %, peak pressure {:+.3} %",
            force * 1e-3,
            100.0 * (s.approach_m / h.approach_m(force) - 1.0),
            100.0 * (s.patch_length_m / (2.0 * a) - 1.0),
            100.0 * (s.patch_width_m / (2.0 * b) - 1.0),
            100.0 * (s.peak_pressure_pa / h.peak_pressure_pa(force) - 1.0)
        );
    }
    println!("  grid refinement, force at the Hertz approach for 100 kN:");
    let mut previous_error: Option<f64> = None;
    for element in [1e-3 / 2.0, 1e-3 / 4.0, 1e-3 / 8.0] {
        let g = geo.grid_for_force(q, element, 1.25)?;
        let mut rs = NormalContactSolver::new(
            g,
            geo.contact_modulus_pa(),
            SolverOptions {
                tolerance: 1e-9,
                ..SolverOptions::default()
            },
        )?;
        let gap = geo.gap(&g, &RailSurface::smooth(), 0.0)?;
        let err = (rs.solve_for_approach(&gap, d0, None)?.force_n / q - 1.0).abs();
        let order = previous_error.map_or(String::new(), |e| {
            format!(", observed order {:.2}", (e / err).log2())
        });
        println!(
            "    element {:.3} mm: |F/F_Hertz - 1| = {err:.2e}{order}",
            element * 1e3
        );
        previous_error = Some(err);
    }

    // --- Squat passage proxy: 2 m at 80 km/h, dt = 10 µs.
    let speed: f64 = 80.0 / 3.6;
    let dt = 10e-6;
    let length: f64 = 2.0;
    let n_steps = (length / (speed * dt)).round() as usize;
    let squat_x = 1.15; // a quarter of a 0.6 m sleeper bay past a sleeper
    let squat = SquatParams {
        depth_m: 0.5e-3,
        half_length_m: 15e-3,
        half_width_m: 15e-3,
        centre_x_m: squat_x,
        lateral_offset_m: 0.0,
    }
    .validate()?;
    let surface = RailSurface::smooth().with(squat);
    let element = 0.5e-3;
    // The weran defaults (`contact.kalker_3d`): 150 kN design force, 6 base approach
    // intervals, solves to 3e-3, 1 % of max(F, Q) bisection tolerance.
    let f_max = 150e3;
    let pgrid = geo.grid_for_force(f_max, element, 2.0)?;
    let d_max = geo.hertz().approach_m(f_max);
    let n_d = 6;
    let table_options = SolverOptions {
        tolerance: 3e-3,
        ..SolverOptions::default()
    };
    let mut psolver = NormalContactSolver::new(pgrid, geo.contact_modulus_pa(), table_options)?;
    let t = Instant::now();
    let plan = PassagePlan {
        x_start_m: 0.0,
        x_end_m: length,
        spacing_m: 4e-3,
        min_spacing_m: 31.25e-6,
        force_tolerance: 0.01,
        force_floor_n: q,
        max_force_n: f_max,
        max_approach_m: d_max,
        n_approaches: n_d,
    };
    let table = ForceApproachTable::tabulate_passage(&mut psolver, &geo, &surface, &plan)?;
    let t_table = t.elapsed();
    // Time-loop proxy: three interpolations (Newton iterations) per step.
    let t = Instant::now();
    let mut acc = 0.0;
    for k in 0..n_steps {
        let x = k as f64 * speed * dt;
        for it in 0..3 {
            let (f, kf) = table.force_and_stiffness(x, d0 * (1.0 + 0.01 * f64::from(it)));
            acc += f + 1e-9 * kf;
        }
    }
    let t_loop = t.elapsed();
    let total = t_table + t_loop;
    println!(
        "  squat passage proxy (0.5 mm deep, 30 mm squat; 2 m at 80 km/h, dt 10 us): {} x {} grid ({} mm), \
         {} positions (adaptive, 4 mm first pass, >= 1/32 mm) x {} base approaches -> {} solves, {:.1} iterations each (tolerance 3e-3)",
        pgrid.nx(),
        pgrid.ny(),
        element * 1e3,
        table.x_positions_m().len(),
        table.approaches_m().len(),
        table.solves(),
        table.iterations() as f64 / table.solves().max(1) as f64
    );
    println!(
        "    tabulation {:8.1} ms + time loop ({n_steps} steps) {:6.2} ms = {:8.1} ms   target: <= 1000 ms  [{acc:.3e}]",
        t_table.as_secs_f64() * 1e3,
        t_loop.as_secs_f64() * 1e3,
        total.as_secs_f64() * 1e3
    );
    // Accuracy of the table at random off-node points over the squat.
    let mut rng = ChaCha8Rng::seed_from_u64(80);
    let mut worst = 0.0_f64;
    let mut rel = Vec::new();
    for _ in 0..30 {
        let x = rng.random_range(squat_x - 20e-3..squat_x + 20e-3);
        let d = rng.random_range(0.1 * d_max..d_max);
        let gap = geo.gap(&pgrid, &surface, x)?;
        let direct = psolver.solve_for_approach(&gap, d, None)?.force_n;
        let err = (table.force_n(x, d) - direct).abs();
        worst = worst.max(err);
        if direct > 0.1 * q {
            rel.push(err / direct);
        }
    }
    rel.sort_by(f64::total_cmp);
    println!(
        "    table vs direct solves, 30 random off-node points over the squat: max |dF| = {:.2} kN \
         ({:.2} % of Q = 100 kN); where F > 10 kN: median {:.3} %, max {:.3} % of F",
        worst * 1e-3,
        100.0 * worst / q,
        100.0 * rel.get(rel.len() / 2).copied().unwrap_or(0.0),
        100.0 * rel.last().copied().unwrap_or(0.0)
    );
    Ok(())
}
