//! The model configuration of a checkpoint: widths read from the tensor shapes, everything
//! else (GroupNorm groups, radii, σ's, heads, block list, neighbour limits, matching and
//! registration parameters) from a preset or a configuration file.

use std::path::Path;

use speal_core::config::MAX_STAGES;
use speal_core::{ModelConfig, Preset};

use super::{ImportError, StateDict};

/// Where the values that shapes cannot tell come from.
#[derive(Debug, Clone, PartialEq)]
pub enum BaseConfig {
    /// A named preset.
    Preset(Preset),
    /// A JSON [`ModelConfig`] file (serde layout of `speal_core::config`).
    File {
        /// The file, for messages.
        path: String,
        /// Its configuration.
        config: Box<ModelConfig>,
    },
    /// Another base with dotted field overrides (`--set key=value`, [`BaseConfig::with_overrides`]).
    Overridden {
        /// The base the overrides apply to.
        base: Box<BaseConfig>,
        /// The overrides as given.
        sets: Vec<String>,
        /// The configuration after them.
        config: Box<ModelConfig>,
    },
}

impl BaseConfig {
    /// This base with dotted overrides `key=value` applied in order (`speal export --set`):
    /// `key` names a field of the JSON configuration (`backbone.group_norm`,
    /// `matching.num_correspondences`, `backbone.neighbor_limits`, …); `value` is JSON (a
    /// number, `true`, an array), or else a string. An unknown key, or a value of the wrong
    /// type, is an error that names the override and the fields it could have meant.
    pub fn with_overrides(self, sets: &[String]) -> Result<BaseConfig, ImportError> {
        if sets.is_empty() {
            return Ok(self);
        }
        let bad = |set: &str, reason: String| ImportError::Format {
            path: format!("--set {set}"),
            reason,
        };
        let mut value = serde_json::to_value(self.config())
            .map_err(|e| bad(&sets[0], format!("the configuration as JSON: {e}")))?;
        for set in sets {
            let (key, text) = set.split_once('=').ok_or_else(|| {
                bad(
                    set,
                    "expected KEY=VALUE, e.g. backbone.group_norm=16".into(),
                )
            })?;
            let mut slot = &mut value;
            let mut path = String::new();
            for part in key.trim().split('.') {
                let fields = match slot.as_object() {
                    Some(map) => map.keys().cloned().collect::<Vec<_>>().join(", "),
                    None => String::new(),
                };
                match slot.get_mut(part) {
                    Some(next) => slot = next,
                    None if fields.is_empty() => {
                        return Err(bad(set, format!("`{path}` is a value, not a section")));
                    }
                    None => {
                        let within = if path.is_empty() {
                            "the configuration"
                        } else {
                            &path
                        };
                        return Err(bad(
                            set,
                            format!("no field `{part}` in {within} (its fields: {fields})"),
                        ));
                    }
                }
                if !path.is_empty() {
                    path.push('.');
                }
                path.push_str(part);
            }
            let text = text.trim();
            *slot = serde_json::from_str(text)
                .unwrap_or_else(|_| serde_json::Value::String(text.to_owned()));
        }
        let config: ModelConfig = serde_json::from_value(value).map_err(|e| {
            bad(
                &sets.join(" --set "),
                format!("the overridden configuration does not parse: {e}"),
            )
        })?;
        Ok(BaseConfig::Overridden {
            base: Box::new(self),
            sets: sets.to_vec(),
            config: Box::new(config),
        })
    }

    /// The KITTI-layout preset whose unpublished neighbour limits this base still carries
    /// (none once `--set backbone.neighbor_limits=…` replaced them).
    fn unpublished_limits(&self) -> Option<Preset> {
        match self {
            BaseConfig::Preset(p) if is_kitti_layout(*p) => Some(*p),
            BaseConfig::Overridden { base, sets, .. }
                if !sets
                    .iter()
                    .any(|s| s.trim_start().starts_with("backbone.neighbor_limits")) =>
            {
                base.unpublished_limits()
            }
            _ => None,
        }
    }

    /// Reads a JSON [`ModelConfig`] from `path`.
    pub fn from_json_file(path: &Path) -> Result<BaseConfig, ImportError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ImportError::Io {
            path: p.clone(),
            source,
        })?;
        let config = serde_json::from_str(&text).map_err(|e| ImportError::Format {
            path: p.clone(),
            reason: format!("not a JSON model configuration: {e}"),
        })?;
        Ok(BaseConfig::File {
            path: p,
            config: Box::new(config),
        })
    }

    /// The base configuration.
    pub fn config(&self) -> ModelConfig {
        match self {
            BaseConfig::Preset(p) => p.config(),
            BaseConfig::File { config, .. } | BaseConfig::Overridden { config, .. } => **config,
        }
    }

    /// `preset NAME` or `config file PATH`.
    pub fn describe(&self) -> String {
        match self {
            BaseConfig::Preset(p) => format!("preset {}", p.name()),
            BaseConfig::File { path, .. } => format!("config file {path}"),
            BaseConfig::Overridden { base, sets, .. } => {
                format!("{} with --set {}", base.describe(), sets.join(" --set "))
            }
        }
    }
}

/// Whether `preset` has GeoTransformer's KITTI layout (or one of the project's LiDAR layouts
/// derived from it), whose neighbour limits were never published (facts §1.7, §8 item 19) and
/// must come from a calibration.
pub fn is_kitti_layout(preset: Preset) -> bool {
    matches!(
        preset,
        Preset::GeoTransformerKitti
            | Preset::SpealKitti
            | Preset::GeoTransformerKittiSmall
            | Preset::SpealKittiSmall
            | Preset::SpealLidar
            | Preset::GeoTransformerLidar
            | Preset::SpealTiny
    )
}

/// Errors of building a configuration for a checkpoint.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A width read from the checkpoint does not fit its configuration field.
    #[error("{key}: dimension {value} does not fit the configuration field {field}")]
    TooLarge {
        /// Key the width was read from.
        key: String,
        /// Field.
        field: &'static str,
        /// The width.
        value: usize,
    },
    /// A KITTI-layout preset and no `--neighbor-limits`.
    #[error(
        "neighbour limits required: preset {preset} has GeoTransformer's KITTI layout, whose \
         neighbour limits were never published (the GeoTransformer authors do not have them; \
         official checkpoints do not carry them either). Calibrate them on your training set \
         (GeoTransformer's calibrate_neighbors_stack_mode: the 80 % quantile of the neighbour \
         counts per stage) and pass --neighbor-limits with {stages} comma-separated values, \
         one per stage"
    )]
    NeighborLimitsUnpublished {
        /// Preset name.
        preset: &'static str,
        /// Stages of the checkpoint.
        stages: usize,
    },
    /// Neighbour limits whose count differs from the checkpoint's stage count.
    #[error(
        "the checkpoint has {stages} stages but {origin} gives {given} neighbour limits; pass \
         --neighbor-limits with {stages} comma-separated values"
    )]
    NeighborLimitCount {
        /// Where the limits came from.
        origin: String,
        /// Limits given.
        given: usize,
        /// Stages of the checkpoint.
        stages: usize,
    },
    /// The resulting configuration is out of range.
    #[error("the configuration (checkpoint widths + {base}) is invalid: {error} {detail}")]
    Invalid {
        /// Preset or file.
        base: String,
        /// The engine's verdict, naming the field.
        error: speal_core::Error,
        /// The configuration's main values in brackets, then the constraint broken and the
        /// flag that fixes it.
        detail: String,
    },
}

/// Shape of `key` when it has rank `rank`.
fn shape_of<'a>(sd: &'a StateDict, key: &str, rank: usize) -> Option<&'a [usize]> {
    sd.get(key)
        .map(|t| t.shape.as_slice())
        .filter(|s| s.len() == rank)
}

fn narrow<T: TryFrom<usize>>(
    key: &str,
    field: &'static str,
    value: usize,
) -> Result<T, ConfigError> {
    T::try_from(value).map_err(|_| ConfigError::TooLarge {
        key: key.to_owned(),
        field,
        value,
    })
}

/// Pyramid stages of a state dict: the highest `S` of the `backbone.encoder{S}_{B}.*` keys.
pub fn stage_count(sd: &StateDict) -> Option<usize> {
    sd.tensors
        .keys()
        .filter_map(|k| {
            let rest = k.strip_prefix("backbone.encoder")?;
            let digits = rest.split('_').next()?;
            if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
                return None;
            }
            digits.parse::<usize>().ok()
        })
        .max()
}

/// `base` with every width the state dict shows replaced by the checkpoint's value:
///
/// * `backbone.num_stages` from the `backbone.encoder{S}_*` keys;
/// * `kernel_size`, `input_dim`, `init_dim` from `backbone.encoder1_1.KPConv.weights`
///   `[K, in, init]`;
/// * `backbone.output_dim` from `backbone.decoder2.mlp.weight` `[out, in]`;
/// * transformer `input_dim`, `hidden_dim` from `transformer.in_proj.weight` `[d, in]`,
///   `output_dim` from `transformer.out_proj.weight` `[out, d]`;
/// * `skeleton.mlp_hidden` and `num_skeleton` from `sem.mlp.{0,3,6}.weight` when present.
///
/// A key that is absent or of the wrong rank leaves the base value, so strict validation
/// ([`super::check_schema`]) reports it together with every other problem. Neighbour
/// limits are left as in `base` (see [`resolve_config`]).
pub fn infer_config(sd: &StateDict, base: &ModelConfig) -> Result<ModelConfig, ConfigError> {
    let mut c = *base;
    if let Some(l) = stage_count(sd) {
        c.backbone.num_stages = narrow("backbone.encoder*", "backbone.num_stages", l)?;
    }
    const KP: &str = "backbone.encoder1_1.KPConv.weights";
    if let Some(&[k, inp, init]) = shape_of(sd, KP, 3) {
        c.backbone.kernel_size = narrow(KP, "backbone.kernel_size", k)?;
        c.backbone.input_dim = narrow(KP, "backbone.input_dim", inp)?;
        c.backbone.init_dim = narrow(KP, "backbone.init_dim", init)?;
    }
    const DEC: &str = "backbone.decoder2.mlp.weight";
    if let Some(&[out, _]) = shape_of(sd, DEC, 2) {
        c.backbone.output_dim = narrow(DEC, "backbone.output_dim", out)?;
    }
    const IN: &str = "transformer.in_proj.weight";
    if let Some(&[d, inp]) = shape_of(sd, IN, 2) {
        c.transformer.hidden_dim = narrow(IN, "transformer.hidden_dim", d)?;
        c.transformer.input_dim = narrow(IN, "transformer.input_dim", inp)?;
    }
    const OUT: &str = "transformer.out_proj.weight";
    if let Some(&[out, _]) = shape_of(sd, OUT, 2) {
        c.transformer.output_dim = narrow(OUT, "transformer.output_dim", out)?;
    }
    const SEM: [&str; 3] = ["sem.mlp.0.weight", "sem.mlp.3.weight", "sem.mlp.6.weight"];
    if let Some(&[h1, _]) = shape_of(sd, SEM[0], 2) {
        c.skeleton.mlp_hidden[0] = narrow(SEM[0], "skeleton.mlp_hidden", h1)?;
    }
    if let Some(&[h2, _]) = shape_of(sd, SEM[1], 2) {
        c.skeleton.mlp_hidden[1] = narrow(SEM[1], "skeleton.mlp_hidden", h2)?;
    }
    if let Some(&[ns, _]) = shape_of(sd, SEM[2], 2) {
        c.skeleton.num_skeleton = narrow(SEM[2], "skeleton.num_skeleton", ns)?;
    }
    Ok(c)
}

/// One line with a configuration's main values, for messages and summaries.
pub fn summary(c: &ModelConfig) -> String {
    let b = &c.backbone;
    let t = &c.transformer;
    let l = (b.num_stages as usize).min(MAX_STAGES);
    let skeleton = if c.has_skeleton() {
        format!(
            "skeleton N_s {} (SEM {}, {})",
            c.skeleton.num_skeleton, c.skeleton.mlp_hidden[0], c.skeleton.mlp_hidden[1]
        )
    } else {
        "skeleton off".to_owned()
    };
    format!(
        "{} stages, kernel {}, input {}, init {}, output {}, GroupNorm {}, neighbour limits \
         {:?}; transformer {} -> {} -> {}, {} heads, {} blocks; {skeleton}",
        b.num_stages,
        b.kernel_size,
        b.input_dim,
        b.init_dim,
        b.output_dim,
        b.group_norm,
        &b.neighbor_limits[..l],
        t.input_dim,
        t.hidden_dim,
        t.output_dim,
        t.num_heads,
        t.blocks.len,
    )
}

/// The configuration to export `sd` with: [`infer_config`] over `base`, neighbour limits
/// from `neighbor_limits` (one per stage) when given, and validated.
///
/// Without `neighbor_limits`, a KITTI-layout preset is refused (its limits were never
/// published, facts §1.7); a 3DMatch preset uses the official `[38, 36, 36, 38]`, and a
/// configuration file its own limits. Either must have one limit per checkpoint stage.
pub fn resolve_config(
    sd: &StateDict,
    base: &BaseConfig,
    neighbor_limits: Option<&[u16]>,
) -> Result<ModelConfig, ConfigError> {
    let base_config = base.config();
    let mut c = infer_config(sd, &base_config)?;
    let stages = c.num_stages();
    match neighbor_limits {
        Some(given) => {
            if given.len() != stages || stages > MAX_STAGES {
                return Err(ConfigError::NeighborLimitCount {
                    origin: "--neighbor-limits".to_owned(),
                    given: given.len(),
                    stages,
                });
            }
            c.backbone.neighbor_limits = [0; MAX_STAGES];
            c.backbone.neighbor_limits[..stages].copy_from_slice(given);
        }
        None => {
            if let Some(p) = base.unpublished_limits() {
                return Err(ConfigError::NeighborLimitsUnpublished {
                    preset: p.name(),
                    stages,
                });
            }
            let given = base_config
                .backbone
                .neighbor_limits
                .iter()
                .take_while(|&&n| n != 0)
                .count();
            if given != stages {
                return Err(ConfigError::NeighborLimitCount {
                    origin: base.describe(),
                    given,
                    stages,
                });
            }
        }
    }
    c.validate().map_err(|error| ConfigError::Invalid {
        base: base.describe(),
        error,
        detail: format!("[{}]; {}", summary(&c), constraint_hint(&c, &error)),
    })?;
    Ok(c)
}

/// What an invalid configuration breaks, in words, and how to fix it from the command line.
fn constraint_hint(c: &ModelConfig, error: &speal_core::Error) -> String {
    let b = &c.backbone;
    let fix = "fix it with --set KEY=VALUE, or write the whole configuration with `speal export \
               --preset NAME --print-config > c.json`, edit it and pass --config c.json";
    match error {
        speal_core::Error::InvalidConfig {
            field: "backbone.group_norm",
        } => {
            let half = b.init_dim / 2;
            let fits = (1..=b.group_norm.min(half).max(1))
                .rev()
                .find(|&g| half.is_multiple_of(g))
                .unwrap_or(1);
            format!(
                "GroupNorm groups {} must divide {half} = init_dim / 2 (init_dim {} from the \
                 checkpoint): pass --set backbone.group_norm={fits} (or the value the checkpoint \
                 was trained with)",
                b.group_norm, b.init_dim
            )
        }
        speal_core::Error::InvalidConfig { field } => {
            format!("the field is {field}: {fix}")
        }
        _ => fix.to_owned(),
    }
}
