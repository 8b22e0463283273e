//! A trip whose positions do not cover its recording: processed where they do, and
//! the rest named.

use bundle::fixture::{SmwTrip, smw_trip_json};
use bundle::trajectory::SmoothingParams;
use bundle::{Orientation, parse_positions, parse_trip};
use detect::detector::Coverage;
use detect::layout::TripLayout;

/// Truth by construction: fixes from 5 s to 20 s of a 30 s recording leave 0–5 s and
/// 20–30 s without positions; nothing is placed there, and inside it is.
#[test]
fn the_stretches_without_positions_are_named_and_nothing_is_placed_there() {
    let mut w = Vec::new();
    let trip = parse_trip(
        &smw_trip_json(&SmwTrip {
            n_channels: 4,
            scale: 1.0,
            sample_rate_hz: 20_000,
            recorded_at: "2026-03-14T09:12:00Z",
            orientation: Orientation::Forward,
            notes: "",
        }),
        &mut w,
    )
    .expect("trip.json");
    let mut csv = String::from("t_s,line,km,speed_kmh\n");
    for i in 0..=150 {
        let t = 5.0 + f64::from(i) * 0.1;
        csv.push_str(&format!("{t:.3},5510,{:.6},72.0\n", 12.0 + 0.02 * t));
    }
    let fixes = parse_positions(csv.as_bytes(), &mut w).expect("positions");
    let layout = TripLayout::new(&trip, &fixes, 30.0, SmoothingParams::default()).expect("layout");
    let c = Coverage::of(&layout);
    assert_eq!((c.covered_from_s, c.covered_to_s), (5.0, 20.0));
    assert_eq!(c.uncovered_s, vec![(0.0, 5.0), (20.0, 30.0)]);
    assert!(layout.place(0, 2.0).is_none() && layout.place(0, 25.0).is_none());
    assert!(layout.place(0, 12.0).is_some());
}
