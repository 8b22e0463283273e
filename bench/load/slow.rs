//! The slow clients: one 4 MiB upload each, trickled at 1 KiB/s; the server's cuts
//! and the kept offsets recorded.

use super::*;

#[derive(Default)]
pub(crate) struct SlowResult {
    /// (outcome, seconds the PATCH ran, bytes sent in it, bytes the server kept of it).
    pub(crate) patches: Vec<(String, f64, u64, Option<u64>)>,
    pub(crate) sent: u64,
    pub(crate) kept: Option<u64>,
    pub(crate) delete: Option<u16>,
    pub(crate) error: Option<String>,
}

/// Trickles one PATCH of the rest of the upload from `offset` until the server answers
/// or `end`; returns (outcome, seconds, bytes sent, the offset the answer gave).
pub(crate) fn trickle(ctx: &Ctx, src: Option<Ipv4Addr>, token: &str, loc: &str, offset: u64, end: Instant) -> (String, f64, u64, Option<u64>, Option<f64>) {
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

pub(crate) fn slow_client(ctx: &Ctx, i: usize) -> SlowResult {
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
