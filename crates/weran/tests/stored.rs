//! The results blob (`weran::stored`) against the passage it was made from.

// Shared helpers; not all of them are used by this binary.
#[allow(dead_code)]
mod support;

use std::fmt::Write as _;

use support::{run, squat_scenario};
use weran::stored::{self, SERIES_CSV_HEADER, SeriesColumn, StoredError, StoredResults};

/// Truth: the passage's own vectors (bit for bit), and the CSV as the standard formatter
/// writes it, which is what `squatwatch simulate` wrote before the blob existed.
#[test]
fn a_results_blob_gives_back_the_passage_bit_for_bit() {
    let sim = run(&squat_scenario(0.5, 30.0, 400.0));
    let blob = stored::encode(&sim);
    let view = StoredResults::parse(&blob).expect("parses");
    let r = &sim.recorded;
    assert_eq!(view.n_rows(), r.t_s.len());
    assert_eq!(view.sample_rate_hz().to_bits(), r.sample_rate_hz.to_bits());
    let columns = [
        (SeriesColumn::Time, &r.t_s),
        (SeriesColumn::Position, &r.x_m),
        (SeriesColumn::ContactForce, &r.force_n),
        (SeriesColumn::WheelDisplacement, &r.wheel_displacement_m),
        (SeriesColumn::RailDisplacement, &r.rail_displacement_m),
        (SeriesColumn::Aba, &r.aba_m_per_s2),
    ];
    for (c, truth) in columns {
        let got: Vec<u64> = view.column(c, 0..view.n_rows()).map(f64::to_bits).collect();
        let want: Vec<u64> = truth.iter().map(|v| v.to_bits()).collect();
        assert!(got == want, "{} differs", c.json_name());
    }
    assert_eq!(view.n_bins(), sim.spectrum.values.len());
    for (k, &p) in sim.spectrum.values.iter().enumerate() {
        let (f, q) = view.bin(k);
        assert_eq!(
            (f.to_bits(), q.to_bits()),
            (sim.spectrum.bin_hz(k).to_bits(), p.to_bits())
        );
    }

    let mut want = String::from(SERIES_CSV_HEADER);
    for i in 0..r.t_s.len() {
        writeln!(
            want,
            "{:.7},{:.6},{:.6},{:.4},{:.4},{:.5}",
            r.t_s[i],
            r.x_m[i],
            r.force_n[i] * 1e-3,
            r.wheel_displacement_m[i] * 1e6,
            r.rail_displacement_m[i] * 1e6,
            r.aba_m_per_s2[i]
        )
        .expect("string");
    }
    let mut from_blob = SERIES_CSV_HEADER.as_bytes().to_vec();
    // In two pieces, as the server streams it.
    let half = view.n_rows() / 2;
    view.write_series_csv_rows(&mut from_blob, 0..half)
        .expect("rows");
    view.write_series_csv_rows(&mut from_blob, half..view.n_rows())
        .expect("rows");
    let mut from_sim = Vec::new();
    sim.write_series_csv(&mut from_sim).expect("csv");
    assert!(
        from_sim == want.as_bytes(),
        "the CLI's series CSV is the standard formatter's"
    );
    assert!(from_blob == from_sim, "the blob's series CSV is the CLI's");

    let mut want = String::from("frequency_hz,psd_m2_per_s4_per_hz\n");
    for (k, v) in sim.spectrum.values.iter().enumerate() {
        writeln!(want, "{},{:.6e}", sim.spectrum.bin_hz(k), v).expect("string");
    }
    let mut from_blob = Vec::new();
    view.write_spectrum_csv(&mut from_blob).expect("csv");
    let mut from_sim = Vec::new();
    sim.write_spectrum_csv(&mut from_sim).expect("csv");
    assert!(from_sim == want.as_bytes() && from_blob == from_sim);
}

/// Property: a blob cut short, lengthened, of another kind or version, or whose counts
/// overflow is refused with the reason, never read out of bounds.
#[test]
fn a_damaged_results_blob_is_refused() {
    let sim = run(&squat_scenario(0.3, 20.0, 400.0));
    let blob = stored::encode(&sim);
    for n in (0..64).chain([blob.len() - 1]) {
        assert!(
            StoredResults::parse(&blob[..n]).is_err(),
            "{n} bytes accepted"
        );
    }
    let mut longer = blob.clone();
    longer.push(0);
    assert!(matches!(
        StoredResults::parse(&longer),
        Err(StoredError::Field {
            field: "length",
            ..
        })
    ));
    let mut other = blob.clone();
    other[0] = b'X';
    assert_eq!(StoredResults::parse(&other).err(), Some(StoredError::Magic));
    let mut newer = blob.clone();
    newer[8..12].copy_from_slice(&2u32.to_le_bytes());
    assert_eq!(
        StoredResults::parse(&newer).err(),
        Some(StoredError::Version(2))
    );
    let mut huge = blob.clone();
    huge[24..32].copy_from_slice(&(u64::MAX / 4).to_le_bytes());
    assert!(StoredResults::parse(&huge).is_err());
    let mut rate = blob;
    rate[16..24].copy_from_slice(&f64::NAN.to_le_bytes());
    assert!(matches!(
        StoredResults::parse(&rate),
        Err(StoredError::Field {
            field: "sample_rate_hz",
            ..
        })
    ));
}
