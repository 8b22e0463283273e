//! Shared by the examples: a campaign's runs generated in memory, and their labelled
//! patches.

use std::time::Instant;

use bundle::trajectory::SmoothingParams;
use bundle::{parse_defects, parse_positions, parse_trip};
use detect::Class;
use detect::candidates::{Screen, ScreenParams};
use detect::channel::{ChannelParams, LabelledPatch, PlainTrack, labelled_patches};
use detect::dataset::{defect_group, plain_track_group};
use detect::evaluate::defect_free_km_by_band;
use detect::features::PatchExtractor;
use detect::layout::TripLayout;
use synth::{Campaign, ComputeGreen, Generator};

/// One generated run, parsed as the detector sees a trip.
pub struct Trip {
    /// Its geometry.
    pub layout: TripLayout,
    /// Ground truth.
    pub defects: Vec<bundle::Defect>,
    /// Samples per channel, m/s².
    pub channels: Vec<Vec<f32>>,
    /// Sample rate, Hz.
    pub fs: f64,
}

/// Every run of the campaign file at `path`.
/// How many runs the campaign file at `path` has.
// Each example compiles its own copy of this module.
#[allow(dead_code)]
pub fn runs_in(path: &str) -> usize {
    let text = std::fs::read_to_string(path).expect("campaign file");
    Campaign::from_json_str(&text)
        .expect("valid campaign")
        .runs
        .len()
}

pub fn runs(path: &str) -> Vec<Trip> {
    let text = std::fs::read_to_string(path).expect("campaign file");
    let campaign = Campaign::from_json_str(&text).expect("valid campaign");
    let g = Generator::new(campaign).expect("valid campaign");
    let cache = std::env::var_os("SYNTH_CACHE").map(std::path::PathBuf::from);
    let digest = {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        text.hash(&mut h);
        h.finish()
    };
    (0..g.campaign().runs.len())
        .map(|i| {
            let t = Instant::now();
            let (trip_json, position_csv, defects_csv, fs, channels) =
                cached_run(cache.as_deref(), digest, i, || {
                    let run = g
                        .generate_run(i, &ComputeGreen, &|| false)
                        .expect("generates");
                    (
                        run.trip_json,
                        run.position_csv,
                        run.defects_csv,
                        f64::from(run.sample_rate_hz),
                        run.channels,
                    )
                });
            let mut w = Vec::new();
            let trip = parse_trip(&trip_json, &mut w).expect("trip.json");
            let fixes = parse_positions(position_csv.as_bytes(), &mut w).expect("positions");
            let defects = parse_defects(defects_csv.as_bytes(), &mut w).expect("defects");
            #[allow(clippy::cast_precision_loss)]
            let duration = channels[0].len() as f64 / fs;
            let layout = TripLayout::new(&trip, &fixes, duration, SmoothingParams::default())
                .expect("layout");
            eprintln!(
                "{path} run {i}: {duration:.0} s generated in {:.1} s",
                t.elapsed().as_secs_f64()
            );
            Trip {
                layout,
                defects,
                channels,
                fs,
            }
        })
        .collect()
}

type RunParts = (String, String, String, f64, Vec<Vec<f32>>);

/// A run from `dir` (keyed by the campaign text's hash) when `SYNTH_CACHE` names one,
/// else generated (and stored there): repeated development runs skip `synth`.
fn cached_run(
    dir: Option<&std::path::Path>,
    digest: u64,
    i: usize,
    generate: impl FnOnce() -> RunParts,
) -> RunParts {
    let Some(dir) = dir else {
        return generate();
    };
    let base = dir.join(format!("{digest:016x}-{i}"));
    let text = |ext: &str| std::fs::read_to_string(base.with_extension(ext));
    if let (Ok(t), Ok(p), Ok(d), Ok(raw)) = (
        text("trip.json"),
        text("position.csv"),
        text("defects.csv"),
        std::fs::read(base.with_extension("f32")),
    ) {
        let fs = f64::from_le_bytes(raw[..8].try_into().expect("8 bytes"));
        let n_ch = u64::from_le_bytes(raw[8..16].try_into().expect("8 bytes"));
        let body: Vec<f32> = raw[16..]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect();
        let per = body.len() / usize::try_from(n_ch).expect("fits");
        return (t, p, d, fs, body.chunks(per).map(<[f32]>::to_vec).collect());
    }
    let parts = generate();
    std::fs::create_dir_all(dir).expect("cache dir");
    std::fs::write(base.with_extension("trip.json"), &parts.0).expect("write");
    std::fs::write(base.with_extension("position.csv"), &parts.1).expect("write");
    std::fs::write(base.with_extension("defects.csv"), &parts.2).expect("write");
    let mut raw = parts.3.to_le_bytes().to_vec();
    raw.extend((parts.4.len() as u64).to_le_bytes());
    for c in &parts.4 {
        raw.extend(c.iter().flat_map(|v| v.to_le_bytes()));
    }
    std::fs::write(base.with_extension("f32"), raw).expect("write");
    parts
}

/// Labelled patches of every vertical channel of `trips`, their groups (a known
/// defect's passages; plain track in 100 m stretches per run) and the defect-free
/// channel-km they were screened from.
pub fn labelled(
    trips: &[Trip],
    screen_params: ScreenParams,
    params: &ChannelParams,
) -> (Vec<LabelledPatch>, Vec<u64>, f64) {
    let mut patches = Vec::new();
    let mut groups = Vec::new();
    let mut none_channel_km = 0.0;
    for trip in trips {
        let screen = Screen::new(trip.fs, screen_params).expect("screen");
        let ex = PatchExtractor::new(trip.fs).expect("extractor");
        for ch in trip.layout.vertical_channels() {
            none_channel_km +=
                defect_free_km_by_band(&trip.layout, ch, &trip.defects, params.exclusion_radius_m)
                    .values()
                    .sum::<f64>();
            for p in labelled_patches(
                &trip.layout,
                ch,
                &trip.channels[ch],
                &trip.defects,
                &PlainTrack::AwayFromDefects,
                &screen,
                &ex,
                params,
            )
            .expect("patches")
            {
                // The service's groups (`detect::dataset`): across runs.
                let g = match p.defect {
                    Some(d) => defect_group(&trip.defects[d]),
                    None => plain_track_group(&p.place.line, p.place.chainage_m),
                };
                groups.push(g);
                patches.push(p);
            }
        }
    }
    let mut counts = [0usize; Class::COUNT];
    for p in &patches {
        counts[p.class.index()] += 1;
    }
    eprintln!(
        "labelled patches (none, squat, joint, weld): {counts:?}, {none_channel_km:.1} defect-free channel-km"
    );
    (patches, groups, none_channel_km)
}

/// Row-major features, labels and peaks of `patches`, as a `train::Dataset` takes them.
// Each example compiles its own copy of this module; `train_bench` selects rows itself.
#[allow(dead_code)]
pub fn columns(patches: &[LabelledPatch]) -> (Vec<f32>, Vec<Class>, Vec<f32>) {
    (
        patches
            .iter()
            .flat_map(|p| p.features.iter().copied())
            .collect(),
        patches.iter().map(|p| p.class).collect(),
        patches.iter().map(|p| p.peak_m_per_s2).collect(),
    )
}

/// CPU time this process has used so far (user + system, all threads), s, from
/// `/proc/self/stat` (clock ticks of 10 ms): steadier than wall time on a shared host.
#[allow(dead_code)]
pub fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the command's closing parenthesis; utime and stime are 14 and 15.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let ticks: Vec<f64> = rest
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|v| v.parse().ok())
        .collect();
    ticks.iter().sum::<f64>() / 100.0
}
