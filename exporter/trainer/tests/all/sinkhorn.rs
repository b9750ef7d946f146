//! The fused point matching loss (`train::sinkhorn`) against the tensor form it replaces in a
//! training step (`optimal_transport_with` + `point_matching_loss` on the autodiff device):
//! the same loss, the same log assignment and the same gradients for the scores and α, on
//! random patch pairs with invalid slots, a pair without a valid source slot, and after a few
//! and after the configured 100 iterations.

use burn::tensor::{Bool, DType, Tensor, TensorData};
use speal_exporter::blob::SplitMix64;
use speal_testkit::{Tol, assert_close};
use speal_trainer::reference::autodiff_device;
use speal_trainer::reference::registration::{MASKED, optimal_transport_with};
use speal_trainer::train::loss::point_matching_loss;
use speal_trainer::train::sinkhorn::{FusedInputs, attach, fused_point_matching};

struct Case {
    p: usize,
    k: usize,
    scores: Vec<f32>,
    ref_valid: Vec<bool>,
    src_valid: Vec<bool>,
    labels: Vec<bool>,
    alpha: f32,
}

fn unit(rng: &mut SplitMix64) -> f32 {
    (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32
}

/// Scores of the magnitude a trained model reaches (±4), one slot in five invalid, pair 1 with
/// no valid source slot when `empty`; labels as `point_matching_labels` sets them (valid
/// cells, dustbin cells of valid slots).
fn case(seed: u64, p: usize, k: usize, empty: bool) -> Case {
    let mut rng = SplitMix64(seed);
    let scores = (0..p * k * k).map(|_| 8.0 * unit(&mut rng) - 4.0).collect();
    let mut ref_valid: Vec<bool> = (0..p * k).map(|_| unit(&mut rng) > 0.2).collect();
    let mut src_valid: Vec<bool> = (0..p * k).map(|_| unit(&mut rng) > 0.2).collect();
    for b in 0..p {
        ref_valid[b * k] = true;
        src_valid[b * k] = true;
    }
    if empty {
        src_valid[k..2 * k].iter_mut().for_each(|v| *v = false);
    }
    let n = k + 1;
    let mut labels = vec![false; p * n * n];
    for b in 0..p {
        for i in 0..n {
            for j in 0..n {
                let ri = i == k || ref_valid[b * k + i];
                let sj = j == k || src_valid[b * k + j];
                if ri && sj && !(i == k && j == k) {
                    labels[b * n * n + i * n + j] = unit(&mut rng) < 0.15;
                }
            }
        }
    }
    Case {
        p,
        k,
        scores,
        ref_valid,
        src_valid,
        labels,
        alpha: 0.7,
    }
}

/// Loss, log Q, ∂L/∂scores and ∂L/∂α of the tensor form in `dtype`.
fn tensor_form(c: &Case, iterations: usize, dtype: DType) -> (f64, Vec<f64>, Vec<f64>, f64) {
    let device = autodiff_device();
    let scores =
        Tensor::<3>::from_data(TensorData::new(c.scores.clone(), [c.p, c.k, c.k]), &device)
            .require_grad();
    let alpha = Tensor::<1>::from_data(TensorData::new(vec![c.alpha], [1]), &device).require_grad();
    let mask =
        |v: &[bool]| Tensor::<2, Bool>::from_data(TensorData::new(v.to_vec(), [c.p, c.k]), &device);
    let q = optimal_transport_with(
        scores.clone(),
        mask(&c.ref_valid),
        mask(&c.src_valid),
        alpha.clone(),
        iterations,
        dtype,
    );
    let log_q = q
        .clone()
        .cast(DType::F64)
        .into_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .unwrap();
    let loss = point_matching_loss(q, &c.labels).unwrap();
    let value = loss
        .clone()
        .cast(DType::F64)
        .into_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .unwrap()[0];
    let grads = loss.backward();
    let read = |t: Tensor<3>| t.into_data().convert::<f64>().try_to_vec::<f64>().unwrap();
    let gs = read(scores.grad(&grads).unwrap());
    let ga = alpha
        .grad(&grads)
        .unwrap()
        .into_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .unwrap()[0];
    (value, log_q, gs, ga)
}

fn fused(c: &Case, iterations: usize) -> speal_trainer::train::sinkhorn::FusedLoss {
    fused_point_matching(&FusedInputs {
        scores: &c.scores,
        ref_valid: &c.ref_valid,
        src_valid: &c.src_valid,
        labels: &c.labels,
        k: c.k,
        alpha: c.alpha,
        iterations,
    })
    .unwrap()
}

/// Fused (f32) against the tensor form in f64. The loss and log Q are sums of f32 terms of
/// magnitude ≤ 10 over ≤ 100 iterations: they agree to 1e-4; the gradients are O(1/#labels)
/// and agree to 1e-5.
fn check(c: &Case, iterations: usize) {
    let (loss, log_q, gs, ga) = tensor_form(c, iterations, DType::F64);
    let f = fused(c, iterations);
    assert_close("loss", &[f.loss], &[loss], Tol::scaled(1e-4));
    // Cells the tensor form masks hold −1e12 in both.
    let valid_q: Vec<usize> = (0..log_q.len())
        .filter(|&i| log_q[i] > MASKED / 2.0)
        .collect();
    let fused_q: Vec<f32> = valid_q.iter().map(|&i| f.log_q[i]).collect();
    let tensor_q: Vec<f64> = valid_q.iter().map(|&i| log_q[i]).collect();
    assert_close(
        "log Q (valid cells)",
        &fused_q,
        &tensor_q,
        Tol::scaled(1e-4),
    );
    for (i, &q) in log_q.iter().enumerate() {
        if q <= MASKED / 2.0 {
            assert_eq!(
                f64::from(f.log_q[i]),
                MASKED as f32 as f64,
                "masked cell {i}"
            );
        }
    }
    // Gradients are O(1/#labels) ≪ 1: the bound is absolute.
    assert_close("score gradients", &f.grad_scores, &gs, Tol::scaled(1e-5));
    assert_close("α gradient", &[f.grad_alpha], &[ga], Tol::scaled(1e-5));
    // The gradients are not trivially zero.
    assert!(
        gs.iter().any(|g| g.abs() > 1e-3),
        "the case has no gradient"
    );
}

#[test]
fn fused_sinkhorn_matches_the_tensor_form_after_a_few_iterations() {
    check(&case(1, 3, 6, false), 3);
}

#[test]
fn fused_sinkhorn_matches_the_tensor_form_after_100_iterations() {
    check(&case(2, 4, 9, false), 100);
}

#[test]
fn fused_sinkhorn_matches_the_tensor_form_with_an_empty_side() {
    // Pair 1 has no valid source slot: the tensor form masks it whole, and its labelled
    // dustbin-row cells count −1e12 each.
    let mut c = case(3, 3, 5, true);
    // Keep the loss finite-scale: no label in the empty pair.
    let n = c.k + 1;
    c.labels[n * n..2 * n * n]
        .iter_mut()
        .for_each(|l| *l = false);
    check(&c, 20);
}

#[test]
fn fused_sinkhorn_agrees_with_the_f32_training_form() {
    // The form a step used so far (f32 tensors): the same to f32 accumulation.
    let c = case(4, 2, 8, false);
    let (loss, _, gs, ga) = tensor_form(&c, 100, DType::F32);
    let f = fused(&c, 100);
    assert_close("loss", &[f.loss], &[loss], Tol::scaled(1e-4));
    assert_close("score gradients", &f.grad_scores, &gs, Tol::scaled(1e-5));
    assert_close("α gradient", &[f.grad_alpha], &[ga], Tol::scaled(1e-5));
}

#[test]
fn attached_loss_carries_the_fused_value_and_gradients() {
    let c = case(5, 2, 4, false);
    let f = fused(&c, 10);
    let device = autodiff_device();
    let scores =
        Tensor::<3>::from_data(TensorData::new(c.scores.clone(), [c.p, c.k, c.k]), &device)
            .require_grad();
    let alpha = Tensor::<1>::from_data(TensorData::new(vec![c.alpha], [1]), &device).require_grad();
    let loss = attach(scores.clone(), alpha.clone(), &f);
    let value = loss
        .clone()
        .into_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .unwrap()[0];
    assert!((value - f.loss).abs() <= 1e-5 * f.loss.abs().max(1.0));
    let grads = loss.backward();
    let gs: Vec<f32> = scores
        .grad(&grads)
        .unwrap()
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .unwrap();
    assert_eq!(gs, f.grad_scores);
    let ga = alpha
        .grad(&grads)
        .unwrap()
        .into_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .unwrap()[0];
    assert!((ga - f.grad_alpha).abs() <= 1e-6);
}

#[test]
fn fused_sinkhorn_refuses_bad_shapes_and_no_labels() {
    let c = case(6, 2, 4, false);
    let mut input = FusedInputs {
        scores: &c.scores,
        ref_valid: &c.ref_valid,
        src_valid: &c.src_valid,
        labels: &c.labels,
        k: c.k,
        alpha: c.alpha,
        iterations: 5,
    };
    input.labels = &c.labels[1..];
    assert!(fused_point_matching(&input).is_err());
    let none = vec![false; c.labels.len()];
    input.labels = &none;
    assert!(fused_point_matching(&input).is_err());
}
