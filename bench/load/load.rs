//! Load benchmark client (std only, built by `bench/load/run` with `rustc -O`, so the
//! client costs little CPU beside the server on a small machine).
//!
//! Usage: load HOST:PORT [--uploaders N] [--slow N] [--trickle-s S] [--addrs one|split|each]
//!                       [--server-pid PID] [--log FILE] [--deadline-s S] [--probe-ms MS]
//!                       [--wav-s S] [--channels N] [--slow-mib N] [--slow-rate B] [--seed 1|0]
//!
//! All at once, on loopback:
//! * N uploader threads (default 200), each with its own small valid `smw-trip/1`
//!   bundle (trip.json, position.csv, one int16 `aba.wav` of 2 s x 6 channels at
//!   20 kHz; each bundle differs: trip time, notes, km, samples). Each creates its
//!   three tus uploads, PATCHes every file whole (`Expect: 100-continue`, so a 429 is
//!   answered before the body is sent), honours `Retry-After` on 429/503, resumes
//!   from `HEAD` after a 409 or a broken connection, creates the bundle with its own
//!   SHA-256s and polls it until it is final.
//! * slow threads (default 50): each creates a 4 MiB upload `aba-slowNN.wav` and
//!   trickles it in one PATCH at 1 KiB/s until the end of the trickle window
//!   (default 90 s); when the server cuts a PATCH (below 16 KiB/s after 60 s) or
//!   answers 429, the outcome is recorded and the client starts again from the kept
//!   offset. At the end it closes its PATCH, asks HEAD for the kept offset (the bytes
//!   sent should all be kept) and deletes the upload.
//! * a probe thread: `GET /livez` and a spectrogram tile every `--probe-ms` (50 ms):
//!   in turn the same tile (cached), a tile of a trip of this run not asked before
//!   (rendered from its stored pyramid) or a new `band` (rendered). Its base trip is a
//!   seed bundle's, uploaded and ingested before the load starts (`--seed 0`: none;
//!   then the tiles start with the first trip this run accepted), so that the tiles
//!   are measured during the whole run, also while no uploader gets through.
//! At the end: the trip catalogue (every bundle a trip, exactly once), the server's
//! own HTTP counts (`/metrics`), its log (panics, errors), the peak RSS (VmHWM) of the
//! server (`--server-pid`) and its worker processes, and a table of figures beside
//! their targets.
//!
//! `--addrs`: `one` (default) sends everything from 127.0.0.1, as from one site behind
//! one address, so the server's per-address PATCH limit (16) is shared by all; `split`
//! sends the slow clients from 127.0.0.2; `each` gives every client its own loopback
//! address (127.1.x.y uploaders, 127.2.x.y slow clients).

use std::collections::{BTreeMap, HashSet};
use std::io::{self, BufRead, BufReader, Read, Write};
use std::net::{Ipv4Addr, SocketAddrV4, TcpStream};
use std::os::fd::FromRawFd;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

// ---------------------------------------------------------------- options

#[derive(Clone, Copy, PartialEq, Debug)]
enum AddrMode {
    One,
    Split,
    Each,
}

#[derive(Clone, Debug)]
struct Opts {
    addr: SocketAddrV4,
    uploaders: usize,
    slow: usize,
    trickle_s: f64,
    addrs: AddrMode,
    server_pid: Option<u32>,
    log: Option<String>,
    deadline_s: f64,
    probe_ms: u64,
    wav_s: f64,
    channels: usize,
    slow_bytes: u64,
    slow_rate: usize,
    seed: bool,
    /// An admin token: it makes every client an uploader token of its own (as every
    /// depot has), and reads the catalogue.
    admin_token: String,
}

fn usage() -> ! {
    eprintln!(
        "usage: load HOST:PORT [--uploaders N] [--slow N] [--trickle-s S] [--addrs one|split|each] \
         [--server-pid PID] [--log FILE] [--deadline-s S] [--probe-ms MS] [--wav-s S] \
         [--channels N] [--slow-mib N] [--slow-rate BYTES_PER_S] [--seed 1|0]"
    );
    std::process::exit(2);
}

fn parse_opts() -> Opts {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.is_empty() || args[0].starts_with('-') {
        usage();
    }
    let addr: SocketAddrV4 = args[0].parse().unwrap_or_else(|_| usage());
    let mut o = Opts {
        addr,
        uploaders: 200,
        slow: 50,
        trickle_s: 90.0,
        addrs: AddrMode::One,
        server_pid: None,
        log: None,
        deadline_s: 280.0,
        probe_ms: 50,
        wav_s: 2.0,
        channels: 6,
        slow_bytes: 4 << 20,
        slow_rate: 1024,
        seed: true,
        admin_token: String::new(),
    };
    let mut i = 1;
    while i < args.len() {
        let v = args.get(i + 1).cloned().unwrap_or_else(|| usage());
        let num = |v: &str| -> f64 { v.parse().unwrap_or_else(|_| usage()) };
        match args[i].as_str() {
            "--uploaders" => o.uploaders = num(&v) as usize,
            "--slow" => o.slow = num(&v) as usize,
            "--trickle-s" => o.trickle_s = num(&v),
            "--addrs" => {
                o.addrs = match v.as_str() {
                    "one" => AddrMode::One,
                    "split" => AddrMode::Split,
                    "each" => AddrMode::Each,
                    _ => usage(),
                }
            }
            "--server-pid" => o.server_pid = Some(num(&v) as u32),
            "--log" => o.log = Some(v),
            "--deadline-s" => o.deadline_s = num(&v),
            "--probe-ms" => o.probe_ms = num(&v) as u64,
            "--wav-s" => o.wav_s = num(&v),
            "--channels" => o.channels = (num(&v) as usize).clamp(1, 6),
            "--slow-mib" => o.slow_bytes = (num(&v) * 1048576.0) as u64,
            "--slow-rate" => o.slow_rate = (num(&v) as usize).max(1),
            "--seed" => o.seed = num(&v) != 0.0,
            "--admin-token" => o.admin_token = v,
            _ => usage(),
        }
        i += 2;
    }
    o
}

/// The source address of a client (`None`: the kernel's choice, 127.0.0.1).
fn source(mode: AddrMode, slow: bool, i: usize) -> Option<Ipv4Addr> {
    match (mode, slow) {
        (AddrMode::One, _) | (AddrMode::Split, false) => None,
        (AddrMode::Split, true) => Some(Ipv4Addr::new(127, 0, 0, 2)),
        (AddrMode::Each, s) => Some(Ipv4Addr::new(
            127,
            if s { 2 } else { 1 },
            (i / 250) as u8,
            (i % 250 + 1) as u8,
        )),
    }
}

// ---------------------------------------------------------------- small tools

/// xorshift64*: jitter and sample noise.
struct Rng(u64);
impl Rng {
    fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// Uniform in [0, 1).
    fn f64(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn sha256(data: &[u8]) -> [u8; 32] {
    const K: [u32; 64] = [
        0x428a2f98, 0x71374491, 0xb5c0fbcf, 0xe9b5dba5, 0x3956c25b, 0x59f111f1, 0x923f82a4,
        0xab1c5ed5, 0xd807aa98, 0x12835b01, 0x243185be, 0x550c7dc3, 0x72be5d74, 0x80deb1fe,
        0x9bdc06a7, 0xc19bf174, 0xe49b69c1, 0xefbe4786, 0x0fc19dc6, 0x240ca1cc, 0x2de92c6f,
        0x4a7484aa, 0x5cb0a9dc, 0x76f988da, 0x983e5152, 0xa831c66d, 0xb00327c8, 0xbf597fc7,
        0xc6e00bf3, 0xd5a79147, 0x06ca6351, 0x14292967, 0x27b70a85, 0x2e1b2138, 0x4d2c6dfc,
        0x53380d13, 0x650a7354, 0x766a0abb, 0x81c2c92e, 0x92722c85, 0xa2bfe8a1, 0xa81a664b,
        0xc24b8b70, 0xc76c51a3, 0xd192e819, 0xd6990624, 0xf40e3585, 0x106aa070, 0x19a4c116,
        0x1e376c08, 0x2748774c, 0x34b0bcb5, 0x391c0cb3, 0x4ed8aa4a, 0x5b9cca4f, 0x682e6ff3,
        0x748f82ee, 0x78a5636f, 0x84c87814, 0x8cc70208, 0x90befffa, 0xa4506ceb, 0xbef9a3f7,
        0xc67178f2,
    ];
    let mut h: [u32; 8] = [
        0x6a09e667, 0xbb67ae85, 0x3c6ef372, 0xa54ff53a, 0x510e527f, 0x9b05688c, 0x1f83d9ab,
        0x5be0cd19,
    ];
    let mut tail = data[data.len() / 64 * 64..].to_vec();
    tail.push(0x80);
    while tail.len() % 64 != 56 {
        tail.push(0);
    }
    tail.extend_from_slice(&((data.len() as u64) * 8).to_be_bytes());
    let blocks = data[..data.len() / 64 * 64].chunks(64).chain(tail.chunks(64));
    for block in blocks {
        let mut w = [0u32; 64];
        for t in 0..16 {
            w[t] = u32::from_be_bytes([block[4 * t], block[4 * t + 1], block[4 * t + 2], block[4 * t + 3]]);
        }
        for t in 16..64 {
            let s0 = w[t - 15].rotate_right(7) ^ w[t - 15].rotate_right(18) ^ (w[t - 15] >> 3);
            let s1 = w[t - 2].rotate_right(17) ^ w[t - 2].rotate_right(19) ^ (w[t - 2] >> 10);
            w[t] = w[t - 16].wrapping_add(s0).wrapping_add(w[t - 7]).wrapping_add(s1);
        }
        let [mut a, mut b, mut c, mut d, mut e, mut f, mut g, mut hh] = h;
        for t in 0..64 {
            let s1 = e.rotate_right(6) ^ e.rotate_right(11) ^ e.rotate_right(25);
            let ch = (e & f) ^ (!e & g);
            let t1 = hh.wrapping_add(s1).wrapping_add(ch).wrapping_add(K[t]).wrapping_add(w[t]);
            let s0 = a.rotate_right(2) ^ a.rotate_right(13) ^ a.rotate_right(22);
            let maj = (a & b) ^ (a & c) ^ (b & c);
            let t2 = s0.wrapping_add(maj);
            hh = g;
            g = f;
            f = e;
            e = d.wrapping_add(t1);
            d = c;
            c = b;
            b = a;
            a = t1.wrapping_add(t2);
        }
        for (x, y) in h.iter_mut().zip([a, b, c, d, e, f, g, hh]) {
            *x = x.wrapping_add(y);
        }
    }
    let mut out = [0u8; 32];
    for (i, v) in h.iter().enumerate() {
        out[4 * i..4 * i + 4].copy_from_slice(&v.to_be_bytes());
    }
    out
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn base64(b: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::new();
    for c in b.chunks(3) {
        let n = (u32::from(c[0]) << 16)
            | (u32::from(*c.get(1).unwrap_or(&0)) << 8)
            | u32::from(*c.get(2).unwrap_or(&0));
        s.push(A[(n >> 18) as usize & 63] as char);
        s.push(A[(n >> 12) as usize & 63] as char);
        s.push(if c.len() > 1 { A[(n >> 6) as usize & 63] as char } else { '=' });
        s.push(if c.len() > 2 { A[n as usize & 63] as char } else { '=' });
    }
    s
}

/// Minimal JSON value and parser (the server's answers).
#[derive(Debug, Clone)]
enum J {
    Null,
    Bool(bool),
    Num(f64),
    Str(String),
    Arr(Vec<J>),
    Obj(Vec<(String, J)>),
}

impl J {
    fn get(&self, k: &str) -> Option<&J> {
        match self {
            J::Obj(m) => m.iter().find(|(x, _)| x == k).map(|(_, v)| v),
            _ => None,
        }
    }
    fn str(&self) -> Option<&str> {
        match self {
            J::Str(s) => Some(s),
            _ => None,
        }
    }
    fn i64(&self) -> Option<i64> {
        match self {
            J::Num(n) => Some(*n as i64),
            _ => None,
        }
    }
    fn arr(&self) -> &[J] {
        match self {
            J::Arr(a) => a,
            _ => &[],
        }
    }
    #[allow(dead_code)]
    fn is_null(&self) -> bool {
        matches!(self, J::Null | J::Bool(false))
    }
}

fn json(s: &[u8]) -> Result<J, String> {
    struct P<'a> {
        s: &'a [u8],
        i: usize,
    }
    impl P<'_> {
        fn ws(&mut self) {
            while self.i < self.s.len() && self.s[self.i].is_ascii_whitespace() {
                self.i += 1;
            }
        }
        fn lit(&mut self, l: &str, v: J) -> Result<J, String> {
            if self.s[self.i..].starts_with(l.as_bytes()) {
                self.i += l.len();
                Ok(v)
            } else {
                Err(format!("bad literal at {}", self.i))
            }
        }
        fn val(&mut self) -> Result<J, String> {
            self.ws();
            match self.s.get(self.i) {
                None => Err("unexpected end".into()),
                Some(b'n') => self.lit("null", J::Null),
                Some(b't') => self.lit("true", J::Bool(true)),
                Some(b'f') => self.lit("false", J::Bool(false)),
                Some(b'"') => self.string().map(J::Str),
                Some(b'[') => {
                    self.i += 1;
                    let mut a = Vec::new();
                    self.ws();
                    if self.s.get(self.i) == Some(&b']') {
                        self.i += 1;
                        return Ok(J::Arr(a));
                    }
                    loop {
                        a.push(self.val()?);
                        self.ws();
                        match self.s.get(self.i) {
                            Some(b',') => self.i += 1,
                            Some(b']') => {
                                self.i += 1;
                                return Ok(J::Arr(a));
                            }
                            _ => return Err(format!("bad array at {}", self.i)),
                        }
                    }
                }
                Some(b'{') => {
                    self.i += 1;
                    let mut m = Vec::new();
                    self.ws();
                    if self.s.get(self.i) == Some(&b'}') {
                        self.i += 1;
                        return Ok(J::Obj(m));
                    }
                    loop {
                        self.ws();
                        let k = self.string()?;
                        self.ws();
                        if self.s.get(self.i) != Some(&b':') {
                            return Err(format!("expected : at {}", self.i));
                        }
                        self.i += 1;
                        m.push((k, self.val()?));
                        self.ws();
                        match self.s.get(self.i) {
                            Some(b',') => self.i += 1,
                            Some(b'}') => {
                                self.i += 1;
                                return Ok(J::Obj(m));
                            }
                            _ => return Err(format!("bad object at {}", self.i)),
                        }
                    }
                }
                Some(_) => {
                    let st = self.i;
                    while self.i < self.s.len() && b"+-0123456789.eE".contains(&self.s[self.i]) {
                        self.i += 1;
                    }
                    std::str::from_utf8(&self.s[st..self.i])
                        .ok()
                        .and_then(|t| t.parse().ok())
                        .map(J::Num)
                        .ok_or_else(|| format!("bad number at {st}"))
                }
            }
        }
        fn string(&mut self) -> Result<String, String> {
            if self.s.get(self.i) != Some(&b'"') {
                return Err(format!("expected string at {}", self.i));
            }
            self.i += 1;
            let mut out = Vec::new();
            loop {
                let c = *self.s.get(self.i).ok_or("unterminated string")?;
                self.i += 1;
                match c {
                    b'"' => return Ok(String::from_utf8_lossy(&out).into_owned()),
                    b'\\' => {
                        let e = *self.s.get(self.i).ok_or("bad escape")?;
                        self.i += 1;
                        let ch = match e {
                            b'n' => '\n',
                            b't' => '\t',
                            b'r' => '\r',
                            b'b' => '\u{8}',
                            b'f' => '\u{c}',
                            b'u' => {
                                let h = std::str::from_utf8(self.s.get(self.i..self.i + 4).ok_or("bad \\u")?)
                                    .ok()
                                    .and_then(|h| u32::from_str_radix(h, 16).ok())
                                    .ok_or("bad \\u")?;
                                self.i += 4;
                                char::from_u32(h).unwrap_or('\u{fffd}')
                            }
                            other => other as char,
                        };
                        let mut b = [0u8; 4];
                        out.extend_from_slice(ch.encode_utf8(&mut b).as_bytes());
                    }
                    _ => out.push(c),
                }
            }
        }
    }
    let mut p = P { s, i: 0 };
    p.val()
}

/// p-quantile (0..=1) of sorted values.
fn q(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v[(((v.len() - 1) as f64) * p).round() as usize]
}

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(f64::total_cmp);
    v
}

/// "p50 a ms, p95 b ms, max c ms (n)" of latencies in seconds.
fn lat_line(v: &[f64]) -> String {
    let v = sorted(v.to_vec());
    if v.is_empty() {
        return "no samples".into();
    }
    format!(
        "p50 {:.1} ms, p95 {:.1} ms, max {:.1} ms (n {})",
        q(&v, 0.5) * 1e3,
        q(&v, 0.95) * 1e3,
        v[v.len() - 1] * 1e3,
        v.len()
    )
}

// ---------------------------------------------------------------- HTTP/1.1 client

#[repr(C)]
struct SockaddrIn {
    family: u16,
    port: u16,
    addr: [u8; 4],
    zero: [u8; 8],
}

unsafe extern "C" {
    fn socket(domain: i32, ty: i32, protocol: i32) -> i32;
    fn bind(fd: i32, addr: *const SockaddrIn, len: u32) -> i32;
    fn connect(fd: i32, addr: *const SockaddrIn, len: u32) -> i32;
    fn close(fd: i32) -> i32;
}

/// A TCP connection to `dst` from the local address `src` (bound before connecting;
/// std cannot, hence the three libc calls).
fn connect_from(src: Ipv4Addr, dst: SocketAddrV4) -> io::Result<TcpStream> {
    const AF_INET: i32 = 2;
    const SOCK_STREAM: i32 = 1;
    const SOCK_CLOEXEC: i32 = 0o2000000;
    let sa = |ip: Ipv4Addr, port: u16| SockaddrIn {
        family: AF_INET as u16,
        port: port.to_be(),
        addr: ip.octets(),
        zero: [0; 8],
    };
    // SAFETY: plain socket calls on a descriptor this function owns until it is handed
    // to TcpStream (or closed on error).
    unsafe {
        let fd = socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
        if fd < 0 {
            return Err(io::Error::last_os_error());
        }
        let (s, d) = (sa(src, 0), sa(*dst.ip(), dst.port()));
        let len = std::mem::size_of::<SockaddrIn>() as u32;
        if bind(fd, &s, len) != 0 || connect(fd, &d, len) != 0 {
            let e = io::Error::last_os_error();
            close(fd);
            return Err(e);
        }
        Ok(TcpStream::from_raw_fd(fd))
    }
}

fn open(dst: SocketAddrV4, src: Option<Ipv4Addr>) -> io::Result<TcpStream> {
    let s = match src {
        None => TcpStream::connect(dst)?,
        Some(ip) => connect_from(ip, dst)?,
    };
    s.set_nodelay(true)?;
    s.set_read_timeout(Some(Duration::from_secs(60)))?;
    s.set_write_timeout(Some(Duration::from_secs(60)))?;
    Ok(s)
}

struct Resp {
    status: u16,
    headers: Vec<(String, String)>,
    body: Vec<u8>,
}

impl Resp {
    fn header(&self, k: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(x, _)| x.eq_ignore_ascii_case(k))
            .map(|(_, v)| v.as_str())
    }
    fn num(&self, k: &str) -> Option<u64> {
        self.header(k).and_then(|v| v.trim().parse().ok())
    }
    fn close(&self) -> bool {
        self.header("connection").is_some_and(|v| v.eq_ignore_ascii_case("close"))
    }
    /// Retry-After in seconds (delta form; an HTTP date counts as 1 s).
    fn retry_after(&self) -> Option<f64> {
        self.header("retry-after").map(|v| v.trim().parse().unwrap_or(1.0))
    }
    fn json(&self) -> Option<J> {
        json(&self.body).ok()
    }
    /// The problem's detail, or the start of the body.
    fn detail(&self) -> String {
        match self.json().and_then(|j| j.get("detail").and_then(J::str).map(str::to_owned)) {
            Some(d) => d,
            None => String::from_utf8_lossy(&self.body[..self.body.len().min(200)]).into_owned(),
        }
    }
}

fn read_head(r: &mut BufReader<TcpStream>) -> io::Result<(u16, Vec<(String, String)>)> {
    let mut line = String::new();
    if r.read_line(&mut line)? == 0 {
        return Err(io::Error::new(io::ErrorKind::UnexpectedEof, "connection closed before the status line"));
    }
    let status = line
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidData, format!("bad status line {line:?}")))?;
    let mut headers = Vec::new();
    loop {
        line.clear();
        if r.read_line(&mut line)? == 0 {
            return Err(io::Error::new(io::ErrorKind::UnexpectedEof, "connection closed in the headers"));
        }
        let l = line.trim_end();
        if l.is_empty() {
            break;
        }
        if let Some((k, v)) = l.split_once(':') {
            headers.push((k.trim().to_ascii_lowercase(), v.trim().to_owned()));
        }
    }
    Ok((status, headers))
}

fn read_body(r: &mut BufReader<TcpStream>, head: bool, status: u16, headers: &[(String, String)]) -> io::Result<Vec<u8>> {
    let h = |k: &str| headers.iter().find(|(x, _)| x == k).map(|(_, v)| v.as_str());
    let mut body = Vec::new();
    if head || status == 204 || status == 304 || status < 200 {
        return Ok(body);
    }
    if h("transfer-encoding").is_some_and(|v| v.to_ascii_lowercase().contains("chunked")) {
        let mut line = String::new();
        loop {
            line.clear();
            r.read_line(&mut line)?;
            let n = usize::from_str_radix(line.trim().split(';').next().unwrap_or(""), 16)
                .map_err(|_| io::Error::new(io::ErrorKind::InvalidData, "bad chunk size"))?;
            if n == 0 {
                loop {
                    line.clear();
                    if r.read_line(&mut line)? == 0 || line.trim_end().is_empty() {
                        return Ok(body);
                    }
                }
            }
            let at = body.len();
            body.resize(at + n, 0);
            r.read_exact(&mut body[at..])?;
            line.clear();
            r.read_line(&mut line)?;
        }
    }
    match h("content-length").and_then(|v| v.parse::<usize>().ok()) {
        Some(n) => {
            body.resize(n, 0);
            r.read_exact(&mut body)?;
        }
        None => {
            r.read_to_end(&mut body)?;
        }
    }
    Ok(body)
}

struct Conn {
    r: BufReader<TcpStream>,
    w: TcpStream,
    used: bool,
}

/// One client's connection to the server: keep-alive, reopened when the server closed
/// it (a request on a reused connection that finds it closed is sent once more).
struct Http {
    dst: SocketAddrV4,
    src: Option<Ipv4Addr>,
    conn: Option<Conn>,
    /// Sent as `Authorization: Bearer` on every request.
    token: String,
}

fn stale(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::UnexpectedEof
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::BrokenPipe
            | io::ErrorKind::ConnectionAborted
    )
}

impl Http {
    fn new(dst: SocketAddrV4, src: Option<Ipv4Addr>, token: &str) -> Self {
        Http { dst, src, conn: None, token: token.to_owned() }
    }

    fn conn(&mut self) -> io::Result<&mut Conn> {
        if self.conn.is_none() {
            let s = open(self.dst, self.src)?;
            self.conn = Some(Conn {
                r: BufReader::with_capacity(64 << 10, s.try_clone()?),
                w: s,
                used: false,
            });
        }
        Ok(self.conn.as_mut().expect("connection"))
    }

    /// One request; `body` goes after `Expect: 100-continue` when `expect` (the answer
    /// may come before it: then it is never sent, and the connection is closed).
    fn send(&mut self, method: &str, path: &str, headers: &[(&str, String)], body: &[u8], expect: bool) -> io::Result<Resp> {
        let mut with_token = headers.to_vec();
        with_token.push(("Authorization", format!("Bearer {}", self.token)));
        let headers = &with_token[..];
        for attempt in 0..2 {
            let c = self.conn()?;
            let reused = c.used;
            c.used = true;
            let r = Self::exchange(c, method, path, headers, body, expect);
            match r {
                Ok((resp, keep)) => {
                    if !keep || resp.close() {
                        self.conn = None;
                    }
                    return Ok(resp);
                }
                Err(e) => {
                    self.conn = None;
                    if !(reused && attempt == 0 && stale(&e.0) && !e.1) {
                        return Err(e.0);
                    }
                }
            }
        }
        unreachable!()
    }

    /// The error carries whether any byte of the answer had arrived.
    fn exchange(
        c: &mut Conn,
        method: &str,
        path: &str,
        headers: &[(&str, String)],
        body: &[u8],
        expect: bool,
    ) -> Result<(Resp, bool), (io::Error, bool)> {
        let mut req = format!("{method} {path} HTTP/1.1\r\nHost: bench\r\n");
        for (k, v) in headers {
            req.push_str(&format!("{k}: {v}\r\n"));
        }
        if !body.is_empty() || method == "POST" || method == "PATCH" {
            req.push_str(&format!("Content-Length: {}\r\n", body.len()));
        }
        if expect {
            req.push_str("Expect: 100-continue\r\n");
        }
        req.push_str("\r\n");
        let fresh = |e| (e, false);
        if expect {
            c.w.write_all(req.as_bytes()).map_err(fresh)?;
            let (status, hs) = read_head(&mut c.r).map_err(fresh)?;
            if status != 100 {
                let b = read_body(&mut c.r, false, status, &hs).map_err(|e| (e, true))?;
                return Ok((Resp { status, headers: hs, body: b }, false));
            }
            c.w.write_all(body).map_err(|e| (e, true))?;
        } else {
            let mut all = req.into_bytes();
            all.extend_from_slice(body);
            c.w.write_all(&all).map_err(fresh)?;
        }
        let (status, hs) = read_head(&mut c.r).map_err(|e| (e, expect))?;
        let b = read_body(&mut c.r, method == "HEAD", status, &hs).map_err(|e| (e, true))?;
        Ok((Resp { status, headers: hs, body: b }, true))
    }
}

fn tus() -> (&'static str, String) {
    ("Tus-Resumable", "1.0.0".to_owned())
}

// ---------------------------------------------------------------- shared state

#[derive(Default)]
struct Counts(Mutex<BTreeMap<String, u64>>);
impl Counts {
    fn add(&self, k: impl Into<String>) {
        *self.0.lock().expect("counts").entry(k.into()).or_insert(0) += 1;
    }
    fn get(&self, k: &str) -> u64 {
        self.0.lock().expect("counts").get(k).copied().unwrap_or(0)
    }
    fn sum_prefix(&self, p: &str) -> u64 {
        self.0.lock().expect("counts").iter().filter(|(k, _)| k.starts_with(p)).map(|(_, v)| v).sum()
    }
}

#[derive(Default)]
struct Lats(Mutex<BTreeMap<String, Vec<f64>>>);
impl Lats {
    fn add(&self, k: &str, s: f64) {
        self.0.lock().expect("lats").entry(k.to_owned()).or_default().push(s);
    }
    fn get(&self, k: &str) -> Vec<f64> {
        self.0.lock().expect("lats").get(k).cloned().unwrap_or_default()
    }
}

struct Ctx {
    o: Opts,
    t0: Instant,
    /// Status counts: "<who> <op> <status|error>".
    counts: Counts,
    /// Latencies of the uploaders' requests, s.
    lats: Lats,
    /// Seconds slept honouring Retry-After, uploaders and slow clients.
    slept_ms: [AtomicU64; 2],
    /// Trips accepted so far, in order (the probe tiles them).
    trips: Mutex<Vec<i64>>,
    done: AtomicBool,
    /// First lines of the unexpected answers, for the report.
    notes: Mutex<Vec<String>>,
    /// The seed bundle's trip (uploaded before the load), the probe's base trip.
    seed_trip: Option<i64>,
    /// When the uploaders' first PATCH was answered 204, ms after the start.
    first_204_ms: AtomicU64,
    /// Each client's uploader token: the uploaders', then the slow clients'.
    tokens: Vec<String>,
}

impl Ctx {
    fn new(o: &Opts, seed_trip: Option<i64>, tokens: Vec<String>) -> Self {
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
    fn t(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }
    fn past_deadline(&self) -> bool {
        self.t() > self.o.deadline_s
    }
    fn note(&self, s: String) {
        let mut n = self.notes.lock().expect("notes");
        if n.len() < 40 {
            n.push(format!("[{:6.1} s] {s}", self.t()));
        }
    }
}

// ---------------------------------------------------------------- bundles

struct Bundle {
    files: Vec<(&'static str, Vec<u8>)>,
    recorded_at: String,
}

const SMW: [(&str, u32, &str, &str, f64); 6] = [
    ("ab1l_v", 1, "left", "vertical", 1.25),
    ("ab1r_v", 1, "right", "vertical", 1.25),
    ("ab2l_v", 2, "left", "vertical", -1.25),
    ("ab2r_v", 2, "right", "vertical", -1.25),
    ("ab1l_h", 1, "left", "lateral", 1.25),
    ("ab2r_h", 2, "right", "lateral", -1.25),
];

/// Bundle `i` of this run: `recorded_at` 2030-01-01T00:00:00Z + i s, a 16-bit PCM
/// WAV (scale 100 m/s² per full scale) of sines at frequencies of its own, noise from
/// its own seed and one impact; fixes at 10 Hz, 80 km/h from a km of its own.
fn make_bundle(i: usize, nonce: u64, seconds: f64, nch: usize) -> Bundle {
    let fs = 20_000u32;
    let recorded_at = format!(
        "2030-01-{:02}T{:02}:{:02}:{:02}Z",
        1 + i / 86_400,
        i / 3600 % 24,
        i / 60 % 60,
        i % 60
    );
    let channels: Vec<String> = SMW[..nch]
        .iter()
        .map(|(n, axle, side, axis, off)| {
            format!(
                "{{\"name\": \"{n}\", \"axle\": {axle}, \"side\": \"{side}\", \"axis\": \"{axis}\", \
                 \"offset_m\": {off}, \"unit\": \"m/s^2\", \"scale\": 100.0}}"
            )
        })
        .collect();
    let trip = format!(
        "{{\"format\": \"smw-trip/1\", \"vehicle\": \"SMW\", \"recorded_at\": \"{recorded_at}\", \
         \"sample_rate_hz\": {fs}, \"orientation\": \"{}\", \"channels\": [{}], \
         \"notes\": \"bench/load uploader {i}, run {nonce:016x}\"}}",
        if i % 2 == 0 { "forward" } else { "reverse" },
        channels.join(", ")
    );
    let km0 = 10.0 + i as f64 * 0.01;
    let mut pos = String::from("t_s,line,km,speed_kmh\n");
    let nfix = (seconds * 10.0).ceil() as usize;
    for k in 0..=nfix {
        let t = k as f64 / 10.0;
        pos.push_str(&format!("{t:.3},5510,{:.6},80.0\n", km0 + 80.0 / 3600.0 * t));
    }
    let n = (seconds * f64::from(fs)).round() as usize;
    let align = 2 * nch;
    let data_len = n * align;
    let mut wav = Vec::with_capacity(44 + data_len);
    wav.extend_from_slice(b"RIFF");
    wav.extend_from_slice(&((36 + data_len) as u32).to_le_bytes());
    wav.extend_from_slice(b"WAVEfmt ");
    wav.extend_from_slice(&16u32.to_le_bytes());
    wav.extend_from_slice(&1u16.to_le_bytes());
    wav.extend_from_slice(&(nch as u16).to_le_bytes());
    wav.extend_from_slice(&fs.to_le_bytes());
    wav.extend_from_slice(&(fs * align as u32).to_le_bytes());
    wav.extend_from_slice(&(align as u16).to_le_bytes());
    wav.extend_from_slice(&16u16.to_le_bytes());
    wav.extend_from_slice(b"data");
    wav.extend_from_slice(&(data_len as u32).to_le_bytes());
    let mut rng = Rng::new(nonce ^ (i as u64 + 1));
    let f0 = 60.0 + 13.0 * (i % 300) as f64;
    let impact = (i * 7919) % n.max(1);
    let w = 2.0 * std::f64::consts::PI / f64::from(fs);
    for f in 0..n {
        for c in 0..nch {
            let v = if f == impact {
                0.9
            } else {
                0.2 * (w * (f0 + 37.0 * c as f64) * f as f64).sin() + 0.02 * (rng.f64() - 0.5)
            };
            wav.extend_from_slice(&((v * 32767.0).round() as i16).to_le_bytes());
        }
    }
    Bundle {
        files: vec![("trip.json", trip.into_bytes()), ("position.csv", pos.into_bytes()), ("aba.wav", wav)],
        recorded_at,
    }
}

// ---------------------------------------------------------------- uploaders

#[derive(Default)]
struct UpResult {
    state: String,
    trip_id: Option<i64>,
    bundle_id: Option<i64>,
    /// Seconds since the start: every file complete, bundle created, verdict.
    uploaded_at: Option<f64>,
    verdict_at: Option<f64>,
    /// Verdict after bundle creation, s.
    verdict_after: Option<f64>,
    error: Option<String>,
}

/// Sleeps `s` seconds plus up to 20 % jitter; counts it.
fn backoff(ctx: &Ctx, who: usize, s: f64, rng: &mut Rng) {
    let d = s * (1.0 + 0.2 * rng.f64());
    ctx.slept_ms[who].fetch_add((d * 1e3) as u64, Ordering::Relaxed);
    std::thread::sleep(Duration::from_secs_f64(d));
}

/// POST /api/v1/uploads; returns the upload's path. Retries 503/5xx and broken
/// connections (a retried creation may leave an unused upload behind; harmless).
fn create_upload(ctx: &Ctx, http: &mut Http, who: &str, name: &str, len: u64, rng: &mut Rng) -> Result<String, String> {
    let w = usize::from(who == "slow");
    let mut tries = 0;
    loop {
        tries += 1;
        let t = Instant::now();
        let r = http.send(
            "POST",
            "/api/v1/uploads",
            &[tus(), ("Upload-Length", len.to_string()), ("Upload-Metadata", format!("filename {}", base64(name.as_bytes())))],
            &[],
            false,
        );
        match r {
            Ok(r) if r.status == 201 => {
                ctx.counts.add(format!("{who} POST upload 201"));
                ctx.lats.add(&format!("{who} POST /uploads"), t.elapsed().as_secs_f64());
                return r.header("location").map(str::to_owned).ok_or_else(|| "201 without Location".to_owned());
            }
            Ok(r) => {
                ctx.counts.add(format!("{who} POST upload {}", r.status));
                ctx.note(format!("{who} POST /uploads {name}: {} {}", r.status, r.detail()));
                if (r.status == 429 || r.status >= 500) && tries < 20 && !ctx.past_deadline() {
                    backoff(ctx, w, r.retry_after().unwrap_or(1.0), rng);
                    continue;
                }
                return Err(format!("POST /uploads {name}: {} {}", r.status, r.detail()));
            }
            Err(e) => {
                ctx.counts.add(format!("{who} POST upload error"));
                ctx.note(format!("{who} POST /uploads {name}: {e}"));
                if tries < 20 && !ctx.past_deadline() {
                    backoff(ctx, w, 1.0, rng);
                    continue;
                }
                return Err(format!("POST /uploads {name}: {e}"));
            }
        }
    }
}

/// HEAD: the upload's offset.
fn head_offset(ctx: &Ctx, http: &mut Http, who: &str, loc: &str) -> Option<u64> {
    for _ in 0..10 {
        match http.send("HEAD", loc, &[tus()], &[], false) {
            Ok(r) if r.status == 200 => {
                ctx.counts.add(format!("{who} HEAD 200"));
                return r.num("upload-offset");
            }
            Ok(r) => {
                ctx.counts.add(format!("{who} HEAD {}", r.status));
                ctx.note(format!("{who} HEAD {loc}: {} {}", r.status, r.detail()));
                if r.status < 500 && r.status != 429 {
                    return None;
                }
                std::thread::sleep(Duration::from_secs_f64(r.retry_after().unwrap_or(1.0)));
            }
            Err(e) => {
                ctx.counts.add(format!("{who} HEAD error"));
                ctx.note(format!("{who} HEAD {loc}: {e}"));
                std::thread::sleep(Duration::from_secs(1));
            }
        }
    }
    None
}

/// Sends `data` whole to the upload `loc` (tus core): one PATCH of the rest, again
/// after 429 (Retry-After), 409 (HEAD, resume), 503 and broken connections.
fn send_file(ctx: &Ctx, http: &mut Http, loc: &str, data: &[u8], rng: &mut Rng) -> Result<(), String> {
    let len = data.len() as u64;
    let mut offset = 0u64;
    let mut failures = 0;
    while offset < len {
        if ctx.past_deadline() {
            return Err(format!("deadline: {loc} at {offset} of {len} bytes"));
        }
        let t = Instant::now();
        let r = http.send(
            "PATCH",
            loc,
            &[tus(), ("Content-Type", "application/offset+octet-stream".into()), ("Upload-Offset", offset.to_string())],
            &data[offset as usize..],
            true,
        );
        match r {
            Ok(r) if r.status == 204 => {
                ctx.counts.add("uploader PATCH 204");
                ctx.first_204_ms.fetch_min((ctx.t() * 1e3) as u64, Ordering::Relaxed);
                ctx.lats.add("uploader PATCH (204)", t.elapsed().as_secs_f64());
                match r.num("upload-offset") {
                    Some(o) => offset = o,
                    None => return Err("204 without Upload-Offset".into()),
                }
            }
            Ok(r) if r.status == 429 => {
                ctx.counts.add("uploader PATCH 429");
                backoff(ctx, 0, r.retry_after().unwrap_or(1.0), rng);
            }
            Ok(r) if r.status == 409 => {
                ctx.counts.add("uploader PATCH 409");
                ctx.note(format!("uploader PATCH {loc}: 409 {}", r.detail()));
                std::thread::sleep(Duration::from_millis(200));
                offset = head_offset(ctx, http, "uploader", loc).ok_or("HEAD after 409 failed")?;
            }
            Ok(r) => {
                ctx.counts.add(format!("uploader PATCH {}", r.status));
                ctx.note(format!("uploader PATCH {loc}: {} {}", r.status, r.detail()));
                failures += 1;
                if r.status >= 500 && failures < 10 {
                    backoff(ctx, 0, r.retry_after().unwrap_or(1.0), rng);
                    offset = head_offset(ctx, http, "uploader", loc).ok_or("HEAD after 5xx failed")?;
                } else {
                    return Err(format!("PATCH {loc}: {} {}", r.status, r.detail()));
                }
            }
            Err(e) => {
                ctx.counts.add("uploader PATCH error");
                ctx.note(format!("uploader PATCH {loc}: {e}"));
                failures += 1;
                if failures >= 10 {
                    return Err(format!("PATCH {loc}: {e}"));
                }
                backoff(ctx, 0, 1.0, rng);
                offset = head_offset(ctx, http, "uploader", loc).ok_or("HEAD after a broken PATCH failed")?;
            }
        }
    }
    Ok(())
}

fn uploader(ctx: &Ctx, i: usize, b: &Bundle) -> UpResult {
    let mut res = UpResult::default();
    let mut http = Http::new(ctx.o.addr, source(ctx.o.addrs, false, i), &ctx.tokens[i]);
    let mut rng = Rng::new(0xC0FFEE + i as u64);
    let mut ids = Vec::new();
    let mut shas = Vec::new();
    let fail = |mut res: UpResult, e: String| {
        res.state = "error".into();
        res.error = Some(e);
        res
    };
    for (name, data) in &b.files {
        match create_upload(ctx, &mut http, "uploader", name, data.len() as u64, &mut rng) {
            Ok(loc) => {
                ids.push(loc);
                shas.push(hex(&sha256(data)));
            }
            Err(e) => return fail(res, e),
        }
    }
    for ((_, data), loc) in b.files.iter().zip(&ids) {
        if let Err(e) = send_file(ctx, &mut http, loc, data, &mut rng) {
            return fail(res, e);
        }
    }
    res.uploaded_at = Some(ctx.t());
    let uuid = |loc: &str| loc.rsplit('/').next().unwrap_or("").to_owned();
    let body = format!(
        "{{\"uploads\": [{}], \"sha256\": {{{}}}}}",
        ids.iter().map(|l| format!("\"{}\"", uuid(l))).collect::<Vec<_>>().join(", "),
        ids.iter().zip(&shas).map(|(l, s)| format!("\"{}\": \"{s}\"", uuid(l))).collect::<Vec<_>>().join(", ")
    );
    let created = Instant::now();
    let mut tries = 0;
    let view = loop {
        tries += 1;
        let t = Instant::now();
        match http.send("POST", "/api/v1/bundles", &[("Content-Type", "application/json".into())], body.as_bytes(), false) {
            Ok(r) if r.status == 202 => {
                ctx.counts.add("uploader POST bundle 202");
                ctx.lats.add("uploader POST /bundles", t.elapsed().as_secs_f64());
                match r.json() {
                    Some(j) => break j,
                    None => return fail(res, "202 with a body that is not JSON".into()),
                }
            }
            Ok(r) => {
                ctx.counts.add(format!("uploader POST bundle {}", r.status));
                ctx.note(format!("uploader POST /bundles: {} {}", r.status, r.detail()));
                if (r.status >= 500 || r.status == 429) && tries < 10 && !ctx.past_deadline() {
                    backoff(ctx, 0, r.retry_after().unwrap_or(1.0), &mut rng);
                    continue;
                }
                return fail(res, format!("POST /bundles: {} {}", r.status, r.detail()));
            }
            Err(e) => {
                // Not retried: a lost answer would make a retry a 422 (uploads bundled).
                ctx.counts.add("uploader POST bundle error");
                return fail(res, format!("POST /bundles: {e}"));
            }
        }
    };
    let Some(id) = view.get("id").and_then(J::i64) else {
        return fail(res, "bundle view without id".into());
    };
    res.bundle_id = Some(id);
    let mut view = view;
    let mut wait = 0.1;
    loop {
        let state = view.get("state").and_then(J::str).unwrap_or("").to_owned();
        if matches!(state.as_str(), "accepted" | "duplicate" | "rejected" | "failed") {
            res.state = state.clone();
            res.trip_id = view.get("trip_id").and_then(J::i64);
            res.verdict_at = Some(ctx.t());
            res.verdict_after = Some(created.elapsed().as_secs_f64());
            if state == "accepted"
                && let Some(t) = res.trip_id
            {
                ctx.trips.lock().expect("trips").push(t);
            }
            if state != "accepted" {
                let p = view.get("problem").and_then(|p| p.get("detail")).and_then(J::str).unwrap_or("");
                let items: Vec<String> = view
                    .get("problem")
                    .and_then(|p| p.get("errors"))
                    .map(|e| {
                        e.arr()
                            .iter()
                            .take(3)
                            .map(|x| {
                                format!(
                                    "{} {}",
                                    x.get("location").and_then(J::str).unwrap_or(""),
                                    x.get("reason").and_then(J::str).unwrap_or("")
                                )
                            })
                            .collect()
                    })
                    .unwrap_or_default();
                ctx.note(format!("bundle {id} {state} (trip {:?}): {p} {}", res.trip_id, items.join("; ")));
            }
            return res;
        }
        if ctx.past_deadline() {
            res.state = format!("no verdict ({state})");
            return res;
        }
        std::thread::sleep(Duration::from_secs_f64(wait));
        wait = (wait * 1.5).min(1.0);
        let t = Instant::now();
        match http.send("GET", &format!("/api/v1/bundles/{id}"), &[], &[], false) {
            Ok(r) if r.status == 200 => {
                ctx.counts.add("uploader GET bundle 200");
                ctx.lats.add("uploader GET /bundles/{id}", t.elapsed().as_secs_f64());
                if let Some(j) = r.json() {
                    view = j;
                }
            }
            Ok(r) => {
                ctx.counts.add(format!("uploader GET bundle {}", r.status));
                ctx.note(format!("uploader GET /bundles/{id}: {} {}", r.status, r.detail()));
            }
            Err(e) => {
                ctx.counts.add("uploader GET bundle error");
                ctx.note(format!("uploader GET /bundles/{id}: {e}"));
            }
        }
    }
}

// ---------------------------------------------------------------- slow clients

#[derive(Default)]
struct SlowResult {
    /// (outcome, seconds the PATCH ran, bytes sent in it, bytes the server kept of it).
    patches: Vec<(String, f64, u64, Option<u64>)>,
    sent: u64,
    kept: Option<u64>,
    delete: Option<u16>,
    error: Option<String>,
}

/// Trickles one PATCH of the rest of the upload from `offset` until the server answers
/// or `end`; returns (outcome, seconds, bytes sent, the offset the answer gave).
fn trickle(ctx: &Ctx, src: Option<Ipv4Addr>, token: &str, loc: &str, offset: u64, end: Instant) -> (String, f64, u64, Option<u64>, Option<f64>) {
    let left = ctx.o.slow_bytes - offset;
    let started = Instant::now();
    let s = match open(ctx.o.addr, src) {
        Ok(s) => s,
        Err(e) => return (format!("connect error: {}", e.kind()), 0.0, 0, None, None),
    };
    let mut r = BufReader::new(s.try_clone().expect("clone socket"));
    let mut w = s;
    let req = format!(
        "PATCH {loc} HTTP/1.1\r\nHost: bench\r\nTus-Resumable: 1.0.0\r\nContent-Type: application/offset+octet-stream\r\n\
         Authorization: Bearer {token}\r\n\
         Upload-Offset: {offset}\r\nContent-Length: {left}\r\nExpect: 100-continue\r\n\r\n"
    );
    if let Err(e) = w.write_all(req.as_bytes()) {
        return (format!("send error: {}", e.kind()), 0.0, 0, None, None);
    }
    let answer = |r: &mut BufReader<TcpStream>, sent: u64| -> (String, f64, u64, Option<u64>, Option<f64>) {
        let _ = r.get_ref().set_read_timeout(Some(Duration::from_secs(10)));
        let el = started.elapsed().as_secs_f64();
        match read_head(r) {
            Ok((status, hs)) => {
                let body = read_body(r, false, status, &hs).unwrap_or_default();
                let resp = Resp { status, headers: hs, body };
                if status != 204 && status != 429 && status != 409 {
                    ctx.note(format!("slow PATCH {loc}: {status} {}", resp.detail()));
                }
                (format!("{status}"), el, sent, resp.num("upload-offset"), resp.retry_after())
            }
            Err(e) => (format!("connection {} without an answer", e.kind()), el, sent, None, None),
        }
    };
    match read_head(&mut r) {
        Ok((100, _)) => {}
        Ok((status, hs)) => {
            let body = read_body(&mut r, false, status, &hs).unwrap_or_default();
            let resp = Resp { status, headers: hs, body };
            if status != 429 && status != 409 {
                ctx.note(format!("slow PATCH {loc} (before the body): {status} {}", resp.detail()));
            }
            return (format!("{status} before the body"), started.elapsed().as_secs_f64(), 0, resp.num("upload-offset"), resp.retry_after());
        }
        Err(e) => return (format!("no 100-continue: {}", e.kind()), started.elapsed().as_secs_f64(), 0, None, None),
    }
    let chunk = vec![0u8; ctx.o.slow_rate.min(left as usize)];
    let mut sent = 0u64;
    let mut next = Instant::now();
    loop {
        // Wait for the next send, watching for an early answer (the server's cut).
        loop {
            let now = Instant::now();
            if now >= next {
                break;
            }
            let _ = r.get_ref().set_read_timeout(Some(next - now));
            match r.fill_buf() {
                Ok([]) => return ("closed by the server without an answer".into(), started.elapsed().as_secs_f64(), sent, None, None),
                Ok(_) => return answer(&mut r, sent),
                Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted) => {}
                Err(e) => return (format!("connection {} without an answer", e.kind()), started.elapsed().as_secs_f64(), sent, None, None),
            }
        }
        if Instant::now() >= end || ctx.past_deadline() {
            // The end of the run: hang up mid-body (tus: the server keeps what arrived).
            drop(r);
            drop(w);
            return ("closed by the client at the end of the run".into(), started.elapsed().as_secs_f64(), sent, None, None);
        }
        let n = chunk.len().min((left - sent) as usize);
        if n == 0 {
            return answer(&mut r, sent);
        }
        if let Err(e) = w.write_all(&chunk[..n]) {
            // The server may have answered and closed: read what it said.
            let _ = r.get_ref().set_read_timeout(Some(Duration::from_millis(500)));
            return match r.fill_buf() {
                Ok(b) if !b.is_empty() => answer(&mut r, sent),
                _ => (format!("send {} without an answer", e.kind()), started.elapsed().as_secs_f64(), sent, None, None),
            };
        }
        sent += n as u64;
        next += Duration::from_secs(1);
    }
}

fn slow_client(ctx: &Ctx, i: usize) -> SlowResult {
    let mut res = SlowResult::default();
    let src = source(ctx.o.addrs, true, i);
    let token = &ctx.tokens[ctx.o.uploaders + i];
    let mut http = Http::new(ctx.o.addr, src, token);
    let mut rng = Rng::new(0x510 + i as u64);
    let name = format!("aba-slow{i:02}.wav");
    let loc = match create_upload(ctx, &mut http, "slow", &name, ctx.o.slow_bytes, &mut rng) {
        Ok(l) => l,
        Err(e) => {
            res.error = Some(e);
            return res;
        }
    };
    let end = ctx.t0 + Duration::from_secs_f64(ctx.o.trickle_s);
    let mut offset = 0u64;
    while Instant::now() < end && !ctx.past_deadline() {
        let (outcome, el, sent, new_offset, retry) = trickle(ctx, src, token, &loc, offset, end);
        ctx.counts.add(format!("slow PATCH {outcome}"));
        res.sent += sent;
        let kept = new_offset.map(|o| o.saturating_sub(offset));
        res.patches.push((outcome.clone(), el, sent, kept));
        if outcome.starts_with("429") {
            let left = end.saturating_duration_since(Instant::now()).as_secs_f64();
            backoff(ctx, 1, retry.unwrap_or(1.0).min(left), &mut rng);
            continue;
        }
        if outcome.starts_with("closed by the client") {
            break;
        }
        match new_offset {
            Some(o) if outcome.starts_with("204") => offset = o,
            _ => {
                std::thread::sleep(Duration::from_millis(500));
                offset = head_offset(ctx, &mut http, "slow", &loc).unwrap_or(offset);
            }
        }
    }
    // The server records what the last PATCH received once it sees the hang-up.
    std::thread::sleep(Duration::from_secs(2));
    res.kept = head_offset(ctx, &mut http, "slow", &loc);
    match http.send("DELETE", &loc, &[tus()], &[], false) {
        Ok(r) => {
            ctx.counts.add(format!("slow DELETE {}", r.status));
            if r.status != 204 {
                ctx.note(format!("slow DELETE {loc}: {} {}", r.status, r.detail()));
            }
            res.delete = Some(r.status);
        }
        Err(e) => {
            ctx.counts.add("slow DELETE error");
            res.error = Some(format!("DELETE: {e}"));
        }
    }
    res
}

// ---------------------------------------------------------------- probe

#[derive(Default)]
struct Probe {
    /// (seconds since the start, latency s).
    livez: Vec<(f64, f64)>,
    /// By kind: "cached", "new trip", "new band".
    tiles: BTreeMap<&'static str, Vec<(f64, f64)>>,
    bad: BTreeMap<String, u64>,
    /// Latencies over 100 ms: (seconds since start, what, ms).
    slow: Vec<(f64, String, f64)>,
}

/// Latencies of samples taken in [from, to) s.
fn window(v: &[(f64, f64)], from: f64, to: f64) -> Vec<f64> {
    v.iter().filter(|(t, _)| *t >= from && *t < to).map(|(_, l)| *l).collect()
}

fn lats_of(v: &[(f64, f64)]) -> Vec<f64> {
    v.iter().map(|(_, l)| *l).collect()
}

/// Every `--probe-ms`: GET /livez, then one tile, in turn: the base trip's first tile
/// (cached after its first request), the first tile of a trip of this run not asked
/// before (rendered from its stored pyramid, then persisted), or the base trip's tile
/// in a band not asked before (rendered, kept in memory only). The base trip is the
/// seed's, or without one the first trip this run accepted.
fn probe(ctx: &Ctx) -> Probe {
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

// ---------------------------------------------------------------- the server's side

/// A `/proc/PID/status` figure in kB (VmHWM, VmRSS), as MB.
fn vm(pid: u32, field: &str) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let l = s.lines().find(|l| l.starts_with(field))?;
    l.split_whitespace().nth(1)?.parse::<f64>().ok().map(|kb| kb / 1024.0)
}

/// Peak RSS of a process, MB.
fn vm_hwm(pid: u32) -> Option<f64> {
    vm(pid, "VmHWM:")
}

/// Every second until the run is done, then once more 3 s later (idle): the RSS of
/// the server and its workers, MB: (seconds since the start, server, workers).
fn sample_rss(ctx: &Ctx, server: u32) -> Vec<(f64, f64, Vec<f64>)> {
    let mut out = Vec::new();
    let mut next = Instant::now();
    let take = |out: &mut Vec<(f64, f64, Vec<f64>)>| {
        let w = workers(server).iter().map(|p| vm(*p, "VmRSS:").unwrap_or(0.0)).collect();
        out.push((ctx.t(), vm(server, "VmRSS:").unwrap_or(0.0), w));
    };
    while !ctx.done.load(Ordering::Relaxed) {
        take(&mut out);
        next += Duration::from_secs(1);
        while !ctx.done.load(Ordering::Relaxed) && Instant::now() < next {
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    std::thread::sleep(Duration::from_secs(3));
    take(&mut out);
    out
}

/// Worker processes: children of the server whose command is `squatwatch work`.
fn workers(server: u32) -> Vec<u32> {
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir("/proc") else { return out };
    for e in rd.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { continue };
        let after = stat.rsplit_once(')').map(|(_, a)| a).unwrap_or("");
        let ppid: u32 = after.split_whitespace().nth(1).and_then(|p| p.parse().ok()).unwrap_or(0);
        if ppid != server {
            continue;
        }
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        if cmd.split(|b| *b == 0).any(|a| a == b"work") {
            out.push(pid);
        }
    }
    out.sort_unstable();
    out
}

fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut it = s.chars().peekable();
    while let Some(c) = it.next() {
        if c == '\u{1b}' {
            if it.peek() == Some(&'[') {
                it.next();
                for d in it.by_ref() {
                    if d.is_ascii_alphabetic() {
                        break;
                    }
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

// ---------------------------------------------------------------- main

/// `load --write-bundle DIR [I]`: writes bundle I (default 0) and prints each file's
/// SHA-256 as computed here (a check of the client against `sha256sum`).
fn write_bundle(args: &[String]) {
    let dir = std::path::Path::new(&args[2]);
    let i: usize = args.get(3).and_then(|v| v.parse().ok()).unwrap_or(0);
    std::fs::create_dir_all(dir).expect("bundle folder");
    for (name, data) in make_bundle(i, 1, 2.0, 6).files {
        std::fs::write(dir.join(name), &data).expect("bundle file");
        println!("{}  {}", hex(&sha256(&data)), dir.join(name).display());
    }
}

/// One uploader token per client (uploaders, then slow clients), made with the admin
/// token through the API before the load starts.
fn mint_tokens(o: &Opts) -> Vec<String> {
    if o.admin_token.is_empty() {
        eprintln!("--admin-token is required (the run script passes up's data/admin-token)");
        std::process::exit(2);
    }
    let t = Instant::now();
    let mut http = Http::new(o.addr, None, &o.admin_token);
    let n = o.uploaders + o.slow;
    let tokens: Vec<String> = (0..n)
        .map(|i| {
            let body = format!("{{\"label\": \"load client {i}\", \"role\": \"uploader\", \"expires_in_days\": 1}}");
            let hs = [("Content-Type", "application/json".to_owned())];
            match http.send("POST", "/api/v1/tokens", &hs, body.as_bytes(), false) {
                Ok(r) if r.status == 201 => r
                    .json()
                    .and_then(|j| j.get("secret").and_then(J::str).map(str::to_owned))
                    .unwrap_or_else(|| panic!("token {i}: no secret in the answer")),
                Ok(r) => panic!("token {i}: {} {}", r.status, r.detail()),
                Err(e) => panic!("token {i}: {e}"),
            }
        })
        .collect();
    println!("tokens: {n} uploader tokens made in {:.2} s (one per client)", t.elapsed().as_secs_f64());
    tokens
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--write-bundle") && args.len() >= 3 {
        return write_bundle(&args);
    }
    let o = parse_opts();
    let nonce = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_nanos() as u64);
    let tg = Instant::now();
    let bundles: Vec<Bundle> = (0..o.uploaders).map(|i| make_bundle(i, nonce, o.wav_s, o.channels)).collect();
    let bundle_bytes: u64 = bundles.iter().flat_map(|b| b.files.iter()).map(|(_, d)| d.len() as u64).sum();
    let mode = match o.addrs {
        AddrMode::One => "one address: every client from 127.0.0.1",
        AddrMode::Split => "split: uploaders from 127.0.0.1, slow clients from 127.0.0.2",
        AddrMode::Each => "each client its own loopback address",
    };
    println!(
        "load: {} uploaders ({} bundles of {:.0} KB: trip.json, position.csv, aba.wav {} s x {} ch int16 20 kHz; generated in {:.1} s), \
         {} slow clients ({} MiB uploads at {} B/s for {} s), probe every {} ms; {mode}",
        o.uploaders,
        o.uploaders,
        bundle_bytes as f64 / o.uploaders.max(1) as f64 / 1e3,
        o.wav_s,
        o.channels,
        tg.elapsed().as_secs_f64(),
        o.slow,
        o.slow_bytes >> 20,
        o.slow_rate,
        o.trickle_s,
        o.probe_ms
    );
    let workers_before = o.server_pid.map(workers).unwrap_or_default();
    // The seed: one more bundle, uploaded and ingested before the load starts, so the
    // probe has a trip to ask tiles of from the first second on.
    let tokens = mint_tokens(&o);
    let seed_trip = if o.seed {
        let mut seed_tokens = vec![String::new(); o.uploaders];
        seed_tokens.push(o.admin_token.clone());
        let seed_ctx = Ctx::new(&o, None, seed_tokens);
        let t = Instant::now();
        let r = uploader(&seed_ctx, o.uploaders, &make_bundle(o.uploaders, nonce, o.wav_s, o.channels));
        println!(
            "seed bundle (before the load; the probe's base trip): {} trip {:?} in {:.2} s{}",
            r.state,
            r.trip_id,
            t.elapsed().as_secs_f64(),
            r.error.map(|e| format!(": {e}")).unwrap_or_default()
        );
        r.trip_id.filter(|_| r.state == "accepted")
    } else {
        None
    };
    let ctx = Arc::new(Ctx::new(&o, seed_trip, tokens));
    let bundles = Arc::new(bundles);
    let stack = 256 << 10;
    let pr = {
        let ctx = ctx.clone();
        std::thread::Builder::new().name("probe".into()).spawn(move || probe(&ctx)).expect("probe thread")
    };
    let rss = o.server_pid.map(|pid| {
        let ctx = ctx.clone();
        std::thread::Builder::new().name("rss".into()).spawn(move || sample_rss(&ctx, pid)).expect("rss thread")
    });
    let slow: Vec<_> = (0..o.slow)
        .map(|i| {
            let ctx = ctx.clone();
            std::thread::Builder::new().stack_size(stack).spawn(move || slow_client(&ctx, i)).expect("slow thread")
        })
        .collect();
    let ups: Vec<_> = (0..o.uploaders)
        .map(|i| {
            let (ctx, bundles) = (ctx.clone(), bundles.clone());
            std::thread::Builder::new().stack_size(stack).spawn(move || uploader(&ctx, i, &bundles[i])).expect("uploader thread")
        })
        .collect();
    let ups: Vec<UpResult> = ups.into_iter().map(|t| t.join().unwrap_or_else(|_| UpResult { state: "client panic".into(), ..Default::default() })).collect();
    let t_uploaders = ctx.t();
    let slow: Vec<SlowResult> = slow.into_iter().map(|t| t.join().unwrap_or_default()).collect();
    let wall = ctx.t();
    ctx.done.store(true, Ordering::Relaxed);
    let probe = pr.join().unwrap_or_default();
    let rss = rss.map(|t| t.join().unwrap_or_default()).unwrap_or_default();

    // ------------------------------------------------ the catalogue, the server's counts
    let mut http = Http::new(o.addr, None, &o.admin_token);
    let mut trips: Vec<(i64, String)> = Vec::new();
    let mut before: Option<i64> = None;
    let mut list_error = None;
    loop {
        let path = match before {
            None => "/api/v1/trips?limit=500".to_owned(),
            Some(b) => format!("/api/v1/trips?limit=500&before={b}"),
        };
        match http.send("GET", &path, &[], &[], false) {
            Ok(r) if r.status == 200 => {
                let j = r.json().unwrap_or(J::Null);
                for t in j.get("trips").map(J::arr).unwrap_or(&[]) {
                    if let Some(id) = t.get("id").and_then(J::i64) {
                        trips.push((id, t.get("recorded_at").and_then(J::str).unwrap_or("").to_owned()));
                    }
                }
                match j.get("next_before").and_then(J::i64) {
                    Some(b) => before = Some(b),
                    None => break,
                }
            }
            Ok(r) => {
                list_error = Some(format!("GET {path}: {} {}", r.status, r.detail()));
                break;
            }
            Err(e) => {
                list_error = Some(format!("GET {path}: {e}"));
                break;
            }
        }
    }
    let metrics = http
        .send("GET", "/metrics", &[], &[], false)
        .ok()
        .filter(|r| r.status == 200)
        .map(|r| String::from_utf8_lossy(&r.body).into_owned())
        .unwrap_or_default();
    // Requests the server answered, by status class, and the non-2xx ones by route.
    let mut by_class: BTreeMap<String, u64> = BTreeMap::new();
    let mut odd: Vec<String> = Vec::new();
    for l in metrics.lines().filter(|l| l.starts_with("squatwatch_http_requests_total{")) {
        let label = |k: &str| l.split(&format!("{k}=\"")).nth(1).and_then(|r| r.split('"').next()).unwrap_or("").to_owned();
        let n: u64 = l.rsplit(' ').next().and_then(|v| v.parse().ok()).unwrap_or(0);
        let status = label("status");
        *by_class.entry(format!("{}xx", &status[..1.min(status.len())])).or_insert(0) += n;
        if !status.starts_with('2') {
            odd.push(format!("{} {} {status}: {n}", label("method"), label("route")));
        }
    }
    let s5xx: u64 = by_class.get("5xx").copied().unwrap_or(0);

    // ------------------------------------------------ the server's processes and log
    let server_hwm = o.server_pid.and_then(vm_hwm);
    let workers_after = o.server_pid.map(workers).unwrap_or_default();
    let worker_hwm: Vec<(u32, Option<f64>)> = workers_after.iter().map(|p| (*p, vm_hwm(*p))).collect();
    let log = o.log.as_ref().and_then(|f| std::fs::read_to_string(f).ok()).map(|s| strip_ansi(&s)).unwrap_or_default();
    let panics: Vec<&str> = log.lines().filter(|l| l.contains("panicked") || l.contains("handler panicked")).collect();
    let errors: Vec<&str> = log.lines().filter(|l| l.contains(" ERROR ")).collect();
    let warns: Vec<&str> = log.lines().filter(|l| l.contains(" WARN ")).collect();
    let cuts = log.lines().filter(|l| l.contains("below the minimum rate")).count();
    let restarts = log.lines().filter(|l| l.contains("worker process exited")).count();

    // ------------------------------------------------ the report
    let mut states: BTreeMap<String, usize> = BTreeMap::new();
    for u in &ups {
        *states.entry(u.state.clone()).or_insert(0) += 1;
    }
    let n_state = |s: &str| states.get(s).copied().unwrap_or(0);
    let accepted = n_state("accepted");
    let not_accepted = o.uploaders - accepted;
    let last_verdict = ups.iter().filter_map(|u| u.verdict_at).fold(0.0, f64::max);
    let ours: HashSet<String> = bundles.iter().map(|b| b.recorded_at[..19].to_owned()).collect();
    let mut per_bundle: BTreeMap<String, usize> = BTreeMap::new();
    let mut other_trips = 0;
    for (_, at) in &trips {
        let k = at.get(..19).unwrap_or("").to_owned();
        if ours.contains(&k) {
            *per_bundle.entry(k).or_insert(0) += 1;
        } else {
            other_trips += 1;
        }
    }
    let distinct_ids: HashSet<i64> = trips.iter().map(|t| t.0).collect();
    let once = per_bundle.values().filter(|n| **n == 1).count();
    let twice = per_bundle.values().filter(|n| **n > 1).count();
    let result_trips: HashSet<i64> = ups.iter().filter_map(|u| u.trip_id).collect();
    let accepted_trip_ids: Vec<i64> = ups.iter().filter(|u| u.state == "accepted").filter_map(|u| u.trip_id).collect();

    println!("\n== uploaders ({} clients) ==", o.uploaders);
    println!(
        "verdicts: {}",
        states.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
    );
    for u in ups.iter().filter(|u| u.error.is_some()).take(5) {
        println!("  error: {}", u.error.as_deref().unwrap_or(""));
    }
    let c = &ctx.counts;
    println!(
        "PATCH: {} x 204, {} x 429 (Retry-After honoured: {:.0} s slept in all), {} x 409, {} other statuses, {} broken connections",
        c.get("uploader PATCH 204"),
        c.get("uploader PATCH 429"),
        ctx.slept_ms[0].load(Ordering::Relaxed) as f64 / 1e3,
        c.get("uploader PATCH 409"),
        c.sum_prefix("uploader PATCH ") - c.get("uploader PATCH 204") - c.get("uploader PATCH 429") - c.get("uploader PATCH 409") - c.get("uploader PATCH error"),
        c.get("uploader PATCH error"),
    );
    for k in ["uploader POST /uploads", "uploader PATCH (204)", "uploader POST /bundles", "uploader GET /bundles/{id}"] {
        println!("  {k:<28} {}", lat_line(&ctx.lats.get(k)));
    }
    let up_at = sorted(ups.iter().filter_map(|u| u.uploaded_at).collect());
    let v_at = sorted(ups.iter().filter_map(|u| u.verdict_at).collect());
    let v_after = sorted(ups.iter().filter_map(|u| u.verdict_after).collect());
    println!(
        "all three files sent, s after the start: first {:.1}, p50 {:.1}, p95 {:.1}, last {:.1}",
        up_at.first().copied().unwrap_or(f64::NAN),
        q(&up_at, 0.5),
        q(&up_at, 0.95),
        up_at.last().copied().unwrap_or(f64::NAN)
    );
    println!(
        "verdict, s after the start: first {:.1}, p50 {:.1}, last {:.1}; after its bundle's creation: p50 {:.2} s, p95 {:.2} s, max {:.2} s",
        v_at.first().copied().unwrap_or(f64::NAN),
        q(&v_at, 0.5),
        v_at.last().copied().unwrap_or(f64::NAN),
        q(&v_after, 0.5),
        q(&v_after, 0.95),
        v_after.last().copied().unwrap_or(f64::NAN)
    );

    println!("\n== slow clients ({}) ==", o.slow);
    let mut outcomes: BTreeMap<String, (usize, Vec<f64>, Vec<u64>)> = BTreeMap::new();
    for s in &slow {
        for (k, el, _sent, kept) in &s.patches {
            let e = outcomes.entry(k.clone()).or_default();
            e.0 += 1;
            e.1.push(*el);
            if let Some(k) = kept {
                e.2.push(*k);
            }
        }
    }
    for (k, (n, el, kept)) in &outcomes {
        let el = sorted(el.clone());
        let mut kept = kept.clone();
        kept.sort_unstable();
        let kept_s = if kept.is_empty() {
            String::new()
        } else {
            format!(", offset kept per PATCH: median {:.1} KiB (min {:.1}, max {:.1})", kept[kept.len() / 2] as f64 / 1024.0, kept[0] as f64 / 1024.0, kept[kept.len() - 1] as f64 / 1024.0)
        };
        println!("  PATCH {k}: {n} (after median {:.1} s, max {:.1} s{kept_s})", q(&el, 0.5), el.last().copied().unwrap_or(0.0));
    }
    let sent: u64 = slow.iter().map(|s| s.sent).sum();
    let kept: u64 = slow.iter().filter_map(|s| s.kept).sum();
    let unknown = slow.iter().filter(|s| s.kept.is_none()).count();
    println!(
        "  bytes trickled {:.1} KiB in all, kept by the server (HEAD at the end) {:.1} KiB{}; Retry-After slept {:.0} s in all; server log: {cuts} PATCHes cut below the minimum rate",
        sent as f64 / 1024.0,
        kept as f64 / 1024.0,
        if unknown > 0 { format!(" ({unknown} uploads without an offset)") } else { String::new() },
        ctx.slept_ms[1].load(Ordering::Relaxed) as f64 / 1e3
    );
    let mut del: BTreeMap<String, usize> = BTreeMap::new();
    for s in &slow {
        *del.entry(s.delete.map_or_else(|| "none".into(), |d| d.to_string())).or_insert(0) += 1;
        if let Some(e) = &s.error {
            println!("  error: {e}");
        }
    }
    println!("  DELETE at the end: {}", del.iter().map(|(k, v)| format!("{k} x {v}")).collect::<Vec<_>>().join(", "));

    println!(
        "\n== probe (every {} ms, whole run; tiles of {}) ==",
        o.probe_ms,
        match seed_trip {
            Some(t) => format!("the seed trip {t} and of this run's trips as they were accepted"),
            None => "this run's trips, from the first accepted on".into(),
        }
    );
    let all_tiles_t: Vec<(f64, f64)> = probe.tiles.values().flatten().copied().collect();
    let all_tiles = lats_of(&all_tiles_t);
    let tw = o.trickle_s;
    let mut plines: Vec<(String, &[(f64, f64)])> = vec![("livez".into(), &probe.livez)];
    for (k, v) in &probe.tiles {
        plines.push((format!("tile {k}"), v));
    }
    plines.push(("tiles (all)".into(), &all_tiles_t));
    for (k, v) in &plines {
        println!("  {k:<15} {}", lat_line(&lats_of(v)));
        println!("    {:<13} {}", format!("0-{tw:.0} s:"), lat_line(&window(v, 0.0, tw)));
        println!("    {:<13} {}", format!("{tw:.0} s-end:"), lat_line(&window(v, tw, f64::INFINITY)));
    }
    if !probe.bad.is_empty() {
        println!("  not 200: {:?}", probe.bad);
    }
    if !probe.slow.is_empty() {
        println!(
            "  over 100 ms ({}), first: {}",
            probe.slow.len(),
            probe.slow.iter().take(8).map(|(t, w, ms)| format!("{w} {ms:.0} ms at {t:.1} s")).collect::<Vec<_>>().join("; ")
        );
    }

    println!("\n== server ==");
    println!("  HTTP answers (/metrics): {}", by_class.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", "));
    for l in &odd {
        println!("    {l}");
    }
    println!(
        "  trips listed: {} ({} distinct ids; of this run's bundles: {} once, {} more than once, {} missing; {} other trips, the seed's included){}",
        trips.len(),
        distinct_ids.len(),
        once,
        twice,
        o.uploaders - per_bundle.len(),
        other_trips,
        list_error.map(|e| format!("; {e}")).unwrap_or_default()
    );
    println!(
        "  trip ids the uploaders were given: {} distinct of {} accepted bundles",
        result_trips.len(),
        accepted_trip_ids.len()
    );
    println!("  log: {} panics, {} ERROR lines, {} WARN lines, {restarts} worker restarts", panics.len(), errors.len(), warns.len());
    for l in panics.iter().chain(errors.iter()).take(10) {
        println!("    {}", l.chars().take(300).collect::<String>());
    }
    match server_hwm {
        Some(m) => println!("  peak RSS (VmHWM): server pid {} {m:.0} MB", o.server_pid.unwrap_or(0)),
        None => println!("  peak RSS: server pid unknown"),
    }
    for (p, m) in &worker_hwm {
        println!("  peak RSS (VmHWM): worker pid {p} {}", m.map_or("?".into(), |m| format!("{m:.0} MB")));
    }
    if !rss.is_empty() {
        // Every 10th second's sample, the highest one, and the idle one after the run.
        let fmt = |(t, s, w): &(f64, f64, Vec<f64>)| {
            format!("{t:.0} s: {s:.0} [{}]", w.iter().map(|m| format!("{m:.0}")).collect::<Vec<_>>().join(" "))
        };
        let peak = rss.iter().max_by(|a, b| a.1.total_cmp(&b.1)).map(fmt).unwrap_or_default();
        let line: Vec<String> = rss[..rss.len() - 1].iter().step_by(10).map(fmt).collect();
        println!("  RSS (VmRSS) timeline, MB, server [workers]: {}", line.join("; "));
        println!(
            "    server's highest sample {peak}; after the run (idle): {}",
            rss.last().map(fmt).unwrap_or_default()
        );
    }
    if workers_before != workers_after {
        println!("  worker pids changed during the run: {workers_before:?} -> {workers_after:?}");
    }
    let notes = ctx.notes.lock().expect("notes");
    if !notes.is_empty() {
        println!("  unexpected answers (first {}):", notes.len());
        for n in notes.iter() {
            println!("    {}", n.chars().take(300).collect::<String>());
        }
    }

    // ------------------------------------------------ the table
    let ingest_s = last_verdict;
    // The busy window: from the first bundle created to the last verdict.
    let first_bundle = up_at.first().copied().unwrap_or(0.0);
    let busy_s = (last_verdict - first_bundle).max(1e-3);
    let first_204 = ctx.first_204_ms.load(Ordering::Relaxed);
    let mut rows: Vec<(String, String, String, Option<bool>)> = Vec::new();
    let pf = |b: bool| Some(b);
    rows.push(("bundles accepted".into(), format!("{accepted} / {}", o.uploaders), format!("= {}", o.uploaders), pf(accepted == o.uploaders)));
    rows.push((
        "bundles rejected / duplicate / failed / no verdict".into(),
        format!("{} / {} / {} / {}", n_state("rejected"), n_state("duplicate"), n_state("failed"), not_accepted - n_state("rejected") - n_state("duplicate") - n_state("failed")),
        "0 / 0 / 0 / 0".into(),
        pf(not_accepted == 0),
    ));
    rows.push((
        "trips of this run's bundles, each exactly once".into(),
        format!("{once} (dup {twice}, missing {})", o.uploaders - per_bundle.len()),
        format!("= {}", o.uploaders),
        pf(once == o.uploaders && twice == 0),
    ));
    rows.push(("uploader PATCH 429s (Retry-After honoured)".into(), c.get("uploader PATCH 429").to_string(), "counted".into(), None));
    rows.push(("slow PATCH 429s".into(), c.sum_prefix("slow PATCH 429").to_string(), "counted".into(), None));
    rows.push((
        "slow PATCHes cut by the server (204)".into(),
        outcomes.get("204").map_or(0, |o| o.0).to_string(),
        "expected after 60 s".into(),
        None,
    ));
    rows.push((
        "slow bytes sent / kept".into(),
        format!("{:.1} / {:.1} KiB", sent as f64 / 1024.0, kept as f64 / 1024.0),
        "kept = sent".into(),
        pf(kept == sent && unknown == 0),
    ));
    let p95 = |v: &[f64]| q(&sorted(v.to_vec()), 0.95) * 1e3;
    let lz = p95(&lats_of(&probe.livez));
    let tl = p95(&all_tiles);
    rows.push(("livez p95".into(), format!("{lz:.1} ms (max {:.0})", sorted(lats_of(&probe.livez)).last().copied().unwrap_or(f64::NAN) * 1e3), "< 100 ms".into(), pf(lz < 100.0)));
    rows.push(("tile p95 (all kinds)".into(), format!("{tl:.1} ms (max {:.0})", sorted(all_tiles.clone()).last().copied().unwrap_or(f64::NAN) * 1e3), "< 100 ms".into(), pf(tl < 100.0)));
    for (k, v) in &probe.tiles {
        let x = p95(&lats_of(v));
        rows.push((format!("  tile p95, {k}"), format!("{x:.1} ms"), "< 100 ms".into(), pf(x < 100.0)));
    }
    rows.push(("probe requests not 200".into(), probe.bad.values().sum::<u64>().to_string(), "0".into(), pf(probe.bad.is_empty())));
    rows.push(("HTTP 5xx (server's /metrics)".into(), s5xx.to_string(), "0".into(), pf(s5xx == 0)));
    rows.push(("panics in the log".into(), panics.len().to_string(), "0".into(), pf(panics.is_empty())));
    rows.push(("wall time (all clients done)".into(), format!("{wall:.1} s (uploaders {t_uploaders:.1} s)"), "—".into(), None));
    rows.push((
        "ingest: last verdict after the start".into(),
        format!("{ingest_s:.1} s: {:.2} MB/s, {:.2} bundles/s", bundle_bytes as f64 / 1e6 / ingest_s, accepted as f64 / ingest_s),
        "—".into(),
        None,
    ));
    rows.push((
        "ingest: first bundle created -> last verdict".into(),
        format!(
            "{first_bundle:.1}-{last_verdict:.1} s: {:.2} MB/s, {:.1} bundles/s",
            bundle_bytes as f64 / 1e6 / busy_s,
            accepted as f64 / busy_s
        ),
        "—".into(),
        None,
    ));
    rows.push((
        "uploaders' first PATCH 204 after the start".into(),
        if first_204 == u64::MAX { "none".into() } else { format!("{:.1} s", first_204 as f64 / 1e3) },
        "—".into(),
        None,
    ));
    rows.push((
        "server peak RSS (VmHWM)".into(),
        server_hwm.map_or("?".into(), |m| format!("{m:.0} MB")),
        // The server's budgets: tile and frame-block caches 64 + 96 MB, at most 64 PATCH
        // bodies at once of <= 6 MiB each (two write buffers and the hash batches),
        // ~30 MB of its own.
        "<= 600 MB (budgets)".into(),
        server_hwm.map(|m| m <= 600.0),
    ));
    for (p, m) in &worker_hwm {
        rows.push((format!("worker {p} peak RSS (VmHWM)"), m.map_or("?".into(), |m| format!("{m:.0} MB")), "—".into(), None));
    }
    let w0 = rows.iter().map(|r| r.0.chars().count()).max().unwrap_or(0);
    let w1 = rows.iter().map(|r| r.1.chars().count()).max().unwrap_or(0);
    let w2 = rows.iter().map(|r| r.2.chars().count()).max().unwrap_or(0);
    println!("\n== summary ==");
    println!("{:<w0$}  {:<w1$}  {:<w2$}  {}", "figure", "measured", "target", "");
    for (a, b, t, v) in &rows {
        let v = match v {
            Some(true) => "PASS",
            Some(false) => "FAIL",
            None => "",
        };
        println!("{a:<w0$}  {b:<w1$}  {t:<w2$}  {v}");
    }
}
