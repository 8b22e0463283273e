//! Track fitting benchmark: `cargo run --release -p weran --example fit_bench`.
//!
//! The default track (70 bays, 12 elements per bay) fitted to a receptance the model
//! computed for another track: 200 frequencies from 20 Hz to 5 kHz, magnitude and
//! phase, 5 % multiplicative noise on the magnitude; the four default parameters, then
//! the sleeper mass too. Prints the wall time of each fit beside the target (< 10 s),
//! the iterations and each parameter's error against the truth.

use std::time::Instant;

use weran::fit::{Excitation, FitParam, Measured, fit_track, model_receptance};
use weran::track::TrackParams;

fn main() {
    let truth = TrackParams {
        pad_stiffness_n_per_m: 250e6,
        pad_damping_ns_per_m: 40e3,
        ballast_stiffness_n_per_m: 120e6,
        ballast_damping_ns_per_m: 70e3,
        sleeper_mass_kg: 170.0,
        ..TrackParams::default()
    };
    let f: Vec<f64> = (0..200)
        .map(|k| 20.0 * 250f64.powf(f64::from(k) / 199.0))
        .collect();
    let a = model_receptance(&truth, Excitation::Midspan, &f).expect("regular");
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let data: Vec<Measured> = f
        .iter()
        .zip(a)
        .map(|(&f, z)| {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            #[allow(clippy::cast_precision_loss)]
            let u = 2.0 * ((state >> 11) as f64 / (1u64 << 53) as f64) - 1.0;
            Measured {
                frequency_hz: f,
                magnitude_m_per_n: z.norm() * (1.0 + 0.05 * u),
                phase_rad: Some(z.arg()),
            }
        })
        .collect();
    let mut with_mass = FitParam::DEFAULT.to_vec();
    with_mass.push(FitParam::SleeperMass);
    for (what, which) in [
        (
            "pad and ballast stiffness and damping",
            FitParam::DEFAULT.to_vec(),
        ),
        ("and the sleeper mass", with_mass),
    ] {
        let t = Instant::now();
        let fit = fit_track(
            &TrackParams::default(),
            Excitation::Midspan,
            &data,
            &which,
            &|| false,
        )
        .expect("fit");
        let s = t.elapsed().as_secs_f64();
        println!(
            "fit of the default track, {what}: {s:.2} s (target < 10 s), {} iterations, rms residual {:.4}",
            fit.iterations, fit.rms_residual
        );
        for v in &fit.fitted {
            let want = match v.name.as_str() {
                "pad_stiffness_n_per_m" => truth.pad_stiffness_n_per_m,
                "pad_damping_ns_per_m" => truth.pad_damping_ns_per_m,
                "ballast_stiffness_n_per_m" => truth.ballast_stiffness_n_per_m,
                "ballast_damping_ns_per_m" => truth.ballast_damping_ns_per_m,
                _ => truth.sleeper_mass_kg,
            };
            println!(
                "  {:<28} {:>12.4e} (truth {want:.4e}, error {:+.2} %, sd {:.2} %)",
                v.name,
                v.value,
                100.0 * (v.value / want - 1.0),
                100.0 * v.relative_sd
            );
        }
    }
}
