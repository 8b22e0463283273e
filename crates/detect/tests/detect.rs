//! The detector's pure parts against truths: closed-form optima, an independent
//! Newton solver, hand-checked tones, and properties of the search.

#[path = "detect/candidates.rs"]
mod candidates;
#[path = "detect/coverage.rs"]
mod coverage;
#[path = "detect/evaluate.rs"]
mod evaluate;
#[path = "detect/features.rs"]
mod features;
#[path = "detect/fusion.rs"]
mod fusion;
#[path = "detect/lbfgs.rs"]
mod lbfgs;
#[path = "detect/logistic.rs"]
mod logistic;
#[path = "detect/sites.rs"]
mod sites;
#[path = "detect/size.rs"]
mod size;
#[path = "detect/train.rs"]
mod train;
