//! `speal register`: load a model blob and two clouds, run the engine, report the transform and
//! optionally write a JSON summary, `.npy` dumps of the intermediate results and the error
//! against a ground-truth transform.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::json;
use speal_core::error::CloudId;
use speal_core::input::Point;
use speal_core::{Error, Model, Options, RegisterOutput, workspace_bytes};
use speal_exporter::blob::AlignedBytes;
use speal_exporter::capacity;
use speal_exporter::cloud::{CloudF64, read_cloud_f64};
use speal_exporter::geometry;

/// A failure: the message on stderr, exit code 1.
#[derive(Debug)]
pub struct Failure(pub String);

type Res<T> = Result<T, Failure>;

fn fail<T>(msg: impl Into<String>) -> Res<T> {
    Err(Failure(msg.into()))
}

/// Where the model comes from.
#[derive(Clone, Copy)]
pub enum ModelSource<'a> {
    /// A blob file (`--model`).
    File(&'a Path),
    /// The blob embedded in this build (the default model).
    Embedded(&'static [u8]),
}

impl ModelSource<'_> {
    /// How messages and the JSON report name the model.
    fn name(&self) -> String {
        match self {
            ModelSource::File(p) => p.display().to_string(),
            ModelSource::Embedded(_) => crate::DEFAULT_MODEL_NAME.to_string(),
        }
    }
}

/// What the command was asked to do.
pub struct Request<'a> {
    /// Model blob.
    pub model: ModelSource<'a>,
    /// Source cloud (mapped into the reference frame).
    pub src: &'a Path,
    /// Reference cloud.
    pub reference: &'a Path,
    /// JSON summary output.
    pub json: Option<&'a Path>,
    /// Directory for `.npy` dumps.
    pub dump: Option<&'a Path>,
    /// Ground-truth transform.
    pub gt: Option<&'a Path>,
    /// PNG picture of the pair before and after alignment.
    pub png: Option<&'a Path>,
    /// Superpoints per cloud above which the pair is refused (`None`: no limit).
    pub max_superpoints: Option<u32>,
    /// Heading hypotheses (`speal_core::heading`; 1: the source as given).
    pub headings: u32,
}

fn load_cloud(path: &Path) -> Res<CloudF64> {
    let cloud = read_cloud_f64(path).map_err(|e| Failure(e.to_string()))?;
    if cloud.dropped_non_finite > 0 {
        return fail(format!(
            "{}: {} point(s) with a NaN or infinite coordinate",
            path.display(),
            cloud.dropped_non_finite
        ));
    }
    if cloud.points.is_empty() {
        return fail(format!("{}: the cloud has no points", path.display()));
    }
    Ok(cloud)
}

/// The cloud's points relative to `origin` in `f32`. Coordinates that stay beyond `beyond`
/// ([`geometry::local_origin_beyond`]) of the common origin cannot be registered in `f32`:
/// the error names the cloud and its coordinate range.
fn local_points(cloud: &CloudF64, origin: [f64; 3], beyond: f64, path: &Path) -> Res<Vec<Point>> {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &cloud.points {
        for i in 0..3 {
            lo[i] = lo[i].min(p[i] - origin[i]);
            hi[i] = hi[i].max(p[i] - origin[i]);
        }
    }
    let reach = lo.iter().chain(&hi).fold(0.0f64, |m, v| m.max(v.abs()));
    if reach > beyond {
        let frame = if origin == [0.0; 3] {
            "the origin".to_owned()
        } else {
            format!(
                "the reference's centroid ({:.0}, {:.0}, {:.0})",
                origin[0], origin[1], origin[2]
            )
        };
        return fail(format!(
            "{}: coordinates reach {reach:.3e} m from {frame} (x {:.6e} … {:.6e}, y {:.6e} … \
             {:.6e}, z {:.6e} … {:.6e}); the model registers scans in metres within {} m of \
             each other: check the units and that both clouds are in one frame",
            path.display(),
            lo[0],
            hi[0],
            lo[1],
            hi[1],
            lo[2],
            hi[2],
            beyond
        ));
    }
    Ok(cloud.to_f32(origin).points)
}

/// Runs the command; the report goes to stdout.
pub fn run(req: &Request<'_>) -> Res<()> {
    let t_load = Instant::now();
    let mp = req.model.name();
    let file;
    let bytes = match req.model {
        ModelSource::File(path) => {
            file = AlignedBytes::read(path)
                .map_err(|e| Failure(format!("{mp}: cannot read file: {e}")))?;
            file.as_slice()
        }
        ModelSource::Embedded(bytes) => bytes,
    };
    let model = Model::open(bytes).map_err(|e| Failure(format!("{mp}: {e}")))?;
    let gt = req
        .gt
        .map(|p| geometry::read_transform(p).map_err(Failure))
        .transpose()?;
    let src64 = load_cloud(req.src)?;
    let ref64 = load_cloud(req.reference)?;
    // Georeferenced clouds are moved to a common local origin in f64 before f32; the
    // transform is composed back into the input frame.
    let beyond = geometry::local_origin_beyond(model.config());
    let origin = geometry::local_origin(&ref64.points, &src64.points, beyond);
    let o = origin.unwrap_or([0.0; 3]);
    let src = local_points(&src64, o, beyond, req.src)?;
    let ref_points = local_points(&ref64, o, beyond, req.reference)?;
    drop((src64, ref64));
    let load_s = t_load.elapsed().as_secs_f64();

    let config = model.config();
    let cap = capacity::fit_headings(config, &src, &ref_points, req.max_superpoints, req.headings)
        .map_err(|e| Failure(cloud_message(&e.to_string(), e.cloud(), req)))?
        .cap;
    let bytes = workspace_bytes(config, &cap);
    let mut arena = vec![0u64; bytes.div_ceil(8)];
    let mut turned = vec![[0.0f32; 3]; if req.headings > 1 { src.len() } else { 0 }];

    let t_reg = Instant::now();
    let (out, heading) = speal_core::register_headings(
        &model,
        &cap,
        bytemuck::cast_slice_mut(&mut arena),
        &mut turned,
        &src,
        &ref_points,
        Options::default(),
        req.headings,
    )
    .map_err(|e| Failure(engine_message(&e, req)))?;
    let register_s = t_reg.elapsed().as_secs_f64();
    let turn_deg = f64::from(heading.angle).to_degrees();

    let dense = out.correspondences.scores.len();
    let coarse = out.coarse.len();
    let coarse_skeleton = coarse - out.coarse.num_superpoint.min(coarse);
    let local = geometry::from_f32(&out.transform);
    let transform = geometry::from_local(&local, o);
    // Errors about the local origin, where the clouds are: in a UTM frame a rotation error of
    // 0.01° alone would move the frame's origin, 4·10⁶ m away, by 750 m.
    let errors = gt.map(|g| {
        let g = geometry::to_local(&g, o);
        (geometry::rre_deg(&local, &g), geometry::rte_m(&local, &g))
    });

    println!("transform (src → ref):");
    for row in &transform {
        println!(
            "  {:>12.6} {:>12.6} {:>12.6} {:>12.6}",
            row[0], row[1], row[2], row[3]
        );
    }
    if let Some(o) = origin {
        println!(
            "local origin: ({:.0}, {:.0}, {:.0}) m, the reference's centroid, subtracted from \
             both clouds in f64 before registration; the transform above is in the input frame",
            o[0], o[1], o[2]
        );
    }
    println!(
        "points: ref {}, src {}; workspace bytes: {bytes}",
        ref_points.len(),
        src.len()
    );
    println!(
        "correspondences: {dense} dense, {coarse} coarse ({coarse_skeleton} skeleton); inliers: {}",
        out.inliers
    );
    if req.headings > 1 {
        println!(
            "heading search: {} turns, kept {turn_deg:.1} deg (the source's intermediate results \
             and correspondences are those of the turned source)",
            req.headings
        );
    }
    if let Some((rre, rte)) = errors {
        println!("RRE: {rre:.4} deg, RTE: {rte:.4} m");
    }
    println!("time: register {register_s:.3} s (load {load_s:.3} s)");

    if let Some(path) = req.json {
        let mut doc = json!({
            "model": req.model.name(),
            "src": req.src.display().to_string(),
            "ref": req.reference.display().to_string(),
            "transform": transform,
            "local_origin": origin,
            "inliers": out.inliers,
            "correspondences": {
                "dense": dense,
                "coarse": coarse,
                "coarse_skeleton": coarse_skeleton,
            },
            "points": { "ref": ref_points.len(), "src": src.len() },
            "workspace_bytes": bytes,
            "heading": { "hypotheses": req.headings, "turn_deg": turn_deg },
            "time": { "register_s": register_s, "load_s": load_s },
        });
        if let Some((rre, rte)) = errors {
            doc["rre_deg"] = json!(rre);
            doc["rte_m"] = json!(rte);
        }
        let text = serde_json::to_string_pretty(&doc)
            .map_err(|e| Failure(format!("{}: {e}", path.display())))?;
        std::fs::write(path, text + "\n")
            .map_err(|e| Failure(format!("{}: cannot write file: {e}", path.display())))?;
    }
    if let Some(dir) = req.dump {
        dump(dir, &out)?;
        if let Some(o) = origin {
            write_npy(dir, "local_origin", &[3], &o)?;
        }
    }
    if let Some(path) = req.png {
        picture(path, req, &ref_points, &src, &out, heading.angle)?;
    }
    Ok(())
}

/// The pair before and after alignment with the dense correspondences drawn.
fn picture(
    path: &Path,
    req: &Request<'_>,
    ref_points: &[Point],
    src: &[Point],
    out: &RegisterOutput<'_>,
    turn: f32,
) -> Res<()> {
    use speal_exporter::view;
    let name = |p: &Path| {
        p.file_name().map_or_else(
            || p.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        )
    };
    let c = &out.correspondences;
    // The correspondences' source points are the turned source's: turned back to the input.
    let mut src_points = vec![[0.0f32; 3]; c.src_points.len()];
    speal_core::heading::turn_about_z(c.src_points, -turn, &mut src_points)
        .map_err(|e| Failure(e.to_string()))?;
    let matches: Vec<(Point, Point)> = src_points
        .into_iter()
        .zip(c.ref_points.iter().copied())
        .collect();
    let panels = view::registration_panels(
        (&name(req.reference), ref_points),
        (&name(req.src), src),
        &geometry::from_f32(&out.transform),
        &matches,
    );
    view::write_png(&panels, &view::Style::default(), path).map_err(|e| Failure(e.to_string()))
}

fn engine_message(e: &Error, req: &Request<'_>) -> String {
    cloud_message(&e.to_string(), e.cloud(), req)
}

/// `message` prefixed with the file of the cloud it is about, or with the whole request.
fn cloud_message(message: &str, cloud: Option<CloudId>, req: &Request<'_>) -> String {
    match cloud {
        Some(CloudId::Ref) => format!("{}: {message}", req.reference.display()),
        Some(CloudId::Src) => format!("{}: {message}", req.src.display()),
        None => format!(
            "registering {} to {} with {}: {message}",
            req.src.display(),
            req.reference.display(),
            req.model.name()
        ),
    }
}

fn write_npy<T: npyz::AutoSerialize + Copy>(
    dir: &Path,
    name: &str,
    shape: &[u64],
    data: &[T],
) -> Res<()> {
    let path: PathBuf = dir.join(format!("{name}.npy"));
    speal_exporter::cloud::npy::write_npy(&path, shape, data)
        .map_err(|e| Failure(format!("{}: cannot write file: {e}", path.display())))
}

fn write_points(dir: &Path, name: &str, points: &[Point]) -> Res<()> {
    let flat: &[f32] = bytemuck::cast_slice(points);
    write_npy(dir, name, &[points.len() as u64, 3], flat)
}

fn write_rows(dir: &Path, name: &str, rows: usize, data: &[f32]) -> Res<()> {
    let width = data.len().checked_div(rows).unwrap_or(0);
    write_npy(dir, name, &[rows as u64, width as u64], data)
}

fn dump(dir: &Path, out: &RegisterOutput<'_>) -> Res<()> {
    std::fs::create_dir_all(dir)
        .map_err(|e| Failure(format!("{}: cannot create directory: {e}", dir.display())))?;
    for (side, c) in ["ref", "src"].into_iter().zip(&out.clouds) {
        write_points(dir, &format!("{side}_points_c"), c.nodes)?;
        write_points(dir, &format!("{side}_points_f"), c.fine)?;
        write_rows(dir, &format!("{side}_feats_c"), c.nodes.len(), c.feats_c)?;
        write_rows(dir, &format!("{side}_feats_f"), c.fine.len(), c.feats_f)?;
        if let Some(s) = c.skeleton {
            write_points(dir, &format!("{side}_skeleton_points"), s.points)?;
            write_npy(
                dir,
                &format!("{side}_skeleton_radii"),
                &[s.radii.len() as u64],
                s.radii,
            )?;
        }
    }
    let p = out.coarse.len() as u64;
    let idx = |v: &[u32]| v.iter().map(|&i| i64::from(i)).collect::<Vec<_>>();
    write_npy(
        dir,
        "ref_node_corr_indices",
        &[p],
        &idx(out.coarse.ref_index),
    )?;
    write_npy(
        dir,
        "src_node_corr_indices",
        &[p],
        &idx(out.coarse.src_index),
    )?;
    write_npy(dir, "node_corr_scores", &[p], out.coarse.score)?;
    let r = &out.correspondences;
    write_points(dir, "ref_corr_points", r.ref_points)?;
    write_points(dir, "src_corr_points", r.src_points)?;
    write_npy(dir, "corr_scores", &[r.scores.len() as u64], r.scores)?;
    let t: &[f32] = bytemuck::cast_slice(&out.transform);
    write_npy(dir, "estimated_transform", &[4, 4], t)?;
    println!("dump: {}", dir.display());
    Ok(())
}
