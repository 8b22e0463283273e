//! Green's functions by tiers: the process's recent entries in memory (when enabled),
//! this machine's disk cache, then the store every worker shares (the blob store,
//! `green/<key>.green`), then a computation, whose result is put in every tier. Keys
//! are `weran::GreenFunctions::cache_key` of the inputs. On the shared tier one
//! computation per key: whoever misses takes a PostgreSQL advisory lock on the key and
//! looks again before computing, so workers on many machines starting the same study
//! pay once, and the others read what it put.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use synth::{GreenOrigin, GreenSource, GreenSourceError};
use tokio::runtime::Handle;
use weran::{GreenFunctions, GreenInputs};

/// The shared tier.
#[derive(Debug, Clone)]
struct Shared {
    blobs: blob::BlobStore,
    pool: db::PgPool,
    rt: Handle,
}

/// The entries this process used last, most recent first, within a byte budget: the
/// cases of a study on one track then skip the disk cache's read and checksum (about
/// 1 ms of a 20 ms case at the default track's 0.5 MB).
#[derive(Debug)]
struct Recent {
    budget_bytes: usize,
    entries: Mutex<VecDeque<(String, GreenFunctions)>>,
}

impl Recent {
    fn get(&self, key: &str) -> Option<GreenFunctions> {
        let mut e = self.entries.lock().ok()?;
        let at = e.iter().position(|(k, _)| k == key)?;
        let hit = e.remove(at)?;
        let g = hit.1.clone();
        e.push_front(hit);
        Some(g)
    }

    /// Keeps `g` unless it alone is over the budget, dropping the least recent
    /// entries beyond it.
    fn put(&self, key: &str, g: &GreenFunctions) {
        if g.track().bytes() > self.budget_bytes {
            return;
        }
        let Ok(mut e) = self.entries.lock() else {
            return;
        };
        e.retain(|(k, _)| k != key);
        e.push_front((key.to_owned(), g.clone()));
        let mut total = 0;
        e.retain(|(_, g)| {
            total += g.track().bytes();
            total <= self.budget_bytes
        });
    }
}

/// Green's functions from memory (when enabled), the disk cache, the shared store
/// (when given) or computed.
#[derive(Debug, Clone)]
pub struct GreenStore {
    recent: Option<Arc<Recent>>,
    disk: Option<PathBuf>,
    shared: Option<Shared>,
}

impl GreenStore {
    /// This machine's disk cache in `dir` only (the CLI).
    pub fn disk(dir: impl Into<PathBuf>) -> Self {
        GreenStore {
            recent: None,
            disk: Some(dir.into()),
            shared: None,
        }
    }

    /// The disk cache in `dir` (if any) in front of the store shared through `blobs`,
    /// its computations serialised per key by `pool`'s advisory locks. Its calls block
    /// on `rt`: call it off the runtime (`spawn_blocking`).
    pub fn shared(
        dir: Option<PathBuf>,
        blobs: blob::BlobStore,
        pool: db::PgPool,
        rt: Handle,
    ) -> Self {
        GreenStore {
            recent: None,
            disk: dir,
            shared: Some(Shared { blobs, pool, rt }),
        }
    }

    /// Keeps the entries used last in memory, up to `budget_bytes` of kernels, in
    /// front of the other tiers (a hit there is [`GreenOrigin::LocalCache`]).
    #[must_use]
    pub fn with_memory(mut self, budget_bytes: usize) -> Self {
        self.recent = Some(Arc::new(Recent {
            budget_bytes,
            entries: Mutex::new(VecDeque::new()),
        }));
        self
    }
}

/// The blob of key `key` in the shared store.
pub fn shared_key(key: &str) -> String {
    format!("green/{key}.green")
}

/// The entry of `key` in `bytes`, if it decodes and is that key's (a corrupt or stray
/// entry is never trusted).
fn decode(bytes: &[u8], key: &str) -> Option<GreenFunctions> {
    GreenFunctions::from_bytes(bytes)
        .ok()
        .filter(|g| GreenFunctions::cache_key(g.inputs()) == key)
}

fn read_disk(dir: &Path, key: &str) -> Option<GreenFunctions> {
    let path = dir.join(format!("{key}.green"));
    let bytes = std::fs::read(&path).ok()?;
    let g = decode(&bytes, key);
    if g.is_none() {
        tracing::warn!(path = %path.display(), "ignoring a corrupt Green's function cache entry");
    }
    g
}

/// Writes the entry through a temporary file and a rename (a reader never sees half of
/// it); a failure only costs a later recomputation.
fn write_disk(dir: &Path, key: &str, g: &GreenFunctions) {
    let path = dir.join(format!("{key}.green"));
    if std::fs::create_dir_all(dir).is_ok() {
        let tmp = path.with_extension(format!("partial.{}", std::process::id()));
        if std::fs::write(&tmp, g.to_bytes()).is_ok() {
            let _ = std::fs::rename(&tmp, &path);
        }
    }
}

impl Shared {
    async fn read(&self, key: &str) -> Result<Option<GreenFunctions>, GreenSourceError> {
        match self.blobs.get(&shared_key(key)).await {
            Ok(b) => Ok(decode(&b, key)),
            Err(blob::BlobError::NotFound { .. }) => Ok(None),
            Err(e) => Err(Box::new(e)),
        }
    }

    /// The shared entry of `key`, computed under the key's lock when there is none.
    async fn fetch(
        &self,
        key: &str,
        inputs: &GreenInputs,
    ) -> Result<(GreenFunctions, GreenOrigin), GreenSourceError> {
        if let Some(g) = self.read(key).await? {
            return Ok((g, GreenOrigin::SharedStore));
        }
        let lock = db::green_locks::lock(&self.pool, key).await?;
        // Whoever held the lock before may have put it meanwhile.
        let got = match self.read(key).await? {
            Some(g) => (g, GreenOrigin::SharedStore),
            None => {
                let inputs = inputs.clone();
                let g =
                    tokio::task::spawn_blocking(move || GreenFunctions::compute(&inputs)).await??;
                self.blobs
                    .put(&shared_key(key), g.to_bytes().into())
                    .await?;
                (g, GreenOrigin::Computed)
            }
        };
        lock.release().await?;
        Ok(got)
    }
}

impl GreenSource for GreenStore {
    fn green_from(
        &self,
        inputs: &GreenInputs,
    ) -> Result<(GreenFunctions, GreenOrigin), GreenSourceError> {
        let key = GreenFunctions::cache_key(inputs);
        if let Some(g) = self.recent.as_deref().and_then(|r| r.get(&key)) {
            return Ok((g, GreenOrigin::LocalCache));
        }
        if let Some(g) = self.disk.as_deref().and_then(|d| read_disk(d, &key)) {
            if let Some(r) = &self.recent {
                r.put(&key, &g);
            }
            return Ok((g, GreenOrigin::LocalCache));
        }
        let (g, origin) = match &self.shared {
            Some(s) => s.rt.block_on(s.fetch(&key, inputs))?,
            None => (GreenFunctions::compute(inputs)?, GreenOrigin::Computed),
        };
        if let Some(d) = &self.disk {
            write_disk(d, &key, &g);
        }
        if let Some(r) = &self.recent {
            r.put(&key, &g);
        }
        Ok((g, origin))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Truth: `GreenFunctions::compute`. A miss computes and stores the entry, a hit
    /// reads it without writing, a corrupt entry is recomputed and rewritten, and
    /// other inputs have another key.
    #[test]
    fn the_disk_cache_keeps_entries_by_their_inputs_and_recomputes_corrupt_ones() {
        let dir = tempfile::tempdir().expect("tmp");
        let sc = weran::Scenario::default()
            .validate(&weran::RunLimits::default())
            .expect("default scenario is valid");
        let inputs = sc.green_inputs();
        let key = GreenFunctions::cache_key(&inputs);
        let path = dir.path().join(format!("{key}.green"));
        let store = GreenStore::disk(dir.path());
        let (first, origin) = store.green_from(&inputs).expect("computed");
        assert_eq!(origin, GreenOrigin::Computed);
        assert_eq!(
            first.to_bytes(),
            GreenFunctions::compute(&inputs).expect("truth").to_bytes()
        );
        assert!(path.is_file(), "a miss stores the entry");
        let stored = std::fs::read(&path).expect("read");
        let written = std::fs::metadata(&path)
            .and_then(|m| m.modified())
            .expect("mtime");
        std::thread::sleep(std::time::Duration::from_millis(20));
        let (second, origin) = store.green_from(&inputs).expect("hit");
        assert_eq!(origin, GreenOrigin::LocalCache);
        assert_eq!(second.to_bytes(), first.to_bytes());
        let after = std::fs::metadata(&path)
            .and_then(|m| m.modified())
            .expect("mtime");
        assert_eq!(after, written, "a hit must not rewrite the entry");
        std::fs::write(&path, &stored[..stored.len() / 2]).expect("truncate");
        let (third, origin) = store.green_from(&inputs).expect("recomputed");
        assert_eq!(origin, GreenOrigin::Computed);
        assert_eq!(third.to_bytes(), first.to_bytes());
        assert_eq!(std::fs::read(&path).expect("read"), stored);
        let mut other = inputs.clone();
        other.speed_m_per_s *= 1.5;
        assert_ne!(GreenFunctions::cache_key(&other), key);
    }

    /// Truth: `GreenFunctions::compute` and the budget's arithmetic. A memory hit
    /// needs no disk entry; the least recent entry beyond the budget is dropped and
    /// computed again; an entry alone above the budget is never kept.
    #[test]
    fn the_memory_tier_keeps_the_most_recent_entries_within_its_budget() {
        let dir = tempfile::tempdir().expect("tmp");
        let sc = weran::Scenario::default()
            .validate(&weran::RunLimits::default())
            .expect("default scenario is valid");
        let a = sc.green_inputs();
        let mut b = a.clone();
        b.speed_m_per_s *= 1.25;
        let truth_a = GreenFunctions::compute(&a).expect("truth");
        let one = truth_a.track().bytes();
        let clear_disk = || {
            for e in std::fs::read_dir(dir.path()).expect("dir") {
                std::fs::remove_file(e.expect("entry").path()).expect("rm");
            }
        };
        // Room for one entry of this size, not two.
        let store = GreenStore::disk(dir.path()).with_memory(one + one / 2);
        let (first, origin) = store.green_from(&a).expect("computed");
        assert_eq!(origin, GreenOrigin::Computed);
        clear_disk();
        let (hit, origin) = store.green_from(&a).expect("memory");
        assert_eq!(origin, GreenOrigin::LocalCache);
        assert_eq!(hit.to_bytes(), truth_a.to_bytes());
        assert_eq!(first.to_bytes(), truth_a.to_bytes());
        let (_, origin) = store.green_from(&b).expect("computed");
        assert_eq!(origin, GreenOrigin::Computed);
        clear_disk();
        let (_, origin) = store.green_from(&b).expect("memory");
        assert_eq!(origin, GreenOrigin::LocalCache, "b is the most recent");
        let (again, origin) = store.green_from(&a).expect("recomputed");
        assert_eq!(
            origin,
            GreenOrigin::Computed,
            "b pushed a out of the budget"
        );
        assert_eq!(again.to_bytes(), truth_a.to_bytes());

        let small = GreenStore::disk(dir.path()).with_memory(one - 1);
        small.green_from(&a).expect("from disk");
        clear_disk();
        let (_, origin) = small.green_from(&a).expect("computed");
        assert_eq!(
            origin,
            GreenOrigin::Computed,
            "above the budget, never kept"
        );
    }
}
