//! Core transformer against the official GeoTransformer outputs (N_s = 0), fed the golden
//! backbone features and superpoints: `in_proj`, every layer, `out_proj` and the normalised
//! features within 1e-4·max(1, |x|), in the exact and in the tabulated embedding mode; the
//! exact mode's structure-embedding rows against the stored first rows.

use speal_core::error::CloudId;
use speal_core::input::Point;
use speal_core::transformer::embedding::{
    Embedder, EmbedderBuffers, ExactBuffers, GeometryBuffers, TokenGeometry, scalar_stride,
    table_elems, widen_div_term,
};
use speal_core::transformer::{self, CloudInput, EmbeddingMode, Observed, plan};
use speal_core::workspace::{Capacity, Carver};
use speal_core::{Error, Model};
use speal_exporter::blob::AlignedBytes;
use speal_host_tests::golden::{Golden, Npz};
use speal_testkit::{Tol, assert_close};

/// The worst error of `got` against `want` at `tol` ([`Tol::scaled`]); fails past it.
fn worst(name: &str, got: &[f32], want: &[f32], tol: f32) -> f32 {
    assert_close(name, got, want, Tol::scaled(tol.into())) as f32
}
use speal_host_tests::{golden_blob, golden_config};

const CASES: [&str; 2] = ["geotransformer_kitti_small", "geotransformer_3dmatch_small"];

struct Case {
    config: speal_core::ModelConfig,
    blob: AlignedBytes,
    points: [Vec<Point>; 2],
    feats: [Vec<f32>; 2],
    golden: Npz,
}

fn load(case: &str) -> Case {
    let g = Golden::case(case);
    let config = golden_config(case);
    let blob = golden_blob(case);
    let inputs = g.npz("inputs");
    let last = config.num_stages() - 1;
    let pts = inputs.get(&format!("points_{last}")).f32();
    let lens = inputs.get(&format!("lengths_{last}")).i64();
    let n_ref = lens[0] as usize;
    let all: Vec<Point> = pts.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let c = config.coarse_channels();
    let feats = g.npz("backbone").get("feats_c").f32().to_vec();
    Case {
        config,
        blob,
        points: [all[..n_ref].to_vec(), all[n_ref..].to_vec()],
        feats: [feats[..n_ref * c].to_vec(), feats[n_ref * c..].to_vec()],
        golden: g.npz("transformer"),
    }
}

fn capacity(case: &Case) -> Capacity {
    let n = case.points[0].len().max(case.points[1].len()) as u32;
    Capacity::for_points(n)
}

fn run(case_name: &str, mode: EmbeddingMode, tol: f32) {
    let case = load(case_name);
    let model = Model::open(case.blob.as_slice()).unwrap();
    let config = case.config;
    let cap = capacity(&case);
    let bytes = plan::bytes(&config, &cap);
    let mut arena = vec![0u64; bytes / 8 + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
    let clouds = [0, 1].map(|c| CloudInput {
        points: &case.points[c],
        feats: &case.feats[c],
    });
    let mut worst_all = 0.0f32;
    let mut seen = 0;
    let g = &case.golden;
    let out = transformer::forward(
        &config,
        &cap,
        &model.weights().transformer,
        mode,
        clouds,
        None,
        &mut carver,
        |what, cloud, x, width| {
            let side = match cloud {
                CloudId::Ref => "ref",
                CloudId::Src => "src",
            };
            let name = match what {
                Observed::InProj => format!("in_proj_{side}"),
                Observed::Layer(i) => {
                    let kind = if i % 2 == 0 { "self" } else { "cross" };
                    format!("layer{i}_{kind}_{side}")
                }
                Observed::OutProj => format!("{side}_feats_c_raw"),
            };
            let want = g.get(&name);
            assert_eq!(want.shape[1], width, "{name} width");
            let e = worst(&name, x, want.f32(), tol);
            println!("{case_name} {mode:?} {name}: worst {e:.2e}");
            worst_all = worst_all.max(e);
            seen += 1;
        },
    )
    .unwrap();
    assert_eq!(seen, 2 * (2 + config.transformer.blocks.len as usize));
    assert_eq!(
        carver.offset(),
        bytes,
        "the transformer takes exactly its plan"
    );
    for (side, o) in ["ref", "src"].iter().zip(&out) {
        let name = format!("{side}_feats_c");
        let e = worst(&name, o.feats, g.get(&name).f32(), tol);
        println!("{case_name} {mode:?} {name}: worst {e:.2e}");
        worst_all = worst_all.max(e);
    }
    println!("{case_name} {mode:?}: worst relative error over all arrays {worst_all:.2e}");
}

#[test]
fn kitti_small_exact_matches_official() {
    run(CASES[0], EmbeddingMode::Exact, 1e-4);
}

#[test]
fn threedmatch_small_exact_matches_official() {
    run(CASES[1], EmbeddingMode::Exact, 1e-4);
}

#[test]
fn kitti_small_tabulated_matches_official() {
    run(CASES[0], EmbeddingMode::Tabulated, 1e-4);
}

#[test]
fn threedmatch_small_tabulated_matches_official() {
    run(CASES[1], EmbeddingMode::Tabulated, 1e-4);
}

/// The exact embedder reproduces the stored first rows of the official structure embedding
/// `(R, M, d)`; the tabulated one stays within its interpolation error of them.
#[test]
fn embedding_rows_match_official() {
    for case_name in CASES {
        let case = load(case_name);
        let model = Model::open(case.blob.as_slice()).unwrap();
        let config = case.config;
        let d = config.transformer.hidden_dim as usize;
        for mode in [EmbeddingMode::Exact, EmbeddingMode::Tabulated] {
            for (c, side) in ["ref", "src"].iter().enumerate() {
                let tokens = &case.points[c];
                let l = tokens.len();
                let k = config.transformer.angle_k as usize;
                let (mut sq, mut knn, mut rho) = (vec![0f32; l], vec![0u32; l * k], vec![0f32; l]);
                let mut lanes = vec![0f32; 3 * l];
                let (mut si, mut sk) = (vec![0u32; k + 1], vec![0f32; k + 1]);
                let mut div = vec![0f32; d / 2];
                let div = widen_div_term(&model.weights().transformer, d, &mut div).unwrap();
                let geo = TokenGeometry::build(
                    &config,
                    tokens,
                    l,
                    div,
                    GeometryBuffers {
                        sq: &mut sq,
                        angle_knn: &mut knn,
                        skel_knn: &mut [],
                        rho: &mut rho,
                        rho_pe: &mut [],
                        lanes: &mut lanes,
                    },
                    (&mut si, &mut sk),
                )
                .unwrap();
                let mut tables = vec![0f32; table_elems(&config)];
                let mut scalars = vec![0f32; l * scalar_stride(&config)];
                let (mut cells, mut fractions) = (vec![0u32; (1 + k) * l], vec![0f32; (1 + k) * l]);
                let (mut pe, mut proj, mut acc) = (
                    vec![0f32; l.max(64) * d],
                    vec![0f32; l * d],
                    vec![0f32; l * d],
                );
                let mut pack = vec![0f32; speal_core::linalg::PACK_LEN];
                let mut emb = Embedder::new(
                    &config,
                    mode,
                    &model.weights().transformer,
                    [&geo, &geo],
                    EmbedderBuffers {
                        div_term: div,
                        tables: &mut tables,
                        scalars: &mut scalars,
                        cells: &mut cells,
                        fractions: &mut fractions,
                        exact: ExactBuffers {
                            pe: &mut pe,
                            proj: &mut proj,
                            acc: &mut acc,
                        },
                        pack: &mut pack,
                    },
                )
                .unwrap();
                let want = case.golden.get(&format!("embedding_{side}_first_rows"));
                assert_eq!(want.shape, vec![want.shape[0], l, d]);
                let mut row = vec![0f32; l * d];
                let mut w = 0.0f32;
                for i in 0..want.shape[0] {
                    emb.rows(&geo, i, &mut row, None).unwrap();
                    let name = format!("{case_name} {mode:?} embedding_{side} row {i}");
                    w = w.max(worst(
                        &name,
                        &row,
                        &want.f32()[i * l * d..(i + 1) * l * d],
                        1e-4,
                    ));
                }
                println!("{case_name} {mode:?} embedding_{side}: worst {w:.2e}");
            }
        }
    }
}

/// Fewer superpoints than the structure embedding's k-NN needs is a typed error.
#[test]
fn too_few_superpoints_is_a_typed_error() {
    let case = load(CASES[1]);
    let model = Model::open(case.blob.as_slice()).unwrap();
    let config = case.config;
    let cap = capacity(&case);
    let mut arena = vec![0u64; plan::bytes(&config, &cap) / 8 + 1];
    let c = config.coarse_channels();
    for n in [0usize, 1, 3] {
        let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
        let clouds = [
            CloudInput {
                points: &case.points[0],
                feats: &case.feats[0],
            },
            CloudInput {
                points: &case.points[1][..n],
                feats: &case.feats[1][..n * c],
            },
        ];
        let r = transformer::forward(
            &config,
            &cap,
            &model.weights().transformer,
            EmbeddingMode::Tabulated,
            clouds,
            None,
            &mut carver,
            |_, _, _, _| {},
        );
        assert_eq!(
            r.err(),
            Some(Error::TooFewPoints {
                cloud: CloudId::Src,
                what: speal_core::error::Shortage::Superpoints,
                needed: 4,
                found: n as u32
            })
        );
    }
}
