//! Post-filters on a trip's detections, against outcomes worked out by hand.

use bundle::Rail;
use detect::Class;
use detect::channel::{Detection, drop_unpaired_joints, fuse, relabel_welds_opposite_joints};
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

#[test]
fn two_axles_of_one_rail_confirm_a_detection_of_the_same_class() {
    use Class::{Squat as S, Weld as W};
    // Channels 0, 2 are axles 1, 2 on the left rail; 1, 3 the same on the right.
    let axle = |c: usize| u32::try_from(c / 2 + 1).expect("small");
    let mut d = vec![
        // 0, 1: both axles, left, 0.4 m apart: confirmed.
        det(0, "5510", 100.0, Rail::Left, S, 0.8),
        det(2, "5510", 100.4, Rail::Left, S, 0.8),
        // 2: the right rail between them is no partner, and has none: unconfirmed.
        det(1, "5510", 100.2, Rail::Right, S, 0.8),
        // 3, 4: one axle twice: unconfirmed.
        det(0, "5510", 200.0, Rail::Left, S, 0.8),
        det(0, "5510", 200.1, Rail::Left, S, 0.8),
        // 5, 6: other classes: unconfirmed. 7, 8: 0.6 m apart: unconfirmed.
        det(1, "5510", 300.0, Rail::Right, S, 0.8),
        det(3, "5510", 300.1, Rail::Right, W, 0.8),
        det(1, "5510", 400.0, Rail::Right, W, 0.8),
        det(3, "5510", 400.6, Rail::Right, W, 0.8),
        // 9, 10: the same place on two lines: unconfirmed.
        det(0, "5510", 500.0, Rail::Left, W, 0.8),
        det(2, "5511", 500.0, Rail::Left, W, 0.8),
    ];
    fuse(&mut d, &|c| axle(c), 0.5);
    let confirmed: Vec<bool> = d.iter().map(|x| x.confirmed).collect();
    let mut want = vec![false; 11];
    want[0] = true;
    want[1] = true;
    assert_eq!(confirmed, want);
}

#[test]
fn a_weld_opposite_a_joint_is_that_joints_other_rail() {
    use Class::{InsulatedJoint as J, Squat as S, Weld as W};
    let mut d = vec![
        // 0, 1: a weld 0.7 m from a joint in the other rail: a joint, at its defect score.
        det(0, "5510", 100.0, Rail::Left, J, 0.8),
        det(1, "5510", 100.7, Rail::Right, W, 0.6),
        // 2: a lone weld stays one. 3, 4: a weld beside a joint in its own rail too.
        det(0, "5510", 200.0, Rail::Left, W, 0.6),
        det(0, "5510", 300.0, Rail::Left, J, 0.8),
        det(2, "5510", 300.3, Rail::Left, W, 0.6),
        // 5, 6: 1.2 m from the other rail's joint: stays. 7, 8: a squat opposite a
        // joint stays a squat. 9, 10: another line's joint is no partner.
        det(0, "5510", 400.0, Rail::Left, J, 0.8),
        det(1, "5510", 401.2, Rail::Right, W, 0.6),
        det(0, "5510", 500.0, Rail::Left, J, 0.8),
        det(1, "5510", 500.1, Rail::Right, S, 0.6),
        det(0, "5510", 600.0, Rail::Left, J, 0.8),
        det(1, "5511", 600.0, Rail::Right, W, 0.6),
    ];
    for x in &mut d {
        // P(class) below the defect score, to see which one a relabelled weld keeps.
        x.probability = 0.5;
    }
    relabel_welds_opposite_joints(&mut d, 1.0);
    let classes: Vec<Class> = d.iter().map(|x| x.class).collect();
    assert_eq!(classes, [J, J, W, J, W, J, W, J, S, J, W]);
    // Exact: the value is copied, not computed.
    assert_eq!(
        d[1].probability.to_bits(),
        0.6f64.to_bits(),
        "the relabelled weld's defect score"
    );
    assert!(
        d.iter()
            .enumerate()
            .all(|(i, x)| i == 1 || x.probability.to_bits() == 0.5f64.to_bits())
    );
}
