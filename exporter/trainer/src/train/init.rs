//! Initial weights of a model to train, as the official code initialises its modules
//! (facts §2 "Initialisation", §3.1, §4.2, §5.4):
//!
//! * KPConv `weights` `[K, C_in, C_out]`: Kaiming-uniform with a = √5, PyTorch's fan-in rule for
//!   a 3-d tensor giving fan_in = C_in · C_out, so the bound is 1/√fan_in; KPConv `bias` uniform
//!   in ±1/√fan_in with the same fan-in;
//! * `kernel_points` `[K, 3]`: the official 15-point disposition with its centre point (facts
//!   §2 table), jittered by N(0, 0.01²) per coordinate, scaled by the layer's radius ρ_s and
//!   rotated about z by a random angle, per layer (`load_kernels(radius, 15, 3, 'center')`);
//! * `nn.Linear` `weight` `[out, in]` and `bias`: uniform in ±1/√in (PyTorch's default);
//! * GroupNorm / LayerNorm: γ = 1, β = 0;
//! * `div_term`: the sinusoidal embedding's constant (facts §4.2);
//! * `optimal_transport.alpha`: 1.0 (facts Appendix A, "α init 1.0").
//!
//! Every draw comes from one seeded generator in the schema's tensor order, so a seed fixes
//! the initial state dict bit for bit.

use speal_core::ModelConfig;
use speal_core::model::schema::{self, Scope};
use speal_exporter::blob::SplitMix64;
use speal_exporter::import::{StateDict, TensorData};

/// The official unit-scale 15-point kernel disposition with a fixed centre (facts §2).
#[allow(clippy::excessive_precision)]
const DISPOSITION_15: [[f64; 3]; 15] = [
    [0.0, 0.0, 0.0],
    [
        -0.49820612446519752,
        0.41826796715512771,
        0.11736718319251960,
    ],
    [
        -0.24123564899318725,
        -0.34214048364890648,
        -0.51154809691734937,
    ],
    [
        -0.28288080073983218,
        -0.58614265916157371,
        0.11553227719987667,
    ],
    [
        0.29054036421745955,
        -0.10093209154426704,
        -0.58509100177475326,
    ],
    [
        0.42820039044957797,
        0.39929883025634566,
        -0.30681813398215169,
    ],
    [
        -0.63586492786334703,
        -0.081964407727659838,
        -0.16090402983021967,
    ],
    [
        -0.43181081916559372,
        -0.14729416644105348,
        0.47830957478722991,
    ],
    [
        -0.044666001624735101,
        0.27973214136338759,
        0.59723308192037261,
    ],
    [
        0.22552417024986607,
        -0.34462543541129897,
        0.50794659011810372,
    ],
    [
        0.63889212311574572,
        -0.16914905918114065,
        -0.011901081494663384,
    ],
    [
        -0.22552414870165857,
        0.34462545113052062,
        -0.50794658902576018,
    ],
    [
        0.49054665545314652,
        0.26880703235056747,
        0.35219206363799427,
    ],
    [
        0.25233083792271604,
        -0.59706652604393262,
        -0.12951142127628598,
    ],
    [
        0.03415393794300986,
        0.65858341266389342,
        0.045139583770273363,
    ],
];

/// Standard deviation of the kernel-point jitter, in units of the radius (facts §2).
const KERNEL_JITTER: f64 = 0.01;

/// A standard normal draw (Box–Muller on two uniform draws in (0, 1]).
fn normal(rng: &mut SplitMix64) -> f64 {
    let u = |r: &mut SplitMix64| ((r.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
    let (a, b) = (u(rng), u(rng));
    (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
}

/// Uniform in `[-bound, bound)`.
fn uniform(rng: &mut SplitMix64, n: usize, bound: f32) -> Vec<f32> {
    (0..n).map(|_| bound * rng.next_f32()).collect()
}

/// The KPConv radius ρ of the layer named by `scope`: the radius of the stage whose points
/// are the layer's supports (facts §2 table: a strided block's kernel lives at the previous
/// stage's radius).
fn kpconv_radius(config: &ModelConfig, scope: Scope) -> f64 {
    let stage = match scope {
        Scope::Encoder { stage, block } => {
            let s = stage as usize;
            if s > 0 && block == 0 { s - 1 } else { s }
        }
        _ => 0,
    };
    f64::from(config.radius(stage))
}

/// Kernel points of one layer of radius `rho`: jittered disposition × ρ, rotated by −θ about z
/// (row vectors times R(θ)), rounded to f32.
fn kernel_points(rng: &mut SplitMix64, k: usize, rho: f64) -> Vec<f32> {
    let theta = std::f64::consts::TAU * (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    let (s, c) = theta.sin_cos();
    let mut out = Vec::with_capacity(k * 3);
    for p in DISPOSITION_15.iter().cycle().take(k) {
        let q = p.map(|v| (v + KERNEL_JITTER * normal(rng)) * rho);
        // [x y z] · [[c, −s, 0], [s, c, 0], [0, 0, 1]]
        out.extend([q[0] * c + q[1] * s, -q[0] * s + q[1] * c, q[2]].map(|v| v as f32));
    }
    out
}

/// The initial state dict of `config` (every tensor of its schema) from `seed`.
pub fn initial_state(config: &ModelConfig, seed: u64) -> Result<StateDict, speal_core::Error> {
    let mut keys = Vec::new();
    schema::for_each_tensor(config, |k, s| {
        keys.push((
            k,
            k.to_string(),
            s.dims().iter().map(|&d| d as usize).collect::<Vec<_>>(),
        ))
    })?;
    let mut rng = SplitMix64(seed ^ 0x5EA1_1A17_0000_0001);
    let mut state = StateDict::default();
    let find = |state: &StateDict, name: &str| state.get(name).map(|t| t.shape.clone());
    for (key, name, shape) in keys {
        let n: usize = shape.iter().product();
        let local = key.local;
        let values = if local.ends_with("kernel_points") {
            kernel_points(&mut rng, shape[0], kpconv_radius(config, key.scope))
        } else if local.ends_with("div_term") {
            let d = 2 * n;
            (0..n)
                .map(|i| (-(2.0 * i as f64) * 10000f64.ln() / d as f64).exp() as f32)
                .collect()
        } else if name == "optimal_transport.alpha" {
            vec![1.0; n.max(1)]
        } else if local.ends_with("KPConv.weights") {
            let fan_in = shape[1] * shape[2];
            uniform(&mut rng, n, 1.0 / (fan_in as f32).sqrt())
        } else if local.ends_with("KPConv.bias") {
            let weights = name.replace("KPConv.bias", "KPConv.weights");
            let fan_in = find(&state, &weights).map_or(n, |w| w[1] * w[2]);
            uniform(&mut rng, n, 1.0 / (fan_in as f32).sqrt())
        } else if shape.len() == 2 {
            uniform(&mut rng, n, 1.0 / (shape[1] as f32).sqrt())
        } else if local.ends_with("bias") {
            let weight = format!("{}weight", name.strip_suffix("bias").unwrap_or(&name));
            match find(&state, &weight) {
                // A Linear's bias: ±1/√in of its weight.
                Some(w) if w.len() == 2 => uniform(&mut rng, n, 1.0 / (w[1] as f32).sqrt()),
                // A norm's β.
                _ => vec![0.0; n],
            }
        } else if local.ends_with("weight") && shape.len() == 1 {
            vec![1.0; n]
        } else {
            uniform(&mut rng, n, 1.0)
        };
        state.tensors.insert(name, TensorData { shape, values });
    }
    Ok(state)
}

/// Prefix of the skeleton-aware structure embedding's projections (spec §3.2).
const SKELETON_EMBEDDING: &str = "transformer.skeleton_embedding.";

/// What [`warm_state`] took from the trained weights and what it initialised.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WarmStart {
    /// Tensors copied from the trained weights.
    pub loaded: usize,
    /// Tensors of the model the trained weights lack, initialised as [`initial_state`] does.
    pub fresh: Vec<String>,
    /// Tensors the trained weights lack that start at zero (the skeleton embedding's).
    pub zeroed: Vec<String>,
    /// Tensors of the trained weights that the model has no use for.
    pub unused: Vec<String>,
}

/// The initial state dict of `config` warm-started from `trained`: every tensor that `trained`
/// holds under the same key is copied (its shape must match), the others are initialised from
/// `seed` as [`initial_state`] does — except the skeleton-aware structure embedding's
/// projections (`proj_d`, `proj_a`, spec §3.2), which start at zero when `trained` lacks them.
///
/// With a zero embedding `r^s = 0`, so the skeleton term of every self-attention score is
/// constant along a row and the skeleton-aware positional encoding `E′` vanishes: a SPEAL
/// model warm-started from its GeoTransformer ablation starts as that network with the
/// skeleton points as extra tokens, and the skeleton branch is learnt on top of it. Gradients
/// reach the projections from the first step through `E′` (cross layers) and `proj_s`.
pub fn warm_state(
    config: &ModelConfig,
    seed: u64,
    trained: &StateDict,
) -> Result<(StateDict, WarmStart), String> {
    let mut state = initial_state(config, seed).map_err(|e| e.to_string())?;
    let mut report = WarmStart::default();
    let mut mismatched = Vec::new();
    for (name, t) in state.tensors.iter_mut() {
        match trained.get(name) {
            Some(src) if src.shape == t.shape => {
                t.values.clone_from(&src.values);
                report.loaded += 1;
            }
            Some(src) => mismatched.push(format!("{name} {:?} (model {:?})", src.shape, t.shape)),
            None if name.starts_with(SKELETON_EMBEDDING) => {
                t.values.iter_mut().for_each(|v| *v = 0.0);
                report.zeroed.push(name.clone());
            }
            None => report.fresh.push(name.clone()),
        }
    }
    if !mismatched.is_empty() {
        return Err(format!(
            "{} tensor(s) of the trained weights have another shape than this model's (a \
             different layout): {}",
            mismatched.len(),
            mismatched.join(", ")
        ));
    }
    if report.loaded == 0 {
        return Err("the trained weights hold none of this model's tensors".into());
    }
    report.unused = trained
        .tensors
        .keys()
        .filter(|k| state.get(k).is_none())
        .cloned()
        .collect();
    Ok((state, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use speal_core::Preset;

    #[test]
    fn initial_state_follows_the_official_rules() {
        let config = Preset::SpealTiny.config();
        let a = initial_state(&config, 3).unwrap();
        assert_eq!(a, initial_state(&config, 3).unwrap());
        assert_ne!(a, initial_state(&config, 4).unwrap());
        let mut n = 0;
        schema::for_each_tensor(&config, |_, _| n += 1).unwrap();
        assert_eq!(a.len(), n);
        let t = |k: &str| a.get(k).unwrap_or_else(|| panic!("{k}"));
        assert_eq!(t("optimal_transport.alpha").values, vec![1.0]);
        assert!(
            t("backbone.encoder1_1.norm.norm.weight")
                .values
                .iter()
                .all(|&v| v == 1.0)
        );
        assert!(
            t("backbone.encoder1_1.norm.norm.bias")
                .values
                .iter()
                .all(|&v| v == 0.0)
        );
        // KPConv weights within ±1/√(C_in·C_out), and not all equal.
        let w = t("backbone.encoder2_2.KPConv.weights");
        let bound = 1.0 / ((w.shape[1] * w.shape[2]) as f32).sqrt();
        assert!(w.values.iter().all(|v| v.abs() <= bound));
        assert!(w.values.iter().any(|&v| v != w.values[0]));
        // Kernel points: centre near 0, the others near 0.66 ρ, ρ = the stage radius.
        for (key, stage) in [
            ("backbone.encoder1_1.KPConv.kernel_points", 0),
            ("backbone.encoder2_1.KPConv.kernel_points", 0),
            ("backbone.encoder3_2.KPConv.kernel_points", 2),
        ] {
            let rho = f64::from(config.radius(stage));
            let kp = &t(key).values;
            let norm = |i: usize| {
                (0..3)
                    .map(|a| f64::from(kp[3 * i + a]).powi(2))
                    .sum::<f64>()
                    .sqrt()
            };
            assert!(norm(0) < 0.05 * rho, "{key}");
            for i in 1..15 {
                assert!(
                    (norm(i) / rho - 0.66).abs() < 0.05,
                    "{key} {i}: {}",
                    norm(i) / rho
                );
            }
        }
        // A Linear's bias follows its weight's fan-in.
        let b = t("transformer.in_proj.bias");
        let win = t("transformer.in_proj.weight").shape[1] as f32;
        assert!(b.values.iter().all(|v| v.abs() <= 1.0 / win.sqrt()));
        assert!(b.values.iter().any(|&v| v != 0.0));
    }
    #[test]
    fn warm_state_copies_the_ablation_and_zeroes_the_skeleton_embedding() {
        let speal = Preset::SpealTiny.config();
        let mut geo = speal;
        geo.skeleton.num_skeleton = 0;
        let trained = initial_state(&geo, 11).unwrap();
        let (w, report) = warm_state(&speal, 3, &trained).unwrap();
        let fresh = initial_state(&speal, 3).unwrap();
        assert_eq!(report.loaded, trained.len());
        assert!(report.unused.is_empty());
        for (name, t) in &w.tensors {
            if let Some(src) = trained.get(name) {
                assert_eq!(t, src, "{name}");
            } else if name.starts_with(SKELETON_EMBEDDING) {
                assert!(t.values.iter().all(|&v| v == 0.0), "{name}");
                assert!(report.zeroed.contains(name));
            } else {
                assert_eq!(t, fresh.get(name).unwrap(), "{name}");
                assert!(report.fresh.contains(name));
            }
        }
        assert_eq!(report.zeroed.len(), 4);
        assert!(report.fresh.iter().any(|n| n.starts_with("sem.")));
        assert!(report.fresh.iter().any(|n| n.ends_with("proj_s.weight")));
        // The reverse direction leaves the skeleton tensors unused.
        let (_, back) = warm_state(&geo, 3, &w).unwrap();
        assert_eq!(back.loaded, trained.len());
        assert_eq!(back.unused.len(), w.len() - trained.len());
    }

    #[test]
    fn warm_state_refuses_another_layout() {
        let speal = Preset::SpealTiny.config();
        let mut trained = initial_state(&speal, 1).unwrap();
        let t = trained
            .tensors
            .get_mut("transformer.in_proj.weight")
            .unwrap();
        t.shape[0] += 1;
        let err = warm_state(&speal, 1, &trained).unwrap_err();
        assert!(err.contains("transformer.in_proj.weight"), "{err}");
        assert!(warm_state(&speal, 1, &StateDict::default()).is_err());
    }
}
