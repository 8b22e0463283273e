//! Defect sites: the detections of every trip clustered per line, rail and position
//! (`shared/spec/detection.md`, step 6).
//!
//! **Assignment.** A trip's detections are assigned one by one to the nearest known
//! site of their line and rail within ±`tolerance_m` (default 1 m, the odometry error
//! between runs). The rest are clustered among themselves in chainage order: a
//! detection joins the new site being formed while it lies within the tolerance of that
//! site's running mean position, else it starts the next one. So a site is a place on
//! a rail, whichever trips, axles or directions saw it.
//!
//! **A site's kind** is the kind most of its detections were called (ties: squat
//! before joint before weld, the costlier miss first); its **severity** that of its
//! estimated squat size ([`bundle::Severity::of_squat`]).

use bundle::Rail;
use serde::{Deserialize, Serialize};

use crate::{Class, DetectError};

/// Unchecked site settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SiteParams {
    /// Detections within ± this of a site are that site, m.
    pub tolerance_m: f64,
}

impl Default for SiteParams {
    /// ±1 m.
    fn default() -> Self {
        Self { tolerance_m: 1.0 }
    }
}

impl SiteParams {
    /// `tolerance_m` finite and in (0, 50] m.
    pub fn validate(self) -> Result<Self, DetectError> {
        let t = self.tolerance_m;
        if !(t.is_finite() && t > 0.0 && t <= 50.0) {
            return Err(DetectError::InvalidParam {
                field: "tolerance_m",
                reason: format!("must be in (0, 50] m, got {t}"),
            });
        }
        Ok(self)
    }
}

/// A site already known.
#[derive(Debug, Clone, PartialEq)]
pub struct KnownSite {
    /// Its id.
    pub id: i64,
    /// Line.
    pub line: String,
    /// Rail.
    pub rail: Rail,
    /// Position, m.
    pub chainage_m: f64,
}

/// Where a detection is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Located<'a> {
    /// Line.
    pub line: &'a str,
    /// Rail.
    pub rail: Rail,
    /// Position, m.
    pub chainage_m: f64,
}

/// The site a detection was assigned to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SiteOf {
    /// A known site, by id.
    Known(i64),
    /// A new site, by index in the new sites returned.
    New(usize),
}

/// A site formed by this assignment.
#[derive(Debug, Clone, PartialEq)]
pub struct NewSite {
    /// Line.
    pub line: String,
    /// Rail.
    pub rail: Rail,
    /// Mean position of its detections, m.
    pub chainage_m: f64,
}

/// Assigns `located` to `known` sites or to new ones (module docs).
pub fn assign(
    known: &[KnownSite],
    located: &[Located<'_>],
    params: SiteParams,
) -> (Vec<SiteOf>, Vec<NewSite>) {
    let tol = params.tolerance_m;
    let mut out = vec![SiteOf::New(usize::MAX); located.len()];
    let mut unassigned = Vec::new();
    for (i, d) in located.iter().enumerate() {
        let nearest = known
            .iter()
            .filter(|s| s.line == d.line && s.rail == d.rail)
            .map(|s| (s, (s.chainage_m - d.chainage_m).abs()))
            .filter(|&(_, gap)| gap <= tol)
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.id.cmp(&b.0.id)));
        match nearest {
            Some((s, _)) => out[i] = SiteOf::Known(s.id),
            None => unassigned.push(i),
        }
    }
    unassigned.sort_by(|&a, &b| {
        let (x, y) = (&located[a], &located[b]);
        (x.line, x.rail as u8)
            .cmp(&(y.line, y.rail as u8))
            .then(x.chainage_m.total_cmp(&y.chainage_m))
    });
    let mut new: Vec<NewSite> = Vec::new();
    let mut members = 0usize;
    for i in unassigned {
        let d = &located[i];
        let joins = new.last().is_some_and(|s| {
            s.line == d.line && s.rail == d.rail && (d.chainage_m - s.chainage_m).abs() <= tol
        });
        if joins {
            let s = new.last_mut().expect("a site is being formed");
            members += 1;
            #[allow(clippy::cast_precision_loss)]
            let m = members as f64;
            s.chainage_m += (d.chainage_m - s.chainage_m) / m;
        } else {
            new.push(NewSite {
                line: d.line.to_owned(),
                rail: d.rail,
                chainage_m: d.chainage_m,
            });
            members = 1;
        }
        out[i] = SiteOf::New(new.len() - 1);
    }
    (out, new)
}

/// The kind of a site whose detections were called `calls` (module docs); `None` for
/// no calls.
pub fn site_kind(calls: impl IntoIterator<Item = Class>) -> Option<Class> {
    let mut n = [0usize; Class::COUNT];
    for c in calls {
        n[c.index()] += 1;
    }
    [Class::Squat, Class::InsulatedJoint, Class::Weld]
        .into_iter()
        .filter(|c| n[c.index()] > 0)
        .max_by(|a, b| {
            n[a.index()]
                .cmp(&n[b.index()])
                .then(b.index().cmp(&a.index()))
        })
}
