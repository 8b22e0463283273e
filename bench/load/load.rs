//! Load benchmark client (std only, built by `bench/load/run` with `rustc -O`, so the
//! client costs little CPU beside the server on a small machine).
//! The modules beside this file hold its parts; this one runs them and reports.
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

mod options;
mod tools;
mod http;
mod state;
mod bundle;
mod uploaders;
mod slow;
mod probe;
mod server_side;

use options::*;
use tools::*;
use http::*;
use state::*;
use bundle::*;
use uploaders::*;
use slow::*;
use probe::*;
use server_side::*;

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
