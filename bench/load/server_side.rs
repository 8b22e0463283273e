//! The server's side of the run: its processes' memory, its worker processes, its log.

use super::*;

/// A `/proc/PID/status` figure in kB (VmHWM, VmRSS), as MB.
pub(crate) fn vm(pid: u32, field: &str) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let l = s.lines().find(|l| l.starts_with(field))?;
    l.split_whitespace().nth(1)?.parse::<f64>().ok().map(|kb| kb / 1024.0)
}

/// Peak RSS of a process, MB.
pub(crate) fn vm_hwm(pid: u32) -> Option<f64> {
    vm(pid, "VmHWM:")
}

/// Every second until the run is done, then once more 3 s later (idle): the RSS of
/// the server and its workers, MB: (seconds since the start, server, workers).
pub(crate) fn sample_rss(ctx: &Ctx, server: u32) -> Vec<(f64, f64, Vec<f64>)> {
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
pub(crate) fn workers(server: u32) -> Vec<u32> {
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

pub(crate) fn strip_ansi(s: &str) -> String {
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
