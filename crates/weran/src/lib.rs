//! # weran — the WERAN wheel/rail interaction model (vertical, one wheel on one rail)
//!
//! A pure library: no file system, no network, no async. The specification is
//! `shared/spec/weran-model.md`; the scenario format is documented in
//! `docs/weran-scenario.md`.
//!
//! Pipeline:
//! 1. [`Scenario::from_json_str`] → [`Scenario::validate`] → [`ValidScenario`] (SI units,
//!    every bad field named by its JSON path, before any work);
//! 2. [`GreenFunctions::compute`] from [`ValidScenario::green_inputs`] — the expensive,
//!    cacheable part, keyed by [`GreenFunctions::cache_key`], serialisable with
//!    [`GreenFunctions::to_bytes`] / [`GreenFunctions::from_bytes`];
//! 3. [`simulate`] (or [`simulate_with`] with a progress/cancel hook) → [`Simulation`]
//!    with [`Simulation::summary`] and CSV writers;
//! 4. [`study::run_study`] for parameter studies on the rayon pool.
//!
//! Models: [`track`] (FE, Rayleigh–Timoshenko rail on discrete pads, sleepers, ballast),
//! [`wheelset`] (modal), [`contact_law`] (Hertz on the wheel-filtered centre line, or any
//! tabulated `F(x, δ)`), [`contact3d`] (the 3D half-space contact tabulated once per
//! scenario over non-smooth rail, `"model": "kalker_3d"`; why tabulation is exact is
//! explained there), [`surface`] (squat, weld, joint, random and measured roughness).
//! The discretisation of the convolution and the truncation of the Green's functions are
//! documented in [`green`].
//!
//! Design choices (each validated by a test in `tests/validation.rs`):
//! * convolution with a piecewise-linear (first-order-hold) force, kernels `h_m = (g ∗ Λ)(m·dt)`;
//!   implicit scalar contact solve per step (`h_0 > 0`) — see [`green`];
//! * track kernels band-limited to the FE band (by default up to the Nyquist frequency of
//!   the time step, at most 50 kHz) with a causal spring–damper or spring–damper–mass
//!   reference split off (whichever leaves less residual in the band-edge taper),
//!   truncated at 25 ms (doubling changes the peak force < 0.5 %), 24 excitation phases
//!   per bay with linear interpolation; the hot loop (two f32 axpys of the kernel length
//!   per step into a ring buffer of future rail displacements) — see [`sim`];
//! * the rail convolves the *full* force (the spec writes `F − Q`), so that the moving
//!   static load sees the discrete supports (sleeper-passing modulation); the wheel, which
//!   is time-invariant, uses `F − Q` through exact recursive modal filters; the shipped
//!   mode table has no instantaneous feed-through from the contact force to the axle-box
//!   acceleration (`Σ φ_c φ_ab ≈ 0`, as for any two distinct points of a structure);
//! * outputs resampled to the recording rate through a 0.45·fs windowed-sinc anti-alias
//!   filter; spectrum and spectrogram by the `signal` crate's STFT (the detector's).
//!
//! Conventions: SI inside; the wheel and rail displacements at the contact are positive
//! downward, the contact force positive in compression, the interpenetration
//! `δ = u_w − u_r + z_eff(x)`, the axle-box acceleration positive upward (so an unloading
//! shows as a dip and an impact as a peak, as in the seed paper's Fig. 4).

pub mod contact3d;
pub mod contact_law;
pub mod error;
pub mod fe;
pub mod fit;
pub mod fixed;
pub mod green;
pub mod grid;
pub mod scenario;
pub mod sim;
pub mod stored;
pub mod study;
pub mod surface;
pub mod track;
pub mod wheelset;

pub use error::{FieldError, ScenarioError, WeranError};
pub use green::{GreenFunctions, GreenInputs, GreenSettings};
pub use scenario::{RunLimits, Scenario, ValidScenario};
pub use sim::{Recorded, Simulation, Summary, simulate, simulate_with};
