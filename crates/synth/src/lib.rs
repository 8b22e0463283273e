//! Synthetic SMW measurement campaigns: complete `smw-trip/1` bundles simulated with
//! WERAN, with their ground truth (`docs/synthetic-campaigns.md`).
//!
//! A campaign describes one line section (track sections, sleepers, both rails' roughness,
//! defects) and several runs over it. [`Generator::generate_run`] gives each run's bundle:
//! the linearised response to roughness and sleeper passing everywhere ([`linear`]),
//! non-linear WERAN passages over the defects blended in ([`windows`]), sensor noise and
//! the recorder's quantisation, the position log with odometry errors ([`motion`]) and
//! `defects.csv`. Pure: no I/O but the `Write` the caller hands in; the Green's functions
//! come from the caller's [`GreenSource`] (a disk cache in the CLI). Seeded: the same
//! campaign gives the same bytes.

pub mod campaign;
pub mod line;
pub mod linear;
pub mod motion;
pub mod roughness;
pub mod run;
pub mod wheelsets;
pub mod windows;

use sha2::{Digest, Sha256};
use weran::{GreenFunctions, GreenInputs};

pub use campaign::Campaign;
pub use run::RunBundle;
pub use weran::FieldError;

/// Why a campaign cannot be generated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SynthError {
    /// Not valid campaign JSON.
    #[error("campaign JSON at `{path}` (line {line}, column {column}): {message}")]
    Json {
        /// JSON path.
        path: String,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// Parser message.
        message: String,
    },
    /// Every offending field.
    #[error("invalid campaign: {}", .0.iter().map(ToString::to_string).collect::<Vec<_>>().join("; "))]
    Invalid(Vec<FieldError>),
    /// A run index beyond the campaign's runs.
    #[error("the campaign has {runs} runs; there is no run {index}")]
    NoSuchRun {
        /// Requested (0-based).
        index: usize,
        /// Runs in the campaign.
        runs: usize,
    },
    /// The model failed (a passage diverged, a defect is beyond the run, …).
    #[error("{0}")]
    Model(String),
    /// Stopped by the caller.
    #[error("cancelled")]
    Cancelled,
}

/// An error of a [`GreenSource`] (a cache may fail in its own ways).
pub type GreenSourceError = Box<dyn std::error::Error + Send + Sync>;

/// Which tier of a cache gave a set of Green's functions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GreenOrigin {
    /// Computed for this request.
    Computed,
    /// Read from this worker's own cache: its memory or this machine's disk.
    LocalCache,
    /// Read from the store shared by every worker.
    SharedStore,
}

impl GreenOrigin {
    pub fn as_str(self) -> &'static str {
        match self {
            GreenOrigin::Computed => "computed",
            GreenOrigin::LocalCache => "local",
            GreenOrigin::SharedStore => "shared",
        }
    }
}

/// Where Green's functions come from (a disk cache, a store shared by the workers, or a
/// plain computation).
pub trait GreenSource {
    /// The Green's functions of `inputs`.
    fn green(&self, inputs: &GreenInputs) -> Result<GreenFunctions, GreenSourceError> {
        self.green_from(inputs).map(|(g, _)| g)
    }

    /// The Green's functions of `inputs`, and where they came from.
    fn green_from(
        &self,
        inputs: &GreenInputs,
    ) -> Result<(GreenFunctions, GreenOrigin), GreenSourceError>;
}

/// Computes every request.
#[derive(Debug, Clone, Copy, Default)]
pub struct ComputeGreen;

impl GreenSource for ComputeGreen {
    fn green_from(
        &self,
        inputs: &GreenInputs,
    ) -> Result<(GreenFunctions, GreenOrigin), GreenSourceError> {
        Ok((GreenFunctions::compute(inputs)?, GreenOrigin::Computed))
    }
}

/// A seed for one random stream of a campaign: SHA-256 of (master seed, purpose, index).
/// Streams are independent of each other and of the order in which they are used.
pub fn stream_seed(master: u64, purpose: &str, index: u64) -> u64 {
    let mut h = Sha256::new();
    h.update(master.to_le_bytes());
    h.update(purpose.as_bytes());
    h.update(index.to_le_bytes());
    let d = h.finalize();
    let mut b = [0u8; 8];
    b.copy_from_slice(&d[..8]);
    u64::from_le_bytes(b)
}

/// A validated campaign and its line.
#[derive(Debug, Clone)]
pub struct Generator {
    campaign: Campaign,
    line: line::Line,
}

impl Generator {
    /// Validates `campaign` (every bad field named) and builds its line.
    pub fn new(campaign: Campaign) -> Result<Self, SynthError> {
        campaign.validate()?;
        let line = line::Line::build(&campaign)?;
        Ok(Self { campaign, line })
    }

    /// The campaign.
    pub fn campaign(&self) -> &Campaign {
        &self.campaign
    }

    /// The line (ground truth: roughness, sleepers, defects).
    pub fn line(&self) -> &line::Line {
        &self.line
    }

    /// Generates run `index` (0-based). `cancel` is polled between passages.
    pub fn generate_run(
        &self,
        index: usize,
        greens: &dyn GreenSource,
        cancel: &(dyn Fn() -> bool + Sync),
    ) -> Result<RunBundle, SynthError> {
        if index >= self.campaign.runs.len() {
            return Err(SynthError::NoSuchRun {
                index,
                runs: self.campaign.runs.len(),
            });
        }
        run::generate_run(&self.campaign, &self.line, index, greens, cancel)
    }
}
