//! Adam with L2 weight decay and a step learning-rate decay (facts §6.4: lr 1e-4, weight
//! decay 1e-6, StepLR γ = 0.95), computed on the host in f32 with PyTorch's update order:
//!
//! `g ← g + λ p; m ← β₁ m + (1 − β₁) g; v ← β₂ v + (1 − β₂) g²;`
//! `p ← p − (lr / (1 − β₁ᵗ)) · m / (√v / √(1 − β₂ᵗ) + ε)`
//!
//! with β₁ = 0.9, β₂ = 0.999, ε = 1e-8 (`torch.optim.Adam`'s defaults). The moments live in two
//! [`StateDict`]s under the parameters' keys, so a checkpoint stores them exactly and a resumed
//! run continues bit for bit.

use speal_exporter::import::{StateDict, TensorData};

/// Adam's hyper-parameters and the learning-rate schedule.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamConfig {
    /// Initial learning rate.
    pub lr: f64,
    /// L2 weight decay λ, added to the gradient.
    pub weight_decay: f32,
    /// β₁.
    pub beta1: f32,
    /// β₂.
    pub beta2: f32,
    /// ε.
    pub eps: f32,
    /// Step decay factor γ of the learning rate.
    pub decay: f64,
    /// Steps between two decays.
    pub decay_steps: u64,
}

impl AdamConfig {
    /// The official values (facts §6.4) with a decay every `decay_steps` steps.
    pub fn official(decay_steps: u64) -> Self {
        AdamConfig {
            lr: 1e-4,
            weight_decay: 1e-6,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            decay: 0.95,
            decay_steps: decay_steps.max(1),
        }
    }

    /// The learning rate of step `step` (0-based): `lr · γ^⌊step / decay_steps⌋`.
    pub fn lr_at(&self, step: u64) -> f64 {
        self.lr * self.decay.powf((step / self.decay_steps.max(1)) as f64)
    }
}

/// The optimiser state: steps taken and both moments per parameter key.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AdamState {
    /// Updates applied so far (t of the bias corrections).
    pub steps: u64,
    /// First moments.
    pub m: StateDict,
    /// Second moments.
    pub v: StateDict,
}

/// Why an update could not be applied.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AdamError {
    /// A gradient names no weight, or has another size.
    #[error("gradient of {key}: {reason}")]
    Mismatch {
        /// Parameter key.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// A gradient is NaN or infinite: the step is refused and nothing changes.
    #[error(
        "non-finite gradient of {0}: the step was skipped (lower the learning rate or check the data)"
    )]
    NonFinite(String),
}

impl AdamState {
    /// Applies one update with `grads` (key, gradient) to `weights`. Every gradient is checked
    /// before anything changes, so a refused step leaves weights and moments as they were.
    pub fn update(
        &mut self,
        config: &AdamConfig,
        weights: &mut StateDict,
        grads: &[(String, Vec<f32>)],
    ) -> Result<(), AdamError> {
        for (key, g) in grads {
            let mismatch = |reason: String| AdamError::Mismatch {
                key: key.clone(),
                reason,
            };
            let w = weights
                .get(key)
                .ok_or_else(|| mismatch("no such weight".into()))?;
            if w.values.len() != g.len() {
                return Err(mismatch(format!(
                    "{} values for a weight of {}",
                    g.len(),
                    w.values.len()
                )));
            }
            if g.iter().any(|x| !x.is_finite()) {
                return Err(AdamError::NonFinite(key.clone()));
            }
        }
        let t = self.steps + 1;
        let lr = config.lr_at(self.steps) as f32;
        let bc1 = 1.0 - config.beta1.powi(t.min(i32::MAX as u64) as i32);
        let bc2 = 1.0 - config.beta2.powi(t.min(i32::MAX as u64) as i32);
        let step_size = lr / bc1;
        let bc2_sqrt = bc2.sqrt();
        for (key, g) in grads {
            let Some(w) = weights.tensors.get_mut(key) else {
                continue;
            };
            let zeros = || TensorData {
                shape: w.shape.clone(),
                values: vec![0.0; w.values.len()],
            };
            let m = self.m.tensors.entry(key.clone()).or_insert_with(zeros);
            let v = self.v.tensors.entry(key.clone()).or_insert_with(zeros);
            for (((p, &g), m), v) in w
                .values
                .iter_mut()
                .zip(g)
                .zip(m.values.iter_mut())
                .zip(v.values.iter_mut())
            {
                let g = g + config.weight_decay * *p;
                *m = config.beta1 * *m + (1.0 - config.beta1) * g;
                *v = config.beta2 * *v + (1.0 - config.beta2) * g * g;
                let denom = v.sqrt() / bc2_sqrt + config.eps;
                *p -= step_size * *m / denom;
            }
        }
        self.steps = t;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dict(values: &[(&str, Vec<f32>)]) -> StateDict {
        let mut s = StateDict::default();
        for (k, v) in values {
            s.tensors.insert(
                (*k).into(),
                TensorData {
                    shape: vec![v.len()],
                    values: v.clone(),
                },
            );
        }
        s
    }

    /// Two steps computed by hand in f64 from the update rule.
    #[test]
    fn two_steps_match_the_update_rule() {
        let cfg = AdamConfig::official(1000);
        let mut w = dict(&[("a", vec![0.5, -1.0])]);
        let mut st = AdamState::default();
        let g1 = [0.2f64, -0.4];
        let g2 = [-0.1f64, 0.3];
        st.update(&cfg, &mut w, &[("a".into(), g1.map(|x| x as f32).to_vec())])
            .unwrap();
        st.update(&cfg, &mut w, &[("a".into(), g2.map(|x| x as f32).to_vec())])
            .unwrap();
        let (b1, b2, eps, lr, wd) = (0.9f64, 0.999f64, 1e-8f64, 1e-4f64, 1e-6f64);
        for (i, p0) in [0.5f64, -1.0].into_iter().enumerate() {
            let (mut p, mut m, mut v) = (p0, 0.0, 0.0);
            for (t, g) in [(1, g1[i]), (2, g2[i])] {
                let g = g + wd * p;
                m = b1 * m + (1.0 - b1) * g;
                v = b2 * v + (1.0 - b2) * g * g;
                let mh = m / (1.0 - b1.powi(t));
                let vh = v / (1.0 - b2.powi(t));
                p -= lr * mh / (vh.sqrt() + eps);
            }
            let got = f64::from(w.get("a").unwrap().values[i]);
            assert!((got - p).abs() < 1e-7, "{i}: {got} vs {p}");
        }
        assert_eq!(st.steps, 2);
    }

    #[test]
    fn refused_steps_change_nothing() {
        let cfg = AdamConfig::official(10);
        let mut w = dict(&[("a", vec![1.0]), ("b", vec![2.0])]);
        let mut st = AdamState::default();
        let before = (w.clone(), st.clone());
        let bad = [("a".into(), vec![0.1]), ("b".into(), vec![f32::NAN])];
        assert!(matches!(st.update(&cfg, &mut w, &bad), Err(AdamError::NonFinite(k)) if k == "b"));
        let wrong = [("a".into(), vec![0.1, 0.2])];
        assert!(st.update(&cfg, &mut w, &wrong).is_err());
        assert!(st.update(&cfg, &mut w, &[("c".into(), vec![0.1])]).is_err());
        assert_eq!((w, st), before);
    }

    #[test]
    fn learning_rate_decays_in_steps() {
        let cfg = AdamConfig::official(4);
        assert_eq!(cfg.lr_at(0), 1e-4);
        assert_eq!(cfg.lr_at(3), 1e-4);
        assert!((cfg.lr_at(4) - 0.95e-4).abs() < 1e-18);
        assert!((cfg.lr_at(9) - 0.95f64.powi(2) * 1e-4).abs() < 1e-18);
    }
}
