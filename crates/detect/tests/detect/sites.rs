//! Site assignment against its definition.

use bundle::Rail;
use detect::Class;
use detect::sites::{KnownSite, Located, SiteOf, SiteParams, assign, site_kind};

fn at(line: &str, rail: Rail, chainage_m: f64) -> Located<'_> {
    Located {
        line,
        rail,
        chainage_m,
    }
}

/// Truths from the definition: the nearest known site within the tolerance wins; a
/// site of the other rail or line never does; the rest cluster in chainage order around
/// their running mean; every detection is assigned exactly once.
#[test]
fn detections_join_the_nearest_site_of_their_rail_or_form_new_ones() {
    let known = vec![
        KnownSite {
            id: 7,
            line: "5510".into(),
            rail: Rail::Left,
            chainage_m: 100.0,
        },
        KnownSite {
            id: 8,
            line: "5510".into(),
            rail: Rail::Left,
            chainage_m: 101.5,
        },
        KnownSite {
            id: 9,
            line: "5510".into(),
            rail: Rail::Right,
            chainage_m: 200.0,
        },
    ];
    let located = vec![
        at("5510", Rail::Left, 100.6),  // 0.6 from 7, 0.9 from 8: site 7
        at("5510", Rail::Left, 101.2),  // 1.2 from 7, 0.3 from 8: site 8
        at("5510", Rail::Right, 100.2), // 7 is the other rail: new
        at("5510", Rail::Right, 100.9), // joins it (0.7 from its first member)
        at("5510", Rail::Right, 102.3), // 1.75 from the mean 100.55: another new one
        at("6100", Rail::Right, 200.0), // another line: new
        at("5510", Rail::Right, 199.1), // 0.9 from 9
    ];
    let (of, new) = assign(&known, &located, SiteParams::default());
    assert_eq!(of[0], SiteOf::Known(7));
    assert_eq!(of[1], SiteOf::Known(8));
    assert_eq!(of[6], SiteOf::Known(9));
    assert_eq!(of[2], of[3]);
    assert_ne!(of[3], of[4]);
    assert_eq!(new.len(), 3);
    let SiteOf::New(k) = of[2] else {
        panic!("new site")
    };
    assert!(
        (new[k].chainage_m - 100.55).abs() < 1e-12,
        "mean of its members"
    );
    assert!(matches!(of[5], SiteOf::New(j) if new[j].line == "6100"));
}

/// The majority kind; ties prefer squats, then joints.
#[test]
fn a_sites_kind_is_the_majority_call_with_squats_first_on_ties() {
    let (w, s, j) = (Class::Weld, Class::Squat, Class::InsulatedJoint);
    assert_eq!(site_kind([w, w, s]), Some(w));
    assert_eq!(site_kind([w, s]), Some(s));
    assert_eq!(site_kind([w, j]), Some(j));
    assert_eq!(site_kind([]), None);
}
