//! WERAN benchmarks: `cargo run --release -p weran --example weran_bench`.
//!
//! Prints each measured figure beside its target (issue 3):
//! 1. Green's functions of the default track and wheelset from parameters: <= 2 s;
//! 2. one squat passage (2 m of track at 80 km/h, dt = 10 us, Hertz, cached Green's
//!    functions) on one core: <= 50 ms;
//! 3. a 7 x 7 depth x diameter squat study on all cores of the pool: wall time and
//!    speed-up over one core.

use std::time::{Duration, Instant};

use weran::{GreenFunctions, RunLimits, Scenario, ValidScenario, simulate, study::run_study};

fn pool(threads: usize) -> rayon::ThreadPool {
    match rayon::ThreadPoolBuilder::new().num_threads(threads).build() {
        Ok(p) => p,
        Err(e) => panic!("thread pool: {e}"),
    }
}

fn valid(sc: &Scenario) -> ValidScenario {
    match sc.validate(&RunLimits::default()) {
        Ok(v) => v,
        Err(e) => panic!("{e}"),
    }
}

/// CPU time of the calling thread, s (Linux `/proc/thread-self/schedstat`, ns on CPU);
/// `None` elsewhere. Printed beside wall times because the 2-core machine is shared.
fn thread_cpu_s() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = text.split_whitespace().next()?.parse().ok()?;
    Some(ns * 1e-9)
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg").map_or_else(
        |_| "unknown".into(),
        |s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "),
    )
}

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn main() {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!(
        "weran bench ({cores} cores available, load average {})",
        load_average()
    );

    // 1. Green's functions from parameters.
    let mut passage = Scenario::default();
    passage.run.start_m = -0.5;
    passage.run.end_m = 1.0;
    passage.run.run_in_m = 0.5;
    let v = valid(&passage);
    let inputs = v.green_inputs();
    let times: Vec<Duration> = (0..3)
        .map(|_| {
            let t = Instant::now();
            let g = GreenFunctions::compute(&inputs);
            let d = t.elapsed();
            assert!(g.is_ok());
            d
        })
        .collect();
    let g = match GreenFunctions::compute(&inputs) {
        Ok(g) => g,
        Err(e) => panic!("{e}"),
    };
    println!(
        "green functions, default track + SMW-like wheelset ({} dofs x {} positions x {} samples): {:8.3} s   target <= 2 s (all cores)",
        weran::track::TrackModel::new(&v.track).dof_count(),
        g.track().positions(),
        g.track().len(),
        median(times).as_secs_f64()
    );
    let one = pool(1);
    let (t1, c1) = one.install(|| {
        let c = thread_cpu_s();
        let t = Instant::now();
        let _ = GreenFunctions::compute(&inputs);
        (t.elapsed(), c.zip(thread_cpu_s()).map(|(a, b)| b - a))
    });
    println!(
        "green functions on one core: {:.3} s (CPU {:.3} s; for reference)",
        t1.as_secs_f64(),
        c1.unwrap_or(f64::NAN)
    );

    // 2. One squat passage on one core.
    let steps = v.steps;
    let runs = 15;
    let (times, cpu): (Vec<Duration>, Option<f64>) = one.install(|| {
        let c0 = thread_cpu_s();
        let t: Vec<Duration> = (0..runs)
            .map(|_| {
                let t = Instant::now();
                let s = simulate(&v, &g);
                let d = t.elapsed();
                assert!(s.is_ok());
                d
            })
            .collect();
        (
            t,
            c0.zip(thread_cpu_s()).map(|(a, b)| (b - a) / runs as f64),
        )
    });
    let fastest = times.iter().min().copied().unwrap_or_default();
    println!(
        "one squat passage, {:.1} m at 80 km/h, dt 10 us ({steps} steps, kernel {} samples), one core: median {:.1} ms, fastest {:.1} ms, CPU {:.1} ms per passage   target <= 50 ms",
        v.x_end_m - v.x_start_m,
        g.track().len(),
        median(times).as_secs_f64() * 1e3,
        fastest.as_secs_f64() * 1e3,
        cpu.unwrap_or(f64::NAN) * 1e3
    );

    // 2b. The same passage with the 3D contact: table build + loop, one core.
    let mut k3 = passage.clone();
    k3.contact.model = weran::scenario::ContactModelKind::Kalker3d;
    let vk = valid(&k3);
    let weran::contact3d::ContactModel::Kalker3d(settings) = vk.contact_model else {
        panic!("kalker_3d scenario without 3D settings")
    };
    let go = |_: f64| std::ops::ControlFlow::Continue(());
    let (build, total, law, hertz_peak, k3_peak, cpu) = one.install(|| {
        let c0 = thread_cpu_s();
        let t = Instant::now();
        let law = match weran::contact3d::Kalker3dLaw::build(&vk, &settings) {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        let build = t.elapsed();
        let s = weran::sim::run_loop(&vk, &g, &law, &go);
        let total = t.elapsed();
        let cpu = c0.zip(thread_cpu_s()).map(|(a, b)| b - a);
        let k3_peak = s.map_or(f64::NAN, |s| s.summary().peak_contact_force_kn);
        let hertz_peak = simulate(&v, &g).map_or(f64::NAN, |s| s.summary().peak_contact_force_kn);
        (build, total, law, hertz_peak, k3_peak, cpu)
    });
    println!(
        "3D-contact squat passage ({:.0} x {:.0} mm squat, grid {} x {} elements of {:.2} mm, {} table positions (adaptive) x {} base approaches, {} solves, {} CG iterations), one core: table {:.3} s + loop {:.3} s = {:.3} s (CPU {:.3} s)   target <= 1 s; peak force 3D {:.1} kN vs Hertz {:.1} kN",
        k3.surface.squats[0].length_mm,
        k3.surface.squats[0].width_mm,
        law.grid().nx(),
        law.grid().ny(),
        law.grid().dx() * 1e3,
        law.table().x_positions_m().len(),
        law.table().approaches_m().len(),
        law.table().solves(),
        law.table().iterations(),
        build.as_secs_f64(),
        (total - build).as_secs_f64(),
        total.as_secs_f64(),
        cpu.unwrap_or(f64::NAN),
        k3_peak,
        hertz_peak
    );

    // 3. 7 x 7 depth x diameter study.
    let depths = [0.1, 0.3, 0.5, 0.7, 0.9, 1.1, 1.4];
    let diameters = [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0];
    let mut base = Scenario::default();
    base.run.start_m = -0.15;
    base.run.end_m = 0.45;
    base.run.max_loss_of_contact_ms = 50.0;
    let cases: Vec<ValidScenario> = depths
        .iter()
        .flat_map(|&h| diameters.iter().map(move |&d| (h, d)))
        .map(|(h, d)| {
            let mut sc = base.clone();
            sc.surface.squats[0].depth_mm = h;
            sc.surface.squats[0].length_mm = d;
            sc.surface.squats[0].width_mm = d;
            valid(&sc)
        })
        .collect();
    let time_study = |threads: usize| {
        pool(threads).install(|| {
            let t = Instant::now();
            let r = run_study(&cases);
            (t.elapsed(), r)
        })
    };
    let (t_one, r_one) = time_study(1);
    let (t_all, r_all) = time_study(cores);
    let failed = r_all.iter().filter(|r| r.is_err()).count();
    assert_eq!(r_one.len(), r_all.len());
    println!(
        "7 x 7 depth x diameter study (49 passages + 1 Green's function set): one core {:.2} s, {cores} cores {:.2} s, speed-up {:.2}x ({failed} runs ended with an error)",
        t_one.as_secs_f64(),
        t_all.as_secs_f64(),
        t_one.as_secs_f64() / t_all.as_secs_f64()
    );
    println!("\npeak ABA (m/s^2) by depth (rows, mm) x diameter (columns, mm):");
    print!("{:>6}", "");
    for d in diameters {
        print!("{d:>8.0}");
    }
    println!();
    for (i, h) in depths.iter().enumerate() {
        print!("{h:>6.1}");
        for j in 0..diameters.len() {
            match &r_all[i * diameters.len() + j] {
                Ok(s) => print!("{:>8.0}", s.peak_aba_m_per_s2),
                Err(_) => print!("{:>8}", "err"),
            }
        }
        println!();
    }
}
