//! How many PATCH bodies the server receives at once, in all and per client address:
//! a PATCH holds a connection, a claim and a blob writer for as long as its body
//! streams, so slow clients could otherwise hold every one of them.

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::{Arc, Mutex};

use axum::extract::{ConnectInfo, FromRequestParts};
use axum::http::request::Parts;

/// The counts of PATCH bodies being received.
#[derive(Debug, Default)]
pub(crate) struct PatchAdmission {
    counts: Mutex<Counts>,
}

#[derive(Debug, Default)]
struct Counts {
    total: usize,
    per_client: HashMap<IpAddr, usize>,
}

/// Why a PATCH was not admitted.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum Refusal {
    /// The server receives its most PATCH bodies at once.
    Server { max: usize },
    /// This client address sends its most at once.
    Client { max: usize },
}

/// A PATCH admitted; its counts go when it drops.
#[derive(Debug)]
pub(crate) struct PatchPermit {
    admission: Arc<PatchAdmission>,
    client: Option<IpAddr>,
}

impl PatchAdmission {
    /// Admits one more PATCH from `client` (unknown when the router runs without a
    /// socket, as in tests) within `max_total` and `max_per_client` at once.
    pub(crate) fn admit(
        self: &Arc<Self>,
        client: Option<IpAddr>,
        max_total: usize,
        max_per_client: usize,
    ) -> Result<PatchPermit, Refusal> {
        let mut c = self.counts.lock().unwrap_or_else(|p| p.into_inner());
        if c.total >= max_total {
            return Err(Refusal::Server { max: max_total });
        }
        if let Some(ip) = client {
            let n = c.per_client.entry(ip).or_insert(0);
            if *n >= max_per_client {
                return Err(Refusal::Client {
                    max: max_per_client,
                });
            }
            *n += 1;
        }
        c.total += 1;
        Ok(PatchPermit {
            admission: Arc::clone(self),
            client,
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
        if let Some(ip) = self.client
            && let Some(n) = c.per_client.get_mut(&ip)
        {
            *n -= 1;
            if *n == 0 {
                c.per_client.remove(&ip);
            }
        }
    }
}

/// The peer's address of the connection, when the server runs on a socket
/// (`serve` records it); `None` in an in-process router.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ClientAddr(pub Option<IpAddr>);

impl<S: Send + Sync> FromRequestParts<S> for ClientAddr {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(ClientAddr(
            parts
                .extensions
                .get::<ConnectInfo<SocketAddr>>()
                .map(|ConnectInfo(a)| a.ip()),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The counts are exact under admission and release, per client and in all.
    #[test]
    fn permits_count_per_client_and_in_all() {
        let a = Arc::new(PatchAdmission::default());
        let (x, y) = (IpAddr::from([10, 0, 0, 1]), IpAddr::from([10, 0, 0, 2]));
        let p1 = a.admit(Some(x), 3, 2).expect("first");
        let p2 = a.admit(Some(x), 3, 2).expect("second");
        assert_eq!(
            a.admit(Some(x), 3, 2).map(|_| ()),
            Err(Refusal::Client { max: 2 })
        );
        let p3 = a.admit(Some(y), 3, 2).expect("other client");
        assert_eq!(
            a.admit(None, 3, 2).map(|_| ()),
            Err(Refusal::Server { max: 3 })
        );
        drop(p1);
        let p4 = a.admit(Some(x), 3, 2).expect("a slot came free");
        assert_eq!(a.in_flight(), 3);
        drop((p2, p3, p4));
        assert_eq!(a.in_flight(), 0);
        assert!(a.counts.lock().expect("lock").per_client.is_empty());
    }
}
