//! Failed authentications per client address: a token bucket of `burst` failures
//! refilled at one per `refill`. While an address has none left, its requests that
//! carry credentials are answered 429 before any lookup, so guessing costs the guesser
//! time and the database nothing.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Addresses tracked at most; past it, those owed nothing are forgotten first.
const MAX_ADDRESSES: usize = 100_000;

/// How many failures an address may have, and how fast they are forgiven.
#[derive(Debug, Clone, Copy)]
pub struct ThrottlePolicy {
    pub burst: u32,
    pub refill: Duration,
}

impl Default for ThrottlePolicy {
    /// 10 failures at once, then one per 6 s (10 per minute): a person who mistypes
    /// is never slowed; a guesser gets 14 400 tries a day against a 256-bit secret.
    fn default() -> Self {
        Self {
            burst: 10,
            refill: Duration::from_secs(6),
        }
    }
}

#[derive(Debug, Default)]
pub(crate) struct FailedAuth {
    buckets: Mutex<HashMap<Option<IpAddr>, Bucket>>,
}

#[derive(Debug, Clone, Copy)]
struct Bucket {
    /// Failures still allowed (fractional while refilling).
    left: f64,
    at: Instant,
}

impl Bucket {
    fn refilled(self, p: ThrottlePolicy, now: Instant) -> Bucket {
        let gained = now.duration_since(self.at).as_secs_f64() / p.refill.as_secs_f64();
        Bucket {
            left: (self.left + gained).min(f64::from(p.burst)),
            at: now,
        }
    }
}

impl FailedAuth {
    /// `Err(wait)` while `client` has no failure left: how long until it has one.
    pub(crate) fn check(&self, p: ThrottlePolicy, client: Option<IpAddr>) -> Result<(), Duration> {
        let now = Instant::now();
        let buckets = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        let Some(b) = buckets.get(&client) else {
            return Ok(());
        };
        let b = b.refilled(p, now);
        if b.left >= 1.0 {
            Ok(())
        } else {
            Err(p.refill.mul_f64(1.0 - b.left))
        }
    }

    /// Counts one failure of `client`.
    pub(crate) fn fail(&self, p: ThrottlePolicy, client: Option<IpAddr>) {
        let now = Instant::now();
        let mut buckets = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        if buckets.len() >= MAX_ADDRESSES && !buckets.contains_key(&client) {
            let full = f64::from(p.burst);
            buckets.retain(|_, b| b.refilled(p, now).left < full);
            if buckets.len() >= MAX_ADDRESSES {
                // Memory stays bounded: a flood from more addresses than this is
                // forgiven rather than remembered.
                buckets.clear();
            }
        }
        let b = buckets.entry(client).or_insert(Bucket {
            left: f64::from(p.burst),
            at: now,
        });
        let mut next = b.refilled(p, now);
        next.left = (next.left - 1.0).max(0.0);
        *b = next;
    }

    #[cfg(test)]
    fn tracked(&self) -> usize {
        self.buckets.lock().map_or(0, |b| b.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `burst` failures pass, the next is refused for about one refill period, and a
    /// period later one more is allowed; other addresses are not affected.
    #[test]
    fn failures_are_limited_per_address_and_forgiven_over_time() {
        let p = ThrottlePolicy {
            burst: 3,
            refill: Duration::from_millis(200),
        };
        let t = FailedAuth::default();
        let a = Some(IpAddr::from([10, 0, 0, 1]));
        let b = Some(IpAddr::from([10, 0, 0, 2]));
        for _ in 0..3 {
            assert!(t.check(p, a).is_ok());
            t.fail(p, a);
        }
        let wait = t.check(p, a).expect_err("throttled");
        assert!(
            wait <= p.refill && wait > Duration::from_millis(150),
            "{wait:?}"
        );
        assert!(t.check(p, b).is_ok(), "another address");
        std::thread::sleep(p.refill + Duration::from_millis(20));
        assert!(t.check(p, a).is_ok(), "one failure forgiven");
        t.fail(p, a);
        assert!(t.check(p, a).is_err(), "and spent again");
    }

    /// The map never holds more than its bound.
    #[test]
    fn the_addresses_tracked_are_bounded() {
        let p = ThrottlePolicy::default();
        let t = FailedAuth::default();
        for i in 0..(MAX_ADDRESSES as u32 + 10) {
            t.fail(p, Some(IpAddr::from(i.to_be_bytes())));
        }
        assert!(t.tracked() <= MAX_ADDRESSES, "{}", t.tracked());
    }
}
