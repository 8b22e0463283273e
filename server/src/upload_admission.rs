//! How many PATCH bodies the server receives at once, in all and per API token: a
//! PATCH holds a connection, a claim and a blob writer for as long as its body
//! streams, so slow clients could otherwise hold every one of them. Per token, not
//! per address: the depots behind one NAT or proxy do not share a limit, and a token
//! used from many addresses does not multiply it.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// The counts of PATCH bodies being received.
#[derive(Debug, Default)]
pub(crate) struct PatchAdmission {
    counts: Mutex<Counts>,
}

#[derive(Debug, Default)]
struct Counts {
    total: usize,
    per_token: HashMap<i64, usize>,
}

/// Why a PATCH was not admitted.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum Refusal {
    /// The server receives its most PATCH bodies at once.
    Server { max: usize },
    /// This token sends its most at once.
    Token { max: usize },
}

/// A PATCH admitted; its counts go when it drops.
#[derive(Debug)]
pub(crate) struct PatchPermit {
    admission: Arc<PatchAdmission>,
    token_id: i64,
}

impl PatchAdmission {
    /// Admits one more PATCH of token `token_id` within `max_total` and
    /// `max_per_token` at once.
    pub(crate) fn admit(
        self: &Arc<Self>,
        token_id: i64,
        max_total: usize,
        max_per_token: usize,
    ) -> Result<PatchPermit, Refusal> {
        let mut c = self.counts.lock().unwrap_or_else(|p| p.into_inner());
        if c.total >= max_total {
            return Err(Refusal::Server { max: max_total });
        }
        let n = c.per_token.entry(token_id).or_insert(0);
        if *n >= max_per_token {
            return Err(Refusal::Token { max: max_per_token });
        }
        *n += 1;
        c.total += 1;
        Ok(PatchPermit {
            admission: Arc::clone(self),
            token_id,
        })
    }

    /// PATCH bodies being received now.
    #[cfg(test)]
    pub(crate) fn in_flight(&self) -> usize {
        self.counts.lock().map_or(0, |c| c.total)
    }
}

impl Drop for PatchPermit {
    fn drop(&mut self) {
        let mut c = self
            .admission
            .counts
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        c.total = c.total.saturating_sub(1);
        if let Some(n) = c.per_token.get_mut(&self.token_id) {
            *n -= 1;
            if *n == 0 {
                c.per_token.remove(&self.token_id);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The counts are exact under admission and release, per token and in all.
    #[test]
    fn permits_count_per_token_and_in_all() {
        let a = Arc::new(PatchAdmission::default());
        let (x, y, z) = (1, 2, 3);
        let p1 = a.admit(x, 3, 2).expect("first");
        let p2 = a.admit(x, 3, 2).expect("second");
        assert_eq!(a.admit(x, 3, 2).map(|_| ()), Err(Refusal::Token { max: 2 }));
        let p3 = a.admit(y, 3, 2).expect("other token");
        assert_eq!(
            a.admit(z, 3, 2).map(|_| ()),
            Err(Refusal::Server { max: 3 })
        );
        drop(p1);
        let p4 = a.admit(x, 3, 2).expect("a slot came free");
        assert_eq!(a.in_flight(), 3);
        drop((p2, p3, p4));
        assert_eq!(a.in_flight(), 0);
        assert!(a.counts.lock().expect("lock").per_token.is_empty());
    }
}
