//! What every client thread shares: the options, the clock, status counts and
//! latencies, the trips accepted so far, notes for the report.

use super::*;

#[derive(Default)]
pub(crate) struct Counts(pub(crate) Mutex<BTreeMap<String, u64>>);
impl Counts {
    pub(crate) fn add(&self, k: impl Into<String>) {
        *self.0.lock().expect("counts").entry(k.into()).or_insert(0) += 1;
    }
    pub(crate) fn get(&self, k: &str) -> u64 {
        self.0.lock().expect("counts").get(k).copied().unwrap_or(0)
    }
    pub(crate) fn sum_prefix(&self, p: &str) -> u64 {
        self.0.lock().expect("counts").iter().filter(|(k, _)| k.starts_with(p)).map(|(_, v)| v).sum()
    }
}

#[derive(Default)]
pub(crate) struct Lats(pub(crate) Mutex<BTreeMap<String, Vec<f64>>>);
impl Lats {
    pub(crate) fn add(&self, k: &str, s: f64) {
        self.0.lock().expect("lats").entry(k.to_owned()).or_default().push(s);
    }
    pub(crate) fn get(&self, k: &str) -> Vec<f64> {
        self.0.lock().expect("lats").get(k).cloned().unwrap_or_default()
    }
}

pub(crate) struct Ctx {
    pub(crate) o: Opts,
    pub(crate) t0: Instant,
    /// Status counts: "<who> <op> <status|error>".
    pub(crate) counts: Counts,
    /// Latencies of the uploaders' requests, s.
    pub(crate) lats: Lats,
    /// Seconds slept honouring Retry-After, uploaders and slow clients.
    pub(crate) slept_ms: [AtomicU64; 2],
    /// Trips accepted so far, in order (the probe tiles them).
    pub(crate) trips: Mutex<Vec<i64>>,
    pub(crate) done: AtomicBool,
    /// First lines of the unexpected answers, for the report.
    pub(crate) notes: Mutex<Vec<String>>,
    /// The seed bundle's trip (uploaded before the load), the probe's base trip.
    pub(crate) seed_trip: Option<i64>,
    /// When the uploaders' first PATCH was answered 204, ms after the start.
    pub(crate) first_204_ms: AtomicU64,
    /// Each client's uploader token: the uploaders', then the slow clients'.
    pub(crate) tokens: Vec<String>,
}

impl Ctx {
    pub(crate) fn new(o: &Opts, seed_trip: Option<i64>, tokens: Vec<String>) -> Self {
        Ctx {
            tokens,
            o: o.clone(),
            t0: Instant::now(),
            counts: Counts::default(),
            lats: Lats::default(),
            slept_ms: [AtomicU64::new(0), AtomicU64::new(0)],
            trips: Mutex::new(Vec::new()),
            done: AtomicBool::new(false),
            notes: Mutex::new(Vec::new()),
            seed_trip,
            first_204_ms: AtomicU64::new(u64::MAX),
        }
    }
    pub(crate) fn t(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }
    pub(crate) fn past_deadline(&self) -> bool {
        self.t() > self.o.deadline_s
    }
    pub(crate) fn note(&self, s: String) {
        let mut n = self.notes.lock().expect("notes");
        if n.len() < 40 {
            n.push(format!("[{:6.1} s] {s}", self.t()));
        }
    }
}
