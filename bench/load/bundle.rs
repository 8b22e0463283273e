//! The small valid `smw-trip/1` bundles the uploaders send, each one different.

use super::*;

pub(crate) struct Bundle {
    pub(crate) files: Vec<(&'static str, Vec<u8>)>,
    pub(crate) recorded_at: String,
}

pub(crate) const SMW: [(&str, u32, &str, &str, f64); 6] = [
    ("ab1l_v", 1, "left", "vertical", 1.25),
    ("ab1r_v", 1, "right", "vertical", 1.25),
    ("ab2l_v", 2, "left", "vertical", -1.25),
    ("ab2r_v", 2, "right", "vertical", -1.25),
    ("ab1l_h", 1, "left", "lateral", 1.25),
    ("ab2r_h", 2, "right", "lateral", -1.25),
];

/// Bundle `i` of this run: `recorded_at` 2030-01-01T00:00:00Z + i s, a 16-bit PCM
/// WAV (scale 100 m/s² per full scale) of sines at frequencies of its own, noise from
/// its own seed and one impact; fixes at 10 Hz, 80 km/h from a km of its own.
pub(crate) fn make_bundle(i: usize, nonce: u64, seconds: f64, nch: usize) -> Bundle {
    let fs = 20_000u32;
    let recorded_at = format!(
        "2030-01-{:02}T{:02}:{:02}:{:02}Z",
        1 + i / 86_400,
        i / 3600 % 24,
        i / 60 % 60,
        i % 60
    );
    let channels: Vec<String> = SMW[..nch]
        .iter()
        .map(|(n, axle, side, axis, off)| {
            format!(
                "{{\"name\": \"{n}\", \"axle\": {axle}, \"side\": \"{side}\", \"axis\": \"{axis}\", \
                 \"offset_m\": {off}, \"unit\": \"m/s^2\", \"scale\": 100.0}}"
            )
        })
        .collect();
    let trip = format!(
        "{{\"format\": \"smw-trip/1\", \"vehicle\": \"SMW\", \"recorded_at\": \"{recorded_at}\", \
         \"sample_rate_hz\": {fs}, \"orientation\": \"{}\", \"channels\": [{}], \
         \"notes\": \"bench/load uploader {i}, run {nonce:016x}\"}}",
        if i % 2 == 0 { "forward" } else { "reverse" },
        channels.join(", ")
    );
    let km0 = 10.0 + i as f64 * 0.01;
    let mut pos = String::from("t_s,line,km,speed_kmh\n");
    let nfix = (seconds * 10.0).ceil() as usize;
    for k in 0..=nfix {
        let t = k as f64 / 10.0;
        pos.push_str(&format!("{t:.3},5510,{:.6},80.0\n", km0 + 80.0 / 3600.0 * t));
    }
    let n = (seconds * f64::from(fs)).round() as usize;
    let align = 2 * nch;
    let data_len = n * align;
    let mut wav = Vec::with_capacity(44 + data_len);
    wav.extend_from_slice(b"RIFF");
    wav.extend_from_slice(&((36 + data_len) as u32).to_le_bytes());
    wav.extend_from_slice(b"WAVEfmt ");
    wav.extend_from_slice(&16u32.to_le_bytes());
    wav.extend_from_slice(&1u16.to_le_bytes());
    wav.extend_from_slice(&(nch as u16).to_le_bytes());
    wav.extend_from_slice(&fs.to_le_bytes());
    wav.extend_from_slice(&(fs * align as u32).to_le_bytes());
    wav.extend_from_slice(&(align as u16).to_le_bytes());
    wav.extend_from_slice(&16u16.to_le_bytes());
    wav.extend_from_slice(b"data");
    wav.extend_from_slice(&(data_len as u32).to_le_bytes());
    let mut rng = Rng::new(nonce ^ (i as u64 + 1));
    let f0 = 60.0 + 13.0 * (i % 300) as f64;
    let impact = (i * 7919) % n.max(1);
    let w = 2.0 * std::f64::consts::PI / f64::from(fs);
    for f in 0..n {
        for c in 0..nch {
            let v = if f == impact {
                0.9
            } else {
                0.2 * (w * (f0 + 37.0 * c as f64) * f as f64).sin() + 0.02 * (rng.f64() - 0.5)
            };
            wav.extend_from_slice(&((v * 32767.0).round() as i16).to_le_bytes());
        }
    }
    Bundle {
        files: vec![("trip.json", trip.into_bytes()), ("position.csv", pos.into_bytes()), ("aba.wav", wav)],
        recorded_at,
    }
}
