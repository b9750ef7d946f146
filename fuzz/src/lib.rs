//! Fuzz harnesses of every input surface: each takes arbitrary bytes and must return without
//! a panic, an abort, undefined behaviour, a leak or a hang, whatever the bytes. The
//! libFuzzer entry points (`fuzz_targets/`, feature `fuzz`) call them; `tests/corpus.rs`
//! replays the seed corpus and every regression input through them on stable Rust.
//!
//! * [`model_open`]: `Model::open` on arbitrary bytes;
//! * [`model_mutate`]: a valid blob with mutated prefix, header, table or payload (CRC fixed
//!   up, so that the checks behind it are reached);
//! * [`cloud_read`]: every point cloud reader (PLY, PCD, LAS/LAZ, KITTI `.bin`, `.npy`, `.xyz`);
//! * [`checkpoint_import`]: `.pth` (zip, pickle) and `.safetensors` import;
//! * [`register`]: `register` on a tiny model with arbitrary clouds and capacities;
//! * [`c_abi`]: the C entry points with arbitrary lengths and null pointers.
#![allow(unsafe_code)]

use std::io::Write as _;
use std::path::PathBuf;
use std::sync::OnceLock;

use speal_core::blob::{PREFIX_LEN, Prefix, blob_crc};
use speal_core::capi::{self, SpealCapacity, SpealModel, SpealOutputs, SpealResult};
use speal_core::config::BlockList;
use speal_core::config::MAX_STAGES;
use speal_core::input::Point;
use speal_core::tensor::DType;
use speal_core::workspace::Capacity;
use speal_core::{Model, ModelConfig, Options, Preset, workspace_bytes};
use speal_exporter::blob::{AlignedBytes, random_blob};
use speal_exporter::cloud::{CloudFormat, read_cloud_as};

/// Largest arena a harness allocates; larger plans are only sized, not run.
const ARENA_LIMIT: usize = 64 << 20;

/// The model of the harnesses that run the pipeline: `speal-tiny` cut to three stages and
/// the narrowest widths the configuration allows, so that one registration takes
/// milliseconds.
pub fn fuzz_config() -> ModelConfig {
    let mut c = Preset::SpealTiny.config();
    c.backbone.num_stages = 3;
    c.backbone.neighbor_limits = [24, 24, 24, 0, 0, 0, 0, 0];
    c.backbone.init_dim = 2;
    c.backbone.group_norm = 1;
    c.backbone.output_dim = 4;
    c.transformer.input_dim = 2 << 3;
    c.transformer.hidden_dim = 4;
    c.transformer.output_dim = 4;
    c.transformer.num_heads = 1;
    c.transformer.blocks = BlockList::self_cross(1);
    c.skeleton.num_skeleton = 4;
    c.skeleton.mlp_hidden = [4, 4];
    c.skeleton.num_correspondences = 4;
    c.skeleton.num_kept = 2;
    c.matching.num_correspondences = 16;
    c.matching.num_points_in_patch = 8;
    c.matching.num_sinkhorn_iterations = 10;
    c
}

/// The blob of [`fuzz_config`] (f32, uniform random weights from seed 1), built once.
pub fn fuzz_blob() -> &'static AlignedBytes {
    static BLOB: OnceLock<AlignedBytes> = OnceLock::new();
    BLOB.get_or_init(|| {
        let bytes = random_blob(&fuzz_config(), DType::F32, 1).expect("the fuzz configuration");
        AlignedBytes::copy_from(&bytes)
    })
}

/// Bytes read front to back; zeros once exhausted.
struct Input<'a>(&'a [u8]);

impl Input<'_> {
    fn u8(&mut self) -> u8 {
        match self.0.split_first() {
            Some((b, rest)) => {
                self.0 = rest;
                *b
            }
            None => 0,
        }
    }

    fn u16(&mut self) -> u16 {
        u16::from_le_bytes([self.u8(), self.u8()])
    }

    fn u32(&mut self) -> u32 {
        u32::from_le_bytes([self.u8(), self.u8(), self.u8(), self.u8()])
    }

    fn bool(&mut self) -> bool {
        self.u8() & 1 == 1
    }
}

/// A file holding `bytes` with extension `ext`, unique to this process and call site.
fn temp_file(tag: &str, ext: &str, bytes: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir();
    let path = dir.join(format!("speal-fuzz-{}-{tag}.{ext}", std::process::id()));
    let mut f = std::fs::File::create(&path).expect("creating a temporary file");
    f.write_all(bytes).expect("writing a temporary file");
    path
}

/// What an opened model answers without running it: counts, sizes and capacity checks.
fn exercise(model: &Model<'_>) {
    let _ = (model.tensor_count(), model.parameter_count());
    let c = model.config();
    let _ = c.validate();
    for cap in [
        Capacity::for_points(0),
        Capacity::for_points(64),
        Capacity::geometric(1 << 20, 2),
        Capacity::for_points(u32::MAX),
    ] {
        if cap.validate(c).is_ok() {
            let _ = workspace_bytes(c, &cap);
        }
    }
}

/// `Model::open` on arbitrary bytes, aligned and misaligned.
pub fn model_open(data: &[u8]) {
    let aligned = AlignedBytes::copy_from(data);
    if let Ok(m) = Model::open(aligned.as_slice()) {
        exercise(&m);
    }
    let mut shifted = vec![0u8; data.len() + 1];
    shifted[1..].copy_from_slice(data);
    if let Ok(m) = Model::open(&shifted[1..]) {
        exercise(&m);
    }
}

/// The fuzz blob with up to 16 byte mutations (`offset u32, xor u8`; offsets past the prefix
/// are taken modulo the blob, so header, table and payload are all reached), an optional
/// truncation, and the CRC recomputed so that the parser gets past it.
pub fn model_mutate(data: &[u8]) {
    let mut input = Input(data);
    let mut blob = fuzz_blob().as_slice().to_vec();
    let n = (input.u8() % 17) as usize;
    for _ in 0..n {
        let at = input.u32() as usize % blob.len();
        blob[at] ^= input.u8();
    }
    if input.bool() {
        let keep = input.u32() as usize % (blob.len() + 1);
        blob.truncate(keep);
    }
    if blob.len() >= PREFIX_LEN
        && let Ok(mut prefix) = Prefix::decode(&blob)
    {
        let len = prefix.total_len().ok().map(|l| l as usize);
        if let Some(len) = len.filter(|&l| (PREFIX_LEN..=blob.len()).contains(&l)) {
            prefix.crc = blob_crc(&blob[..len]);
            blob[..PREFIX_LEN].copy_from_slice(&prefix.encode());
        }
    }
    let aligned = AlignedBytes::copy_from(&blob);
    let Ok(model) = Model::open(aligned.as_slice()) else {
        return;
    };
    exercise(&model);
    // Same configuration (the mutations hit tensors): run it on a fixed small pair.
    if *model.config() == fuzz_config() {
        let pair: Vec<Point> = (0..96)
            .map(|i| {
                let t = i as f32 * 0.37;
                [libm_free_cos(t) * 6.0, (i % 7) as f32 * 0.9, t * 0.5]
            })
            .collect();
        run_register(&model, &Capacity::for_points(96), &pair, &pair, false);
    }
}

/// A cheap deterministic curve coordinate (no transcendental needed).
fn libm_free_cos(t: f32) -> f32 {
    let x = t % 6.0 - 3.0;
    1.0 - x * x / 4.5
}

/// Registers and checks the outcome: an error, or a finite transform.
fn run_register(model: &Model<'_>, cap: &Capacity, src: &[Point], r: &[Point], short: bool) {
    if cap.validate(model.config()).is_err() {
        return;
    }
    let need = workspace_bytes(model.config(), cap);
    if need > ARENA_LIMIT {
        return;
    }
    let len = if short { need.saturating_sub(64) } else { need };
    let mut arena = vec![0u64; len.div_ceil(8)];
    let bytes = &mut bytemuck_bytes(&mut arena)[..len];
    match speal_core::register(model, cap, bytes, src, r, Options::default()) {
        Ok(out) => {
            assert!(!short, "a workspace short by 64 bytes was accepted");
            assert!(
                out.transform.iter().flatten().all(|v| v.is_finite()),
                "register returned a non-finite transform: {:?}",
                out.transform
            );
        }
        Err(e) => {
            // Every error has a code and a message.
            assert!(e.code() != 0);
            let _ = e.to_string();
        }
    }
}

fn bytemuck_bytes(words: &mut [u64]) -> &mut [u8] {
    // SAFETY: u64 has no padding; any byte pattern is a valid u8.
    unsafe { core::slice::from_raw_parts_mut(words.as_mut_ptr().cast::<u8>(), words.len() * 8) }
}

/// Every point cloud reader: the first byte picks the format, the rest is the file.
pub fn cloud_read(data: &[u8]) {
    // The LAS reader turns a panic of the `laz` decoder on a damaged stream (its debug
    // assertions, on in fuzzing builds) into the file's error; the fuzzer's panic hook, which
    // aborts on every panic, lets those through to the reader and aborts on any other.
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let fuzzer_hook = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let in_laz = info.location().is_some_and(|l| l.file().contains("/laz-"));
            if !in_laz {
                fuzzer_hook(info);
            }
        }));
    });
    let mut input = Input(data);
    let (format, ext) = match input.u8() % 7 {
        0 => (CloudFormat::Ply, "ply"),
        1 => (CloudFormat::Pcd, "pcd"),
        2 => (CloudFormat::Las, "las"),
        3 => (CloudFormat::Las, "laz"),
        4 => (CloudFormat::KittiBin, "bin"),
        5 => (CloudFormat::Npy, "npy"),
        _ => (CloudFormat::Xyz, "xyz"),
    };
    let path = temp_file("cloud", ext, input.0);
    if let Ok(cloud) = read_cloud_as(&path, format) {
        assert!(
            cloud.points.iter().flatten().all(|v| v.is_finite()),
            "a reader returned a non-finite point"
        );
    }
    let _ = std::fs::remove_file(path);
}

/// Checkpoint import: the first byte picks `.pth` or `.safetensors`, the rest is the file; a
/// state dict that loads is then matched against a configuration.
pub fn checkpoint_import(data: &[u8]) {
    let mut input = Input(data);
    let ext = if input.bool() { "safetensors" } else { "pth" };
    let path = temp_file("ckpt", ext, input.0);
    if let Ok(sd) = speal_exporter::import::read_checkpoint(&path) {
        let _ = speal_exporter::import::infer_config(&sd, &fuzz_config());
        let _ = speal_exporter::import::check_schema(&sd, &fuzz_config());
        let base = speal_exporter::import::BaseConfig::Preset(Preset::SpealTiny);
        let _ = speal_exporter::import::resolve_config(&sd, &base, Some(&[40, 40, 40, 40, 40]));
    }
    let _ = std::fs::remove_file(path);
}

/// One coordinate: an i16 step at a scale the input picks (sub-millimetre to 1e30, and
/// subnormal), or a non-finite value.
fn coordinate(input: &mut Input<'_>, scale: f32) -> f32 {
    let v = input.u16() as i16;
    match v {
        i16::MIN => f32::NAN,
        i16::MAX => f32::INFINITY,
        -32767 => f32::NEG_INFINITY,
        _ => v as f32 * scale,
    }
}

fn cloud(input: &mut Input<'_>, n: usize) -> Vec<Point> {
    const SCALES: [f32; 8] = [1e-3, 0.05, 0.3, 1.0, 1e3, 1e30, 1e-40, 0.0];
    let scale = SCALES[input.u8() as usize % SCALES.len()];
    // Points repeat with a period the input picks (1: every point the same).
    let period = (input.u16() as usize).max(1);
    let mut base = Vec::new();
    for _ in 0..n.min(period) {
        base.push([
            coordinate(input, scale),
            coordinate(input, scale),
            coordinate(input, scale),
        ]);
    }
    (0..n).map(|i| base[i % base.len().max(1)]).collect()
}

fn capacity(input: &mut Input<'_>) -> Capacity {
    let points = match input.u8() % 4 {
        0 => input.u16() as u32 % 1024,
        1 => input.u32(),
        2 => 512,
        _ => 0,
    };
    let mut cap = Capacity::for_points(points);
    if input.bool() {
        for s in 1..MAX_STAGES {
            cap.level_points[s] = input.u16() as u32;
        }
    }
    cap.skeleton = match input.u8() % 3 {
        0 => 4,
        1 => input.u8() as u32,
        _ => input.u32(),
    };
    cap.correspondences = if input.bool() { input.u32() } else { 0 };
    cap
}

/// `register` on the fuzz model with arbitrary clouds (up to 2 047 points, duplicates,
/// non-finite, subnormal and huge coordinates) and capacities, and a workspace that is
/// sometimes 64 bytes short.
pub fn register(data: &[u8]) {
    let mut input = Input(data);
    let model = Model::open(fuzz_blob().as_slice()).expect("the fuzz blob opens");
    let cap = capacity(&mut input);
    let short = input.u8() == 0xA5;
    let n_ref = (input.u16() % 2048) as usize;
    let n_src = (input.u16() % 2048) as usize;
    let r = cloud(&mut input, n_ref);
    let s = if input.bool() {
        r.clone()
    } else {
        cloud(&mut input, n_src)
    };
    run_register(&model, &cap, &s, &r, short);
}

/// Storage for one opened model.
fn storage() -> Vec<u64> {
    vec![0u64; capi::speal_model_storage_size().div_ceil(8) + 1]
}

/// The C entry points with arbitrary lengths (never past the real buffers) and null pointers.
pub fn c_abi(data: &[u8]) {
    let mut input = Input(data);
    // Error texts for any code.
    let text = capi::speal_error_describe(input.u32() as i32);
    assert!(!text.is_null());

    let blob = fuzz_blob().as_slice();
    let own = AlignedBytes::copy_from(input.0);
    let (src_blob, full) = if input.bool() {
        (blob, blob.len())
    } else {
        (own.as_slice(), own.as_slice().len())
    };
    let blob_len = if input.bool() {
        full
    } else {
        input.u32() as usize % (full + 1)
    };
    let mut store = storage();
    let store_len = if input.bool() {
        store.len() * 8
    } else {
        input.u16() as usize % (store.len() * 8 + 1)
    };
    let mut model: *const SpealModel = core::ptr::null();
    let null_blob = input.u8() == 1;
    let null_store = input.u8() == 1;
    let null_out = input.u8() == 1;
    // SAFETY: every non-null pointer is valid for the length passed with it.
    let rc = unsafe {
        capi::speal_model_open(
            if null_blob {
                core::ptr::null()
            } else {
                src_blob.as_ptr()
            },
            blob_len,
            if null_store {
                core::ptr::null_mut()
            } else {
                store.as_mut_ptr().cast()
            },
            store_len,
            if null_out {
                core::ptr::null_mut()
            } else {
                &mut model
            },
        )
    };
    if rc == capi::SPEAL_OK {
        // SAFETY: a model just opened into `store`.
        let mut info = core::mem::MaybeUninit::uninit();
        let _ = unsafe { capi::speal_model_info(model, info.as_mut_ptr()) };
    }
    // Run the rest on the fuzz model, opened properly.
    let mut store = storage();
    let mut model: *const SpealModel = core::ptr::null();
    // SAFETY: valid blob, storage and out pointer.
    let rc = unsafe {
        capi::speal_model_open(
            blob.as_ptr(),
            blob.len(),
            store.as_mut_ptr().cast(),
            store.len() * 8,
            &mut model,
        )
    };
    assert_eq!(rc, capi::SPEAL_OK);
    let cap = SpealCapacity {
        points: input.u16() as u32 % 1024,
        level_points: [0; MAX_STAGES],
        skeleton: 4 + input.u8() as u32 % 8,
        correspondences: 0,
    };
    let mut need = 0usize;
    let null_model = input.u8() == 1;
    let null_cap = input.u8() == 1;
    // SAFETY: valid or null pointers.
    let rc = unsafe {
        capi::speal_workspace_bytes(
            if null_model { core::ptr::null() } else { model },
            if null_cap { core::ptr::null() } else { &cap },
            if input.u8() == 1 {
                core::ptr::null_mut()
            } else {
                &mut need
            },
        )
    };
    if rc != capi::SPEAL_OK || need > ARENA_LIMIT {
        return;
    }
    let mut arena = vec![0u64; need.div_ceil(8) + 1];
    let arena_len = if input.bool() {
        need
    } else {
        input.u32() as usize % (need + 1)
    };
    let n_ref = input.u16() as usize % 1024;
    let n_src = input.u16() as usize % 1024;
    let r: Vec<f32> = cloud(&mut input, n_ref).into_iter().flatten().collect();
    let s: Vec<f32> = cloud(&mut input, n_src).into_iter().flatten().collect();
    let max_corr = input.u16() as u32 % 4096;
    let max_coarse = input.u8() as u32;
    let max_skel = input.u8() as u32 % 16;
    let mut corr = vec![0f32; max_corr as usize * 3];
    let mut corr2 = vec![0f32; max_corr as usize * 3];
    let mut scores = vec![0f32; max_corr as usize];
    let mut cref = vec![0u32; max_coarse as usize];
    let mut csrc = vec![0u32; max_coarse as usize];
    let mut cscore = vec![0f32; max_coarse as usize];
    let mut ckind = vec![0u8; max_coarse as usize];
    let mut sk = [
        vec![0f32; max_skel as usize * 3],
        vec![0f32; max_skel as usize * 3],
    ];
    let mut rad = [vec![0f32; max_skel as usize], vec![0f32; max_skel as usize]];
    let mask = input.u16();
    let p = |bit: u16, ptr: *mut f32| {
        if mask & (1 << bit) != 0 {
            ptr
        } else {
            core::ptr::null_mut()
        }
    };
    let outputs = SpealOutputs {
        corr_ref_points: p(0, corr.as_mut_ptr()),
        corr_src_points: p(1, corr2.as_mut_ptr()),
        corr_scores: p(2, scores.as_mut_ptr()),
        max_correspondences: max_corr,
        coarse_ref: if mask & 8 != 0 {
            cref.as_mut_ptr()
        } else {
            core::ptr::null_mut()
        },
        coarse_src: if mask & 16 != 0 {
            csrc.as_mut_ptr()
        } else {
            core::ptr::null_mut()
        },
        coarse_scores: p(5, cscore.as_mut_ptr()),
        coarse_kinds: if mask & 64 != 0 {
            ckind.as_mut_ptr()
        } else {
            core::ptr::null_mut()
        },
        max_coarse,
        ref_skeleton_points: p(7, sk[0].as_mut_ptr()),
        src_skeleton_points: p(8, sk[1].as_mut_ptr()),
        ref_skeleton_radii: p(9, rad[0].as_mut_ptr()),
        src_skeleton_radii: p(10, rad[1].as_mut_ptr()),
        max_skeleton: max_skel,
    };
    let mut result = SpealResult {
        transform: [0.0; 16],
        inliers: 0,
        num_correspondences: 0,
        num_coarse: 0,
        num_skeleton: 0,
    };
    let null_src = mask & (1 << 11) != 0;
    let null_outputs = mask & (1 << 12) != 0;
    // SAFETY: every non-null pointer is valid for the count passed with it.
    let rc = unsafe {
        capi::speal_register(
            model,
            &cap,
            arena.as_mut_ptr().cast(),
            arena_len,
            if null_src {
                core::ptr::null()
            } else {
                s.as_ptr()
            },
            n_src,
            r.as_ptr(),
            n_ref,
            if null_outputs {
                core::ptr::null()
            } else {
                &outputs
            },
            &mut result,
        )
    };
    if rc == capi::SPEAL_OK {
        assert!(result.transform.iter().all(|v| v.is_finite()));
        assert!(result.num_correspondences <= max_corr || outputs_unused(mask, null_outputs));
    }
}

/// Whether no correspondence array was passed (then any count is fine).
fn outputs_unused(mask: u16, null_outputs: bool) -> bool {
    null_outputs || mask & 0b111 == 0
}
