//! Post-filters on a trip's detections, against outcomes worked out by hand.

use bundle::Rail;
use detect::Class;
use detect::channel::{Detection, drop_unpaired_joints};
use detect::layout::Place;

fn det(channel: usize, line: &str, m: f64, rail: Rail, class: Class, score: f64) -> Detection {
    Detection {
        channel,
        sample: 0,
        t_s: 0.0,
        place: Place {
            line: line.into(),
            track: None,
            chainage_m: m,
            rail,
        },
        speed_m_per_s: 20.0,
        class,
        probability: score,
        defect_score: score,
        peak_m_per_s2: 30.0,
        confirmed: false,
        size: None,
    }
}

#[test]
fn a_weak_joint_heard_in_one_rail_only_is_dropped() {
    use Class::{InsulatedJoint as J, Squat as S};
    let mut d = vec![
        // 0, 1: a pair across the rails 0.8 m apart (inside ±1 m): both kept.
        det(0, "5510", 100.0, Rail::Left, J, 0.6),
        det(1, "5510", 100.8, Rail::Right, J, 0.6),
        // 2: alone (its nearest partner is on another line): weak, dropped.
        det(0, "5510", 200.0, Rail::Left, J, 0.6),
        det(1, "5511", 200.0, Rail::Right, J, 0.6),
        // 4: alone but strong: kept. 5: the same rail is no partner: dropped.
        det(0, "5510", 300.0, Rail::Left, J, 0.95),
        det(2, "5510", 300.2, Rail::Left, J, 0.6),
        // 6: 1.5 m from the other rail's joint: dropped; 7 keeps its 0.92.
        det(0, "5510", 400.0, Rail::Left, J, 0.6),
        det(1, "5510", 401.5, Rail::Right, J, 0.92),
        // 8: a weak squat is no joint: kept.
        det(0, "5510", 500.0, Rail::Left, S, 0.6),
    ];
    drop_unpaired_joints(&mut d, 1.0, 0.9);
    let kept: Vec<(String, f64)> = d
        .iter()
        .map(|x| (x.place.line.clone(), x.place.chainage_m))
        .collect();
    let want: Vec<(String, f64)> = [100.0, 100.8, 300.0, 401.5, 500.0]
        .iter()
        .map(|&m| ("5510".to_owned(), m))
        .collect();
    assert_eq!(kept, want);
}
