//! The spectrogram-tile pyramid: one definition shared by the ingest job that writes
//! it and the server that renders tiles from it.
//!
//! Frames are those of `signal::StftParams::tiles` (1024-sample Hann, hop 256). Power is
//! PSD in (m/s²)²/Hz, converted to dB re 1 (m/s²)²/Hz and quantised to one byte:
//! `q = clamp(round((dB − DB_MIN) / DB_STEP), 0, 255)`, i.e. −90 dB … +37.5 dB in
//! 0.5 dB steps. Level `k` (blob `ch<i>.spec<k>`) has one row of `n_bins` bytes per
//! `b · 2^k` consecutive frames, `b` the channel's base (frames per row of level 0,
//! recorded with the channel), holding the *maximum* over those frames (max of power =
//! max of dB, so a short impact survives every level). Row `j` of level `k` covers
//! frames `[j·g, (j+1)·g)`, `g = b·2^k`, clipped.
//!
//! New ingests use `b =` [`BASE_FRAMES`] `= 2`: every zoom but the finest (one frame per
//! pixel) is read from the store, and the finest computes 256 frames per tile. The
//! pyramid then holds about half as many bytes as the f32 samples.

/// Frames per row of spectrogram level 0 for new ingests (a power of two).
pub const BASE_FRAMES: u64 = 2;
/// Lowest level represented (q = 0), dB re 1 (m/s²)²/Hz.
pub const DB_MIN: f64 = -90.0;
/// Quantisation step, dB.
pub const DB_STEP: f64 = 0.5;
/// Highest level represented (q = 255), dB.
pub const DB_MAX: f64 = DB_MIN + 255.0 * DB_STEP;
/// Width of a tile, px.
pub const TILE_WIDTH_PX: u64 = 256;

/// Quantises a level in dB.
#[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
pub fn quantize_db(db: f64) -> u8 {
    if db.is_nan() {
        return 0;
    }
    ((db - DB_MIN) / DB_STEP).round().clamp(0.0, 255.0) as u8
}

/// [`quantize_db`]`(10·log10(p))` for PSD `p` re 1 (m/s²)²/Hz, by table: level
/// `k` starts at `p_k = 10^((DB_MIN + (k − ½)·DB_STEP)/10)` (round half up, as
/// [`quantize_db`]; equal but for rounding exactly at a boundary). The ingest and the
/// fine-zoom tiles quantise every bin of every frame, so the level is found in O(1) instead of by
/// `log10`: the top 16 bits of a positive `f32` (exponent and 7 mantissa bits) name a
/// bucket 2^-7 wide (0.034 dB), narrower than a level (0.5 dB), so a bucket holds at
/// most one level start and one comparison with it finishes the lookup.
#[derive(Debug)]
pub struct Quantizer {
    /// Per bucket (the top 16 bits of an `f32`, all 2^16 of them): the level of the
    /// bucket's smallest value in the low 8 bits, and above them the low 16 bits of
    /// the smallest `f32` at or above the next level start inside the bucket, or
    /// 2^16 when none starts there. Comparing bits of positive `f32`s is comparing the
    /// values, and `p >= p_k` in `f64` is `p >=` that `f32`. One table indexed by a
    /// `u16`: one load, no bounds check, per value.
    buckets: Box<[u32; 1 << 16]>,
}

/// [`Quantizer`]'s "no level starts in this bucket".
const NO_CUT: u32 = 1 << 16;

impl Quantizer {
    #[allow(clippy::cast_possible_truncation)]
    fn new() -> Self {
        let starts: Vec<f64> = (1..=255)
            .map(|k| 10f64.powf((DB_MIN + (f64::from(k) - 0.5) * DB_STEP) / 10.0))
            .collect();
        let mut buckets = Box::new([0u32; 1 << 16]);
        for (b, entry) in (0u32..).zip(buckets.iter_mut()) {
            let lo = f32::from_bits(b << 16);
            // NaN, and negative powers (sign bit set), sit at the floor, as in
            // quantize_db; so does zero (its bucket is level 0).
            if lo.is_nan() || lo.is_sign_negative() {
                *entry = NO_CUT << 8;
                continue;
            }
            let q = starts.partition_point(|&t| t <= f64::from(lo));
            // The next level start, if it falls inside this bucket.
            let cut = starts.get(q).map(|&t| {
                // The smallest f32 >= t: the nearest one, or the next above it.
                let near = t as f32;
                if f64::from(near) >= t {
                    near.to_bits()
                } else {
                    near.to_bits() + 1
                }
            });
            let low = cut.filter(|c| c >> 16 == b).map_or(NO_CUT, |c| c & 0xFFFF);
            *entry = (q as u32) | (low << 8);
        }
        Self { buckets }
    }

    /// The level of power `p`.
    #[inline]
    #[allow(clippy::cast_possible_truncation)]
    pub fn level(&self, p: f32) -> u8 {
        let bits = p.to_bits();
        let e = self.buckets[usize::from((bits >> 16) as u16)];
        // A bucket's level is below 255 whenever a level starts in it.
        (e as u8) + u8::from(bits & 0xFFFF >= e >> 8)
    }
}

static QUANTIZER: std::sync::LazyLock<Quantizer> = std::sync::LazyLock::new(Quantizer::new);

/// The shared [`Quantizer`] (its tables are built on first use).
pub fn quantizer() -> &'static Quantizer {
    &QUANTIZER
}

/// The level in dB a byte stands for.
pub fn dequantize(q: u8) -> f64 {
    DB_MIN + f64::from(q) * DB_STEP
}

/// Frames per row of level `k` of a pyramid with base `base_frames`.
pub fn frames_per_row(base_frames: u64, level: u32) -> u64 {
    base_frames.saturating_mul(1u64 << level.min(40))
}

/// Rows of level `k` for `n_frames` frames.
pub fn rows(n_frames: u64, base_frames: u64, level: u32) -> u64 {
    n_frames.div_ceil(frames_per_row(base_frames, level))
}

/// Highest zoom level: at `z = zmax` one pixel is one frame; at `z = 0` one
/// tile covers the whole recording. `zmax = ceil(log2(ceil(n_frames / W)))`.
pub fn zmax(n_frames: u64) -> u32 {
    let tiles = n_frames.div_ceil(TILE_WIDTH_PX).max(1);
    let mut z = 0;
    while (1u64 << z) < tiles {
        z += 1;
    }
    z
}

/// Frames per pixel at zoom `z` (`2^(zmax − z)`), for `z <= zmax`.
pub fn frames_per_px(n_frames: u64, z: u32) -> u64 {
    1u64 << (zmax(n_frames).saturating_sub(z))
}

/// Stored spectrogram levels: those with `frames_per_row(k) <= 2^zmax`
/// (coarser ones would never be read).
pub fn n_levels(n_frames: u64, base_frames: u64) -> u32 {
    let top = 1u64 << zmax(n_frames);
    let mut k = 0;
    while frames_per_row(base_frames, k) <= top {
        k += 1;
    }
    k
}

pub fn sample_key(prefix: &str, ch: usize) -> String {
    format!("{prefix}/ch{ch}.f32")
}
pub fn envelope_key(prefix: &str, ch: usize, level: u32) -> String {
    format!("{prefix}/ch{ch}.env{level}")
}
pub fn spectro_key(prefix: &str, ch: usize, level: u32) -> String {
    format!("{prefix}/ch{ch}.spec{level}")
}
/// The recording-store prefix of a bundle.
pub fn prefix(bundle_id: i64) -> String {
    format!("recordings/{bundle_id}")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The table gives the levels of the definition (`log10`, then round), over the
    /// whole range and beyond, wherever the dB value is not within 1e-9 of a boundary.
    #[test]
    fn quantizer_matches_the_log_definition() {
        let q = Quantizer::new();
        let mut checked = 0;
        for i in 0..200_000 {
            // -100 dB .. +50 dB in irregular steps.
            let level_db = -100.0 + 150.0 * (f64::from(i) * 0.618_033_988_75).fract();
            let p = 10f64.powf(level_db / 10.0) as f32;
            let d = 10.0 * f64::from(p).log10();
            let frac = ((d - DB_MIN) / DB_STEP).fract();
            if (frac - 0.5).abs() < 1e-9 {
                continue;
            }
            assert_eq!(q.level(p), quantize_db(d), "p = {p:e} ({d} dB)");
            checked += 1;
        }
        assert!(checked > 199_000);
        assert_eq!(q.level(0.0), 0);
        assert_eq!(q.level(f32::NAN), quantize_db(f64::NAN));
        assert_eq!(q.level(f32::INFINITY), 255);
        for negative in [-0.0, -1e-30, -1.0, f32::NEG_INFINITY] {
            assert_eq!(q.level(negative), 0, "{negative}");
        }
    }
}
