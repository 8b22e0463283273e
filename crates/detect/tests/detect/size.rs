//! The size model against a planted linear truth.

use detect::size::{SizeRow, fit_size};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Truth: rows whose `ln depth` and `ln length` are known linear functions of three of
/// 40 inputs plus Gaussian noise of σ = 0.05 and 0.1. The fitted model predicts fresh
/// rows within a few noise σ, and its out-of-fold σ estimates the planted noise.
#[test]
fn a_planted_linear_size_law_is_recovered_with_its_noise() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let d = 40;
    let n = 400;
    let gauss = |rng: &mut ChaCha8Rng| -> f64 {
        // Box–Muller.
        let (u, v): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random_range(0.0..1.0));
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    };
    let law = |x: &[f32], speed: f64| -> (f64, f64) {
        let ln_depth = -7.0 + 0.4 * f64::from(x[3]) - 0.3 * f64::from(x[17]) + 0.2 * speed.ln();
        let ln_length = -3.4 + 0.5 * f64::from(x[8]);
        (ln_depth, ln_length)
    };
    let mut patches = Vec::new();
    let mut meta = Vec::new();
    for i in 0..n + 100 {
        let x: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let speed = rng.random_range(11.0..44.0);
        let (ld, ll) = law(&x, speed);
        let noise = (0.05 * gauss(&mut rng), 0.1 * gauss(&mut rng));
        patches.push(x);
        meta.push((speed, ld + noise.0, ll + noise.1, (i / 4) as u64));
    }
    let rows: Vec<SizeRow<'_>> = (0..n)
        .map(|i| SizeRow {
            patch: &patches[i],
            speed_m_per_s: meta[i].0,
            peak_m_per_s2: 50.0,
            depth_m: meta[i].1.exp(),
            length_m: meta[i].2.exp(),
            group: meta[i].3,
        })
        .collect();
    let m = fit_size(&rows, &|| true).expect("fits");
    m.validate(d).expect("valid");
    assert!(
        (0.035..0.08).contains(&m.depth_ln_sd),
        "out-of-fold σ of ln depth {} vs planted 0.05",
        m.depth_ln_sd
    );
    assert!(
        (0.07..0.14).contains(&m.length_ln_sd),
        "out-of-fold σ of ln length {} vs planted 0.1",
        m.length_ln_sd
    );
    let mut work = Vec::new();
    let mut worst = 0.0f64;
    for i in n..n + 100 {
        let e = m.estimate(&patches[i], meta[i].0, 50.0, &mut work);
        let (ld, _) = law(&patches[i], meta[i].0);
        worst = worst.max((e.depth_m.ln() - ld).abs());
    }
    assert!(worst < 0.15, "worst ln-depth error on fresh rows {worst}");
}

/// Too few rows of known size: refused with the reason, no model.
#[test]
fn too_few_squats_of_known_size_give_no_size_model() {
    let x = vec![0.0f32; 8];
    let rows: Vec<SizeRow<'_>> = (0..5)
        .map(|i| SizeRow {
            patch: &x,
            speed_m_per_s: 20.0,
            peak_m_per_s2: 50.0,
            depth_m: 1e-3,
            length_m: 0.04,
            group: i,
        })
        .collect();
    let e = fit_size(&rows, &|| true).expect_err("refused");
    assert!(e.to_string().contains("at least 20"), "{e}");
}
