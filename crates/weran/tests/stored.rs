//! The results blob (`weran::stored`) against the passage it was made from.

// Shared helpers; not all of them are used by this binary.
#[allow(dead_code)]
mod support;

use std::fmt::Write as _;

use support::{run, squat_scenario};
use weran::stored::{self, HEADER_BYTES, Layout, SERIES_CSV_HEADER, SeriesColumn, StoredError};

/// The header of `blob`, checked against its length.
fn layout(blob: &[u8]) -> Result<Layout, StoredError> {
    Layout::parse(&blob[..blob.len().min(HEADER_BYTES)], blob.len() as u64)
}

/// Samples `rows` of `column`, read by their byte range as the server reads them.
fn read(blob: &[u8], l: &Layout, column: SeriesColumn, rows: std::ops::Range<usize>) -> Vec<f64> {
    let r = l.series_bytes(column, rows);
    stored::f64s(&blob[r.start as usize..r.end as usize]).collect()
}

/// Truth: the passage's own vectors (bit for bit), and the CSV as the standard formatter
/// writes it, which is what `squatwatch simulate` wrote before the blob existed.
#[test]
fn a_results_blob_gives_back_the_passage_bit_for_bit() {
    let sim = run(&squat_scenario(0.5, 30.0, 400.0));
    let blob = stored::encode(&sim);
    let l = layout(&blob).expect("parses");
    let r = &sim.recorded;
    assert_eq!(l.n_rows, r.t_s.len());
    assert_eq!(l.sample_rate_hz.to_bits(), r.sample_rate_hz.to_bits());
    let columns = [
        (SeriesColumn::Time, &r.t_s),
        (SeriesColumn::Position, &r.x_m),
        (SeriesColumn::ContactForce, &r.force_n),
        (SeriesColumn::WheelDisplacement, &r.wheel_displacement_m),
        (SeriesColumn::RailDisplacement, &r.rail_displacement_m),
        (SeriesColumn::Aba, &r.aba_m_per_s2),
    ];
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for (c, truth) in columns {
        // In two ranges that meet mid-column.
        let half = l.n_rows / 2;
        let mut got = read(&blob, &l, c, 0..half);
        got.extend(read(&blob, &l, c, half..l.n_rows));
        assert!(bits(&got) == bits(truth), "{} differs", c.json_name());
    }
    assert_eq!(l.n_bins, sim.spectrum.values.len());
    let s = l.spectrum_bytes();
    let spectrum: Vec<f64> = stored::f64s(&blob[s.start as usize..s.end as usize]).collect();
    let frequency: Vec<f64> = (0..l.n_bins).map(|k| sim.spectrum.bin_hz(k)).collect();
    assert!(bits(&spectrum[..l.n_bins]) == bits(&frequency));
    assert!(bits(&spectrum[l.n_bins..]) == bits(&sim.spectrum.values));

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
    let all: Vec<Vec<f64>> = SeriesColumn::ALL
        .iter()
        .map(|&c| read(&blob, &l, c, 0..l.n_rows))
        .collect();
    (0..l.n_rows)
        .map(|i| std::array::from_fn(|k| all[k][i]))
        .try_for_each(|row| stored::write_series_csv_row(&mut from_blob, row))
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
    let mut from_blob = stored::SPECTRUM_CSV_HEADER.as_bytes().to_vec();
    for k in 0..l.n_bins {
        stored::write_spectrum_csv_row(&mut from_blob, spectrum[k], spectrum[l.n_bins + k])
            .expect("row");
    }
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
            Layout::parse(&blob[..n], n as u64).is_err(),
            "{n} bytes accepted"
        );
    }
    let mut longer = blob.clone();
    longer.push(0);
    assert!(matches!(
        layout(&longer),
        Err(StoredError::Field {
            field: "length",
            ..
        })
    ));
    let mut other = blob.clone();
    other[0] = b'X';
    assert_eq!(layout(&other).err(), Some(StoredError::Magic));
    let mut newer = blob.clone();
    newer[8..12].copy_from_slice(&2u32.to_le_bytes());
    assert_eq!(layout(&newer).err(), Some(StoredError::Version(2)));
    let mut huge = blob.clone();
    huge[24..32].copy_from_slice(&(u64::MAX / 4).to_le_bytes());
    assert!(layout(&huge).is_err());
    let mut rate = blob;
    rate[16..24].copy_from_slice(&f64::NAN.to_le_bytes());
    assert!(matches!(
        layout(&rate),
        Err(StoredError::Field {
            field: "sample_rate_hz",
            ..
        })
    ));
}
