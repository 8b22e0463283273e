//! Credentials that authenticated, remembered for a moment: a page's tile requests, a
//! client's polling, carry the same secret many times a second, and a database lookup
//! each cost more than the tile (the cached tile's p95 went from ~1 ms to ~8 ms).
//! An entry lives [`REMEMBER`] at most, and never past the token's or session's own
//! expiry. A revocation or a log-out on this server forgets its entries at once; one
//! made elsewhere (another server, `squatwatch token revoke`) holds within
//! [`REMEMBER`]. Failures are never remembered (the throttle counts them).

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use chrono::{DateTime, Utc};

use super::Caller;

/// How long a success is remembered.
pub const REMEMBER: Duration = Duration::from_secs(2);
/// Entries at most; past it, the expired go, and if none has, all.
const MAX_ENTRIES: usize = 10_000;

#[derive(Debug, Clone)]
pub(crate) struct Remembered {
    pub caller: Caller,
    /// A session's CSRF token digest.
    pub csrf_sha256: Option<[u8; 32]>,
}

#[derive(Debug, Default)]
pub(crate) struct RememberedCredentials {
    entries: Mutex<HashMap<[u8; 32], (Instant, Remembered)>>,
}

impl RememberedCredentials {
    /// What authenticated with the secret of digest `secret_sha256`, if still fresh.
    pub(crate) fn get(&self, secret_sha256: &[u8; 32]) -> Option<Remembered> {
        let e = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        e.get(secret_sha256)
            .filter(|(until, _)| Instant::now() < *until)
            .map(|(_, r)| r.clone())
    }

    /// Remembers a success until [`REMEMBER`] from now or `expires_at`, if sooner.
    pub(crate) fn put(
        &self,
        secret_sha256: [u8; 32],
        r: Remembered,
        expires_at: Option<DateTime<Utc>>,
    ) {
        let now = Instant::now();
        let left = expires_at
            .and_then(|t| (t - Utc::now()).to_std().ok())
            .map_or(REMEMBER, |d| d.min(REMEMBER));
        let mut e = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        if e.len() >= MAX_ENTRIES {
            e.retain(|_, (until, _)| now < *until);
            if e.len() >= MAX_ENTRIES {
                e.clear();
            }
        }
        e.insert(secret_sha256, (now + left, r));
    }

    /// Forgets every entry of token `token_id` (revoked here).
    pub(crate) fn forget_token(&self, token_id: i64) {
        let mut e = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        e.retain(|_, (_, r)| r.caller.token_id != token_id);
    }

    /// Forgets session `session_id` (logged out here).
    pub(crate) fn forget_session(&self, session_id: i64) {
        let mut e = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        e.retain(|_, (_, r)| r.caller.session_id != Some(session_id));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use db::tokens::Role;

    fn caller(token_id: i64, session_id: Option<i64>) -> Remembered {
        Remembered {
            caller: Caller {
                token_id,
                label: "t".into(),
                role: Role::Viewer,
                session_id,
                session_expires_at: None,
            },
            csrf_sha256: None,
        }
    }

    /// An entry is given back until its own expiry (sooner than REMEMBER here), and
    /// forgotten by its token or its session; the map stays bounded.
    #[test]
    fn entries_expire_and_are_forgotten_by_token_or_session() {
        let m = RememberedCredentials::default();
        let soon = Utc::now() + chrono::Duration::milliseconds(60);
        m.put([1; 32], caller(1, None), Some(soon));
        m.put([2; 32], caller(2, Some(20)), None);
        m.put([3; 32], caller(2, Some(21)), None);
        assert_eq!(m.get(&[1; 32]).map(|r| r.caller.token_id), Some(1));
        std::thread::sleep(Duration::from_millis(90));
        assert!(m.get(&[1; 32]).is_none(), "past its token's expiry");
        m.forget_session(20);
        assert!(m.get(&[2; 32]).is_none());
        assert!(m.get(&[3; 32]).is_some());
        m.forget_token(2);
        assert!(m.get(&[3; 32]).is_none());
        for i in 0..(MAX_ENTRIES + 5) {
            let mut k = [0u8; 32];
            k[..8].copy_from_slice(&(i as u64).to_le_bytes());
            m.put(k, caller(5, None), None);
        }
        assert!(m.entries.lock().map_or(0, |e| e.len()) <= MAX_ENTRIES);
    }
}
