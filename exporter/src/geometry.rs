//! Rigid transforms in f64 on the std side: `[R t; 0 1]` as a row-major 4×4 matrix mapping src
//! into ref (`p_ref = R p_src + t`, the convention of every transform in the project), and the
//! registration errors of facts §6.6.

use std::path::Path;

/// A rigid transform `[R t; 0 1]`, row-major, in f64.
pub type Matrix4 = [[f64; 4]; 4];

/// The identity.
pub const IDENTITY: Matrix4 = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// Widens the engine's f32 transform.
pub fn from_f32(t: &[[f32; 4]; 4]) -> Matrix4 {
    t.map(|row| row.map(f64::from))
}

/// `a · b` (apply `b`, then `a`).
pub fn compose(a: &Matrix4, b: &Matrix4) -> Matrix4 {
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        for (k, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|j| a[i][j] * b[j][k]).sum();
        }
    }
    m
}

/// The inverse of a rigid transform: `[Rᵀ −Rᵀt; 0 1]`.
pub fn inverse(t: &Matrix4) -> Matrix4 {
    let mut m = IDENTITY;
    for i in 0..3 {
        for k in 0..3 {
            m[i][k] = t[k][i];
        }
        m[i][3] = -(0..3).map(|k| t[k][i] * t[k][3]).sum::<f64>();
    }
    m
}

/// Distance from the origin (metres) beyond which `f32` coordinates lose millimetres (their
/// step is 2⁻¹⁰ m from 2¹⁴ m on; at UTM northings of 4·10⁶ m it is 0.5 m).
pub const LOCAL_ORIGIN_BEYOND_M: f64 = 16_384.0;

/// The distance from the origin beyond which a pair for `config` is moved to a local origin:
/// [`LOCAL_ORIGIN_BEYOND_M`], or the model's own limit where it is nearer
/// ([`speal_core::ModelConfig::coordinate_limit`], which the engine refuses beyond).
pub fn local_origin_beyond(config: &speal_core::ModelConfig) -> f64 {
    LOCAL_ORIGIN_BEYOND_M.min(f64::from(config.coordinate_limit()))
}

/// The local origin a pair is registered about: `None` when every coordinate of both clouds
/// lies within ±`beyond` (the clouds are used as they are; see [`local_origin_beyond`]), else
/// the reference's centroid rounded to whole metres (georeferenced clouds: UTM, ECEF).
pub fn local_origin(reference: &[[f64; 3]], src: &[[f64; 3]], beyond: f64) -> Option<[f64; 3]> {
    let far = reference
        .iter()
        .chain(src)
        .flatten()
        .any(|c| c.abs() > beyond);
    if !far || reference.is_empty() {
        return None;
    }
    let n = reference.len() as f64;
    let mut sum = [0.0f64; 3];
    for p in reference {
        for (s, c) in sum.iter_mut().zip(p) {
            *s += c;
        }
    }
    Some(sum.map(|s| (s / n).round()))
}

/// `t` estimated between clouds moved by `−origin`, in the clouds' own frame: the rotation is
/// the same and the translation is `t + o − R o` (`p_ref − o = R (p_src − o) + t`).
pub fn from_local(t: &Matrix4, origin: [f64; 3]) -> Matrix4 {
    let mut m = *t;
    for (i, row) in m.iter_mut().enumerate().take(3) {
        let ro: f64 = (0..3).map(|k| t[i][k] * origin[k]).sum();
        row[3] = t[i][3] + origin[i] - ro;
    }
    m
}

/// The inverse of [`from_local`]: a transform of the clouds' frame about the local origin
/// `origin` (translation `t − o + R o`).
pub fn to_local(t: &Matrix4, origin: [f64; 3]) -> Matrix4 {
    from_local(t, origin.map(|c| -c))
}

/// `R p + t`.
pub fn apply(t: &Matrix4, p: [f64; 3]) -> [f64; 3] {
    core::array::from_fn(|i| t[i][0] * p[0] + t[i][1] * p[1] + t[i][2] * p[2] + t[i][3])
}

/// `R p + t` on an f32 point, computed in f64 and rounded once.
pub fn apply_f32(t: &Matrix4, p: [f32; 3]) -> [f32; 3] {
    apply(t, p.map(f64::from)).map(|v| v as f32)
}

/// Whether `t` is a proper rigid transform within `tol`: finite, `RᵀR = I`, `det R = 1`, last
/// row `0 0 0 1`.
pub fn is_rigid(t: &Matrix4, tol: f64) -> bool {
    if t.iter().flatten().any(|v| !v.is_finite()) {
        return false;
    }
    let last = t[3] == [0.0, 0.0, 0.0, 1.0];
    let orthonormal = (0..3).all(|i| {
        (0..3).all(|k| {
            let dot: f64 = (0..3).map(|j| t[j][i] * t[j][k]).sum();
            (dot - f64::from(u8::from(i == k))).abs() <= tol
        })
    });
    let det = t[0][0] * (t[1][1] * t[2][2] - t[1][2] * t[2][1])
        - t[0][1] * (t[1][0] * t[2][2] - t[1][2] * t[2][0])
        + t[0][2] * (t[1][0] * t[2][1] - t[1][1] * t[2][0]);
    last && orthonormal && (det - 1.0).abs() <= tol
}

/// Relative rotation error in degrees, `acos(clamp((tr(R_estᵀ R_gt) − 1) / 2, −1, 1))`
/// (facts §6.6).
pub fn rre_deg(est: &Matrix4, gt: &Matrix4) -> f64 {
    let trace: f64 = (0..3)
        .flat_map(|i| (0..3).map(move |k| (i, k)))
        .map(|(i, k)| est[k][i] * gt[k][i])
        .sum();
    ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Relative translation error in metres, `‖t_gt − t_est‖₂` (facts §6.6).
pub fn rte_m(est: &Matrix4, gt: &Matrix4) -> f64 {
    (0..3)
        .map(|i| (est[i][3] - gt[i][3]).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// Rotation about the unit axis `axis` by `angle` radians (Rodrigues), with translation `t`.
pub fn axis_angle(axis: [f64; 3], angle: f64, t: [f64; 3]) -> Matrix4 {
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    let [x, y, z] = axis.map(|a| a / n);
    let (s, c) = angle.sin_cos();
    let v = 1.0 - c;
    [
        [c + x * x * v, x * y * v - z * s, x * z * v + y * s, t[0]],
        [y * x * v + z * s, c + y * y * v, y * z * v - x * s, t[1]],
        [z * x * v - y * s, z * y * v + x * s, c + z * z * v, t[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// Reads a 4×4 transform: a `.npy` (float32/float64, shape 4×4) or text with 16 numbers
/// separated by whitespace and/or commas (`#` starts a comment).
pub fn read_transform(path: &Path) -> Result<Matrix4, String> {
    let p = path.display();
    let bytes = std::fs::read(path).map_err(|e| format!("{p}: cannot read file: {e}"))?;
    let values: Vec<f64> = if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"))
    {
        read_npy_4x4(&bytes).map_err(|e| format!("{p}: malformed NPY transform: {e}"))?
    } else {
        let text = std::str::from_utf8(&bytes)
            .map_err(|_| format!("{p}: transform file is not UTF-8 text"))?;
        let mut v = Vec::new();
        for line in text.lines() {
            let line = line.split('#').next().unwrap_or("");
            for tok in line.split(|c: char| c.is_whitespace() || c == ',') {
                if tok.is_empty() {
                    continue;
                }
                let x: f64 = tok
                    .parse()
                    .map_err(|_| format!("{p}: `{tok}` is not a number"))?;
                v.push(x);
            }
        }
        v
    };
    if values.len() != 16 {
        return Err(format!(
            "{p}: expected a 4×4 transform (16 numbers), found {} numbers",
            values.len()
        ));
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(format!("{p}: transform has a non-finite entry"));
    }
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        row.copy_from_slice(&values[i * 4..i * 4 + 4]);
    }
    Ok(m)
}

fn read_npy_4x4(bytes: &[u8]) -> Result<Vec<f64>, String> {
    let npy = npyz::NpyFile::new(bytes).map_err(|e| e.to_string())?;
    if npy.shape() != [4, 4] {
        return Err(format!("shape {:?}, expected [4, 4]", npy.shape()));
    }
    let fortran = npy.order() == npyz::Order::Fortran;
    let descr = npy.dtype().descr();
    let mut v: Vec<f64> = match descr.as_str() {
        "'<f8'" | "'>f8'" => npy.into_vec::<f64>().map_err(|e| e.to_string())?,
        "'<f4'" | "'>f4'" => npy
            .into_vec::<f32>()
            .map_err(|e| e.to_string())?
            .into_iter()
            .map(f64::from)
            .collect(),
        other => return Err(format!("dtype {other}, expected float32 or float64")),
    };
    if v.len() != 16 {
        return Err(format!("{} values, expected 16", v.len()));
    }
    if fortran {
        let c = v.clone();
        for i in 0..4 {
            for k in 0..4 {
                v[i * 4 + k] = c[k * 4 + i];
            }
        }
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A transform found about a local origin maps the original points: for p in the source,
    /// `from_local(t, o)` applied to p equals `t` applied to `p − o`, plus `o`.
    #[test]
    fn local_frames_compose_back() {
        let t = axis_angle([0.2, -0.4, 1.0], 0.7, [3.0, -2.0, 0.5]);
        let o = [412_345.0, 4_301_234.0, 57.0];
        let global = from_local(&t, o);
        for p in [
            [o[0] + 1.5, o[1] - 2.0, o[2] + 0.25],
            [o[0] - 30.0, o[1] + 12.0, o[2]],
        ] {
            let local = apply(&t, [p[0] - o[0], p[1] - o[1], p[2] - o[2]]);
            let want = [local[0] + o[0], local[1] + o[1], local[2] + o[2]];
            let got = apply(&global, p);
            for i in 0..3 {
                assert!((got[i] - want[i]).abs() < 1e-8, "{got:?} vs {want:?}");
            }
        }
        assert_eq!(from_local(&t, [0.0; 3]), t);
        let back = to_local(&global, o);
        for (a, b) in back.iter().flatten().zip(t.iter().flatten()) {
            assert!((a - b).abs() < 1e-8, "{back:?} vs {t:?}");
        }
    }

    #[test]
    fn local_origin_only_for_far_coordinates() {
        let near = [[1.0, 2.0, 3.0], [-100.0, 5_000.0, 20.0]];
        assert_eq!(local_origin(&near, &near, LOCAL_ORIGIN_BEYOND_M), None);
        let far = [
            [400_000.2, 4_300_000.6, 50.0],
            [400_010.2, 4_300_010.6, 52.0],
        ];
        assert_eq!(
            local_origin(&far, &near, LOCAL_ORIGIN_BEYOND_M),
            Some([400_005.0, 4_300_006.0, 51.0])
        );
        // A far source alone moves the pair to the reference's centroid too.
        assert_eq!(
            local_origin(&near, &far, LOCAL_ORIGIN_BEYOND_M),
            Some([-50.0, 2_501.0, 12.0])
        );
    }

    #[test]
    fn errors_of_known_offsets() {
        let gt = axis_angle([0.0, 0.0, 1.0], 0.3, [1.0, 2.0, 3.0]);
        let est = compose(
            &axis_angle([1.0, 0.0, 0.0], 4f64.to_radians(), [0.0; 3]),
            &gt,
        );
        assert!((rre_deg(&est, &gt) - 4.0).abs() < 1e-9);
        let mut shifted = gt;
        shifted[0][3] += 3.0;
        shifted[2][3] -= 4.0;
        assert!((rte_m(&shifted, &gt) - 5.0).abs() < 1e-12);
        assert_eq!(rre_deg(&gt, &gt), 0.0);
    }

    #[test]
    fn inverse_composes_to_identity() {
        let t = axis_angle([1.0, -2.0, 0.5], 1.1, [4.0, -1.0, 2.5]);
        assert!(is_rigid(&t, 1e-12));
        let id = compose(&t, &inverse(&t));
        for i in 0..4 {
            for k in 0..4 {
                assert!((id[i][k] - IDENTITY[i][k]).abs() < 1e-12);
            }
        }
        let mut bad = t;
        bad[0][0] *= 1.01;
        assert!(!is_rigid(&bad, 1e-6));
        let p = apply(&t, [1.0, 2.0, 3.0]);
        let back = apply(&inverse(&t), p);
        assert!((back[2] - 3.0).abs() < 1e-12);
    }
}
