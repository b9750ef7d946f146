//! Checkpoint import and `speal export` on the shared golden checkpoints (real `torch.save`
//! zip pickles and safetensors files of the official GeoTransformer code), on trainer-style
//! `{'model': state_dict}` checkpoints written here the way `torch.save` lays them out, and on
//! broken inputs.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use half::f16;
use speal_core::blob::Blob;
use speal_core::tensor::{DType, TensorData as ViewData};
use speal_core::{ModelConfig, Preset};
use speal_exporter::blob::AlignedBytes;
use speal_exporter::import::{
    self, BaseConfig, ConfigError, ImportError, SchemaError, StateDict, TensorData,
};

const KITTI: &str = "geotransformer_kitti_small";
const MATCH: &str = "geotransformer_3dmatch_small";
const KITTI_LIMITS: &str = "59,59,60,55,57";

fn golden(case: &str, file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/golden")
        .join(case)
        .join(file)
}

fn speal() -> Command {
    Command::new(env!("CARGO_BIN_EXE_speal"))
}

fn run(args: &[&str]) -> Output {
    speal().args(args).output().unwrap()
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn path_str(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `state_dict_keys.txt`: key and shape per line, in state-dict order.
fn key_list(case: &str) -> Vec<(String, Vec<usize>)> {
    let t = std::fs::read_to_string(golden(case, "state_dict_keys.txt")).unwrap();
    t.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let mut cols = l.split('\t');
            let key = cols.next().unwrap().to_owned();
            let shape = cols
                .next()
                .unwrap()
                .trim_matches(|c| c == '(' || c == ')')
                .split(',')
                .map(str::trim)
                .filter(|s| !s.is_empty())
                .map(|s| s.parse().unwrap())
                .collect();
            (key, shape)
        })
        .collect()
}

fn preset_of(case: &str) -> Preset {
    match case {
        KITTI => Preset::GeoTransformerKittiSmall,
        _ => Preset::GeoTransformer3DMatchSmall,
    }
}

fn limits_of(case: &str) -> Option<Vec<u16>> {
    (case == KITTI).then(|| vec![59, 59, 60, 55, 57])
}

/// The CLI arguments exporting `ckpt` of `case` to `out`.
fn export_args<'a>(case: &str, ckpt: &'a str, out: &'a str) -> Vec<&'a str> {
    let mut a = vec!["export", "--from", ckpt, "-o", out, "--preset"];
    a.push(preset_of(case).name());
    if case == KITTI {
        a.extend(["--neighbor-limits", KITTI_LIMITS]);
    }
    a
}

// ---------------------------------------------------------------------------------------
// A writer of `torch.save` zip checkpoints: `archive/data.pkl` (pickle protocol 2, tensors
// as `torch._utils._rebuild_tensor_v2` calls on persistent-id storages), `archive/data/<k>`
// (raw little-endian storage bytes), `archive/byteorder`, `archive/version`.
// ---------------------------------------------------------------------------------------

/// A value of the saved object.
enum Py {
    Int(i64),
    /// Tensor, f32 storage.
    F32(Vec<usize>, Vec<f32>),
    /// Tensor, f64 storage.
    F64(Vec<usize>, Vec<f64>),
    /// `dict` (`ordered`: `collections.OrderedDict`, as `state_dict()` returns).
    Dict(Vec<(String, Py)>, bool),
}

struct Pickler {
    out: Vec<u8>,
    storages: Vec<Vec<u8>>,
}

impl Pickler {
    fn global(&mut self, module: &str, name: &str) {
        self.out.push(b'c');
        self.out
            .extend_from_slice(format!("{module}\n{name}\n").as_bytes());
    }

    fn string(&mut self, s: &str) {
        self.out.push(b'X');
        self.out.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.out.extend_from_slice(s.as_bytes());
    }

    fn int(&mut self, v: i64) {
        self.out.push(b'J');
        self.out.extend_from_slice(&(v as i32).to_le_bytes());
    }

    fn int_tuple(&mut self, v: &[usize]) {
        self.out.push(b'(');
        for &x in v {
            self.int(x as i64);
        }
        self.out.push(b't');
    }

    fn tensor(&mut self, storage_type: &str, shape: &[usize], bytes: Vec<u8>) {
        let key = self.storages.len().to_string();
        let numel: usize = shape.iter().product();
        let mut stride = vec![1usize; shape.len()];
        for i in (0..shape.len().saturating_sub(1)).rev() {
            stride[i] = stride[i + 1] * shape[i + 1];
        }
        self.storages.push(bytes);
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.out.push(b'(');
        // Persistent id ('storage', torch.FloatStorage, key, 'cpu', numel).
        self.out.push(b'(');
        self.string("storage");
        self.global("torch", storage_type);
        self.string(&key);
        self.string("cpu");
        self.int(numel as i64);
        self.out.extend_from_slice(b"tQ");
        self.int(0); // storage offset
        self.int_tuple(shape);
        self.int_tuple(&stride);
        self.out.push(0x89); // requires_grad = False
        self.global("collections", "OrderedDict"); // backward hooks
        self.out.extend_from_slice(b")R");
        self.out.extend_from_slice(b"tR");
    }

    fn value(&mut self, v: &Py) {
        match v {
            Py::Int(i) => self.int(*i),
            Py::F32(shape, values) => {
                let bytes = values.iter().flat_map(|x| x.to_le_bytes()).collect();
                self.tensor("FloatStorage", shape, bytes);
            }
            Py::F64(shape, values) => {
                let bytes = values.iter().flat_map(|x| x.to_le_bytes()).collect();
                self.tensor("DoubleStorage", shape, bytes);
            }
            Py::Dict(items, ordered) => {
                if *ordered {
                    self.global("collections", "OrderedDict");
                    self.out.extend_from_slice(b")R");
                } else {
                    self.out.push(b'}');
                }
                if !items.is_empty() {
                    self.out.push(b'(');
                    for (k, v) in items {
                        self.string(k);
                        self.value(v);
                    }
                    self.out.push(b'u');
                }
            }
        }
    }
}

/// Writes `root` as `torch.save` would (zip container, pickle protocol 2).
fn torch_save(root: &Py, path: &Path) {
    let mut p = Pickler {
        out: b"\x80\x02".to_vec(),
        storages: Vec::new(),
    };
    p.value(root);
    p.out.push(b'.');
    let file = std::fs::File::create(path).unwrap();
    let mut z = zip::ZipWriter::new(file);
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut entry = |name: &str, bytes: &[u8]| {
        z.start_file(format!("archive/{name}"), opts).unwrap();
        z.write_all(bytes).unwrap();
    };
    entry("data.pkl", &p.out);
    entry(".format_version", b"1");
    entry(".storage_alignment", b"64");
    entry("byteorder", b"little");
    for (i, s) in p.storages.iter().enumerate() {
        entry(&format!("data/{i}"), s);
    }
    entry("version", b"3\n");
    entry(".data/serialization_id", b"0123456789");
    z.finish().unwrap();
}

/// A state dict as an `OrderedDict` of f32 tensors, keys in `order` first.
fn state_dict_py(sd: &StateDict, order: &[String]) -> Py {
    let mut keys: Vec<&String> = order.iter().filter(|k| sd.get(k).is_some()).collect();
    keys.extend(sd.tensors.keys().filter(|k| !order.contains(k)));
    Py::Dict(
        keys.into_iter()
            .map(|k| {
                let t = &sd.tensors[k];
                (k.clone(), Py::F32(t.shape.clone(), t.values.clone()))
            })
            .collect(),
        true,
    )
}

/// The trainer's checkpoint `{'epoch', 'iteration', 'model': state_dict}` (facts §7.1).
fn trainer_checkpoint(sd: &StateDict, order: &[String]) -> Py {
    Py::Dict(
        vec![
            ("epoch".to_owned(), Py::Int(40)),
            ("iteration".to_owned(), Py::Int(123_456)),
            ("model".to_owned(), state_dict_py(sd, order)),
        ],
        false,
    )
}

fn safetensors_dict(case: &str) -> StateDict {
    import::read_checkpoint(&golden(case, "model.safetensors")).unwrap()
}

fn keys(case: &str) -> Vec<String> {
    key_list(case).into_iter().map(|(k, _)| k).collect()
}

/// Every tensor of the blob at `path` equals `sd` (bitwise, or its f16 rounding), in the
/// order of `order`; returns the blob's configuration.
fn assert_blob_holds(path: &Path, sd: &StateDict, order: &[String], dtype: DType) -> ModelConfig {
    let bytes = AlignedBytes::read(path).unwrap();
    let blob = Blob::parse(bytes.as_slice()).unwrap();
    let names: Vec<&str> = blob.entries().map(|e| e.name).collect();
    assert_eq!(names, order, "blob tensors must be in state-dict order");
    for e in blob.entries() {
        let want = sd.get(e.name).unwrap();
        let dims: Vec<usize> = e.shape.dims().iter().map(|&d| d as usize).collect();
        assert_eq!(dims, want.shape, "{}", e.name);
        assert_eq!(e.dtype, dtype, "{}", e.name);
        let view = blob.view(&e).unwrap();
        match (view.data, dtype) {
            (ViewData::F32(got), DType::F32) => {
                assert_eq!(got.len(), want.values.len(), "{}", e.name);
                for (i, (g, w)) in got.iter().zip(&want.values).enumerate() {
                    assert_eq!(g.to_bits(), w.to_bits(), "{}[{i}]", e.name);
                }
            }
            (ViewData::F16(got), DType::F16) => {
                assert_eq!(got.len(), want.values.len(), "{}", e.name);
                for (i, (g, w)) in got.iter().zip(&want.values).enumerate() {
                    assert_eq!(g.to_bits(), f16::from_f32(*w).to_bits(), "{}[{i}]", e.name);
                }
            }
            _ => panic!("{}: stored dtype differs", e.name),
        }
    }
    *blob.config()
}

// ---------------------------------------------------------------------------------------
// Import
// ---------------------------------------------------------------------------------------

#[test]
fn golden_pth_and_safetensors_import_to_the_same_state_dict() {
    for case in [KITTI, MATCH] {
        let pth = import::read_checkpoint(&golden(case, "model.pth")).unwrap();
        let st = safetensors_dict(case);
        assert_eq!(pth, st, "{case}");
        let list = key_list(case);
        assert_eq!(pth.len(), list.len(), "{case}");
        for (key, shape) in &list {
            let t = pth
                .get(key)
                .unwrap_or_else(|| panic!("{case}: {key} missing"));
            assert_eq!(&t.shape, shape, "{case}: {key}");
            assert_eq!(t.values.len(), t.numel(), "{case}: {key}");
        }
        let alpha = pth.get("optimal_transport.alpha").unwrap();
        assert!(alpha.shape.is_empty(), "alpha is 0-d");
        assert_eq!(alpha.values.len(), 1);
    }
}

#[test]
fn format_is_detected_from_the_content() {
    let dir = tempfile::tempdir().unwrap();
    // A zip pickle named .safetensors and a safetensors file named .pth still read.
    let a = dir.path().join("really-a-zip.safetensors");
    std::fs::copy(golden(MATCH, "model.pth"), &a).unwrap();
    let b = dir.path().join("really-safetensors.pth");
    std::fs::copy(golden(MATCH, "model.safetensors"), &b).unwrap();
    assert_eq!(
        import::detect_format(&a).unwrap(),
        import::CheckpointFormat::PyTorch
    );
    assert_eq!(
        import::detect_format(&b).unwrap(),
        import::CheckpointFormat::Safetensors
    );
    let st = safetensors_dict(MATCH);
    assert_eq!(import::read_checkpoint(&a).unwrap(), st);
    assert_eq!(import::read_checkpoint(&b).unwrap(), st);
}

#[test]
fn trainer_checkpoint_wrapper_pth_tar_imports_the_model_entry() {
    let dir = tempfile::tempdir().unwrap();
    let st = safetensors_dict(MATCH);
    let path = dir.path().join("geotransformer-3dmatch.pth.tar");
    torch_save(&trainer_checkpoint(&st, &keys(MATCH)), &path);
    let sd = import::read_checkpoint(&path).unwrap();
    assert_eq!(
        sd, st,
        "'epoch' and 'iteration' are dropped, 'model' is the state dict"
    );

    // The writer lays files out as torch does: a bare state dict reads like the golden one.
    let bare = dir.path().join("bare.pth");
    torch_save(&state_dict_py(&st, &keys(MATCH)), &bare);
    assert_eq!(import::read_checkpoint(&bare).unwrap(), st);
}

#[test]
fn nested_dicts_flatten_and_scalars_keep_shape_empty() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nested.pth");
    let root = Py::Dict(
        vec![
            ("epoch".to_owned(), Py::Int(1)),
            (
                "model".to_owned(),
                Py::Dict(
                    vec![
                        (
                            "module.sem".to_owned(),
                            Py::Dict(
                                vec![(
                                    "mlp".to_owned(),
                                    Py::F32(vec![2, 3], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.5]),
                                )],
                                false,
                            ),
                        ),
                        ("module.alpha".to_owned(), Py::F32(vec![], vec![0.75])),
                        (
                            "module.double".to_owned(),
                            Py::F64(vec![2], vec![0.1, -2.0]),
                        ),
                    ],
                    true,
                ),
            ),
        ],
        false,
    );
    torch_save(&root, &path);
    let sd = import::read_checkpoint(&path).unwrap();
    let mut want = BTreeMap::new();
    want.insert(
        "sem.mlp".to_owned(),
        TensorData {
            shape: vec![2, 3],
            values: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.5],
        },
    );
    want.insert(
        "alpha".to_owned(),
        TensorData {
            shape: vec![],
            values: vec![0.75],
        },
    );
    want.insert(
        "double".to_owned(),
        TensorData {
            shape: vec![2],
            values: vec![0.1f64 as f32, -2.0],
        },
    );
    assert_eq!(
        sd.tensors, want,
        "dotted keys, DDP 'module.' prefix removed"
    );
}

// ---------------------------------------------------------------------------------------
// Configuration
// ---------------------------------------------------------------------------------------

#[test]
fn widths_come_from_the_checkpoint_and_the_schema_is_the_key_list() {
    for case in [KITTI, MATCH] {
        let sd = safetensors_dict(case);
        let preset = preset_of(case);
        let limits = limits_of(case);
        let c =
            import::resolve_config(&sd, &BaseConfig::Preset(preset), limits.as_deref()).unwrap();
        let mut want = preset.config();
        if let Some(l) = &limits {
            want.backbone.neighbor_limits = [0; 8];
            want.backbone.neighbor_limits[..l.len()].copy_from_slice(l);
        }
        assert_eq!(c, want, "{case}");
        let schema: Vec<(String, Vec<usize>)> = import::expected_tensors(&c)
            .unwrap()
            .iter()
            .map(|(k, s)| (k.clone(), import::validate::dims(s)))
            .collect();
        assert_eq!(schema, key_list(case), "{case}: schema order and shapes");

        // Widths override a preset of the same layout with other widths: the full-width
        // preset plus the small checkpoint gives the small widths (GroupNorm stays the
        // preset's; 32 groups do not divide the 8-channel bottleneck, so that is refused).
        let full = match case {
            KITTI => Preset::GeoTransformerKitti,
            _ => Preset::GeoTransformer3DMatch,
        };
        let inferred = import::infer_config(&sd, &full.config()).unwrap();
        assert_eq!(inferred.backbone.init_dim, 16);
        assert_eq!(inferred.backbone.output_dim, 64);
        assert_eq!(inferred.transformer.hidden_dim, 32);
        assert_eq!(inferred.transformer.output_dim, 64);
        assert_eq!(
            inferred.transformer.input_dim,
            preset.config().transformer.input_dim
        );
        assert_eq!(inferred.backbone.group_norm, 32);
        match import::resolve_config(&sd, &BaseConfig::Preset(full), limits.as_deref()) {
            Err(e @ ConfigError::Invalid { error, .. }) => {
                assert_eq!(
                    error,
                    speal_core::Error::InvalidConfig {
                        field: "backbone.group_norm"
                    }
                );
                // The message names the constraint and the flag that fixes it.
                let msg = e.to_string();
                assert!(
                    msg.contains("GroupNorm groups 32 must divide 8 = init_dim / 2"),
                    "{msg}"
                );
                assert!(msg.contains("--set backbone.group_norm=8"), "{msg}");
            }
            other => panic!("{case}: {other:?}"),
        }
        // ... and with that flag the full preset takes the small checkpoint.
        let fixed = BaseConfig::Preset(full)
            .with_overrides(&["backbone.group_norm=8".to_owned()])
            .unwrap();
        let c = import::resolve_config(&sd, &fixed, limits.as_deref()).unwrap();
        assert_eq!(c.backbone.group_norm, 8, "{case}");
        assert_eq!(c.backbone.init_dim, 16, "{case}");
        if case == KITTI {
            // A KITTI preset still needs its limits, overridden or not.
            let err = import::resolve_config(&sd, &fixed, None).unwrap_err();
            assert!(
                matches!(err, ConfigError::NeighborLimitsUnpublished { .. }),
                "{err:?}"
            );
        }
    }
}

#[test]
fn skeleton_widths_come_from_the_sem_keys() {
    // A SPEAL state dict with N_s = 12, SEM widths 48 and 24, exported with a GeoTransformer
    // preset: the skeleton branch is switched on with the checkpoint's widths.
    let mut c = Preset::SpealKittiSmall.config();
    c.backbone.neighbor_limits[..5].copy_from_slice(&[38, 36, 36, 38, 40]);
    c.skeleton.num_skeleton = 12;
    c.skeleton.mlp_hidden = [48, 24];
    let mut sd = StateDict::default();
    let mut order = Vec::new();
    for (i, (k, s)) in import::expected_tensors(&c)
        .unwrap()
        .into_iter()
        .enumerate()
    {
        let shape = import::validate::dims(&s);
        let n: usize = shape.iter().product();
        let values = (0..n)
            .map(|j| ((i * 31 + j) % 97) as f32 / 97.0 - 0.5)
            .collect();
        sd.tensors.insert(k.clone(), TensorData { shape, values });
        order.push(k);
    }
    assert!(sd.get("sem.mlp.6.weight").is_some());
    assert!(
        sd.get("transformer.skeleton_embedding.proj_d.weight")
            .is_some()
    );
    assert!(
        sd.get("transformer.transformer.layers.0.attention.attention.proj_s.weight")
            .is_some()
    );
    let limits = [38u16, 36, 36, 38, 40];
    let got = import::resolve_config(
        &sd,
        &BaseConfig::Preset(Preset::GeoTransformerKittiSmall),
        Some(&limits),
    )
    .unwrap();
    assert_eq!(got.skeleton.num_skeleton, 12);
    assert_eq!(got.skeleton.mlp_hidden, [48, 24]);
    assert!(import::check_schema(&sd, &got).is_ok());

    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("speal.pth");
    torch_save(&trainer_checkpoint(&sd, &order), &ckpt);
    let out = dir.path().join("speal.speal");
    let o = run(&[
        "export",
        "--from",
        path_str(&ckpt),
        "--preset",
        "speal-kitti-small",
        "--neighbor-limits",
        "38,36,36,38,40",
        "-o",
        path_str(&out),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let blob_config = assert_blob_holds(&out, &sd, &order, DType::F32);
    assert_eq!(blob_config.skeleton.num_skeleton, 12);
    assert_eq!(blob_config.skeleton.mlp_hidden, [48, 24]);
    assert!(text(&o.stdout).contains("skeleton N_s 12 (SEM 48, 24)"));
}

// ---------------------------------------------------------------------------------------
// speal export
// ---------------------------------------------------------------------------------------

#[test]
fn export_f32_is_bit_equal_to_the_safetensors_values() {
    let dir = tempfile::tempdir().unwrap();
    for case in [KITTI, MATCH] {
        let st = safetensors_dict(case);
        let order = keys(case);
        for file in ["model.pth", "model.safetensors"] {
            let ckpt = golden(case, file);
            let out = dir.path().join(format!("{case}-{file}.speal"));
            let o = run(&export_args(case, path_str(&ckpt), path_str(&out)));
            let stdout = text(&o.stdout);
            assert!(o.status.success(), "{case} {file}: {}", text(&o.stderr));
            let config = assert_blob_holds(&out, &st, &order, DType::F32);
            let mut want = preset_of(case).config();
            if let Some(l) = limits_of(case) {
                want.backbone.neighbor_limits = [0; 8];
                want.backbone.neighbor_limits[..l.len()].copy_from_slice(&l);
            }
            assert_eq!(config, want, "{case}");
            let bytes = std::fs::metadata(&out).unwrap().len();
            assert!(
                stdout.contains(&format!("tensors: {}", order.len())),
                "{stdout}"
            );
            // Parameters as PyTorch counts them; the buffers apart, together all of the
            // state dict.
            let buffers: usize = st
                .tensors
                .iter()
                .filter(|(k, _)| speal_core::model::is_buffer(k))
                .map(|(_, t)| t.numel())
                .sum();
            assert!(buffers > 0, "{case}: the checkpoint has kernel points");
            assert!(
                stdout.contains(&format!(
                    "parameters: {} (and {buffers} buffer values)",
                    st.numel() - buffers
                )),
                "{stdout}"
            );
            assert!(stdout.contains(&format!("bytes: {bytes}")), "{stdout}");
        }
    }
}

#[test]
fn export_f16_stores_the_rounded_values() {
    let dir = tempfile::tempdir().unwrap();
    for case in [KITTI, MATCH] {
        let st = safetensors_dict(case);
        let ckpt = golden(case, "model.pth");
        let out = dir.path().join(format!("{case}.f16.speal"));
        let mut args = export_args(case, path_str(&ckpt), path_str(&out));
        args.extend(["--dtype", "f16"]);
        let o = run(&args);
        assert!(o.status.success(), "{case}: {}", text(&o.stderr));
        assert!(text(&o.stdout).contains("dtype: f16"));
        assert_blob_holds(&out, &st, &keys(case), DType::F16);
    }
}

#[test]
fn export_of_a_trainer_checkpoint_and_a_config_file() {
    let dir = tempfile::tempdir().unwrap();
    let st = safetensors_dict(MATCH);
    let ckpt = dir.path().join("geotransformer-3dmatch.pth.tar");
    torch_save(&trainer_checkpoint(&st, &keys(MATCH)), &ckpt);
    let by_preset = dir.path().join("preset.speal");
    let o = run(&export_args(MATCH, path_str(&ckpt), path_str(&by_preset)));
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert_blob_holds(&by_preset, &st, &keys(MATCH), DType::F32);

    // The same configuration as a JSON file gives the same blob.
    let json = dir.path().join("config.json");
    let config = Preset::GeoTransformer3DMatchSmall.config();
    std::fs::write(&json, serde_json::to_string_pretty(&config).unwrap()).unwrap();
    let by_file = dir.path().join("file.speal");
    let o = run(&[
        "export",
        "--from",
        path_str(&ckpt),
        "--config",
        path_str(&json),
        "-o",
        path_str(&by_file),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(text(&o.stdout).contains("base: config file"));
    assert_eq!(
        std::fs::read(&by_file).unwrap(),
        std::fs::read(&by_preset).unwrap()
    );

    // A KITTI-layout configuration file carries its own limits: no --neighbor-limits needed.
    let mut kitti = Preset::GeoTransformerKittiSmall.config();
    kitti.backbone.neighbor_limits[..5].copy_from_slice(&[59, 59, 60, 55, 57]);
    std::fs::write(&json, serde_json::to_string(&kitti).unwrap()).unwrap();
    let o = run(&[
        "export",
        "--from",
        path_str(&golden(KITTI, "model.safetensors")),
        "--config",
        path_str(&json),
        "-o",
        path_str(&by_file),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let blob = AlignedBytes::read(&by_file).unwrap();
    assert_eq!(*Blob::parse(blob.as_slice()).unwrap().config(), kitti);
}

// ---------------------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------------------

#[test]
fn missing_unexpected_and_misshaped_keys_are_reported_together() {
    let mut sd = safetensors_dict(MATCH);
    let missing = "backbone.encoder3_2.unary1.mlp.bias";
    let misshaped = "backbone.encoder2_1.KPConv.bias";
    let unexpected = "backbone.encoder2_1.num_batches_tracked";
    sd.tensors.remove(missing).unwrap();
    let t = sd.tensors.get_mut(misshaped).unwrap();
    t.shape = vec![t.values.len() + 1];
    t.values.push(0.0);
    sd.tensors.insert(
        unexpected.to_owned(),
        TensorData {
            shape: vec![],
            values: vec![7.0],
        },
    );
    let config = Preset::GeoTransformer3DMatchSmall.config();
    match import::check_schema(&sd, &config) {
        Err(SchemaError::Mismatch(m)) => {
            assert_eq!(m.missing, vec![(missing.to_owned(), vec![32])]);
            assert_eq!(m.unexpected, vec![(unexpected.to_owned(), vec![])]);
            assert_eq!(m.misshaped.len(), 1);
            assert_eq!(m.misshaped[0].key, misshaped);
            assert_eq!(m.misshaped[0].expected, vec![8]);
            assert_eq!(m.misshaped[0].found, vec![9]);
        }
        other => panic!("{other:?}"),
    }

    // Through the CLI: one error naming the file and all three keys; no blob is written.
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("broken.pth");
    torch_save(&trainer_checkpoint(&sd, &keys(MATCH)), &ckpt);
    let out = dir.path().join("broken.speal");
    let o = run(&export_args(MATCH, path_str(&ckpt), path_str(&out)));
    assert_eq!(o.status.code(), Some(1));
    let err = text(&o.stderr);
    assert!(err.contains(path_str(&ckpt)), "{err}");
    assert!(
        err.contains("1 missing, 1 unexpected, 1 mis-shaped"),
        "{err}"
    );
    assert!(
        err.contains(&format!("missing:    {missing} [32]")),
        "{err}"
    );
    assert!(
        err.contains(&format!("unexpected: {unexpected} []")),
        "{err}"
    );
    assert!(
        err.contains(&format!("mis-shaped: {misshaped} is [9], expected [8]")),
        "{err}"
    );
    assert!(!out.exists());
}

#[test]
fn kitti_presets_without_neighbor_limits_are_refused() {
    let sd = safetensors_dict(KITTI);
    for p in [
        Preset::GeoTransformerKitti,
        Preset::SpealKitti,
        Preset::GeoTransformerKittiSmall,
        Preset::SpealKittiSmall,
    ] {
        assert!(import::is_kitti_layout(p));
        assert_eq!(
            import::resolve_config(&sd, &BaseConfig::Preset(p), None),
            Err(ConfigError::NeighborLimitsUnpublished {
                preset: p.name(),
                stages: 5
            })
        );
    }
    let dir = tempfile::tempdir().unwrap();
    let ckpt = golden(KITTI, "model.pth");
    let out = dir.path().join("k.speal");
    let o = run(&[
        "export",
        "--from",
        path_str(&ckpt),
        "--preset",
        "geotransformer-kitti-small",
        "-o",
        path_str(&out),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = text(&o.stderr);
    assert!(err.contains(path_str(&ckpt)), "{err}");
    assert!(err.contains("never published"), "{err}");
    assert!(err.contains("--neighbor-limits with 5"), "{err}");
    assert!(!out.exists());

    // The wrong number of limits is refused too.
    let o = run(&[
        "export",
        "--from",
        path_str(&ckpt),
        "--preset",
        "geotransformer-kitti-small",
        "--neighbor-limits",
        "59,59,60,55",
        "-o",
        path_str(&out),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = text(&o.stderr);
    assert!(
        err.contains("5 stages but --neighbor-limits gives 4"),
        "{err}"
    );
}

#[test]
fn corrupt_and_foreign_files_give_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let pth = std::fs::read(golden(MATCH, "model.pth")).unwrap();
    let st = std::fs::read(golden(MATCH, "model.safetensors")).unwrap();
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("text.pth", b"this is not a checkpoint\n".to_vec()),
        ("empty.pth.tar", Vec::new()),
        ("truncated.pth", pth[..pth.len() / 2].to_vec()),
        ("garbage.safetensors", vec![0xFF; 64]),
        ("truncated.safetensors", st[..st.len() / 2].to_vec()),
        ("pickle-list.pth", b"\x80\x02]q\x00.".to_vec()),
    ];
    for (name, bytes) in &cases {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let e = import::read_checkpoint(&path).unwrap_err();
        assert!(matches!(e, ImportError::Format { .. }), "{name}: {e:?}");
        let msg = e.to_string();
        assert!(msg.contains(path_str(&path)), "{name}: {msg}");

        let out = dir.path().join("out.speal");
        let o = run(&export_args(MATCH, path_str(&path), path_str(&out)));
        assert_eq!(o.status.code(), Some(1), "{name}");
        let err = text(&o.stderr);
        assert!(err.contains(path_str(&path)), "{name}: {err}");
        assert!(!out.exists());
    }
    let missing = dir.path().join("nope.pth");
    let e = import::read_checkpoint(&missing).unwrap_err();
    assert!(matches!(e, ImportError::Io { .. }), "{e:?}");
    assert!(e.to_string().contains("nope.pth"));

    // A broken configuration file is named too.
    let json = dir.path().join("bad.json");
    std::fs::write(&json, "{\"backbone\": 3}").unwrap();
    let o = run(&[
        "export",
        "--from",
        path_str(&golden(MATCH, "model.pth")),
        "--config",
        path_str(&json),
        "-o",
        path_str(&dir.path().join("x.speal")),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o.stderr).contains("bad.json"));
}

#[test]
fn usage_errors_exit_2() {
    let ckpt = golden(MATCH, "model.pth");
    let c = path_str(&ckpt);
    for args in [
        vec!["export", "--from", c, "-o", "x.speal"],
        vec![
            "export",
            "--from",
            c,
            "--preset",
            "no-such-preset",
            "-o",
            "x.speal",
        ],
        vec![
            "export",
            "--from",
            c,
            "--preset",
            "geotransformer-3dmatch-small",
            "--config",
            "c.json",
            "-o",
            "x.speal",
        ],
        vec![
            "export",
            "--from",
            c,
            "--preset",
            "geotransformer-3dmatch-small",
            "--dtype",
            "f64",
            "-o",
            "x.speal",
        ],
        vec![
            "export",
            "--preset",
            "geotransformer-3dmatch-small",
            "-o",
            "x.speal",
        ],
        // A checkpoint and initial weights at once.
        vec![
            "export",
            "--from",
            c,
            "--init",
            "1",
            "--preset",
            "speal-micro",
            "-o",
            "x.speal",
        ],
    ] {
        let o = run(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", text(&o.stderr));
    }
}

/// `--init SEED`: the trainer's initial weights, the same bytes for the same seed, other bytes
/// for another seed, in the preset's configuration.
#[test]
fn init_exports_the_initial_weights() {
    let dir = tempfile::tempdir().unwrap();
    let export = |seed: &str, name: &str| {
        let out = dir.path().join(name);
        let o = run(&[
            "export",
            "--init",
            seed,
            "--preset",
            "speal-micro",
            "--dtype",
            "f16",
            "-o",
            path_str(&out),
        ]);
        assert!(o.status.success(), "{}", text(&o.stderr));
        assert!(text(&o.stdout).contains(&format!("initial weights (seed {seed})")));
        std::fs::read(out).unwrap()
    };
    let (a, b, c) = (
        export("1", "a.speal"),
        export("1", "b.speal"),
        export("2", "c.speal"),
    );
    assert_eq!(a, b);
    assert_ne!(a, c);
    let bytes = AlignedBytes::copy_from(&a);
    let blob = Blob::parse(bytes.as_slice()).unwrap();
    assert_eq!(*blob.config(), Preset::SpealMicro.config());
}
