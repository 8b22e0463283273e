//! A passage's results as one blob: the recorded series and the ABA spectrum as
//! little-endian f64 columns behind a fixed header. The service stores this instead of
//! text, reads it by ranges ([`Layout`]) and writes the CSV (with
//! [`write_series_csv_row`], the same text as [`Simulation::write_series_csv`]) or JSON
//! when asked.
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

use crate::sim::{Recorded, Simulation};

const MAGIC: &[u8; 8] = b"WERANCOL";
const VERSION: u32 = 1;
/// Bytes of a results blob's header.
pub const HEADER_BYTES: usize = 40;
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

    /// Its samples in `r`.
    pub fn of(self, r: &Recorded) -> &[f64] {
        match self {
            Self::Time => &r.t_s,
            Self::Position => &r.x_m,
            Self::ContactForce => &r.force_n,
            Self::WheelDisplacement => &r.wheel_displacement_m,
            Self::RailDisplacement => &r.rail_displacement_m,
            Self::Aba => &r.aba_m_per_s2,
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
    let frequency_hz: Vec<f64> = (0..n_bins).map(|k| sim.spectrum.bin_hz(k)).collect();
    let series = SeriesColumn::ALL.map(|c| c.of(r));
    for column in series
        .into_iter()
        .chain([frequency_hz.as_slice(), &sim.spectrum.values])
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

/// A results blob's header: what its columns are and where.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Layout {
    pub sample_rate_hz: f64,
    /// Samples of each series column.
    pub n_rows: usize,
    /// Bins of the spectrum.
    pub n_bins: usize,
}

impl Layout {
    /// Checks the first [`HEADER_BYTES`] of a blob of `blob_len` bytes, and that its
    /// length is exactly what they say.
    pub fn parse(header: &[u8], blob_len: u64) -> Result<Self, StoredError> {
        let field = |field, why: String| StoredError::Field { field, why };
        if header.len() < HEADER_BYTES || &header[..8] != MAGIC {
            return Err(StoredError::Magic);
        }
        let version = u32_at(header, 8);
        if version != VERSION {
            return Err(StoredError::Version(version));
        }
        let sample_rate_hz = f64_at(header, 16);
        if !(sample_rate_hz.is_finite() && sample_rate_hz > 0.0) {
            return Err(field("sample_rate_hz", format!("{sample_rate_hz}")));
        }
        let count = |at: usize, name| {
            usize::try_from(u64_at(header, at)).map_err(|_| field(name, "too large".into()))
        };
        let n_rows = count(24, "n_rows")?;
        let n_bins = count(32, "n_bins")?;
        let expected = n_rows
            .checked_mul(6)
            .and_then(|s| n_bins.checked_mul(2).and_then(|p| s.checked_add(p)))
            .and_then(|n| n.checked_mul(F64_BYTES))
            .and_then(|n| n.checked_add(HEADER_BYTES));
        if expected.and_then(|n| u64::try_from(n).ok()) != Some(blob_len) {
            return Err(field(
                "length",
                format!("{blob_len} bytes for {n_rows} rows and {n_bins} bins"),
            ));
        }
        Ok(Self {
            sample_rate_hz,
            n_rows,
            n_bins,
        })
    }

    /// The bytes of samples `rows` (within `0..n_rows`) of `column` in the blob.
    pub fn series_bytes(
        &self,
        column: SeriesColumn,
        rows: std::ops::Range<usize>,
    ) -> std::ops::Range<u64> {
        let at = |i: usize| (HEADER_BYTES + F64_BYTES * (column.index() * self.n_rows + i)) as u64;
        at(rows.start)..at(rows.end)
    }

    /// The bytes of the spectrum (its frequencies, then its PSD) in the blob.
    pub fn spectrum_bytes(&self) -> std::ops::Range<u64> {
        let start = (HEADER_BYTES + F64_BYTES * 6 * self.n_rows) as u64;
        start..start + (F64_BYTES * 2 * self.n_bins) as u64
    }
}

/// Little-endian f64s, as a range of a results blob holds them (a trailing partial
/// value is ignored).
pub fn f64s(bytes: &[u8]) -> impl Iterator<Item = f64> + '_ {
    bytes
        .chunks_exact(F64_BYTES)
        .map(|b| f64::from_bits(u64_at(b, 0)))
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
