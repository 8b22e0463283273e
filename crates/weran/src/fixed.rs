//! Fixed-point decimal text of floats, as `format!("{v:.p}")` writes it, without its
//! exact-arithmetic slow path where it is not needed (a simulation's series CSV is
//! written for every case of a study).
//!
//! With s = v·10^p computed in f64 (10^p is exact for p ≤ 15), |s − v·10^p| ≤ ulp(s)/2.
//! When s's fractional part is more than ulp(s) away from ½, rounding s half away from
//! zero gives the same integer as rounding v·10^p exactly, which is what the standard
//! formatter prints; otherwise (a near tie, |s| ≥ 2^52, a non-finite value) this falls
//! back to the standard formatter.

use std::io::{self, Write};

const POW10: [f64; 16] = [
    1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15,
];

/// Writes `v` with `decimals` digits after the point, byte for byte as
/// `write!(w, "{v:.decimals$}")` does.
pub fn write_fixed(w: &mut impl Write, v: f64, decimals: usize) -> io::Result<()> {
    let Some(mut scaled) = rounded_scaled(v, decimals) else {
        return write!(w, "{v:.decimals$}");
    };
    // Digits from the last: `decimals` of them, the point, then at least one more.
    // scaled < 2^52 has at most 16 digits; with the point and the sign, 18 bytes.
    let mut buf = [0u8; 24];
    let mut at = buf.len();
    let mut written = 0;
    while written <= decimals || scaled > 0 {
        if written == decimals && decimals > 0 {
            at -= 1;
            buf[at] = b'.';
        }
        at -= 1;
        #[allow(clippy::cast_possible_truncation)]
        let d = (scaled % 10) as u8;
        buf[at] = b'0' + d;
        scaled /= 10;
        written += 1;
    }
    if v.is_sign_negative() {
        at -= 1;
        buf[at] = b'-';
    }
    w.write_all(&buf[at..])
}

/// round(|v|·10^decimals) when it is certainly the exactly rounded value.
fn rounded_scaled(v: f64, decimals: usize) -> Option<u64> {
    let scale = *POW10.get(decimals)?;
    let s = v.abs() * scale;
    // 2^52: below it ulp(s) ≤ 1/2, so a fraction can be told from a tie at all (and
    // NaN and ∞ are not below it).
    if !s.is_finite() || s >= 4_503_599_627_370_496.0 {
        return None;
    }
    let floor = s.floor();
    let ulp = f64::from_bits(s.to_bits() + 1) - s;
    if ((s - floor) - 0.5).abs() <= ulp {
        return None;
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    Some(s.round() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixed(v: f64, p: usize) -> String {
        let mut b = Vec::new();
        write_fixed(&mut b, v, p).expect("to a Vec");
        String::from_utf8(b).expect("ASCII")
    }

    /// Truth: the standard formatter, on values spread over 24 decades, both signs,
    /// every precision the series CSV uses and more, exact ties (x.5 at the last
    /// digit, which take the fallback), zeros, −0 and non-finite values.
    #[test]
    fn it_writes_what_the_standard_formatter_writes() {
        let mut state = 0x9e37_79b9_7f4a_7c15_u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut values = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.5,
            2.5,
            0.125,
            0.000_05,
            -0.000_05,
            1e-300,
            -1e-300,
            123_456.789_012_5,
            4.5e15,
            9.9e20,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MAX,
            f64::MIN_POSITIVE,
        ];
        for _ in 0..200_000 {
            let mantissa = (next() >> 11) as f64 / (1u64 << 53) as f64;
            let exponent = (next() % 24) as i32 - 12;
            let sign = if next() % 2 == 0 { 1.0 } else { -1.0 };
            values.push(sign * mantissa * 10f64.powi(exponent));
        }
        // Values on a decimal grid: their ties are exact binary fractions.
        for k in 0..2_000 {
            values.push(f64::from(k) / 8.0);
            values.push(-f64::from(k) / 16.0);
        }
        for &v in &values {
            for p in [0, 1, 2, 4, 5, 6, 7, 10, 15, 16] {
                assert_eq!(fixed(v, p), format!("{v:.p$}"), "{v:e} at {p} decimals");
            }
        }
    }
}
