//! Tile latency with N concurrent clients (std only, built by `bench/ingest/run` with
//! `rustc -O`, so the client costs little CPU beside the server on a small machine).
//!
//! Usage: tile_load HOST:PORT URI_FILE CLIENTS TOKEN
//! Requests every URI of URI_FILE (one path a line) once with CLIENTS keep-alive
//! connections (default 16) — the uncached pass, tiles rendered on demand — then the
//! same URIs again (served from the cache), and prints p50/p95 of each pass.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// One keep-alive connection.
struct Conn {
    r: BufReader<TcpStream>,
    w: TcpStream,
    /// Sent as `Authorization: Bearer`.
    token: String,
}

impl Conn {
    fn open(addr: &str, token: &str) -> Self {
        let s = TcpStream::connect(addr).expect("connect");
        s.set_nodelay(true).expect("nodelay");
        Self {
            r: BufReader::new(s.try_clone().expect("clone socket")),
            w: s,
            token: token.to_owned(),
        }
    }

    /// GET `path`; returns the status after reading the whole body (Content-Length).
    fn get(&mut self, path: &str, body: &mut Vec<u8>) -> u16 {
        write!(
            self.w,
            "GET {path} HTTP/1.1\r\nHost: bench\r\nAuthorization: Bearer {}\r\n\r\n",
            self.token
        )
        .expect("send");
        let mut line = String::new();
        self.r.read_line(&mut line).expect("status line");
        let status = line
            .split_whitespace()
            .nth(1)
            .and_then(|c| c.parse().ok())
            .unwrap_or(0);
        let mut len = 0usize;
        loop {
            line.clear();
            self.r.read_line(&mut line).expect("header");
            let l = line.trim_end();
            if l.is_empty() {
                break;
            }
            if let Some((k, v)) = l.split_once(':')
                && k.eq_ignore_ascii_case("content-length")
            {
                len = v.trim().parse().expect("content-length");
            }
        }
        body.resize(len, 0);
        self.r.read_exact(body).expect("body");
        status
    }
}

/// Runs every URI once over `clients` connections; returns the sorted latencies, s.
fn pass(addr: &str, token: &str, uris: &Arc<Vec<String>>, clients: usize) -> Vec<f64> {
    let next = Arc::new(AtomicUsize::new(0));
    let lat = Arc::new(Mutex::new(Vec::with_capacity(uris.len())));
    let threads: Vec<_> = (0..clients)
        .map(|_| {
            let (addr, token) = (addr.to_owned(), token.to_owned());
            let (uris, next, lat) = (uris.clone(), next.clone(), lat.clone());
            std::thread::spawn(move || {
                let mut c = Conn::open(&addr, &token);
                let mut body = Vec::new();
                let mut mine = Vec::new();
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(u) = uris.get(i) else { break };
                    let t = Instant::now();
                    let st = c.get(u, &mut body);
                    mine.push(t.elapsed().as_secs_f64());
                    assert_eq!(st, 200, "{u}");
                }
                lat.lock().expect("latencies").extend(mine);
            })
        })
        .collect();
    for t in threads {
        t.join().expect("client thread");
    }
    let mut v = std::mem::take(&mut *lat.lock().expect("latencies"));
    v.sort_by(f64::total_cmp);
    v
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 5 {
        eprintln!("usage: tile_load HOST:PORT URI_FILE CLIENTS TOKEN");
        std::process::exit(2);
    }
    let clients: usize = args[3].parse().expect("CLIENTS");
    let uris: Vec<String> = std::fs::read_to_string(&args[2])
        .expect("URI file")
        .lines()
        .filter(|l| !l.is_empty())
        .map(str::to_owned)
        .collect();
    let uris = Arc::new(uris);
    let q = |v: &[f64], p: f64| v[((v.len() - 1) as f64 * p) as usize] * 1e3;
    for (name, target) in [("uncached", 20.0), ("cached:  ", 2.0)] {
        let t = Instant::now();
        let v = pass(&args[1], &args[4], &uris, clients);
        let wall = t.elapsed().as_secs_f64();
        println!(
            "tiles {name} {} requests, {clients} clients (Rust client): p50 {:.2} ms, p95 {:.2} ms, {:.0} req/s (target p95 <= {target} ms)",
            v.len(),
            q(&v, 0.5),
            q(&v, 0.95),
            v.len() as f64 / wall
        );
    }
}
