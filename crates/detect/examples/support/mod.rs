//! Shared by the examples: a campaign's runs generated in memory, and their labelled
//! patches.

use std::time::Instant;

use bundle::trajectory::SmoothingParams;
use bundle::{parse_defects, parse_positions, parse_trip};
use detect::Class;
use detect::candidates::{Screen, ScreenParams};
use detect::channel::{ChannelParams, LabelledPatch, PlainTrack, labelled_patches};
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
pub fn runs(path: &str) -> Vec<Trip> {
    let text = std::fs::read_to_string(path).expect("campaign file");
    let campaign = Campaign::from_json_str(&text).expect("valid campaign");
    let g = Generator::new(campaign).expect("valid campaign");
    (0..g.campaign().runs.len())
        .map(|i| {
            let t = Instant::now();
            let run = g
                .generate_run(i, &ComputeGreen, &|| false)
                .expect("generates");
            let mut w = Vec::new();
            let trip = parse_trip(&run.trip_json, &mut w).expect("trip.json");
            let fixes = parse_positions(run.position_csv.as_bytes(), &mut w).expect("positions");
            let defects = parse_defects(run.defects_csv.as_bytes(), &mut w).expect("defects");
            let fs = f64::from(run.sample_rate_hz);
            #[allow(clippy::cast_precision_loss)]
            let duration = run.channels[0].len() as f64 / fs;
            let layout = TripLayout::new(&trip, &fixes, duration, SmoothingParams::default())
                .expect("layout");
            eprintln!(
                "{path} run {i}: {duration:.0} s generated in {:.1} s",
                t.elapsed().as_secs_f64()
            );
            Trip {
                layout,
                defects,
                channels: run.channels,
                fs,
            }
        })
        .collect()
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
    for (ti, trip) in trips.iter().enumerate() {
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
                #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                let g = match p.defect {
                    Some(d) => 1_000_000 + d as u64,
                    None => (ti as u64) << 32 | (p.place.chainage_m / 100.0).floor() as u64,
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
