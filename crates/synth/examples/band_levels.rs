//! `cargo run --release -p synth --example band_levels -- [SPEED_KMH ...]`: median band
//! levels of synth's vertical ABA over whole runs of a defect-free 1 km line (ISO 3095
//! limit roughness, the default track), in dB re 1 m/s² rms: each 0.1 s frame's band
//! power from its PSD, the median over frames and channels. How the ABA above 2 kHz
//! grows with speed is what the contact-patch filter changes.

use synth::campaign::{Campaign, RunSpec};
use synth::{ComputeGreen, Generator};

fn main() {
    let speeds: Vec<f64> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let speeds = if speeds.is_empty() {
        vec![88.0, 135.0]
    } else {
        speeds
    };
    for v in speeds {
        let c = Campaign {
            runs: vec![RunSpec {
                cruise_speed_kmh: v,
                speed_spread_kmh: 0.0,
                ..RunSpec::default()
            }],
            ..Campaign::default()
        };
        let g = Generator::new(c).expect("valid campaign");
        let run = g
            .generate_run(0, &ComputeGreen, &|| false)
            .expect("generates");
        let fs = f64::from(run.sample_rate_hz);
        let stft = signal::Stft::<f32>::new(signal::StftParams {
            window: signal::Window::HannPeriodic,
            window_len: 2000,
            hop: 2000,
            fft_len: 2000,
            sample_rate_hz: fs,
            scaling: signal::Scaling::Density,
            detrend: signal::Detrend::Constant,
        })
        .expect("stft");
        let mut line = format!("{v:5.0} km/h:");
        for (lo, hi) in [(100.0, 400.0), (400.0, 2000.0), (2000.0, 5000.0)] {
            let mut levels = Vec::new();
            for ch in run.channels.iter().take(4) {
                let s = stft.spectrogram(ch).expect("spectrogram");
                for i in 0..s.n_frames {
                    let p: f64 = s
                        .frame(i)
                        .iter()
                        .enumerate()
                        .filter(|(k, _)| (lo..hi).contains(&s.bin_hz(*k)))
                        .map(|(_, v)| f64::from(*v) * fs / 2000.0)
                        .sum();
                    levels.push(10.0 * p.log10());
                }
            }
            levels.sort_by(f64::total_cmp);
            line += &format!("  {lo:.0}–{hi:.0} Hz {:6.1} dB", levels[levels.len() / 2]);
        }
        println!("{line}");
    }
}
