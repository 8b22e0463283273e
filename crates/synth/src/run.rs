//! One run of a campaign: the motion, the signals of every channel (linear response to
//! roughness and sleeper passing everywhere, non-linear passages blended in over the
//! defects, sensor noise), and the bundle's files.

use std::collections::BTreeMap;
use std::io::{self, Write};

use bundle::fixture::{SMW_CHANNELS, SmwTrip, smw_trip_json, write_wav};
use bundle::trajectory::rail_side;
use bundle::{DefectKind, Rail, SampleFormat, Side};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use weran::GreenFunctions;

use crate::campaign::{Campaign, WavEncoding};
use crate::line::{Line, Shape, gauss, rail_index};
use crate::linear::LinearResponse;
use crate::motion::{Motion, position_csv};
use crate::windows::{
    Placed, Vehicle, Window, blend, frame, plan_windows, simulate_window, window_scenario,
};
use crate::{GreenSource, SynthError, stream_seed};

/// Half-width of the blend between the linear responses of two track sections, m.
const SECTION_BLEND_M: f64 = 1.0;

/// A generated run: the bundle's text files and the channels (m/s²) of its WAV.
#[derive(Debug, Clone)]
pub struct RunBundle {
    /// Folder name of the bundle.
    pub name: String,
    /// `trip.json`.
    pub trip_json: String,
    /// `position.csv`.
    pub position_csv: String,
    /// `defects.csv`.
    pub defects_csv: String,
    /// Sample rate, Hz.
    pub sample_rate_hz: u32,
    /// WAV encoding.
    pub encoding: WavEncoding,
    /// `trip.json` scale (PCM full scale in m/s²; 1 for float).
    pub scale: f64,
    /// Channels in `trip.json` order, m/s².
    pub channels: Vec<Vec<f32>>,
    /// Frames per WAV segment.
    pub frames_per_segment: usize,
    /// What the generation cost.
    pub timing: RunTiming,
}

/// Work and wall time of a run's generation.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RunTiming {
    /// Green's functions obtained (sections × speed classes).
    pub green_functions: usize,
    /// Wall time for them and the linear filters, s.
    pub green_s: f64,
    /// Non-linear passages simulated.
    pub passages: usize,
    /// Wall time of the passages, s.
    pub passages_s: f64,
    /// Wall time of the channels (linear model, blending, noise), s.
    pub channels_s: f64,
}

impl RunBundle {
    fn n_frames(&self) -> usize {
        self.channels.first().map_or(0, Vec::len)
    }

    fn sample_format(&self) -> SampleFormat {
        match self.encoding {
            WavEncoding::Pcm24 => SampleFormat::Pcm24,
            WavEncoding::Float32 => SampleFormat::Float32,
        }
    }

    /// The WAV segments: (file name, first frame, frames).
    pub fn segments(&self) -> Vec<(String, usize, usize)> {
        let n = self.n_frames();
        let per = self.frames_per_segment.max(1);
        let k = n.div_ceil(per).max(1);
        (0..k)
            .map(|i| {
                let name = if k == 1 {
                    "aba.wav".to_owned()
                } else {
                    format!("aba-{:03}.wav", i + 1)
                };
                let a = i * per;
                (name, a, per.min(n - a))
            })
            .collect()
    }

    /// Every file name of the bundle.
    pub fn file_names(&self) -> Vec<String> {
        let mut v = vec![
            bundle::TRIP_FILE.to_owned(),
            bundle::POSITION_FILE.to_owned(),
            bundle::DEFECTS_FILE.to_owned(),
        ];
        v.extend(self.segments().into_iter().map(|s| s.0));
        v
    }

    /// Writes file `name` of the bundle to `w`.
    pub fn write_file(&self, name: &str, w: &mut impl Write) -> io::Result<()> {
        match name {
            bundle::TRIP_FILE => w.write_all(self.trip_json.as_bytes()),
            bundle::POSITION_FILE => w.write_all(self.position_csv.as_bytes()),
            bundle::DEFECTS_FILE => w.write_all(self.defects_csv.as_bytes()),
            _ => {
                let Some((_, a, n)) = self.segments().into_iter().find(|s| s.0 == name) else {
                    return Err(io::Error::new(
                        io::ErrorKind::NotFound,
                        format!("no file {name}"),
                    ));
                };
                let inv = 1.0 / self.scale;
                let ch = &self.channels;
                #[allow(clippy::cast_possible_truncation)]
                write_wav(
                    w,
                    self.sample_format(),
                    false,
                    ch.len() as u16,
                    self.sample_rate_hz,
                    n,
                    |f, c| f64::from(ch[c][a + f]) * inv,
                )
            }
        }
    }

    /// The bundle as an uncompressed tar of its folder.
    pub fn write_tar(&self, w: impl Write) -> io::Result<()> {
        let mut b = tar::Builder::new(w);
        for name in self.file_names() {
            let mut data = Vec::new();
            self.write_file(&name, &mut data)?;
            let mut h = tar::Header::new_ustar();
            h.set_size(data.len() as u64);
            h.set_mode(0o644);
            h.set_mtime(0);
            h.set_cksum();
            b.append_data(&mut h, format!("{}/{name}", self.name), data.as_slice())?;
        }
        b.into_inner()?.flush()
    }

    /// The bundle in memory.
    pub fn to_memory_source(&self) -> io::Result<bundle::MemorySource> {
        let mut m = bundle::MemorySource::new();
        for name in self.file_names() {
            let mut data = Vec::new();
            self.write_file(&name, &mut data)?;
            m.insert(name, data);
        }
        Ok(m)
    }
}

/// A vertical channel of the SMW: (trip.json index, axle offset m, vehicle side).
fn vertical_channels() -> Vec<(usize, f64, Side)> {
    SMW_CHANNELS
        .iter()
        .enumerate()
        .filter(|(_, c)| c.3 == "vertical")
        .map(|(i, c)| {
            (
                i,
                c.4,
                if c.2 == "left" {
                    Side::Left
                } else {
                    Side::Right
                },
            )
        })
        .collect()
}

/// Generates run `k` of the campaign over `line`.
pub fn generate_run(
    c: &Campaign,
    line: &Line,
    k: usize,
    greens: &dyn GreenSource,
    cancel: &(dyn Fn() -> bool + Sync),
) -> Result<RunBundle, SynthError> {
    let run = &c.runs[k];
    let fs = f64::from(c.sample_rate_hz);
    let motion = Motion::generate(run, c.length_m, stream_seed(c.seed, "motion", k as u64));
    let n_frames = (motion.duration_s * fs).floor() as usize;
    let q = c.static_load_kn * 1e3;
    let verticals = vertical_channels();

    // Windows over the defects, per vertical channel.
    let mut windows: Vec<Window> = Vec::new();
    for (ch, off, side) in &verticals {
        let rail = rail_side(*side, motion.forward_end_towards_increasing_km);
        windows.extend(plan_windows(
            line,
            &motion,
            rail,
            *ch,
            *off,
            c.speed_class_kmh,
        ));
    }
    // Green's functions: one per (section, speed class), computed serially (each
    // computation is parallel inside); the linear model's at the run's mean speed.
    let mean_kmh = (c.length_m + 2.0 * run.lead_m) / motion.duration_s * 3.6;
    let mean_class = (mean_kmh / c.speed_class_kmh).round().max(1.0) * c.speed_class_kmh;
    let mut needed: BTreeMap<(usize, u64), ()> = BTreeMap::new();
    for s in 0..line.sections.len() {
        needed.insert((s, mean_class.to_bits()), ());
    }
    for w in &windows {
        needed.insert((w.section, w.speed_kmh.to_bits()), ());
    }
    let vehicle = Vehicle::of_run(c, k);
    let clock = std::time::Instant::now();
    let mut green: BTreeMap<(usize, u64), GreenFunctions> = BTreeMap::new();
    for &(s, v) in needed.keys() {
        if cancel() {
            return Err(SynthError::Cancelled);
        }
        let sc = track_scenario(&vehicle, line, s, f64::from_bits(v))?;
        let g = greens
            .green(&sc.green_inputs())
            .map_err(|e| SynthError::Model(format!("Green's functions: {e}")))?;
        green.insert((s, v), g);
    }
    let linear: Vec<LinearResponse> = (0..line.sections.len())
        .map(|s| {
            let sc = track_scenario(&vehicle, line, s, mean_class)?;
            let g = &green[&(s, mean_class.to_bits())];
            Ok(LinearResponse::design(g, &sc.wheelset, &sc.hertz, q, fs))
        })
        .collect::<Result<_, SynthError>>()?;

    let green_s = clock.elapsed().as_secs_f64();
    // Non-linear passages, in parallel.
    let placed: Vec<Placed> = windows
        .par_iter()
        .map(|w| {
            if cancel() {
                return Err(SynthError::Cancelled);
            }
            let fr = frame(line, &motion, w, k, fs);
            let mut sc = window_scenario(line, w, &vehicle, fr.x_out_m, fr.x_end_m)?;
            let g = &green[&(w.section, w.speed_kmh.to_bits())];
            simulate_window(line, &motion, w, &fr, &mut sc, g, k, cancel)
        })
        .collect::<Result<_, SynthError>>()?;

    let passages_s = clock.elapsed().as_secs_f64() - green_s;
    // Vertical channels: linear response, the passages, noise.
    let n_channels = if c.lateral_channels { 6 } else { 4 };
    let mut channels: Vec<Vec<f32>> = (0..n_channels)
        .into_par_iter()
        .map(|ch| {
            let mut rng =
                ChaCha8Rng::seed_from_u64(stream_seed(c.seed, "noise", (k * 16 + ch) as u64));
            let Some(&(_, off, side)) = verticals.iter().find(|v| v.0 == ch) else {
                let sigma = c.recorder.lateral_noise_rms_m_per_s2;
                return (0..n_frames)
                    .map(|_| (sigma * gauss(&mut rng)) as f32)
                    .collect();
            };
            let rail = rail_side(side, motion.forward_end_towards_increasing_km);
            let mut y = linear_channel(line, &motion, &linear, rail, off, n_frames, fs);
            for p in placed.iter().filter(|p| p.channel == ch) {
                blend(&mut y, p);
            }
            let sigma = c.recorder.noise_rms_m_per_s2;
            y.iter()
                .map(|&v| (v + sigma * gauss(&mut rng)) as f32)
                .collect()
        })
        .collect();
    let channels_s = clock.elapsed().as_secs_f64() - green_s - passages_s;
    if cancel() {
        return Err(SynthError::Cancelled);
    }
    let scale = match c.recorder.encoding {
        WavEncoding::Pcm24 => c.recorder.full_scale_m_per_s2,
        WavEncoding::Float32 => 1.0,
    };
    if c.recorder.encoding == WavEncoding::Pcm24 {
        // The recorder clips at full scale.
        let fsc = scale as f32;
        channels
            .iter_mut()
            .flatten()
            .for_each(|v| *v = v.clamp(-fsc, fsc));
    }
    let bytes_per_frame = n_channels
        * if c.recorder.encoding == WavEncoding::Pcm24 {
            3
        } else {
            4
        };
    let max_bytes = (c.recorder.max_segment_mib * 1024 * 1024).min(u64::from(u32::MAX) - 1024);
    Ok(RunBundle {
        name: format!("{}-run{:02}", c.name, k + 1),
        trip_json: trip_json(c, k, &vehicle, n_channels, scale),
        position_csv: position_csv(c, run, &motion, stream_seed(c.seed, "odometry", k as u64)),
        defects_csv: defects_csv(c, line, k),
        sample_rate_hz: c.sample_rate_hz,
        encoding: c.recorder.encoding,
        scale,
        channels,
        frames_per_segment: (max_bytes as usize / bytes_per_frame).max(1),
        timing: RunTiming {
            green_functions: green.len(),
            green_s,
            passages: placed.len(),
            passages_s,
            channels_s,
        },
    })
}

/// The scenario of section `s` at `speed_kmh` without a surface: what the Green's
/// functions and the linear model depend on.
fn track_scenario(
    vehicle: &Vehicle,
    line: &Line,
    s: usize,
    speed_kmh: f64,
) -> Result<weran::ValidScenario, SynthError> {
    let probe = Window {
        channel: 0,
        offset_m: 0.0,
        defects: Vec::new(),
        t_ref_s: 0.0,
        section: s,
        speed_kmh,
    };
    window_scenario(line, &probe, vehicle, -0.6, 0.9)
}

/// Smooth step from 0 at `u = −1` to 1 at `u = 1`.
fn smooth_step(u: f64) -> f64 {
    let u = u.clamp(-1.0, 1.0);
    0.5 + 0.5 * (0.5 * std::f64::consts::PI * u).sin()
}

/// The linear response of one vertical channel at the recording rate: each section's
/// filter over the samples where the axle is in it (plus a warm-up of the filter length),
/// blended across section boundaries by a partition of unity in position.
fn linear_channel(
    line: &Line,
    motion: &Motion,
    linear: &[LinearResponse],
    rail: Rail,
    offset_m: f64,
    n_frames: usize,
    fs: f64,
) -> Vec<f64> {
    let rough = &line.effective_roughness[rail_index(rail)];
    let forward = motion.travel_sign > 0.0;
    let n_in = 2 * n_frames;
    let rate = 2.0 * fs;
    let s_in: Vec<f64> = (0..n_in)
        .map(|j| motion.axle_at(j as f64 / rate, offset_m))
        .collect();
    let mut y = vec![0.0; n_frames];
    let n_sec = line.sections.len();
    for (si, lin) in linear.iter().enumerate() {
        let start = if si == 0 {
            f64::NEG_INFINITY
        } else {
            line.sections[si].start_m
        };
        let end = if si + 1 == n_sec {
            f64::INFINITY
        } else {
            line.sections[si + 1].start_m
        };
        let weight = |s: f64| {
            let a = if start.is_finite() {
                smooth_step((s - start) / SECTION_BLEND_M)
            } else {
                1.0
            };
            let b = if end.is_finite() {
                smooth_step((s - end) / SECTION_BLEND_M)
            } else {
                0.0
            };
            a - b
        };
        let inside = |j: &usize| weight(s_in[*j]) > 0.0;
        let (Some(ja), Some(jb)) = ((0..n_in).find(inside), (0..n_in).rev().find(inside)) else {
            continue;
        };
        let ja = ja.saturating_sub(lin.taps.len()) & !1; // even: decimation phase
        let x: Vec<f64> = (ja..=jb)
            .map(|j| rough.at(s_in[j]) + lin.sleeper_roughness_at(line.bay_phase(s_in[j], forward)))
            .collect();
        let yk = lin.apply_decimated(&x);
        for (m, v) in yk.iter().enumerate() {
            let j = ja + 2 * m;
            if j / 2 < n_frames {
                y[j / 2] += weight(s_in[j]) * v;
            }
        }
    }
    y
}

fn trip_json(c: &Campaign, k: usize, vehicle: &Vehicle, n_channels: usize, scale: f64) -> String {
    let run = &c.runs[k];
    let mut notes = format!(
        "synthetic: campaign {} run {} of {}, seed {}, squatwatch-synth {}",
        c.name,
        k + 1,
        c.runs.len(),
        c.seed,
        env!("CARGO_PKG_VERSION")
    );
    // The run's own draw (`wheelsets`), named where it differs from the campaign's.
    if let (Some(_), Some(table)) = (&c.wheelset_variation, &vehicle.wheelset.table) {
        notes.push_str(&format!("; wheelset: {}", table.name));
    }
    let mut s = smw_trip_json(&SmwTrip {
        n_channels,
        scale,
        sample_rate_hz: c.sample_rate_hz,
        recorded_at: &run.recorded_at,
        orientation: run.orientation,
        notes: &notes,
    });
    s.push('\n');
    s
}

fn defects_csv(c: &Campaign, line: &Line, k: usize) -> String {
    let mut s = String::from("id,line,km,rail,kind,severity,depth_mm,length_mm,width_mm\n");
    for d in &line.defects {
        let km = c.start_km + d.position_m / 1000.0;
        let rail = match d.rail {
            Rail::Left => "left",
            Rail::Right => "right",
        };
        let (kind, sev, depth, length, width) = match d.shape_in_run(k) {
            Shape::Squat {
                depth_m,
                length_m,
                width_m,
                ..
            } => (
                DefectKind::Squat.name(),
                bundle::Severity::of_squat(depth_m, length_m).name(),
                format!("{:.3}", depth_m * 1e3),
                format!("{:.1}", length_m * 1e3),
                format!("{:.1}", width_m * 1e3),
            ),
            Shape::Joint { .. } => (
                DefectKind::InsulatedJoint.name(),
                "",
                String::new(),
                String::new(),
                String::new(),
            ),
            Shape::Weld { length_m, .. } => (
                DefectKind::Weld.name(),
                "",
                String::new(),
                format!("{:.1}", length_m * 1e3),
                String::new(),
            ),
        };
        s.push_str(&format!(
            "{},{},{km:.6},{rail},{kind},{sev},{depth},{length},{width}\n",
            d.id, c.line
        ));
    }
    s
}
