//! Validation of the two input clouds against the model and the capacity (spec §1).

use crate::arena::Capacity;
use crate::config::ModelConfig;
use crate::error::{CloudId, Error, Resource, Result, Shortage};

/// A point: x, y, z in metres.
pub type Point = [f32; 3];

/// Checks one cloud: not empty, every coordinate finite and within
/// [`ModelConfig::coordinate_limit`], within capacity, and at least as many points as a patch
/// needs (level 1 never has more points than level 0, so fewer input points than K can never
/// yield K fine points).
pub fn validate_cloud(
    config: &ModelConfig,
    cap: &Capacity,
    cloud: CloudId,
    points: &[Point],
) -> Result<()> {
    if points.is_empty() {
        return Err(Error::EmptyCloud { cloud });
    }
    if let Some(i) = points.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
        return Err(Error::NonFiniteCoordinate {
            cloud,
            index: i as u32,
        });
    }
    let limit = config.coordinate_limit();
    if let Some(i) = points
        .iter()
        .position(|p| p.iter().any(|c| c.abs() > limit))
    {
        let value = points[i]
            .iter()
            .fold(0f32, |m, c| if c.abs() > m.abs() { *c } else { m });
        return Err(Error::CoordinateOutOfRange {
            cloud,
            index: i as u32,
            value,
            limit,
        });
    }
    if points.len() as u64 > cap.points as u64 {
        return Err(Error::CapacityExceeded {
            what: Resource::InputPoints,
            needed: points.len() as u64,
            capacity: cap.points as u64,
        });
    }
    let k = config.matching.num_points_in_patch as u32;
    let n = points.len() as u32;
    if n < k {
        return Err(Error::TooFewPoints {
            cloud,
            what: Shortage::FinePoints,
            needed: k,
            found: n,
        });
    }
    Ok(())
}

/// Checks both clouds (ref first).
pub fn validate_pair(
    config: &ModelConfig,
    cap: &Capacity,
    ref_points: &[Point],
    src_points: &[Point],
) -> Result<()> {
    validate_cloud(config, cap, CloudId::Ref, ref_points)?;
    validate_cloud(config, cap, CloudId::Src, src_points)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;

    fn cloud(n: usize) -> [[f32; 3]; 200] {
        let mut c = [[0.0f32; 3]; 200];
        for (i, p) in c.iter_mut().enumerate().take(n) {
            *p = [i as f32, 0.5 * i as f32, 1.0];
        }
        c
    }

    #[test]
    fn bad_clouds_get_typed_errors() {
        let cfg = ModelConfig::geotransformer_3dmatch();
        let cap = Capacity::for_points(150);
        let ok = cloud(100);
        assert_eq!(validate_pair(&cfg, &cap, &ok[..100], &ok[..100]), Ok(()));
        assert_eq!(
            validate_pair(&cfg, &cap, &ok[..100], &[]),
            Err(Error::EmptyCloud {
                cloud: CloudId::Src
            })
        );
        let mut nan = cloud(100);
        nan[42][1] = f32::NAN;
        assert_eq!(
            validate_pair(&cfg, &cap, &nan[..100], &ok[..100]),
            Err(Error::NonFiniteCoordinate {
                cloud: CloudId::Ref,
                index: 42
            })
        );
        nan[42][1] = f32::INFINITY;
        assert!(validate_cloud(&cfg, &cap, CloudId::Ref, &nan[..100]).is_err());
        let limit = cfg.coordinate_limit();
        let mut far = cloud(100);
        far[7][2] = -1.5 * limit;
        assert_eq!(
            validate_cloud(&cfg, &cap, CloudId::Src, &far[..100]),
            Err(Error::CoordinateOutOfRange {
                cloud: CloudId::Src,
                index: 7,
                value: -1.5 * limit,
                limit
            })
        );
        far[7][2] = limit;
        assert_eq!(
            validate_cloud(&cfg, &cap, CloudId::Src, &far[..100]),
            Ok(())
        );
        let big = cloud(200);
        assert_eq!(
            validate_cloud(&cfg, &cap, CloudId::Ref, &big),
            Err(Error::CapacityExceeded {
                what: Resource::InputPoints,
                needed: 200,
                capacity: 150
            })
        );
        assert_eq!(
            validate_cloud(&cfg, &cap, CloudId::Src, &ok[..1]),
            Err(Error::TooFewPoints {
                cloud: CloudId::Src,
                what: Shortage::FinePoints,
                needed: 64,
                found: 1
            })
        );
    }
}
