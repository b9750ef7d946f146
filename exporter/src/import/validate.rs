//! Strict validation of a state dict against the tensor schema of a configuration: every
//! missing, unexpected and mis-shaped key is collected and reported together.

use std::fmt;

use speal_core::ModelConfig;
use speal_core::model::schema;
use speal_core::tensor::Shape;

use super::StateDict;

/// A key whose shape differs from the one the configuration implies.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShapeMismatch {
    /// State-dict key.
    pub key: String,
    /// Shape the configuration implies.
    pub expected: Vec<usize>,
    /// Shape in the state dict.
    pub found: Vec<usize>,
}

/// Everything that keeps a state dict from matching a configuration.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SchemaMismatch {
    /// Keys the configuration needs that the state dict lacks, with the expected shape
    /// (schema order).
    pub missing: Vec<(String, Vec<usize>)>,
    /// Keys of the state dict the configuration does not use, with their shape (sorted).
    pub unexpected: Vec<(String, Vec<usize>)>,
    /// Keys present with the wrong shape (schema order).
    pub misshaped: Vec<ShapeMismatch>,
}

impl SchemaMismatch {
    /// Whether nothing is wrong.
    pub fn is_empty(&self) -> bool {
        self.missing.is_empty() && self.unexpected.is_empty() && self.misshaped.is_empty()
    }

    /// Number of problems.
    pub fn len(&self) -> usize {
        self.missing.len() + self.unexpected.len() + self.misshaped.len()
    }
}

impl fmt::Display for SchemaMismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "the state dict does not match the model configuration ({} missing, {} unexpected, \
             {} mis-shaped)",
            self.missing.len(),
            self.unexpected.len(),
            self.misshaped.len()
        )?;
        for (key, shape) in &self.missing {
            write!(f, "\n  missing:    {key} {shape:?}")?;
        }
        for (key, shape) in &self.unexpected {
            write!(f, "\n  unexpected: {key} {shape:?}")?;
        }
        for m in &self.misshaped {
            write!(
                f,
                "\n  mis-shaped: {} is {:?}, expected {:?}",
                m.key, m.found, m.expected
            )?;
        }
        Ok(())
    }
}

impl std::error::Error for SchemaMismatch {}

/// Errors of [`check_schema`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SchemaError {
    /// The configuration itself is out of range, so it has no schema.
    #[error("invalid model configuration: {0}")]
    Config(speal_core::Error),
    /// The state dict does not match the schema.
    #[error("{0}")]
    Mismatch(SchemaMismatch),
}

/// Every tensor `config` needs, in state-dict order, as (key, shape).
pub fn expected_tensors(config: &ModelConfig) -> Result<Vec<(String, Shape)>, speal_core::Error> {
    let mut keys = Vec::new();
    schema::for_each_tensor(config, |k, s| keys.push((k.to_string(), s)))?;
    Ok(keys)
}

/// Dimensions of a shape as `usize`.
pub fn dims(shape: &Shape) -> Vec<usize> {
    shape.dims().iter().map(|&d| d as usize).collect()
}

/// Checks `sd` against the schema of `config`: the state dict must hold exactly the keys the
/// configuration needs, each with the implied shape. Returns the schema (key, shape) in
/// state-dict order on success; on failure, every problem at once.
pub fn check_schema(
    sd: &StateDict,
    config: &ModelConfig,
) -> Result<Vec<(String, Shape)>, SchemaError> {
    let expected = expected_tensors(config).map_err(SchemaError::Config)?;
    let mut m = SchemaMismatch::default();
    for (key, shape) in &expected {
        let want = dims(shape);
        match sd.get(key) {
            None => m.missing.push((key.clone(), want)),
            Some(t) if t.shape != want => m.misshaped.push(ShapeMismatch {
                key: key.clone(),
                expected: want,
                found: t.shape.clone(),
            }),
            Some(_) => {}
        }
    }
    let needed: std::collections::HashSet<&str> =
        expected.iter().map(|(k, _)| k.as_str()).collect();
    m.unexpected = sd
        .tensors
        .iter()
        .filter(|(k, _)| !needed.contains(k.as_str()))
        .map(|(k, t)| (k.clone(), t.shape.clone()))
        .collect();
    if m.is_empty() {
        Ok(expected)
    } else {
        Err(SchemaError::Mismatch(m))
    }
}
