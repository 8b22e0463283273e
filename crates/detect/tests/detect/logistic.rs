//! The fitted multinomial model against an independent Newton solver of the same
//! objective, written here from the formula with a dense Hessian.

use detect::Class;
use detect::features::FeatureDef;
use detect::lbfgs::LbfgsParams;
use detect::train::{Dataset, fit_penalty};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A standard normal deviate (Box–Muller), so the tests need no distribution crate.
pub fn normal(rng: &mut impl Rng) -> f64 {
    let u: f64 = rng.random_range(f64::EPSILON..1.0);
    let v: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
}

/// Overlapping Gaussian clusters, one per class, with unequal class sizes.
pub fn clusters(
    rng: &mut ChaCha8Rng,
    d: usize,
    sizes: &[(Class, usize)],
    separation: f64,
) -> (Vec<f32>, Vec<Class>) {
    let mut x = Vec::new();
    let mut y = Vec::new();
    for &(class, n) in sizes {
        let centre: Vec<f64> = (0..d).map(|_| separation * normal(rng)).collect();
        for _ in 0..n {
            for c in &centre {
                // Features on different scales and offsets, as dB patches are.
                #[allow(clippy::cast_possible_truncation)]
                x.push((3.0 * (c + normal(rng)) - 40.0) as f32);
            }
            y.push(class);
        }
    }
    (x, y)
}

/// Newton's method on `Σ s_i CE_i + λ/2 ‖W‖²` with `x̂ = [x̃; 1]`, balanced weights.
fn newton(x: &[f32], y: &[Class], d: usize, classes: &[Class], lambda: f64) -> DMatrix<f64> {
    let n = y.len();
    let k = classes.len();
    // Standardise (population standard deviation).
    let mut z = DMatrix::<f64>::zeros(n, d + 1);
    for j in 0..d {
        let col: Vec<f64> = (0..n).map(|i| f64::from(x[i * d + j])).collect();
        #[allow(clippy::cast_precision_loss)]
        let mean = col.iter().sum::<f64>() / n as f64;
        #[allow(clippy::cast_precision_loss)]
        let sd = (col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        for i in 0..n {
            z[(i, j)] = (col[i] - mean) / sd;
        }
    }
    for i in 0..n {
        z[(i, d)] = 1.0;
    }
    let label: Vec<usize> = y
        .iter()
        .map(|c| classes.iter().position(|k| k == c).expect("known class"))
        .collect();
    let mut count = vec![0.0; k];
    for &l in &label {
        count[l] += 1.0;
    }
    #[allow(clippy::cast_precision_loss)]
    let raw: Vec<f64> = label
        .iter()
        .map(|&l| n as f64 / (k as f64 * count[l]))
        .collect();
    let total: f64 = raw.iter().sum();
    let s: Vec<f64> = raw.iter().map(|r| r / total).collect();
    let m = (d + 1) * k;
    // θ[c·(d+1) + j]; j = d is the intercept.
    let mut theta = DVector::<f64>::zeros(m);
    for _ in 0..50 {
        let mut g = DVector::<f64>::zeros(m);
        let mut h = DMatrix::<f64>::zeros(m, m);
        for i in 0..n {
            let logits: Vec<f64> = (0..k)
                .map(|c| (0..=d).map(|j| theta[c * (d + 1) + j] * z[(i, j)]).sum())
                .collect();
            let mx = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = logits.iter().map(|l| (l - mx).exp()).collect();
            let se: f64 = e.iter().sum();
            let p: Vec<f64> = e.iter().map(|v| v / se).collect();
            for c in 0..k {
                let r = p[c] - if c == label[i] { 1.0 } else { 0.0 };
                for j in 0..=d {
                    g[c * (d + 1) + j] += s[i] * r * z[(i, j)];
                }
                for c2 in 0..k {
                    let w = s[i] * (if c == c2 { p[c] } else { 0.0 } - p[c] * p[c2]);
                    for j in 0..=d {
                        for j2 in 0..=d {
                            h[(c * (d + 1) + j, c2 * (d + 1) + j2)] += w * z[(i, j)] * z[(i, j2)];
                        }
                    }
                }
            }
        }
        for c in 0..k {
            for j in 0..d {
                let a = c * (d + 1) + j;
                g[a] += lambda * theta[a];
                h[(a, a)] += lambda;
            }
            // The intercepts are free up to a common shift: pin that direction.
            h[(c * (d + 1) + d, c * (d + 1) + d)] += 1e-12;
        }
        let step = h.lu().solve(&g).expect("regular Hessian");
        theta -= &step;
        if g.amax() < 1e-13 {
            break;
        }
    }
    DMatrix::from_column_slice(d + 1, k, theta.as_slice())
}

#[test]
fn lbfgs_fit_matches_an_independent_newton_solution() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let d = 6;
    let sizes = [(Class::None, 180), (Class::Squat, 60), (Class::Weld, 30)];
    let (x, y) = clusters(&mut rng, d, &sizes, 0.8);
    let groups: Vec<u64> = (0..y.len() as u64).collect();
    let peaks = vec![100.0; y.len()];
    let feature = FeatureDef {
        version: 0,
        n_frames: 1,
        n_bins: d,
        n_shape: 0,
    };
    let data = Dataset {
        feature,
        features: &x,
        labels: &y,
        groups: &groups,
        peaks_m_per_s2: &peaks,
        none_channel_km: 1.0,
        screened: None,
    };
    for lambda in [1e-1, 1e-2, 1e-3] {
        let opt = LbfgsParams {
            grad_tol: 1e-7,
            ..LbfgsParams::default()
        };
        let (model, report) = fit_penalty(&data, lambda, opt, &|_| true).expect("fits");
        assert!(report.converged(), "λ = {lambda}: {report:?}");
        let classes = [Class::None, Class::Squat, Class::Weld];
        assert_eq!(model.classes, classes);
        let truth = newton(&x, &y, d, &classes, lambda);
        let scale = truth.rows(0, d).amax();
        for c in 0..3 {
            for j in 0..d {
                let got = f64::from(model.coefficients[c * d + j]);
                let want = truth[(j, c)];
                assert!(
                    (got - want).abs() <= 1e-4 * scale.max(1.0),
                    "λ = {lambda}, class {c}, feature {j}: {got} vs Newton {want}"
                );
            }
        }
        // Intercepts agree up to their common shift.
        let mean_b = model.intercepts.iter().sum::<f64>() / 3.0;
        let mean_t = (0..3).map(|c| truth[(d, c)]).sum::<f64>() / 3.0;
        for c in 0..3 {
            let (got, want) = (model.intercepts[c] - mean_b, truth[(d, c)] - mean_t);
            assert!(
                (got - want).abs() < 1e-4,
                "λ = {lambda}, b{c}: {got} vs {want}"
            );
        }
        // And so do the probabilities of every training row.
        let mut work = Vec::new();
        let mut worst = 0.0f64;
        for i in 0..y.len() {
            let p = model.probabilities(&x[i * d..(i + 1) * d], &mut work);
            let z: Vec<f64> = (0..d)
                .map(|j| {
                    (f64::from(x[i * d + j]) - f64::from(model.standardiser.mean[j]))
                        / f64::from(model.standardiser.scale[j])
                })
                .collect();
            let logits: Vec<f64> = (0..3)
                .map(|c| (0..d).map(|j| truth[(j, c)] * z[j]).sum::<f64>() + truth[(d, c)])
                .collect();
            let mx = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let se: f64 = logits.iter().map(|l| (l - mx).exp()).sum();
            for c in 0..3 {
                worst = worst.max((p[c] - (logits[c] - mx).exp() / se).abs());
            }
        }
        assert!(
            worst < 1e-5,
            "λ = {lambda}: probabilities differ by {worst}"
        );
        model.validate().expect("consistent model");
    }
}

#[test]
fn a_model_reports_the_feature_version_it_reads() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (x, y) = clusters(&mut rng, 3, &[(Class::None, 40), (Class::Squat, 40)], 2.0);
    let groups: Vec<u64> = (0..80).collect();
    let peaks = vec![100.0; 80];
    let feature = FeatureDef {
        version: 0,
        n_frames: 1,
        n_bins: 3,
        n_shape: 0,
    };
    let data = Dataset {
        feature,
        features: &x,
        labels: &y,
        groups: &groups,
        peaks_m_per_s2: &peaks,
        none_channel_km: 1.0,
        screened: None,
    };
    let (model, _) = fit_penalty(&data, 1e-2, LbfgsParams::default(), &|_| true).expect("fits");
    let e = model
        .reads_current_features()
        .expect_err("version 0 is not current");
    assert!(e.to_string().contains("feature version 0"), "{e}");
}
