//! The probe: `/livez` and spectrogram tiles (cached, new trip, new band) every
//! `--probe-ms`, for the whole run.

use super::*;

#[derive(Default)]
pub(crate) struct Probe {
    /// (seconds since the start, latency s).
    pub(crate) livez: Vec<(f64, f64)>,
    /// By kind: "cached", "new trip", "new band".
    pub(crate) tiles: BTreeMap<&'static str, Vec<(f64, f64)>>,
    pub(crate) bad: BTreeMap<String, u64>,
    /// Latencies over 100 ms: (seconds since start, what, ms).
    pub(crate) slow: Vec<(f64, String, f64)>,
}

/// Latencies of samples taken in [from, to) s.
pub(crate) fn window(v: &[(f64, f64)], from: f64, to: f64) -> Vec<f64> {
    v.iter().filter(|(t, _)| *t >= from && *t < to).map(|(_, l)| *l).collect()
}

pub(crate) fn lats_of(v: &[(f64, f64)]) -> Vec<f64> {
    v.iter().map(|(_, l)| *l).collect()
}

/// Every `--probe-ms`: GET /livez, then one tile, in turn: the base trip's first tile
/// (cached after its first request), the first tile of a trip of this run not asked
/// before (rendered from its stored pyramid, then persisted), or the base trip's tile
/// in a band not asked before (rendered, kept in memory only). The base trip is the
/// seed's, or without one the first trip this run accepted.
pub(crate) fn probe(ctx: &Ctx) -> Probe {
    let mut p = Probe::default();
    let mut live = Http::new(ctx.o.addr, None, &ctx.o.admin_token);
    let mut tiles = Http::new(ctx.o.addr, None, &ctx.o.admin_token);
    let mut tick = 0u64;
    let mut next_trip = usize::from(ctx.seed_trip.is_none());
    let mut band = 0u64;
    let mut base_cached = false;
    let period = Duration::from_millis(ctx.o.probe_ms);
    let mut next = Instant::now();
    let get = |h: &mut Http, path: &str, p: &mut Probe| -> Option<f64> {
        let t = Instant::now();
        match h.send("GET", path, &[], &[], false) {
            Ok(r) if r.status == 200 => Some(t.elapsed().as_secs_f64()),
            Ok(r) => {
                *p.bad.entry(format!("{} {}", path.split('?').next().unwrap_or(""), r.status)).or_insert(0) += 1;
                ctx.note(format!("probe GET {path}: {} {}", r.status, r.detail()));
                None
            }
            Err(e) => {
                *p.bad.entry(format!("{path} error {}", e.kind())).or_insert(0) += 1;
                None
            }
        }
    };
    while !ctx.done.load(Ordering::Relaxed) {
        let at = ctx.t();
        if let Some(l) = get(&mut live, "/livez", &mut p) {
            p.livez.push((at, l));
            if l > 0.1 {
                p.slow.push((at, "livez".into(), l * 1e3));
            }
        }
        let trips = ctx.trips.lock().expect("trips").clone();
        if let Some(base) = ctx.seed_trip.or_else(|| trips.first().copied()) {
            let nch = ctx.o.channels as u64;
            let cached = format!("/api/v1/trips/{base}/channels/0/tiles/0/0.png");
            let (kind, path): (&'static str, String) = match (base_cached, tick % 3) {
                // The first request renders it; afterwards it is served from the cache.
                (false, _) => ("new trip", cached.clone()),
                (true, 0) => ("cached", cached),
                (true, 1) if next_trip < trips.len() => {
                    next_trip += 1;
                    ("new trip", format!("/api/v1/trips/{}/channels/{}/tiles/0/0.png", trips[next_trip - 1], tick % nch))
                }
                _ => {
                    band += 1;
                    let lo = band % 5000;
                    let hi = 5000 + (band * 7919) % 5000 + 1;
                    ("new band", format!("/api/v1/trips/{base}/channels/{}/tiles/0/0.png?band={lo}-{hi}", band % nch))
                }
            };
            let at = ctx.t();
            if let Some(l) = get(&mut tiles, &path, &mut p) {
                p.tiles.entry(kind).or_default().push((at, l));
                if l > 0.1 {
                    p.slow.push((at, format!("tile ({kind})"), l * 1e3));
                }
                base_cached = true;
            }
            tick += 1;
        }
        next += period;
        let now = Instant::now();
        if next > now {
            while !ctx.done.load(Ordering::Relaxed) && Instant::now() < next {
                std::thread::sleep((next - Instant::now().min(next)).min(Duration::from_millis(100)));
            }
        } else {
            next = now;
        }
    }
    p
}
