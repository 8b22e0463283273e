//! `squatwatch synth`: a campaign file to trip bundles (folders or tars), and the demo
//! campaign that `up` loads on a first start (generated once, cached in the data folder).

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::commands::cached_green_functions;
use crate::config::{SynthArgs, read_text};

/// The demo campaign (`docs/examples/demo-campaign.json`).
pub const DEMO_CAMPAIGN: &str = include_str!("../../docs/examples/demo-campaign.json");

/// Green's functions from the on-disk cache shared with `simulate`.
struct DiskGreen<'a>(&'a Path);

impl synth::GreenSource for DiskGreen<'_> {
    fn green(
        &self,
        inputs: &weran::GreenInputs,
    ) -> Result<weran::GreenFunctions, synth::GreenSourceError> {
        cached_green_functions(self.0, inputs).map_err(Into::into)
    }
}

fn parse(text: &str, origin: &str) -> anyhow::Result<synth::Generator> {
    let campaign = synth::Campaign::from_json_str(text)
        .with_context(|| format!("{origin}: invalid campaign"))?;
    synth::Generator::new(campaign).with_context(|| format!("{origin}: invalid campaign"))
}

/// Writes run `k` of `g` into `out` as `<name>.tar` or the folder `<name>/`, through a
/// temporary name and a rename: an interrupted run leaves no half-written bundle.
fn write_run(
    g: &synth::Generator,
    k: usize,
    out: &Path,
    tar: bool,
    cache_dir: &Path,
) -> anyhow::Result<(PathBuf, synth::RunBundle)> {
    let b = g
        .generate_run(k, &DiskGreen(cache_dir), &|| false)
        .with_context(|| format!("generating run {}", k + 1))?;
    let (tmp, done) = if tar {
        (
            out.join(format!("{}.tar.partial", b.name)),
            out.join(format!("{}.tar", b.name)),
        )
    } else {
        (out.join(format!("{}.partial", b.name)), out.join(&b.name))
    };
    let cannot = |p: &Path| format!("cannot write {}", p.display());
    if tar {
        let f = std::fs::File::create(&tmp).with_context(|| cannot(&tmp))?;
        b.write_tar(std::io::BufWriter::new(f))
            .with_context(|| cannot(&tmp))?;
    } else {
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).with_context(|| cannot(&tmp))?;
        for name in b.file_names() {
            let p = tmp.join(&name);
            let f = std::fs::File::create(&p).with_context(|| cannot(&p))?;
            let mut w = std::io::BufWriter::new(f);
            b.write_file(&name, &mut w).with_context(|| cannot(&p))?;
            w.flush().with_context(|| cannot(&p))?;
        }
    }
    if done.is_dir() {
        std::fs::remove_dir_all(&done).with_context(|| cannot(&done))?;
    }
    std::fs::rename(&tmp, &done).with_context(|| cannot(&done))?;
    Ok((done, b))
}

pub fn synth(a: &SynthArgs) -> anyhow::Result<()> {
    let origin = a.campaign.display().to_string();
    let g = parse(&read_text(&a.campaign)?, &origin)?;
    let n = g.campaign().runs.len();
    let runs: Vec<usize> = if a.run.is_empty() {
        (0..n).collect()
    } else {
        a.run
            .iter()
            .map(|&r| {
                anyhow::ensure!(
                    (1..=n).contains(&r),
                    "--run {r}: the campaign has runs 1 to {n}"
                );
                Ok(r - 1)
            })
            .collect::<anyhow::Result<_>>()?
    };
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    for k in runs {
        let t = std::time::Instant::now();
        let (path, b) = write_run(&g, k, &a.out, a.tar, &a.cache_dir)?;
        let summary = serde_json::json!({
            "run": k + 1,
            "bundle": path.display().to_string(),
            "frames": b.channels.first().map_or(0, Vec::len),
            "channels": b.channels.len(),
            "nonlinear_passages": b.timing.passages,
            "seconds": t.elapsed().as_secs_f64(),
        });
        println!("{summary}");
    }
    Ok(())
}

/// The demo campaign's bundles as tars under `<data>/demo/<key>/`, generated on the
/// first call and reused after (the key hashes the campaign and the generator version).
pub fn demo_bundles(data_dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    use sha2::Digest;
    let mut h = sha2::Sha256::new();
    h.update(DEMO_CAMPAIGN.as_bytes());
    h.update(env!("CARGO_PKG_VERSION").as_bytes());
    let key = hex::encode(&h.finalize()[..8]);
    let dir = data_dir.join("demo").join(key);
    let g = parse(DEMO_CAMPAIGN, "demo campaign")?;
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let cache = data_dir.join("green-cache");
    let mut out = Vec::new();
    for k in 0..g.campaign().runs.len() {
        let path = dir.join(format!("{}-run{:02}.tar", g.campaign().name, k + 1));
        if !path.is_file() {
            write_run(&g, k, &dir, true, &cache)?;
        }
        out.push(path);
    }
    Ok(out)
}

/// Marker written once the demo bundles of `bundles` are all ingested.
pub fn demo_marker(bundles: &[PathBuf]) -> Option<PathBuf> {
    bundles
        .first()
        .and_then(|p| p.parent())
        .map(|d| d.join("loaded"))
}
