//! A passage's results as one blob: the recorded series and the ABA spectrum as
//! little-endian f64 columns behind a fixed header. The service stores this instead of
//! text, and writes the CSV (the same text as [`Simulation::write_series_csv`] and
//! [`Simulation::write_spectrum_csv`]) or JSON when asked: half the bytes of the CSV
//! alone, one file instead of four.
//!
//! ```text
//! offset  size          field
//!      0     8          magic b"WERANCOL"
//!      8     4          version (u32, 1)
//!     12     4          reserved (u32, 0)
//!     16     8          sample_rate_hz (f64)
//!     24     8          n_rows (u64)
//!     32     8          n_bins (u64)
//!     40  48·n_rows     the series: the 6 columns of `SeriesColumn::ALL`, each n_rows f64
//!      …  16·n_bins     the spectrum: frequency_hz, then psd_m2_per_s4_per_hz
//! ```

use std::io::{self, Write};

use crate::sim::Simulation;

const MAGIC: &[u8; 8] = b"WERANCOL";
const VERSION: u32 = 1;
const HEADER_BYTES: usize = 40;
const F64_BYTES: usize = 8;

/// A column of the recorded series, SI.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeriesColumn {
    Time,
    Position,
    ContactForce,
    WheelDisplacement,
    RailDisplacement,
    Aba,
}

impl SeriesColumn {
    /// The stored order, which is also the CSV's and the JSON's.
    pub const ALL: [SeriesColumn; 6] = [
        Self::Time,
        Self::Position,
        Self::ContactForce,
        Self::WheelDisplacement,
        Self::RailDisplacement,
        Self::Aba,
    ];

    /// Its JSON name, SI with the unit.
    pub fn json_name(self) -> &'static str {
        match self {
            Self::Time => "t_s",
            Self::Position => "x_m",
            Self::ContactForce => "contact_force_n",
            Self::WheelDisplacement => "wheel_displacement_m",
            Self::RailDisplacement => "rail_displacement_m",
            Self::Aba => "aba_m_per_s2",
        }
    }

    /// Its CSV scale from SI and decimals (kN, µm: the CLI's engineering units).
    fn csv_format(self) -> (f64, usize) {
        match self {
            Self::Time => (1.0, 7),
            Self::Position => (1.0, 6),
            Self::ContactForce => (1e-3, 6),
            Self::WheelDisplacement | Self::RailDisplacement => (1e6, 4),
            Self::Aba => (1.0, 5),
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// The series CSV's header line.
pub const SERIES_CSV_HEADER: &str =
    "t_s,x_m,contact_force_kn,wheel_displacement_um,rail_displacement_um,aba_m_per_s2\n";

/// The spectrum CSV's header line.
pub const SPECTRUM_CSV_HEADER: &str = "frequency_hz,psd_m2_per_s4_per_hz\n";

/// One row of the series CSV from its SI values in [`SeriesColumn::ALL`] order.
pub fn write_series_csv_row(w: &mut impl Write, si: [f64; 6]) -> io::Result<()> {
    for (k, (column, v)) in SeriesColumn::ALL.into_iter().zip(si).enumerate() {
        if k > 0 {
            w.write_all(b",")?;
        }
        let (scale, decimals) = column.csv_format();
        crate::fixed::write_fixed(w, v * scale, decimals)?;
    }
    w.write_all(b"\n")
}

/// One row of the spectrum CSV.
pub fn write_spectrum_csv_row(w: &mut impl Write, frequency_hz: f64, psd: f64) -> io::Result<()> {
    writeln!(w, "{frequency_hz},{psd:.6e}")
}

/// The blob of `sim`'s recorded series and ABA spectrum.
pub fn encode(sim: &Simulation) -> Vec<u8> {
    let r = &sim.recorded;
    let n_rows = r.t_s.len();
    let n_bins = sim.spectrum.values.len();
    let mut b = Vec::with_capacity(HEADER_BYTES + F64_BYTES * (6 * n_rows + 2 * n_bins));
    b.extend_from_slice(MAGIC);
    b.extend_from_slice(&VERSION.to_le_bytes());
    b.extend_from_slice(&0u32.to_le_bytes());
    b.extend_from_slice(&r.sample_rate_hz.to_le_bytes());
    b.extend_from_slice(&(n_rows as u64).to_le_bytes());
    b.extend_from_slice(&(n_bins as u64).to_le_bytes());
    let series = [
        &r.t_s,
        &r.x_m,
        &r.force_n,
        &r.wheel_displacement_m,
        &r.rail_displacement_m,
        &r.aba_m_per_s2,
    ];
    let frequency_hz: Vec<f64> = (0..n_bins).map(|k| sim.spectrum.bin_hz(k)).collect();
    for column in series
        .into_iter()
        .chain([&frequency_hz, &sim.spectrum.values])
    {
        // Every series column has n_rows values (`Recorded` is built so).
        for v in column {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    b
}

/// Why a blob is not a results blob.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StoredError {
    #[error("not a WERAN results blob (magic)")]
    Magic,
    #[error("results blob version {0}; this build reads version {VERSION}")]
    Version(u32),
    #[error("results blob: {field}: {why}")]
    Field { field: &'static str, why: String },
}

/// A results blob read in place: values are decoded as they are asked for.
#[derive(Debug, Clone, Copy)]
pub struct StoredResults<'a> {
    sample_rate_hz: f64,
    n_rows: usize,
    n_bins: usize,
    body: &'a [u8],
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

fn f64_at(b: &[u8], at: usize) -> f64 {
    f64::from_bits(u64_at(b, at))
}

impl<'a> StoredResults<'a> {
    /// Checks the header and that the length is exactly what it says.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, StoredError> {
        let field = |field, why: String| StoredError::Field { field, why };
        if bytes.len() < HEADER_BYTES || &bytes[..8] != MAGIC {
            return Err(StoredError::Magic);
        }
        let version = u32_at(bytes, 8);
        if version != VERSION {
            return Err(StoredError::Version(version));
        }
        let sample_rate_hz = f64_at(bytes, 16);
        if !(sample_rate_hz.is_finite() && sample_rate_hz > 0.0) {
            return Err(field("sample_rate_hz", format!("{sample_rate_hz}")));
        }
        let count = |at: usize, name| {
            usize::try_from(u64_at(bytes, at)).map_err(|_| field(name, "too large".into()))
        };
        let n_rows = count(24, "n_rows")?;
        let n_bins = count(32, "n_bins")?;
        let expected = n_rows
            .checked_mul(6)
            .and_then(|s| n_bins.checked_mul(2).and_then(|p| s.checked_add(p)))
            .and_then(|n| n.checked_mul(F64_BYTES))
            .and_then(|n| n.checked_add(HEADER_BYTES));
        if expected != Some(bytes.len()) {
            return Err(field(
                "length",
                format!("{} bytes for {n_rows} rows and {n_bins} bins", bytes.len()),
            ));
        }
        Ok(Self {
            sample_rate_hz,
            n_rows,
            n_bins,
            body: &bytes[HEADER_BYTES..],
        })
    }

    pub fn sample_rate_hz(&self) -> f64 {
        self.sample_rate_hz
    }

    /// Samples of each series column.
    pub fn n_rows(&self) -> usize {
        self.n_rows
    }

    /// Bins of the spectrum.
    pub fn n_bins(&self) -> usize {
        self.n_bins
    }

    /// Sample `i` (< `n_rows`) of `column`, SI.
    pub fn value(&self, column: SeriesColumn, i: usize) -> f64 {
        f64_at(self.body, F64_BYTES * (column.index() * self.n_rows + i))
    }

    /// Row `i` in [`SeriesColumn::ALL`] order.
    pub fn row(&self, i: usize) -> [f64; 6] {
        SeriesColumn::ALL.map(|c| self.value(c, i))
    }

    /// Samples `rows` of `column`.
    pub fn column(
        &self,
        column: SeriesColumn,
        rows: std::ops::Range<usize>,
    ) -> impl Iterator<Item = f64> + 'a {
        let body = self.body;
        let base = column.index() * self.n_rows;
        rows.map(move |i| f64_at(body, F64_BYTES * (base + i)))
    }

    /// Bin `k` (< `n_bins`): its frequency, Hz, and PSD, (m/s²)²/Hz.
    pub fn bin(&self, k: usize) -> (f64, f64) {
        let at = F64_BYTES * (6 * self.n_rows);
        (
            f64_at(self.body, at + F64_BYTES * k),
            f64_at(self.body, at + F64_BYTES * (self.n_bins + k)),
        )
    }

    /// Writes the series CSV's rows `rows` (the header is [`SERIES_CSV_HEADER`]).
    pub fn write_series_csv_rows(
        &self,
        w: &mut impl Write,
        rows: std::ops::Range<usize>,
    ) -> io::Result<()> {
        for i in rows {
            write_series_csv_row(w, self.row(i))?;
        }
        Ok(())
    }

    /// Writes the whole spectrum CSV, header included.
    pub fn write_spectrum_csv(&self, w: &mut impl Write) -> io::Result<()> {
        w.write_all(SPECTRUM_CSV_HEADER.as_bytes())?;
        for k in 0..self.n_bins {
            let (f, p) = self.bin(k);
            write_spectrum_csv_row(w, f, p)?;
        }
        Ok(())
    }
}
