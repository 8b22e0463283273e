//! Green's functions by tiers: this machine's disk cache, then the store every worker
//! shares (the blob store, `green/<key>.green`), then a computation, whose result is
//! put in both. Keys are `weran::GreenFunctions::cache_key` of the inputs. On the
//! shared tier one computation per key: whoever misses takes a PostgreSQL advisory lock
//! on the key and looks again before computing, so workers on many machines starting
//! the same study pay once, and the others read what it put.

use std::path::{Path, PathBuf};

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

/// Green's functions from the disk cache, the shared store (when given) or computed.
#[derive(Debug, Clone)]
pub struct GreenStore {
    disk: Option<PathBuf>,
    shared: Option<Shared>,
}

impl GreenStore {
    /// This machine's disk cache in `dir` only (the CLI).
    pub fn disk(dir: impl Into<PathBuf>) -> Self {
        GreenStore {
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
            disk: dir,
            shared: Some(Shared { blobs, pool, rt }),
        }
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
        if let Some(g) = self.disk.as_deref().and_then(|d| read_disk(d, &key)) {
            return Ok((g, GreenOrigin::LocalCache));
        }
        let (g, origin) = match &self.shared {
            Some(s) => s.rt.block_on(s.fetch(&key, inputs))?,
            None => (GreenFunctions::compute(inputs)?, GreenOrigin::Computed),
        };
        if let Some(d) = &self.disk {
            write_disk(d, &key, &g);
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
}
