//! Test support shared by the workspace's tests: the comparison vocabulary (on [`approx`])
//! and the hostile-cloud table ([`hostile`]).
//!
//! An element passes when `approx::relative_eq!(got, want, epsilon = t·floor, max_relative = t)`,
//! that is `|got − want| ≤ t·max(floor, |got|, |want|)`: [`Tol::scaled`] (floor 1, the bound
//! the reference tests use: absolute near zero, relative beyond 1) or [`Tol::relative`] (floor
//! 0, for values far below 1). NaN never passes. A failure names the first failing element,
//! the worst one and how many failed; a pass returns the worst error
//! `|got − want| / max(floor, |got|, |want|)`, to print.

use std::fmt;

pub mod hostile;

/// A tolerance: `|got − want| ≤ t·max(floor, |got|, |want|)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tol {
    /// The bound `t`.
    pub t: f64,
    /// The magnitude below which the bound is absolute.
    pub floor: f64,
}

impl Tol {
    /// `|got − want| ≤ t·max(1, |got|, |want|)`.
    pub const fn scaled(t: f64) -> Tol {
        Tol { t, floor: 1.0 }
    }

    /// `|got − want| ≤ t·max(|got|, |want|)`.
    pub const fn relative(t: f64) -> Tol {
        Tol { t, floor: 0.0 }
    }

    /// The error of one element in this tolerance's units (`≤ t` passes).
    pub fn error(&self, got: f64, want: f64) -> f64 {
        let d = (got - want).abs();
        if d == 0.0 {
            return 0.0;
        }
        let scale = self.floor.max(got.abs()).max(want.abs());
        if scale > 0.0 {
            d / scale
        } else {
            f64::INFINITY
        }
    }

    /// Whether one element passes.
    pub fn passes(&self, got: f64, want: f64) -> bool {
        approx::relative_eq!(
            got,
            want,
            epsilon = self.t * self.floor,
            max_relative = self.t
        )
    }
}

/// One element of a comparison.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Element {
    /// Its index.
    pub index: usize,
    /// The value under test.
    pub got: f64,
    /// The expected value.
    pub want: f64,
    /// Its error ([`Tol::error`]).
    pub error: f64,
}

/// A failed comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct Mismatch {
    /// What was compared.
    pub name: String,
    /// The tolerance.
    pub tol: Tol,
    /// Elements compared (the expected length where the lengths differ).
    pub len: usize,
    /// The length of the values under test, where it differs.
    pub got_len: Option<usize>,
    /// Elements that failed.
    pub failed: usize,
    /// The first failing element.
    pub first: Option<Element>,
    /// The worst element.
    pub worst: Option<Element>,
}

impl fmt::Display for Mismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if let Some(n) = self.got_len {
            return write!(f, "{}: {n} values, {} expected", self.name, self.len);
        }
        write!(
            f,
            "{}: {} of {} off by more than {:e}·max({}, |x|)",
            self.name, self.failed, self.len, self.tol.t, self.tol.floor
        )?;
        for (what, e) in [("first", self.first), ("worst", self.worst)] {
            if let Some(e) = e {
                write!(
                    f,
                    "; {what} [{}]: {} vs {} (error {:.2e})",
                    e.index, e.got, e.want, e.error
                )?;
            }
        }
        Ok(())
    }
}

/// (So that `?` turns a mismatch into a failing proptest case.)
impl std::error::Error for Mismatch {}

/// Compares `got` with `want` element-wise under `tol`: the worst error, or the mismatch.
pub fn check<G, W>(name: &str, got: &[G], want: &[W], tol: Tol) -> Result<f64, Box<Mismatch>>
where
    G: Copy + Into<f64>,
    W: Copy + Into<f64>,
{
    let mut m = Box::new(Mismatch {
        name: name.to_string(),
        tol,
        len: want.len(),
        got_len: None,
        failed: 0,
        first: None,
        worst: None,
    });
    if got.len() != want.len() {
        m.got_len = Some(got.len());
        return Err(m);
    }
    let mut worst: Option<Element> = None;
    for (index, (&g, &w)) in got.iter().zip(want).enumerate() {
        let (g, w) = (g.into(), w.into());
        let e = Element {
            index,
            got: g,
            want: w,
            error: if g.is_nan() || w.is_nan() {
                f64::NAN
            } else {
                tol.error(g, w)
            },
        };
        if !tol.passes(g, w) {
            m.failed += 1;
            m.first.get_or_insert(e);
        }
        // NaN ranks worst.
        let rank = |x: &Element| {
            if x.error.is_nan() {
                f64::INFINITY
            } else {
                x.error
            }
        };
        if worst.is_none_or(|w| rank(&e) > rank(&w)) {
            worst = Some(e);
        }
    }
    if m.failed == 0 {
        return Ok(worst.map_or(0.0, |e| e.error));
    }
    m.worst = worst;
    Err(m)
}

/// [`check`], panicking with the mismatch.
#[track_caller]
pub fn assert_close<G, W>(name: &str, got: &[G], want: &[W], tol: Tol) -> f64
where
    G: Copy + Into<f64>,
    W: Copy + Into<f64>,
{
    match check(name, got, want, tol) {
        Ok(w) => w,
        Err(m) => panic!("{m}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaled_is_absolute_below_one_and_relative_above() {
        let tol = Tol::scaled(1e-4);
        assert!(check("a", &[0.0f32], &[0.9e-4f32], tol).is_ok());
        assert!(check("a", &[0.0f32], &[1.1e-4f32], tol).is_err());
        assert!(check("b", &[1000.0f64], &[1000.09f64], tol).is_ok());
        assert!(check("b", &[1000.0f64], &[1000.11f64], tol).is_err());
    }

    #[test]
    fn relative_holds_small_values_to_their_size() {
        let tol = Tol::relative(1e-4);
        assert!(check("s", &[1e-6f64], &[1.00009e-6f64], tol).is_ok());
        assert!(check("s", &[1e-6f64], &[1.2e-6f64], tol).is_err());
        assert!(check("s", &[0.0f64], &[0.0f64], tol).is_ok());
    }

    #[test]
    fn a_mismatch_names_the_first_and_the_worst_element_and_the_count() {
        let got = [1.0f32, 2.0, 3.5, 4.0, 7.0];
        let want = [1.0f32, 2.1, 3.0, 4.0, 5.0];
        let m = check("v", &got, &want, Tol::scaled(1e-3)).unwrap_err();
        assert_eq!(m.failed, 3);
        assert_eq!(m.first.unwrap().index, 1);
        assert_eq!(m.worst.unwrap().index, 4);
        let text = m.to_string();
        assert!(text.contains("3 of 5") && text.contains("[1]") && text.contains("[4]"));
    }

    #[test]
    fn nan_and_length_never_pass() {
        let tol = Tol::scaled(1.0);
        let m = check("n", &[1.0f32, f32::NAN], &[1.0f32, 1.0], tol).unwrap_err();
        assert_eq!(m.failed, 1);
        assert!(m.worst.unwrap().error.is_nan());
        assert!(check("n", &[f64::NAN], &[f64::NAN], tol).is_err());
        let m = check("l", &[1.0f32], &[1.0f32, 2.0], tol).unwrap_err();
        assert_eq!(m.got_len, Some(1));
    }

    #[test]
    fn the_worst_error_is_returned_on_success() {
        let w = check("w", &[1.0f64, 10.0], &[1.0f64, 10.0005], Tol::scaled(1e-4)).unwrap();
        assert!((w - 0.0005 / 10.0005).abs() < 1e-9, "{w}");
        assert_eq!(
            assert_close("z", &[0.5f64], &[0.5f64], Tol::scaled(0.0)),
            0.0
        );
    }
}
