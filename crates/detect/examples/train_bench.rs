//! The training benchmark's Rust half (`bench/detect/run` drives it): labelled patches
//! of a `synth` campaign, 18 000 of them (every defect passage, plain track filling the
//! rest), then
//! 1. `detect::train::train` on all of them, penalty search included, timed;
//! 2. one fit at the chosen penalty on a grouped 3/4 split, timed, and its accuracy on
//!    the other quarter;
//! 3. both splits written to `OUT_DIR` (`*.f32` row-major little-endian, `*.u8` class
//!    indices, `meta.json`) for scikit-learn to fit the same problem.
//!
//! `cargo run --release -p detect --example train_bench -- CAMPAIGN.json OUT_DIR [ROWS]`

mod support;

use std::io::Write;
use std::time::Instant;

use detect::Class;
use detect::candidates::ScreenParams;
use detect::channel::ChannelParams;
use detect::features::FeatureDef;
use detect::lbfgs::LbfgsParams;
use detect::train::{Dataset, TrainParams, fit_penalty, mix, train};

fn write_split(
    dir: &str,
    name: &str,
    rows: &[usize],
    features: &[f32],
    labels: &[Class],
    d: usize,
) {
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(format!("{dir}/{name}.f32")).expect("create"),
    );
    for &r in rows {
        for v in &features[r * d..(r + 1) * d] {
            f.write_all(&v.to_le_bytes()).expect("write");
        }
    }
    let l: Vec<u8> = rows
        .iter()
        .map(|&r| u8::try_from(labels[r].index()).expect("4 classes"))
        .collect();
    std::fs::write(format!("{dir}/{name}.u8"), l).expect("write");
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (campaign, out) = (&args[0], &args[1]);
    let total: usize = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(18_000);
    let trips = support::runs(campaign);
    let (patches, groups, none_channel_km) =
        support::labelled(&trips, ScreenParams::default(), &ChannelParams::default());
    // Every defect patch, then plain track in a mixed order up to `total` rows.
    let mut rows: Vec<usize> = (0..patches.len())
        .filter(|&i| patches[i].class != Class::None)
        .collect();
    let mut none: Vec<usize> = (0..patches.len())
        .filter(|&i| patches[i].class == Class::None)
        .collect();
    let none_offered = none.len();
    none.sort_by_key(|&i| mix(i as u64));
    none.truncate(total.saturating_sub(rows.len()));
    rows.extend(none);
    rows.sort_unstable();
    let d = FeatureDef::CURRENT.len();
    let features: Vec<f32> = rows
        .iter()
        .flat_map(|&r| patches[r].features.iter().copied())
        .collect();
    let labels: Vec<Class> = rows.iter().map(|&r| patches[r].class).collect();
    let group: Vec<u64> = rows.iter().map(|&r| groups[r]).collect();
    let peaks: Vec<f32> = rows.iter().map(|&r| patches[r].peak_m_per_s2).collect();
    // The defect-free length the kept `none` rows stand for.
    let none_kept = labels.iter().filter(|c| **c == Class::None).count();
    #[allow(clippy::cast_precision_loss)]
    let km = none_channel_km * none_kept as f64 / none_offered as f64;
    let data = Dataset {
        feature: FeatureDef::CURRENT,
        features: &features,
        labels: &labels,
        groups: &group,
        peaks_m_per_s2: &peaks,
        none_channel_km: km,
        screened: None,
    };
    let params = TrainParams {
        max_none_patches: total,
        ..TrainParams::default()
    };
    let t = Instant::now();
    let (_, report) = train(&data, &params.validate().expect("valid"), &|_| true).expect("trains");
    let train_s = t.elapsed().as_secs_f64();
    let lambda = report.lambda;
    eprintln!(
        "train(): {} rows × {d} features in {train_s:.2} s, λ = {lambda}, search iterations {:?}, final {:?}",
        labels.len(),
        report
            .search
            .iter()
            .map(|s| s.fold_iterations.clone())
            .collect::<Vec<_>>(),
        report.fit
    );
    // A grouped 3/4 – 1/4 split for the comparison.
    let (tr, te): (Vec<usize>, Vec<usize>) =
        (0..labels.len()).partition(|&i| !mix(group[i]).is_multiple_of(4));
    let pick = |idx: &[usize]| -> (Vec<f32>, Vec<Class>, Vec<u64>, Vec<f32>) {
        (
            idx.iter()
                .flat_map(|&i| features[i * d..(i + 1) * d].iter().copied())
                .collect(),
            idx.iter().map(|&i| labels[i]).collect(),
            idx.iter().map(|&i| group[i]).collect(),
            idx.iter().map(|&i| peaks[i]).collect(),
        )
    };
    let (xtr, ytr, gtr, ptr) = pick(&tr);
    let split = Dataset {
        feature: FeatureDef::CURRENT,
        features: &xtr,
        labels: &ytr,
        groups: &gtr,
        peaks_m_per_s2: &ptr,
        none_channel_km: km,
        screened: None,
    };
    let opt = LbfgsParams {
        grad_tol: 1e-5,
        max_iter: 2000,
        ..LbfgsParams::default()
    };
    let t = Instant::now();
    let (model, fit) = fit_penalty(&split, lambda, opt, &|_| true).expect("fits");
    let fit_s = t.elapsed().as_secs_f64();
    let mut work = Vec::new();
    let mut correct = 0usize;
    let mut per_class = [[0usize; 2]; Class::COUNT];
    for &i in &te {
        let p = model.probabilities(&features[i * d..(i + 1) * d], &mut work);
        let best = p
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map_or(0, |(k, _)| k);
        let called = model.classes[best];
        let truth = labels[i];
        per_class[truth.index()][1] += 1;
        if called == truth {
            correct += 1;
            per_class[truth.index()][0] += 1;
        }
    }
    #[allow(clippy::cast_precision_loss)]
    let accuracy = correct as f64 / te.len() as f64;
    #[allow(clippy::cast_precision_loss)]
    let present: Vec<f64> = per_class
        .iter()
        .filter(|c| c[1] > 0)
        .map(|c| c[0] as f64 / c[1] as f64)
        .collect();
    #[allow(clippy::cast_precision_loss)]
    let balanced = present.iter().sum::<f64>() / present.len() as f64;
    std::fs::create_dir_all(out).expect("out dir");
    write_split(out, "train", &tr, &features, &labels, d);
    write_split(out, "test", &te, &features, &labels, d);
    #[allow(clippy::cast_precision_loss)]
    let meta = serde_json::json!({
        "rows": labels.len(),
        "features": d,
        "train_rows": tr.len(),
        "test_rows": te.len(),
        "lambda": lambda,
        // scikit-learn's C for the same objective: C = 1 / (λ·Σ w_i) with balanced
        // class weights summing to the row count.
        "sklearn_c": 1.0 / (lambda * tr.len() as f64),
        "train_s": train_s,
        "fit_s": fit_s,
        "fit_iterations": fit.iterations,
        "fit_evaluations": fit.evaluations,
        "fit_grad_inf_norm": fit.grad_inf_norm,
        "accuracy": accuracy,
        "balanced_accuracy": balanced,
    });
    std::fs::write(format!("{out}/meta.json"), meta.to_string()).expect("write meta");
    eprintln!(
        "fit at λ = {lambda} on {} rows: {fit_s:.2} s ({} iterations), test accuracy {accuracy:.4}",
        tr.len(),
        fit.iterations
    );
}
