//! The trainable parameters of the reference model by their official state-dict keys.
//!
//! Training keeps the weights on the host as a [`StateDict`] under the official PyTorch keys
//! (facts §7), rebuilds the burn model from it for each step, and reads the gradients back per
//! key. Which key each burn parameter came from is found once per configuration by loading the
//! model from a *probe* state dict whose tensor `i` holds the value `i` everywhere and reading
//! the value of every parameter in the module visitor's order: the mapping is thereby defined
//! by the loaders themselves, with no second list of names to keep in step. Buffers
//! (`kernel_points`, `div_term`) are constants of the loaders, not parameters, and are never
//! trained.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Gradients, Tensor};
use speal_core::ModelConfig;
use speal_core::model::schema;
use speal_exporter::import::{StateDict, TensorData};

use crate::reference::{Backbone, CoarseHead, Reference, ReferenceError, plain_device};

/// Key of the learnable dustbin score, kept by [`Reference::alpha`] outside the modules.
pub const ALPHA: &str = "optimal_transport.alpha";

/// Visits every float parameter of the backbone, then of SEM and the transformer.
fn visit(reference: &Reference, v: &mut impl ModuleVisitor) {
    reference.backbone.visit(v);
    reference.head.visit(v);
}

/// First element of every parameter, in visitor order.
struct FirstValues(Vec<f32>);

impl ModuleVisitor for FirstValues {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let first = param
            .val()
            .flatten::<1>(0, D - 1)
            .narrow(0, 0, 1)
            .into_data()
            .try_to_vec::<f32>()
            .ok()
            .and_then(|v| v.first().copied());
        self.0.push(first.unwrap_or(f32::NAN));
    }
}

/// The official key of every module parameter of `config`'s reference model, in the module
/// visitor's order (backbone, then head). [`ALPHA`] is not among them.
pub fn param_keys(config: &ModelConfig) -> Result<Vec<String>, ReferenceError> {
    let mut names = Vec::new();
    schema::for_each_tensor(config, |k, s| {
        names.push((
            k.to_string(),
            s.dims().iter().map(|&d| d as usize).collect::<Vec<_>>(),
        ))
    })
    .map_err(ReferenceError::Config)?;
    if names.len() >= 1 << 24 {
        return Err(ReferenceError::Input("too many tensors to probe".into()));
    }
    let mut probe = StateDict::default();
    for (i, (name, shape)) in names.iter().enumerate() {
        let n: usize = shape.iter().product();
        let t = TensorData {
            shape: shape.clone(),
            values: vec![i as f32; n.max(1)],
        };
        probe.tensors.insert(name.clone(), t);
    }
    let device = plain_device();
    let model = Reference {
        config: *config,
        backbone: Backbone::load(config, &probe, &device)?,
        head: CoarseHead::load(config, &probe, &device)?,
        alpha: 0.0,
        device,
    };
    let mut seen = FirstValues(Vec::new());
    visit(&model, &mut seen);
    seen.0
        .into_iter()
        .map(|v| {
            let i = v as usize;
            match names.get(i) {
                Some((name, _)) if v == i as f32 => Ok(name.clone()),
                _ => Err(ReferenceError::Input(format!(
                    "a parameter that no state-dict key loads (probe value {v})"
                ))),
            }
        })
        .collect()
}

/// Gradient of every parameter, in visitor order (`None` where the loss does not reach it).
struct Grads<'a> {
    grads: &'a Gradients,
    out: Vec<Option<Vec<f32>>>,
}

impl ModuleVisitor for Grads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let g = param
            .val()
            .grad(self.grads)
            .and_then(|g| g.into_data().convert::<f32>().try_to_vec::<f32>().ok());
        self.out.push(g);
    }
}

/// The gradients of `reference`'s parameters after a backward pass, by key (`keys` from
/// [`param_keys`] of the same configuration). A parameter the loss does not reach has no
/// entry.
pub fn gradients(
    reference: &Reference,
    keys: &[String],
    grads: &Gradients,
) -> Result<Vec<(String, Vec<f32>)>, ReferenceError> {
    let mut v = Grads {
        grads,
        out: Vec::with_capacity(keys.len()),
    };
    visit(reference, &mut v);
    if v.out.len() != keys.len() {
        return Err(ReferenceError::Input(format!(
            "{} parameters for {} keys",
            v.out.len(),
            keys.len()
        )));
    }
    Ok(keys
        .iter()
        .zip(v.out)
        .filter_map(|(k, g)| g.map(|g| (k.clone(), g)))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use speal_core::Preset;

    #[test]
    fn every_parameter_has_its_own_key() {
        for preset in [Preset::SpealTiny, Preset::GeoTransformerLidar] {
            let config = preset.config();
            let keys = param_keys(&config).unwrap();
            let mut all = Vec::new();
            schema::for_each_tensor(&config, |k, _| all.push(k.to_string())).unwrap();
            let mut sorted = keys.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), keys.len(), "{}: keys repeat", preset.name());
            // Every schema tensor is a parameter except α and the buffers, which are the
            // tensors the engine counts apart from the parameters (`model::is_buffer`).
            let untrained: Vec<_> = all
                .iter()
                .filter(|k| !keys.contains(k))
                .map(String::as_str)
                .collect();
            let buffers: Vec<_> = all
                .iter()
                .map(String::as_str)
                .filter(|k| speal_core::model::is_buffer(k))
                .chain([ALPHA])
                .collect();
            let mut sorted = untrained.clone();
            sorted.sort_unstable();
            let mut want = buffers.clone();
            want.sort_unstable();
            assert_eq!(sorted, want, "{untrained:?}");
            assert!(keys.iter().any(|k| k.starts_with("transformer.")));
            assert_eq!(
                config.has_skeleton(),
                keys.iter().any(|k| k.starts_with("sem."))
            );
        }
    }
}
