//! The uploaders: tus uploads of a bundle's files, honouring 429 and resuming after
//! 409 or a broken connection, then the bundle, polled to its verdict.

use super::*;

#[derive(Default)]
pub(crate) struct UpResult {
    pub(crate) state: String,
    pub(crate) trip_id: Option<i64>,
    pub(crate) bundle_id: Option<i64>,
    /// Seconds since the start: every file complete, bundle created, verdict.
    pub(crate) uploaded_at: Option<f64>,
    pub(crate) verdict_at: Option<f64>,
    /// Verdict after bundle creation, s.
    pub(crate) verdict_after: Option<f64>,
    pub(crate) error: Option<String>,
}

/// Sleeps `s` seconds plus up to 20 % jitter; counts it.
pub(crate) fn backoff(ctx: &Ctx, who: usize, s: f64, rng: &mut Rng) {
    let d = s * (1.0 + 0.2 * rng.f64());
    ctx.slept_ms[who].fetch_add((d * 1e3) as u64, Ordering::Relaxed);
    std::thread::sleep(Duration::from_secs_f64(d));
}

/// POST /api/v1/uploads; returns the upload's path. Retries 503/5xx and broken
/// connections (a retried creation may leave an unused upload behind; harmless).
pub(crate) fn create_upload(ctx: &Ctx, http: &mut Http, who: &str, name: &str, len: u64, rng: &mut Rng) -> Result<String, String> {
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
pub(crate) fn head_offset(ctx: &Ctx, http: &mut Http, who: &str, loc: &str) -> Option<u64> {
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
pub(crate) fn send_file(ctx: &Ctx, http: &mut Http, loc: &str, data: &[u8], rng: &mut Rng) -> Result<(), String> {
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

pub(crate) fn uploader(ctx: &Ctx, i: usize, b: &Bundle) -> UpResult {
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
