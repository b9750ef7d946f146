//! `speal view`: render clouds (top and side views, one colour per cloud, a legend with the
//! file names) into a PNG ([`speal_exporter::view`]).

use std::path::PathBuf;

use clap::Args;
use speal_exporter::cloud::read_cloud;
use speal_exporter::view::{self, Style};

/// Arguments of `speal view`.
#[derive(Args)]
#[command(
    after_help = "Clouds: .ply, .pcd, .las, .laz, KITTI .bin, .npy, .xyz, .txt. \
Large clouds are drawn as an even subsample of --max-points points each."
)]
pub struct ViewArgs {
    /// Clouds to draw.
    #[arg(required_unless_present = "log", value_name = "CLOUD")]
    clouds: Vec<PathBuf>,
    /// Draw the training curves of these runs instead (a run folder or its log.jsonl; the
    /// legend names each by its folder): losses, training PIR, validation RR and IR.
    #[arg(long, value_name = "RUN", conflicts_with = "clouds")]
    log: Vec<PathBuf>,
    /// Training curves: each loss is the trailing mean over this many steps.
    #[arg(long, default_value_t = 50, value_name = "STEPS")]
    smooth: usize,
    /// Output PNG.
    #[arg(long, value_name = "OUT.png")]
    png: PathBuf,
    /// Width of one view in pixels.
    #[arg(long, default_value_t = 640)]
    width: u32,
    /// Height of one view in pixels.
    #[arg(long, default_value_t = 560)]
    height: u32,
    /// At most this many points drawn per cloud.
    #[arg(long, default_value_t = 20_000)]
    max_points: usize,
}

/// Runs the command; the error names the file and the reason.
pub fn run(a: &ViewArgs) -> Result<(), String> {
    if a.width < 64 || a.height < 64 || a.width > 8192 || a.height > 8192 {
        return Err(format!(
            "--width/--height {}×{}: each must be 64..=8192 pixels",
            a.width, a.height
        ));
    }
    if !a.log.is_empty() {
        return curves(a);
    }
    let mut clouds = Vec::new();
    for path in &a.clouds {
        let c = read_cloud(path).map_err(|e| e.to_string())?;
        if c.points.is_empty() {
            return Err(format!(
                "{}: the cloud has no (finite) points",
                path.display()
            ));
        }
        let label = path.file_name().map_or_else(
            || path.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        clouds.push((label, c.points));
    }
    let style = Style {
        panel: (a.width, a.height),
        max_points: a.max_points.max(1),
        ..Style::default()
    };
    view::write_png(&view::clouds_panels(clouds), &style, &a.png).map_err(|e| e.to_string())?;
    println!("wrote {}", a.png.display());
    Ok(())
}

/// `speal view --log RUN...`: the training curves, three charts per row.
fn curves(a: &ViewArgs) -> Result<(), String> {
    let mut runs = Vec::new();
    for path in &a.log {
        let file = if path.is_dir() {
            path.join("log.jsonl")
        } else {
            path.clone()
        };
        let text = std::fs::read_to_string(&file)
            .map_err(|e| format!("{}: cannot read the training log: {e}", file.display()))?;
        let folder = file.parent().and_then(|p| p.file_name());
        let name = folder.map_or_else(
            || file.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        runs.push((name, text));
    }
    let charts = view::training_charts(&runs, a.smooth.max(1)).map_err(|e| e.to_string())?;
    view::write_charts_png(&charts, (a.width, a.height), 3, &a.png).map_err(|e| match e {
        view::ViewError::Empty => "the logs hold no training steps to draw".to_string(),
        e => e.to_string(),
    })?;
    println!("wrote {}", a.png.display());
    Ok(())
}
