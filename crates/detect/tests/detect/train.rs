//! Cross-validation, folds and the threshold: properties that must hold.

use detect::Class;
use detect::DetectError;
use detect::features::FeatureDef;
use detect::train::{Dataset, TrainParams, folds_of, threshold_for_false_alarms, train};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::logistic::clusters;

fn feature(d: usize) -> FeatureDef {
    FeatureDef {
        version: 0,
        n_frames: 1,
        n_bins: d,
        n_shape: 0,
    }
}

#[test]
fn the_threshold_is_the_lowest_that_keeps_the_false_alarm_budget() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..200 {
        let n = rng.random_range(1..300);
        // Ties on purpose: scores on a coarse grid.
        let scores: Vec<f64> = (0..n)
            .map(|_| f64::from(rng.random_range(0..50u8)) / 49.0)
            .collect();
        let allowed = rng.random_range(0..n / 4 + 1);
        let tau = threshold_for_false_alarms(&scores, allowed);
        let passing = |t: f64| scores.iter().filter(|&&s| s > t).count();
        assert!((0.5..=1.0).contains(&tau), "τ = {tau}");
        assert!(
            passing(tau) <= allowed,
            "{} pass τ = {tau}, {allowed} allowed",
            passing(tau)
        );
        if tau > 0.5 {
            // One step lower and the budget breaks.
            assert!(
                passing(tau.next_down()) > allowed,
                "τ = {tau} is not the lowest"
            );
        }
    }
}

#[test]
fn folds_keep_groups_whole_and_share_out_every_class() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut labels = Vec::new();
    let mut groups = Vec::new();
    for g in 0..90u64 {
        let class = Class::ALL[usize::try_from(g % 4).expect("small")];
        for _ in 0..rng.random_range(1..8) {
            labels.push(class);
            groups.push(g * 7919);
        }
    }
    let folds = folds_of(&labels, &groups, 3);
    for (i, g) in groups.iter().enumerate() {
        for (j, h) in groups.iter().enumerate() {
            if g == h {
                assert_eq!(folds[i], folds[j], "group {g} split");
            }
        }
    }
    for class in Class::ALL {
        let mut per_fold = [
            std::collections::BTreeSet::new(),
            Default::default(),
            Default::default(),
        ];
        for ((l, g), f) in labels.iter().zip(&groups).zip(&folds) {
            if *l == class {
                per_fold[*f].insert(*g);
            }
        }
        let sizes: Vec<usize> = per_fold
            .iter()
            .map(std::collections::BTreeSet::len)
            .collect();
        let (lo, hi) = (
            sizes.iter().min().expect("3"),
            sizes.iter().max().expect("3"),
        );
        assert!(hi - lo <= 1, "{class:?}: groups per fold {sizes:?}");
    }
}

#[test]
fn training_separates_four_classes_and_meets_its_false_alarm_budget() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let d = 12;
    let sizes = [
        (Class::None, 400),
        (Class::Squat, 80),
        (Class::InsulatedJoint, 40),
        (Class::Weld, 40),
    ];
    let (x, y) = clusters(&mut rng, d, &sizes, 1.5);
    // Groups of 4 consecutive rows of one class (a defect's passages).
    let groups: Vec<u64> = (0..y.len() as u64).map(|i| i / 4).collect();
    // 400 `none` rows from 32 channel-km: a budget of 0.25 per channel-km allows 8 of
    // them (2 %) above the threshold. Half the rows peak below the floor and never count.
    let params = TrainParams {
        max_false_alarms_per_channel_km: 0.25,
        floors: detect::channel::PeakFloors {
            squat_m_per_s2: 40.0,
            track_feature_m_per_s2: 40.0,
        },
        ..TrainParams::default()
    }
    .validate()
    .expect("valid");
    let peaks: Vec<f32> = (0..y.len())
        .map(|i| if i % 2 == 0 { 30.0 } else { 90.0 })
        .collect();
    let data = Dataset {
        feature: feature(d),
        features: &x,
        labels: &y,
        groups: &groups,
        peaks_m_per_s2: &peaks,
        none_channel_km: 32.0,
        screened: None,
    };
    let calls = std::cell::Cell::new(0usize);
    let (model, report) = train(&data, &params, &|_| {
        calls.set(calls.get() + 1);
        true
    })
    .expect("trains");
    assert!(calls.get() > 0, "progress reported");
    assert_eq!(report.search.len(), 5);
    assert_eq!(model.classes, Class::ALL.to_vec());
    let best = report
        .search
        .iter()
        .map(|s| s.mean_log_loss)
        .fold(f64::INFINITY, f64::min);
    // The chosen λ is the one (copied, not recomputed) whose held-out loss is lowest.
    #[allow(clippy::float_cmp)]
    let chosen_is_best = report
        .search
        .iter()
        .any(|s| s.lambda == report.lambda && s.mean_log_loss == best);
    assert!(
        chosen_is_best,
        "the chosen λ has the lowest held-out loss: {report:?}"
    );
    // The threshold keeps the out-of-fold reportable false alarms within the budget…
    assert!(
        report.out_of_fold_false_alarms_per_channel_km <= 0.25,
        "{}",
        report.out_of_fold_false_alarms_per_channel_km
    );
    // …and clusters this far apart are found out of fold.
    for c in &Class::ALL[1..] {
        let (hit, total) = report.out_of_fold.recall(*c);
        assert!(hit * 10 >= total * 9, "{c:?}: {hit} of {total}");
    }
    assert!(report.fit.converged(), "{:?}", report.fit);
    model.validate().expect("consistent");
}

#[test]
fn datasets_that_cannot_make_a_model_are_refused_with_the_reason() {
    let params = TrainParams::default().validate().expect("valid");
    let x = vec![0.0f32; 20];
    let one_class = vec![Class::Squat; 10];
    let groups: Vec<u64> = (0..10).collect();
    let peaks = vec![50.0f32; 10];
    let cases: Vec<(Dataset<'_>, &str)> = vec![
        (
            Dataset {
                feature: feature(2),
                features: &[],
                labels: &[],
                groups: &[],
                peaks_m_per_s2: &[],
                none_channel_km: 1.0,
                screened: None,
            },
            "no labelled patches",
        ),
        (
            Dataset {
                feature: feature(2),
                features: &x,
                labels: &one_class,
                groups: &groups,
                peaks_m_per_s2: &peaks,
                none_channel_km: 1.0,
                screened: None,
            },
            "needs `none` patches",
        ),
    ];
    for (data, needle) in cases {
        match train(&data, &params, &|_| true) {
            Err(DetectError::Dataset(msg)) => assert!(msg.contains(needle), "{msg}"),
            other => panic!("{needle}: {other:?}"),
        }
    }
    let mut nan = x.clone();
    nan[13] = f32::NAN;
    let labels: Vec<Class> = (0..10)
        .map(|i| if i < 5 { Class::None } else { Class::Weld })
        .collect();
    let data = Dataset {
        feature: feature(2),
        features: &nan,
        labels: &labels,
        groups: &groups,
        peaks_m_per_s2: &peaks,
        none_channel_km: 1.0,
        screened: None,
    };
    match train(&data, &params, &|_| true) {
        Err(DetectError::Dataset(msg)) => assert_eq!(msg, "row 6 feature 1 is not finite"),
        other => panic!("{other:?}"),
    }
    let bad = TrainParams {
        lambdas: vec![0.1, -1.0],
        ..TrainParams::default()
    };
    assert!(matches!(
        bad.validate(),
        Err(DetectError::InvalidParam {
            field: "lambdas",
            ..
        })
    ));
}

#[test]
fn training_is_reproducible_and_caps_the_none_rows() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let d = 6;
    let sizes = [(Class::None, 600), (Class::Squat, 60), (Class::Weld, 30)];
    let (x, y) = clusters(&mut rng, d, &sizes, 1.0);
    let groups: Vec<u64> = (0..y.len() as u64).map(|i| i / 3).collect();
    let peaks = vec![80.0f32; y.len()];
    let data = Dataset {
        feature: feature(d),
        features: &x,
        labels: &y,
        groups: &groups,
        peaks_m_per_s2: &peaks,
        none_channel_km: 10.0,
        screened: None,
    };
    let params = TrainParams {
        max_none_patches: 200,
        ..TrainParams::default()
    }
    .validate()
    .expect("valid");
    let (a, ra) = train(&data, &params, &|_| true).expect("trains");
    let (b, rb) = train(&data, &params, &|_| true).expect("trains");
    assert_eq!(ra.rows_per_class, [200, 60, 0, 30]);
    assert_eq!(ra.none_rows_offered, 600);
    assert_eq!(a, b, "the same data and settings give the same model");
    assert_eq!(ra, rb);
}

/// Truth: a model fitted from zero (`fit_penalty`) on the rows without the defect, at
/// the trained penalty, calls the defect's passages as leave-one-defect-out does. A
/// mislabelled defect (copies of plain-track rows labelled squat) is found out: left
/// out, it is called `none`.
#[test]
fn leave_one_defect_out_is_a_fit_without_the_defect() {
    use detect::leave_out::leave_one_defect_out;
    use detect::train::fit_penalty;
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let d = 10;
    let sizes = [
        (Class::None, 300),
        (Class::Squat, 60),
        (Class::InsulatedJoint, 40),
        (Class::Weld, 40),
    ];
    let (mut x, mut y) = clusters(&mut rng, d, &sizes, 1.2);
    // Four plain-track rows again, labelled squat: a defect that is not one.
    let twins = x[..4 * d].to_vec();
    x.extend(twins);
    y.extend([Class::Squat; 4]);
    let groups: Vec<u64> = (0..y.len() as u64).map(|i| i / 4).collect();
    let mislabelled = groups[y.len() - 1];
    let peaks = vec![90.0f32; y.len()];
    let data = Dataset {
        feature: feature(d),
        features: &x,
        labels: &y,
        groups: &groups,
        peaks_m_per_s2: &peaks,
        none_channel_km: 30.0,
        screened: None,
    };
    let params = TrainParams::default().validate().expect("valid");
    let (model, _) = train(&data, &params, &|_| true).expect("trains");
    // A squat, a joint, a weld and the mislabelled defect.
    let chosen = [groups[300], groups[360], groups[400], mislabelled];
    let held = leave_one_defect_out(&data, &params, &model, &chosen, &|_| true).expect("runs");
    assert_eq!(held.len(), 4);
    let mut work = Vec::new();
    for h in &held {
        let rows: Vec<usize> = (0..y.len()).filter(|&r| groups[r] == h.group).collect();
        let keep: Vec<usize> = (0..y.len()).filter(|&r| groups[r] != h.group).collect();
        let xs: Vec<f32> = keep
            .iter()
            .flat_map(|&r| x[r * d..(r + 1) * d].iter().copied())
            .collect();
        let ys: Vec<Class> = keep.iter().map(|&r| y[r]).collect();
        let gs: Vec<u64> = keep.iter().map(|&r| groups[r]).collect();
        let ps: Vec<f32> = keep.iter().map(|&r| peaks[r]).collect();
        let reduced = Dataset {
            features: &xs,
            labels: &ys,
            groups: &gs,
            peaks_m_per_s2: &ps,
            ..data
        };
        let optimiser = detect::lbfgs::LbfgsParams {
            grad_tol: 1e-9,
            max_iter: 5000,
            ..detect::lbfgs::LbfgsParams::default()
        };
        let (mut reference, _) =
            fit_penalty(&reduced, model.lambda, optimiser, &|_| true).expect("fits");
        reference.threshold = model.threshold;
        let mut called = [0usize; Class::COUNT];
        for &r in &rows {
            called[reference
                .decide(&x[r * d..(r + 1) * d], &mut work)
                .class
                .index()] += 1;
        }
        assert_eq!(h.called, called, "group {}", h.group);
        assert_eq!(h.class, y[rows[0]]);
    }
    let wrong = held.last().expect("four");
    assert_eq!(
        wrong.called[Class::None.index()],
        4,
        "the mislabelled defect left out: {wrong:?}"
    );
    let (hits, all) = held[0].hits();
    assert_eq!((hits, all), (4, 4), "a clear squat left out: {:?}", held[0]);
}
