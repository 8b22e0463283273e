//! How long an ingest follows an open bundle. Following holds a worker slot while the
//! client uploads; a client that trickles bytes (one every stall time) would hold it
//! until its uploads expire (72 h). So besides the stall time, the bundle must take
//! bytes at a minimum rate over each window, and following ends at a deadline. Giving
//! up costs nothing but time: the ingest keeps nothing, and the seal queues one that
//! reads the uploads whole.

use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The limits of following an open bundle.
#[derive(Debug, Clone, Copy)]
pub struct FollowPolicy {
    /// No new byte for this long: give up.
    pub stall: Duration,
    /// Each window of this length, the bundle receives at least
    /// `min_rate_bytes_per_s × window`.
    pub rate_window: Duration,
    pub min_rate_bytes_per_s: u64,
    /// Followed this long at most in all.
    pub deadline: Duration,
}

impl Default for FollowPolicy {
    /// A 40 s stall (longer than the depot CLI's first four retries, 2, 4, 8 and 16 s
    /// apart, so a dropped connection that comes back soon is still followed); 32 KiB/s
    /// over 2-minute windows (a GSM link does about 30 KiB/s and the CLI's retries fit
    /// in one window); 6 h in all (a 64 GiB tar is never followed, and 6 h of a
    /// 6-channel 20 kHz recording is 3.5 GB, 26 min at 20 Mbit/s).
    fn default() -> Self {
        Self {
            stall: Duration::from_secs(40),
            rate_window: Duration::from_secs(120),
            min_rate_bytes_per_s: 32 << 10,
            deadline: Duration::from_secs(6 * 3600),
        }
    }
}

/// The pace of one followed bundle, shared by its readers and the wait for its seal.
#[derive(Debug)]
pub(super) struct Pace {
    policy: FollowPolicy,
    started: Instant,
    /// The current window's start and the bundle's received bytes then.
    window: Mutex<(Instant, i64)>,
}

impl Pace {
    /// Following starts now, with `received` bytes of the bundle stored.
    pub(super) fn new(policy: FollowPolicy, received: i64) -> Self {
        let now = Instant::now();
        Self {
            policy,
            started: now,
            window: Mutex::new((now, received)),
        }
    }

    pub(super) fn stall(&self) -> Duration {
        self.policy.stall
    }

    /// Whether [`Pace::check`] has something to decide (a window ended, or the
    /// deadline passed); cheap, so the bundle's bytes are counted only then.
    pub(super) fn due(&self) -> bool {
        let start = self.window.lock().map_or(self.started, |w| w.0);
        start.elapsed() >= self.policy.rate_window || self.started.elapsed() >= self.policy.deadline
    }

    /// `Err(why)` when following should end, given the bundle's `received` bytes now;
    /// otherwise a new window starts if the last one ended.
    pub(super) fn check(&self, received: i64) -> Result<(), String> {
        if self.started.elapsed() >= self.policy.deadline {
            return Err(format!(
                "followed for the longest an open bundle is, {:?}",
                self.policy.deadline
            ));
        }
        let mut w = self.window.lock().unwrap_or_else(|p| p.into_inner());
        let elapsed = w.0.elapsed();
        if elapsed < self.policy.rate_window {
            return Ok(());
        }
        let got = u64::try_from(received - w.1).unwrap_or(0);
        let want = self.policy.min_rate_bytes_per_s as f64 * elapsed.as_secs_f64();
        if (got as f64) < want {
            return Err(format!(
                "the bundle took {got} bytes in {elapsed:.1?}, less than {} bytes/s",
                self.policy.min_rate_bytes_per_s
            ));
        }
        *w = (Instant::now(), received);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy(window_ms: u64, rate: u64, deadline_ms: u64) -> FollowPolicy {
        FollowPolicy {
            stall: Duration::from_secs(40),
            rate_window: Duration::from_millis(window_ms),
            min_rate_bytes_per_s: rate,
            deadline: Duration::from_millis(deadline_ms),
        }
    }

    /// Within a window nothing is decided; at its end the bytes that came decide; past
    /// the deadline following ends whatever the rate.
    #[test]
    fn the_rate_is_judged_per_window_and_the_deadline_ends_following() {
        let p = Pace::new(policy(50, 10_000, 60_000), 0);
        assert!(!p.due());
        assert_eq!(p.check(0), Ok(()), "mid-window");
        std::thread::sleep(Duration::from_millis(60));
        assert!(p.due());
        // 60 ms at 10 kB/s wants 600 bytes: 10 000 pass and open a new window.
        assert_eq!(p.check(10_000), Ok(()));
        assert!(!p.due());
        std::thread::sleep(Duration::from_millis(60));
        let why = p.check(10_100).expect_err("100 bytes in 60 ms is too slow");
        assert!(why.contains("100 bytes"), "{why}");

        let p = Pace::new(policy(10_000, 0, 30), 0);
        std::thread::sleep(Duration::from_millis(40));
        assert!(p.due());
        assert!(p.check(1 << 30).expect_err("deadline").contains("longest"));
    }
}
