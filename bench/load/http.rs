//! A small HTTP/1.1 client over std's TcpStream: keep-alive, chunked bodies,
//! `Expect: 100-continue`, and connections from a chosen loopback source address.

use super::*;

#[repr(C)]
pub(crate) struct SockaddrIn {
    pub(crate) family: u16,
    pub(crate) port: u16,
    pub(crate) addr: [u8; 4],
    pub(crate) zero: [u8; 8],
}

unsafe extern "C" {
    fn socket(domain: i32, ty: i32, protocol: i32) -> i32;
    fn bind(fd: i32, addr: *const SockaddrIn, len: u32) -> i32;
    fn connect(fd: i32, addr: *const SockaddrIn, len: u32) -> i32;
    fn close(fd: i32) -> i32;
}

/// A TCP connection to `dst` from the local address `src` (bound before connecting;
/// std cannot, hence the three libc calls).
pub(crate) fn connect_from(src: Ipv4Addr, dst: SocketAddrV4) -> io::Result<TcpStream> {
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

pub(crate) fn open(dst: SocketAddrV4, src: Option<Ipv4Addr>) -> io::Result<TcpStream> {
    let s = match src {
        None => TcpStream::connect(dst)?,
        Some(ip) => connect_from(ip, dst)?,
    };
    s.set_nodelay(true)?;
    s.set_read_timeout(Some(Duration::from_secs(60)))?;
    s.set_write_timeout(Some(Duration::from_secs(60)))?;
    Ok(s)
}

pub(crate) struct Resp {
    pub(crate) status: u16,
    pub(crate) headers: Vec<(String, String)>,
    pub(crate) body: Vec<u8>,
}

impl Resp {
    pub(crate) fn header(&self, k: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(x, _)| x.eq_ignore_ascii_case(k))
            .map(|(_, v)| v.as_str())
    }
    pub(crate) fn num(&self, k: &str) -> Option<u64> {
        self.header(k).and_then(|v| v.trim().parse().ok())
    }
    pub(crate) fn close(&self) -> bool {
        self.header("connection").is_some_and(|v| v.eq_ignore_ascii_case("close"))
    }
    /// Retry-After in seconds (delta form; an HTTP date counts as 1 s).
    pub(crate) fn retry_after(&self) -> Option<f64> {
        self.header("retry-after").map(|v| v.trim().parse().unwrap_or(1.0))
    }
    pub(crate) fn json(&self) -> Option<J> {
        json(&self.body).ok()
    }
    /// The problem's detail, or the start of the body.
    pub(crate) fn detail(&self) -> String {
        match self.json().and_then(|j| j.get("detail").and_then(J::str).map(str::to_owned)) {
            Some(d) => d,
            None => String::from_utf8_lossy(&self.body[..self.body.len().min(200)]).into_owned(),
        }
    }
}

pub(crate) fn read_head(r: &mut BufReader<TcpStream>) -> io::Result<(u16, Vec<(String, String)>)> {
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

pub(crate) fn read_body(r: &mut BufReader<TcpStream>, head: bool, status: u16, headers: &[(String, String)]) -> io::Result<Vec<u8>> {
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

pub(crate) struct Conn {
    pub(crate) r: BufReader<TcpStream>,
    pub(crate) w: TcpStream,
    pub(crate) used: bool,
}

/// One client's connection to the server: keep-alive, reopened when the server closed
/// it (a request on a reused connection that finds it closed is sent once more).
pub(crate) struct Http {
    pub(crate) dst: SocketAddrV4,
    pub(crate) src: Option<Ipv4Addr>,
    pub(crate) conn: Option<Conn>,
    /// Sent as `Authorization: Bearer` on every request.
    pub(crate) token: String,
}

pub(crate) fn stale(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::UnexpectedEof
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::BrokenPipe
            | io::ErrorKind::ConnectionAborted
    )
}

impl Http {
    pub(crate) fn new(dst: SocketAddrV4, src: Option<Ipv4Addr>, token: &str) -> Self {
        Http { dst, src, conn: None, token: token.to_owned() }
    }

    pub(crate) fn conn(&mut self) -> io::Result<&mut Conn> {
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
    pub(crate) fn send(&mut self, method: &str, path: &str, headers: &[(&str, String)], body: &[u8], expect: bool) -> io::Result<Resp> {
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
    pub(crate) fn exchange(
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

pub(crate) fn tus() -> (&'static str, String) {
    ("Tus-Resumable", "1.0.0".to_owned())
}
