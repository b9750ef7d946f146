//! `speal synth`: writes a synthetic `speal-dataset/1` folder (see
//! `speal_exporter::synth`), with a progress bar.

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use speal_exporter::synth::{self, Options, Setting, Split};

/// Arguments of `speal synth`.
#[derive(Args)]
#[command(
    after_help = "Writes DIR/manifest.json (speal-dataset/1) and DIR/clouds/<id>_ref.npy, \
<id>_src.npy (float32 N×3, 0.3 m voxels). The same arguments give the same bytes; splits never \
share a scene. Exit codes: 0 success, 1 failure, 2 usage error."
)]
pub struct SynthArgs {
    /// The dataset the pairs stand for.
    #[arg(long, value_enum)]
    setting: SettingArg,
    /// The split (scenes of different splits are disjoint).
    #[arg(long, value_enum)]
    split: SplitArg,
    /// Number of pairs.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pairs: u32,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder (created if missing).
    #[arg(short = 'o', long = "output", value_name = "DIR")]
    output: PathBuf,
}

#[derive(Clone, Copy, ValueEnum)]
enum SettingArg {
    Kitti,
    #[value(name = "kitti-cs")]
    KittiCs,
    Forest,
}

#[derive(Clone, Copy, ValueEnum)]
enum SplitArg {
    Train,
    Val,
    Test,
}

/// Runs the command; the error message names the file and the reason.
pub fn run(a: &SynthArgs) -> Result<(), String> {
    let opts = Options {
        setting: match a.setting {
            SettingArg::Kitti => Setting::Kitti,
            SettingArg::KittiCs => Setting::KittiCs,
            SettingArg::Forest => Setting::Forest,
        },
        split: match a.split {
            SplitArg::Train => Split::Train,
            SplitArg::Val => Split::Val,
            SplitArg::Test => Split::Test,
        },
        pairs: a.pairs as usize,
        seed: a.seed,
    };
    let bar = ProgressBar::new(u64::from(a.pairs));
    if let Ok(style) =
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} pairs, {elapsed} (eta {eta})")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(format!("{} {}", opts.setting.name(), opts.split.name()));
    let started = std::time::Instant::now();
    let result = synth::write_dataset(&opts, &a.output, &|| bar.inc(1));
    bar.finish_and_clear();
    let manifest = result.map_err(|e| e.to_string())?;
    let points: usize = manifest
        .pairs
        .iter()
        .map(|p| {
            ["ref_points", "src_points"]
                .iter()
                .filter_map(|k| p.extra.get(*k).and_then(|v| v.as_u64()))
                .sum::<u64>() as usize
        })
        .sum();
    let secs = started.elapsed().as_secs_f64();
    println!(
        "{}: {} {} pairs ({}), {:.1} points per cloud on average, {:.2} s per pair",
        a.output
            .join(speal_exporter::dataset::manifest::FILE_NAME)
            .display(),
        manifest.pairs.len(),
        opts.setting.name(),
        opts.split.name(),
        points as f64 / (2 * manifest.pairs.len()) as f64,
        secs / manifest.pairs.len() as f64
    );
    Ok(())
}
