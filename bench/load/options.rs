//! The command line: what to run against, how many clients of each kind, from which
//! loopback addresses.

use super::*;

#[derive(Clone, Copy, PartialEq, Debug)]
pub(crate) enum AddrMode {
    One,
    Split,
    Each,
}

#[derive(Clone, Debug)]
pub(crate) struct Opts {
    pub(crate) addr: SocketAddrV4,
    pub(crate) uploaders: usize,
    pub(crate) slow: usize,
    pub(crate) trickle_s: f64,
    pub(crate) addrs: AddrMode,
    pub(crate) server_pid: Option<u32>,
    pub(crate) log: Option<String>,
    pub(crate) deadline_s: f64,
    pub(crate) probe_ms: u64,
    pub(crate) wav_s: f64,
    pub(crate) channels: usize,
    pub(crate) slow_bytes: u64,
    pub(crate) slow_rate: usize,
    pub(crate) seed: bool,
    /// An admin token: it makes every client an uploader token of its own (as every
    /// depot has), and reads the catalogue.
    pub(crate) admin_token: String,
}

pub(crate) fn usage() -> ! {
    eprintln!(
        "usage: load HOST:PORT [--uploaders N] [--slow N] [--trickle-s S] [--addrs one|split|each] \
         [--server-pid PID] [--log FILE] [--deadline-s S] [--probe-ms MS] [--wav-s S] \
         [--channels N] [--slow-mib N] [--slow-rate BYTES_PER_S] [--seed 1|0]"
    );
    std::process::exit(2);
}

pub(crate) fn parse_opts() -> Opts {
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
pub(crate) fn source(mode: AddrMode, slow: bool, i: usize) -> Option<Ipv4Addr> {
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
