//! Power to decibel conversion with a floor.

use crate::SignalError;

/// Floor used by [`DbScale::new_default_floor`]: −200 dB relative to the
/// reference, far below any physical ABA power (f32 PSD values of a 1e-6 m/s²
/// noise floor are around −130 dB re 1 (m/s²)²/Hz) yet finite.
pub const DEFAULT_FLOOR_DB: f64 = -200.0;

/// Validated decibel mapping of a power quantity:
/// `L = max(10·log10(p / reference), floor_db)`.
///
/// Powers that are zero, negative, NaN or so small that the ratio underflows
/// map to `floor_db`; `+inf` maps to `+inf` only if given (finite inputs give
/// finite outputs). `reference` carries the unit of `p` (e.g. 1 (m/s²)²/Hz).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DbScale {
    reference: f64,
    floor_db: f64,
}

impl DbScale {
    /// `reference` must be finite and positive, `floor_db` finite.
    pub fn new(reference: f64, floor_db: f64) -> Result<Self, SignalError> {
        if !(reference.is_finite() && reference > 0.0) {
            return Err(SignalError::InvalidParam {
                field: "reference",
                reason: format!("must be finite and > 0, got {reference}"),
            });
        }
        if !floor_db.is_finite() {
            return Err(SignalError::InvalidParam {
                field: "floor_db",
                reason: format!("must be finite, got {floor_db}"),
            });
        }
        Ok(Self {
            reference,
            floor_db,
        })
    }

    /// Same as [`DbScale::new`] with [`DEFAULT_FLOOR_DB`].
    pub fn new_default_floor(reference: f64) -> Result<Self, SignalError> {
        Self::new(reference, DEFAULT_FLOOR_DB)
    }

    /// The floor in dB.
    pub fn floor_db(&self) -> f64 {
        self.floor_db
    }

    /// The reference power.
    pub fn reference(&self) -> f64 {
        self.reference
    }

    /// `max(10·log10(p / reference), floor_db)`; never NaN for any input.
    pub fn to_db(&self, power: f64) -> f64 {
        let ratio = power / self.reference;
        // `ratio > 0` is false for NaN, zero and negatives.
        if ratio > 0.0 {
            (10.0 * ratio.log10()).max(self.floor_db)
        } else {
            self.floor_db
        }
    }

    /// [`DbScale::to_db`] in f32, for values kept in f32 anyway (a PSD's f32 rounding is
    /// 5e-7 dB already): the f64 logarithm and the widening cost more than the rest of
    /// a spectrogram frame's dB conversion.
    pub fn to_db_f32(&self, power: f32) -> f32 {
        #[allow(clippy::cast_possible_truncation)]
        let (reference, floor) = (self.reference as f32, self.floor_db as f32);
        let ratio = power / reference;
        // `ratio > 0` is false for NaN, zero and negatives.
        if ratio > 0.0 {
            (10.0 * ratio.log10()).max(floor)
        } else {
            floor
        }
    }

    /// Inverse of [`DbScale::to_db`] above the floor: `reference·10^(L/10)`.
    pub fn from_db(&self, level_db: f64) -> f64 {
        self.reference * 10f64.powf(level_db / 10.0)
    }
}
