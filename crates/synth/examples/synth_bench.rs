//! `cargo run --release -p synth --example synth_bench [length_km]`: one run of a synthetic
//! campaign (default 10 km at 80 km/h cruise, 4 vertical channels, 20 random squats,
//! 3 joints, 5 welds, Hertz windows), timed stage by stage, beside the target
//! (10 km in ≤ 60 s on 2 cores, Green's functions computed from parameters included).

use std::time::Instant;

use synth::campaign::{
    Campaign, JointPlacement, RandomSquats, RunSpec, TrackSectionSpec, WeldPlacement,
};
use synth::{ComputeGreen, Generator};

fn main() {
    let km: f64 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(10.0);
    let length_m = km * 1000.0;
    let campaign = Campaign {
        name: "bench".into(),
        length_m,
        track_sections: vec![
            TrackSectionSpec {
                start_m: 0.0,
                pad_stiffness_mn_per_m: 400.0,
                sleeper_spacing_m: 0.6,
            },
            TrackSectionSpec {
                start_m: length_m * 0.4,
                pad_stiffness_mn_per_m: 120.0,
                sleeper_spacing_m: 0.6,
            },
            TrackSectionSpec {
                start_m: length_m * 0.7,
                pad_stiffness_mn_per_m: 800.0,
                sleeper_spacing_m: 0.65,
            },
        ],
        random_squats: Some(RandomSquats {
            count: 20,
            ..RandomSquats::default()
        }),
        joints: (1..=3)
            .map(|i| JointPlacement {
                position_m: length_m * f64::from(i) / 4.0 + 7.0,
                ..JointPlacement::default()
            })
            .collect(),
        welds: (1..=5)
            .map(|i| WeldPlacement {
                position_m: length_m * f64::from(i) / 6.0 + 3.0,
                ..WeldPlacement::default()
            })
            .collect(),
        runs: vec![RunSpec::default()],
        ..Campaign::default()
    };
    let t0 = Instant::now();
    let g = match Generator::new(campaign) {
        Ok(g) => g,
        Err(e) => {
            eprintln!("bench campaign invalid: {e}");
            std::process::exit(1);
        }
    };
    let t_line = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let run = match g.generate_run(0, &ComputeGreen, &|| false) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("generation failed: {e}");
            std::process::exit(1);
        }
    };
    let t_run = t1.elapsed().as_secs_f64();
    let t2 = Instant::now();
    let mut sink = std::io::sink();
    let mut bytes = 0usize;
    for name in run.file_names() {
        let mut buf = Vec::new();
        if let Err(e) = run.write_file(&name, &mut buf) {
            eprintln!("{name}: {e}");
            std::process::exit(1);
        }
        bytes += buf.len();
        std::io::Write::write_all(&mut sink, &buf).ok();
    }
    let t_write = t2.elapsed().as_secs_f64();
    let total = t0.elapsed().as_secs_f64();
    let frames = run.channels.first().map_or(0, Vec::len);
    let tm = run.timing;
    println!(
        "synthetic run: {km} km, {} channels, {frames} frames ({:.1} s recorded), {:.1} MB of bundle",
        run.channels.len(),
        frames as f64 / f64::from(run.sample_rate_hz),
        bytes as f64 / 1e6
    );
    println!("  line (sleepers, roughness of both rails): {t_line:7.2} s");
    println!("  run:                                      {t_run:7.2} s");
    println!(
        "    {} Green's functions + linear filters: {:7.2} s",
        tm.green_functions, tm.green_s
    );
    println!(
        "    {} non-linear passages:               {:7.2} s",
        tm.passages, tm.passages_s
    );
    println!(
        "    channels (linear model, blend, noise): {:7.2} s",
        tm.channels_s
    );
    println!("  encoding (WAV PCM24, CSV):                {t_write:7.2} s");
    let scaled = total * 10.0 / km;
    println!(
        "total {total:.2} s for {km} km -> {scaled:.2} s per 10 km   (target <= 60 s per 10 km at 80 km/h on 2 cores)  {}",
        if scaled <= 60.0 { "MET" } else { "NOT MET" }
    );
}
