//! The 3D contact in the time loop (`contact::` half-space solver tabulated by
//! `weran::contact3d`). Each test states its truth.

// Shared helpers; not all of them are used by this binary.
#[allow(dead_code)]
mod support;

use std::ops::ControlFlow;

use support::*;
use weran::contact_law::ContactLaw;
use weran::contact3d::{ContactModel, Kalker3dLaw};
use weran::scenario::ContactModelKind;
use weran::*;

/// A 3D-contact squat passage over a short stretch (the squat at x = 0.15 m).
fn k3_scenario(depth_mm: f64, length_mm: f64, width_mm: f64, offset_mm: f64) -> Scenario {
    let mut sc = squat_scenario(depth_mm, length_mm, 400.0);
    let s = &mut sc.surface.squats[0];
    s.width_mm = width_mm;
    s.lateral_offset_mm = offset_mm;
    sc.contact.model = ContactModelKind::Kalker3d;
    // Cheaper table for the tests: the impacts here stay below 150 kN.
    sc.contact.kalker_3d.max_force_kn = 150.0;
    sc
}

fn law(v: &ValidScenario) -> Kalker3dLaw {
    let ContactModel::Kalker3d(s) = v.contact_model else {
        panic!("not a 3D scenario")
    };
    Kalker3dLaw::build(v, &s).expect("3D law")
}

/// Truth (property, module docs of `contact3d`): the law is continuous where it switches
/// between the table and Hertz' closed form — on both sides of each seam the forces agree
/// within 0.5 % at every approach from 20 to 150 kN of Hertz force.
#[test]
fn kalker_3d_law_is_continuous_at_the_seams() {
    let v = valid(&k3_scenario(0.5, 20.0, 20.0, 0.0));
    let l = law(&v);
    let (a, b) = l.table_range_m();
    assert!(a < 0.15 && b > 0.15, "table range {a} … {b}");
    for (seam, outward) in [(a, -1e-6), (b, 1e-6)] {
        for f in [20e3, 80e3, 150e3] {
            let d = l.hertz().approach_m(f);
            let inside = l.force_n(d, seam);
            let outside = l.force_n(d, seam + outward);
            assert!(
                rel(inside, outside) < 0.005,
                "seam {seam}: {inside} vs {outside}"
            );
        }
    }
    let x_flat = l.table().x_positions_m()[0];
    let d = l.hertz().approach_m(80e3);
    println!(
        "seam factor (Hertz / grid smooth-rail stiffness) {:.6}; raw smooth table / Hertz at 80 kN: {:.6}",
        l.scale(),
        l.table().force_n(x_flat, d) / l.hertz().force_n(d)
    );
}

/// Truth: direct solves — at seeded random wheel positions *between* the tabulated ones
/// (over 10, 30 and 50 mm squats, 0.5 mm deep, and a narrow 20 × 8 mm one offset 3 mm)
/// and random approaches from first touch up to the 150 kN design force, the law's raw
/// table (default numerics: adaptive positions and approaches, table tolerance 3e-3)
/// matches a fresh solve at the solver's default tolerance (1e-6) on the same grid within
/// 1 % of max(F, Q), Q = 60 kN: 1 % of the force from Q up, 1 % of the static load
/// (600 N) below it, where a relative error means little (at first touch F → 0) and the
/// time loop feels the error as a force against Q. Points at 20 … 150 kN and at lower
/// forces near the edge of contact are both required.
#[test]
fn table_matches_direct_solves_between_positions() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let mut worst: f64 = 0.0;
    let mut worst_rel_20: f64 = 0.0;
    let (mut high, mut low) = (0, 0);
    for (length, width, offset) in [
        (10.0, 10.0, 0.0),
        (30.0, 30.0, 0.0),
        (50.0, 50.0, 0.0),
        (20.0, 8.0, 3.0),
    ] {
        let v = valid(&k3_scenario(0.5, length, width, offset));
        let q = v.static_load_n;
        let l = law(&v);
        let geo =
            contact::ContactGeometry::new(v.contact_params.clone(), contact::RailProfile::Radius)
                .expect("geo");
        let surface = v
            .surface
            .to_rail_surface(v.x_start_m - 0.05, v.x_end_m + 0.05, 1e-4)
            .expect("surface");
        let mut solver = contact::NormalContactSolver::new(
            *l.grid(),
            geo.contact_modulus_pa(),
            contact::SolverOptions::default(),
        )
        .expect("solver");
        let t = l.table();
        let xs = t.x_positions_m();
        let xc = v.surface.squats[0].centre_x_m;
        let half = 0.6 * length * 1e-3;
        let r_max = l.hertz().approach_m(150e3);
        for _ in 0..60 {
            let x = rng.random_range(xc - half..xc + half);
            if xs.iter().any(|&n| (n - x).abs() < 1e-9) {
                continue;
            }
            let gap = geo.gap(l.grid(), &surface, x).expect("gap");
            let touch = gap.iter().copied().fold(f64::INFINITY, f64::min);
            let d = touch + r_max * rng.random_range(0.0..1.0_f64);
            let direct = solver.solve_for_approach(&gap, d, None).expect("solve");
            let f = direct.force_n;
            if f > 150e3 {
                continue;
            }
            let e = (t.force_n(x, d) - f).abs();
            worst = worst.max(e / f.max(q));
            if f >= 20e3 {
                high += 1;
                worst_rel_20 = worst_rel_20.max(e / f);
            } else {
                low += 1;
            }
        }
    }
    println!(
        "table vs direct solves between positions: worst {:.3} % of max(F, Q); \
         where F >= 20 kN worst {:.3} % of F ({high} points at 20 … 150 kN, {low} below)",
        100.0 * worst,
        100.0 * worst_rel_20
    );
    assert!(high >= 100 && low >= 40, "{high} / {low} points");
    assert!(worst < 0.01, "worst {:.3} % of max(F, Q)", 100.0 * worst);
}

/// Truth: an independent implementation of the same physics — on a smooth rail the raw
/// 3D table (no seam factor, used everywhere) is the Hertz contact up to the grid's
/// discretisation error, so the passage's force matches the Hertz passage within 1 %
/// at every step and the peak ABA within 2 %.
#[test]
fn smooth_rail_3d_passage_equals_hertz() {
    let mut sc = k3_scenario(0.5, 20.0, 20.0, 0.0);
    sc.surface.squats.clear();
    let v = valid(&sc);
    let g = green(&v);
    let hp = v.contact_params.clone();
    let geo = contact::ContactGeometry::new(hp, contact::RailProfile::Radius).expect("geo");
    let grid = geo.grid_for_force(150e3, 0.5e-3, 1.3).expect("grid");
    let mut solver = contact::NormalContactSolver::new(
        grid,
        geo.contact_modulus_pa(),
        contact::SolverOptions::default(),
    )
    .expect("solver");
    let ds: Vec<f64> = (0..=12)
        .map(|k| geo.hertz().approach_m(150e3) * f64::from(k) / 12.0)
        .collect();
    let table = contact::ForceApproachTable::tabulate(
        &mut solver,
        &geo,
        &contact::RailSurface::smooth(),
        &[0.0],
        &ds,
    )
    .expect("table");
    let raw = Kalker3dLaw::from_parts(
        table,
        geo.hertz().clone(),
        (f64::NEG_INFINITY, f64::INFINITY),
        1.0,
        grid,
    );
    let go = |_: f64| ControlFlow::Continue(());
    let a = weran::sim::run_loop(&v, &g, &weran::sim::hertz_law(&v), &go).expect("hertz");
    let b = weran::sim::run_loop(&v, &g, &raw, &go).expect("3d");
    let q = a.static_load_n;
    let worst = a
        .force_n
        .iter()
        .zip(&b.force_n)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    let (pa, pb) = (a.summary().peak_aba_m_per_s2, b.summary().peak_aba_m_per_s2);
    println!(
        "smooth rail: worst force difference {:.3} % of Q; peak ABA {pa:.2} vs {pb:.2} m/s²",
        100.0 * worst / q
    );
    assert!(worst < 0.01 * q);
    assert!(rel(pa, pb) < 0.02);
}

/// Truth: the spec's "width matters" statement and the geometry of Eq. (1) with a ≠ b —
/// at equal depth (0.5 mm) and length (20 mm) a narrower squat (8 mm wide) lets the
/// wheel, supported beside it, drop less, so its impact force and peak ABA are smaller
/// than those of the round squat (20 mm wide). A squat offset laterally beyond the
/// contact patch (centre 25 mm off the running band, half-width 10 mm) gives nearly no
/// impact: peak force within 3 % of the smooth-rail peak (sleeper passing).
#[test]
fn narrower_or_offset_squat_gives_smaller_impact() {
    let round = valid(&k3_scenario(0.5, 20.0, 20.0, 0.0));
    let g = green(&round);
    let go = |_: f64| ControlFlow::Continue(());
    let passage = |v: &ValidScenario| {
        weran::sim::run_loop(v, &g, &law(v), &go)
            .expect("run")
            .summary()
    };
    let r = passage(&round);
    let n = passage(&valid(&k3_scenario(0.5, 20.0, 8.0, 0.0)));
    let o = passage(&valid(&k3_scenario(0.5, 20.0, 20.0, 25.0)));
    let mut flat = k3_scenario(0.5, 20.0, 20.0, 0.0);
    flat.surface.squats.clear();
    let fl = valid(&flat);
    let f = weran::sim::run_loop(&fl, &g, &weran::sim::hertz_law(&fl), &go)
        .expect("flat")
        .summary();
    println!(
        "peak force / ABA: round {:.1} kN / {:.0}, narrow {:.1} kN / {:.0}, offset {:.1} kN / {:.0}, smooth {:.1} kN / {:.0} m/s²",
        r.peak_contact_force_kn,
        r.peak_aba_m_per_s2,
        n.peak_contact_force_kn,
        n.peak_aba_m_per_s2,
        o.peak_contact_force_kn,
        o.peak_aba_m_per_s2,
        f.peak_contact_force_kn,
        f.peak_aba_m_per_s2
    );
    assert!(n.peak_contact_force_kn < r.peak_contact_force_kn);
    assert!(n.peak_aba_m_per_s2 < r.peak_aba_m_per_s2);
    assert!(rel(o.peak_contact_force_kn, f.peak_contact_force_kn) < 0.03);
}

/// Truth: the documented scenario fields — `"kalker_3d"` parses into the 3D model with the
/// given numerics, and every bad 3D field is named.
#[test]
fn kalker_3d_scenario_fields_parse_and_are_checked() {
    let sc = Scenario::from_json_str(
        r#"{"contact": {"model": "kalker_3d", "kalker_3d": {"element_size_mm": 0.4}}}"#,
    )
    .expect("parse");
    let v = valid(&sc);
    match v.contact_model {
        ContactModel::Kalker3d(s) => assert!((s.element_m - 0.4e-3).abs() < 1e-12),
        ContactModel::Hertz => panic!("expected the 3D model"),
    }
    let bad = Scenario::from_json_str(
        r#"{"contact": {"model": "kalker_3d", "kalker_3d": {"element_size_mm": 0.8, "table_spacing_mm": -1, "table_min_spacing_mm": 0, "table_force_tolerance": 2, "approach_intervals": 1, "max_force_kn": 0}}}"#,
    )
    .expect("parse");
    let msg = bad
        .validate(&RunLimits::default())
        .expect_err("invalid")
        .to_string();
    for f in [
        "element_size_mm",
        "table_spacing_mm",
        "table_min_spacing_mm",
        "table_force_tolerance",
        "approach_intervals",
        "max_force_kn",
    ] {
        assert!(
            msg.contains(&format!("contact.kalker_3d.{f}")),
            "{f}: {msg}"
        );
    }
}

/// Truth: the documented presets (`docs/weran-scenario.md`) — the paper-faithful scenario
/// is the JSON `{"contact": {"model": "kalker_3d"}}`, equals the default in every other
/// field, and validates into the 3D model; the default stays Hertz.
#[test]
fn paper_faithful_preset_is_the_default_with_3d_contact() {
    let preset = Scenario::paper_faithful();
    let json = Scenario::from_json_str(r#"{"contact": {"model": "kalker_3d"}}"#).expect("parse");
    assert_eq!(preset, json);
    let mut back = preset.clone();
    back.contact.model = ContactModelKind::Hertz;
    assert_eq!(back, Scenario::default());
    assert_eq!(Scenario::default().contact.model, ContactModelKind::Hertz);
    assert!(matches!(
        valid(&preset).contact_model,
        ContactModel::Kalker3d(_)
    ));
    assert!(matches!(
        valid(&Scenario::default()).contact_model,
        ContactModel::Hertz
    ));
}

/// ABA band level above 700 Hz (700 Hz … 5 kHz), dB re 1 (m/s²)²: the sum of the ABA
/// power spectral density (the `signal` crate's STFT) times the bin width over the band.
fn hf_level_db(s: &Simulation) -> f64 {
    let sp = &s.spectrum;
    let df = sp.bin_hz(1) - sp.bin_hz(0);
    let p: f64 = (0..sp.values.len())
        .filter(|&k| (700.0..=5000.0).contains(&sp.bin_hz(k)))
        .map(|k| sp.values[k] * df)
        .sum();
    10.0 * p.log10()
}

/// Truth: the seed paper's statement (§4.2, Fig. 5a), with the 3D contact — for a 0.5 mm
/// deep round squat the ABA levels above 700 Hz are similar for 30, 50 and 70 mm
/// diameters, while the 10 mm squat (about the contact length) behaves differently.
/// Quantified: the band level 700 Hz … 5 kHz of the three larger squats spans at most
/// 6 dB, and the 10 mm squat lies outside that span by more than 3 dB. Measured (default
/// numerics: adaptive table, 6 base approach intervals, tolerance 3e-3, 150 kN): 10 mm
/// 17.3 dB; 30, 50, 70 mm 32.5, 30.5, 30.9 dB (uniform 1 mm, 8 intervals: 17.2; 32.5,
/// 30.5, 30.8 dB) — the 10 mm squat, about as long as the contact patch, is largely
/// bridged by it.
#[test]
fn ten_mm_squat_differs_at_high_frequency_larger_ones_alike() {
    let base = valid(&k3_scenario(0.5, 10.0, 10.0, 0.0));
    let g = green(&base);
    let go = |_: f64| ControlFlow::Continue(());
    // The four tables are independent: build them on the pool (the long pole of the suite).
    use rayon::prelude::*;
    let levels: Vec<(f64, f64)> = [10.0, 30.0, 50.0, 70.0]
        .par_iter()
        .map(|&d| {
            let v = valid(&k3_scenario(0.5, d, d, 0.0));
            let s = weran::sim::run_loop(&v, &g, &law(&v), &go).expect("run");
            (d, hf_level_db(&s))
        })
        .collect();
    println!("ABA level 700 Hz … 5 kHz by diameter: {levels:?} dB");
    let large: Vec<f64> = levels[1..].iter().map(|p| p.1).collect();
    let lo = large.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = large.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let ten = levels[0].1;
    assert!(hi - lo <= 6.0, "30–70 mm spread {:.1} dB", hi - lo);
    assert!(
        ten < lo - 3.0 || ten > hi + 3.0,
        "10 mm {ten:.1} dB inside {lo:.1} … {hi:.1}"
    );
}
