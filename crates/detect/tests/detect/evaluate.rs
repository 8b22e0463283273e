//! The evaluation protocol from a detections CSV, against counts worked out by hand.

use bundle::{Defect, DefectKind, Rail, Severity};
use detect::Class;
use detect::evaluate::{DetectionRow, EvalParams, Target, evaluate_rows};

fn defect(id: &str, m: f64, rail: Rail, kind: DefectKind, severity: Option<Severity>) -> Defect {
    Defect {
        id: id.into(),
        line: "5510".into(),
        chainage_m: m,
        rail,
        kind,
        severity,
        depth_m: None,
        length_m: None,
        width_m: None,
    }
}

fn det(channel: usize, m: f64, rail: Rail, class: Class) -> DetectionRow {
    DetectionRow {
        trip: "7".into(),
        channel,
        line: "5510".into(),
        chainage_m: m,
        rail,
        class,
        probability: 0.9,
    }
}

/// Truth by hand: two channels on the left rail (0 and 2) pass three left defects;
/// channel 0 finds the severe squat and the weld, channel 2 the severe squat (0.4 m off,
/// inside ±0.5 m) and calls the weld a squat; one detection 10 m from anything is a
/// false alarm on 2 × (1000 − 3 · 4) m of defect-free track.
#[test]
fn hit_rates_confusion_and_false_alarms_follow_the_protocol() {
    let truth = vec![
        defect(
            "A",
            100.0,
            Rail::Left,
            DefectKind::Squat,
            Some(Severity::Severe),
        ),
        defect(
            "B",
            300.0,
            Rail::Left,
            DefectKind::Squat,
            Some(Severity::Light),
        ),
        defect("W", 500.0, Rail::Left, DefectKind::Weld, None),
        defect(
            "R",
            700.0,
            Rail::Right,
            DefectKind::Squat,
            Some(Severity::Severe),
        ),
    ];
    let rows = vec![
        det(0, 100.1, Rail::Left, Class::Squat),
        det(0, 500.0, Rail::Left, Class::Weld),
        det(2, 100.4, Rail::Left, Class::Squat),
        det(2, 500.2, Rail::Left, Class::Squat),
        det(2, 810.0, Rail::Left, Class::Weld),
    ];
    let ev = evaluate_rows(&rows, &truth, &[(0.0, 1000.0)], EvalParams::default()).expect("ok");
    let tally = |t: Target| ev.by_target.get(&t).map(|x| (x.hits, x.passages));
    assert_eq!(
        tally(Target::SquatSevere),
        Some((2, 2)),
        "R is on the right rail: no channel"
    );
    assert_eq!(tally(Target::SquatLight), Some((0, 2)));
    assert_eq!(tally(Target::Weld), Some((1, 2)));
    let c = &ev.confusion.counts;
    assert_eq!(c[Class::Weld.index()][Class::Weld.index()], 1);
    assert_eq!(c[Class::Weld.index()][Class::Squat.index()], 1);
    assert_eq!(
        c[Class::Squat.index()][Class::None.index()],
        2,
        "B missed twice"
    );
    assert_eq!(ev.false_alarms.count, 1);
    assert!(
        (ev.false_alarms.channel_km - 2.0 * 0.988).abs() < 1e-9,
        "{}",
        ev.false_alarms.channel_km
    );
    let bad = evaluate_rows(&rows, &truth, &[(10.0, 5.0)], EvalParams::default());
    assert!(bad.is_err(), "a decreasing range is refused");
}
