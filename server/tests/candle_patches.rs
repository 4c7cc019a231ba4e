//! The patched candle-core (vendor/candle-core/PATCHES.md) against plain loops: each patch is an
//! allocation or loop change that must leave every value as upstream computes it.

use candle_core::{Device, Tensor, Var};

fn values(n: usize, seed: u32) -> Vec<f32> {
    // Irregular, sign-changing values, so a wrong summation order or a missing term shows.
    (0..n)
        .map(|i| {
            ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) % 1000) as f32 / 37.0 - 13.0
        })
        .collect()
}

/// `v` of `shape` summed over the `reduced` axes (kept as size 1), element by element in memory
/// order: upstream's generic loop.
fn summed_in_memory_order(v: &[f32], shape: &[usize], reduced: &[usize]) -> Vec<f32> {
    let kept: Vec<usize> = (0..shape.len())
        .map(|a| if reduced.contains(&a) { 1 } else { shape[a] })
        .collect();
    let mut out = vec![0f32; kept.iter().product()];
    for (flat, &x) in v.iter().enumerate() {
        let (mut rest, mut dst, mut stride) = (flat, 0, 1);
        for a in (0..shape.len()).rev() {
            let i = rest % shape[a];
            rest /= shape[a];
            dst += if reduced.contains(&a) { 0 } else { i * stride };
            stride *= kept[a];
        }
        out[dst] += x;
    }
    out
}

/// Patch 3: a sum over a block of dims — the leading ones (a broadcast's gradient) or a middle
/// block — equals the element-by-element sum in memory order, bit for bit.
#[test]
fn a_sum_over_a_block_of_dims_is_the_row_by_row_sum() -> candle_core::Result<()> {
    let shape = [3, 4, 5, 6];
    let v = values(shape.iter().product(), 7);
    let x = Tensor::from_vec(v.clone(), &shape, &Device::Cpu)?;
    for reduced in [[0, 1], [1, 2]] {
        let got = x
            .sum_keepdim(&reduced[..])?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let want = summed_in_memory_order(&v, &shape, &reduced);
        let bits = |s: &[f32]| s.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want), "sum over {reduced:?}");
    }
    Ok(())
}

/// Patch 2: matmul outputs are written whole (no zero fill first), also through the batch fold
/// and with no inner dimension.
#[test]
fn matmul_outputs_are_the_plain_products() -> candle_core::Result<()> {
    let (bsz, m, k, n) = (3, 5, 7, 4);
    let (lv, rv) = (values(bsz * m * k, 1), values(k * n, 2));
    let lhs = Tensor::from_vec(lv.clone(), (bsz, m, k), &Device::Cpu)?;
    let rhs = Tensor::from_vec(rv.clone(), (k, n), &Device::Cpu)?;
    let got = lhs
        .broadcast_matmul(&rhs)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    for (e, g) in got.iter().enumerate() {
        let (row, col) = (e / n, e % n);
        let want: f64 = (0..k)
            .map(|t| f64::from(lv[row * k + t]) * f64::from(rv[t * n + col]))
            .sum();
        assert!(
            (f64::from(*g) - want).abs() < 1e-3,
            "element {e}: {g} vs {want}"
        );
    }
    let empty = Tensor::zeros((m, 0), candle_core::DType::F32, &Device::Cpu)?.matmul(
        &Tensor::zeros((0, n), candle_core::DType::F32, &Device::Cpu)?,
    )?;
    assert_eq!(empty.flatten_all()?.to_vec1::<f32>()?, vec![0f32; m * n]);
    Ok(())
}

/// Patch 1: gradients that start from a contribution kept as it is (a view, a negation, a
/// tensor used twice) are the analytic ones.
#[test]
fn gradients_without_a_zeroed_first_buffer_are_the_analytic_ones() -> candle_core::Result<()> {
    let w = Var::from_vec(values(6, 3), (2, 3), &Device::Cpu)?;
    let u = Var::from_vec(values(6, 4), (3, 2), &Device::Cpu)?;
    // L = Σ (wᵀ ⊙ u) − Σ w + Σ (w ⊙ w): a transpose view, a subtraction and a tensor used twice.
    let loss = ((w.t()? * u.as_tensor())?.sum_all()? - w.sum_all()?)?
        + (w.as_tensor() * w.as_tensor())?.sum_all()?;
    let grads = loss?.backward()?;
    let (wv, uv) = (
        w.flatten_all()?.to_vec1::<f32>()?,
        u.flatten_all()?.to_vec1::<f32>()?,
    );
    let dw = grads.get(&w).expect("dw").flatten_all()?.to_vec1::<f32>()?;
    let du = grads.get(&u).expect("du").flatten_all()?.to_vec1::<f32>()?;
    for i in 0..2 {
        for j in 0..3 {
            let want = uv[j * 2 + i] - 1.0 + 2.0 * wv[i * 3 + j];
            assert!((dw[i * 3 + j] - want).abs() < 1e-5, "dw[{i},{j}]");
            assert!((du[j * 2 + i] - wv[i * 3 + j]).abs() < 1e-5, "du[{j},{i}]");
        }
    }
    Ok(())
}
