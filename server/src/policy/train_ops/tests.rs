use super::*;
use crate::policy::conv1d::GroupNorm;
use crate::policy::layers::mish;
use crate::policy::params::ParamStore;
use candle_core::{Device, Module, Var};

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .and_then(|d| d.abs()?.max_all()?.to_scalar::<f32>())
        .expect("same shapes")
}

fn scale(t: &Tensor) -> f32 {
    t.abs()
        .and_then(|a| a.max_all()?.to_scalar::<f32>())
        .expect("a tensor")
        .max(1e-6)
}

/// A random `(B, L, C)` input, weights away from 1 and biases away from 0.
fn case(shape: (usize, usize, usize)) -> Result<(Var, Var, Var, Tensor)> {
    let dev = Device::Cpu;
    let x = Var::from_tensor(&(Tensor::randn(0f32, 2.0, shape, &dev)? + 0.7)?)?;
    let w = Var::from_tensor(&(Tensor::randn(0f32, 0.5, shape.2, &dev)? + 1.0)?)?;
    let b = Var::from_tensor(&Tensor::randn(0f32, 0.5, shape.2, &dev)?)?;
    let upstream = Tensor::randn(0f32, 1.0, shape, &dev)?; // weights the output in the loss
    Ok((x, w, b, upstream))
}

#[test]
fn group_norm_mish_matches_the_primitives_in_value_and_gradient() -> Result<()> {
    for (shape, groups) in [((3, 8, 32), 8), ((2, 5, 24), 4), ((4, 1, 16), 4)] {
        let (x, w, b, up) = case(shape)?;
        let fused = x.apply_op3(&w, &b, GroupNormMishOp { groups })?;
        // The primitive path with the same parameters: GroupNorm reads its weight from a store.
        let store = ParamStore::new(0);
        let norm = GroupNorm::new(groups, shape.2, store.var_builder())?;
        let (sw, sb) = (
            store.get("weight").expect("w"),
            store.get("bias").expect("b"),
        );
        sw.set(w.as_tensor())?;
        sb.set(b.as_tensor())?;
        let xs = x.as_tensor();
        let prim = mish(&norm.forward(xs)?)?;
        assert!(
            max_diff(&fused, &prim) <= 1e-5 * scale(&prim),
            "{shape:?}: forward"
        );
        let g_fused = (fused * &up)?.sum_all()?.backward()?;
        let g_prim = (prim * &up)?.sum_all()?.backward()?;
        for (label, got, want) in [
            ("x", g_fused.get(xs), g_prim.get(xs)),
            (
                "weight",
                g_fused.get(w.as_tensor()),
                g_prim.get(sw.as_tensor()),
            ),
            (
                "bias",
                g_fused.get(b.as_tensor()),
                g_prim.get(sb.as_tensor()),
            ),
        ] {
            let (got, want) = (got.expect(label), want.expect(label));
            let err = max_diff(got, want);
            // Relative to the gradient's scale, with an absolute floor: with 1–2 positions per
            // group dx nearly cancels (scale ~1e-4), and the two paths sum in different orders.
            assert!(
                err <= 1e-4 * scale(want) + 1e-6,
                "{shape:?} d{label}: {err} of {}",
                scale(want)
            );
        }
    }
    Ok(())
}

/// dx of `x.apply_op3(w, b, op)` weighted by a random upstream, against central differences.
fn assert_dx_matches_finite_differences<Op>(op: Op) -> Result<()>
where
    Op: CustomOp3 + Copy + Send + Sync + 'static,
{
    let (x, w, b, up) = case((2, 3, 8))?;
    let loss = |x: &Tensor| -> Result<f32> {
        (x.apply_op3(w.as_tensor(), b.as_tensor(), op)? * &up)?
            .sum_all()?
            .to_scalar::<f32>()
    };
    let grads = (x.apply_op3(&w, &b, op)? * &up)?.sum_all()?.backward()?;
    let analytic = grads
        .get(x.as_tensor())
        .expect("dx")
        .flatten_all()?
        .to_vec1::<f32>()?;
    let x0 = x.as_tensor().flatten_all()?.to_vec1::<f32>()?;
    let h = 1e-2f32;
    for i in [0, 5, 11, 23, 40] {
        let (mut plus, mut minus) = (x0.clone(), x0.clone());
        plus[i] += h;
        minus[i] -= h;
        let f = |v: Vec<f32>| Tensor::from_vec(v, (2, 3, 8), &Device::Cpu).and_then(|t| loss(&t));
        let numeric = (f(plus)? - f(minus)?) / (2.0 * h);
        let err = (numeric - analytic[i]).abs();
        assert!(
            err <= 2e-2 * analytic[i].abs().max(1.0),
            "{}: x[{i}]: {numeric} vs {}",
            op.name(),
            analytic[i]
        );
    }
    Ok(())
}

#[test]
fn group_norm_mish_gradient_matches_finite_differences() -> Result<()> {
    assert_dx_matches_finite_differences(GroupNormMishOp { groups: 2 })
}

/// LayerNorm from differentiable primitives (what `layers::LayerNorm` was before the fused op).
fn layer_norm_primitives(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let mean = x.mean_keepdim(candle_core::D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(candle_core::D::Minus1)?;
    let xn = xc.broadcast_div(&(var + f64::from(EPS))?.sqrt()?)?;
    xn.broadcast_mul(w)?.broadcast_add(b)
}

#[test]
fn layer_norm_matches_the_primitives_in_value_and_gradient() -> Result<()> {
    let op = LayerNormOp { eps: EPS };
    for shape in [(3, 8, 32), (2, 1, 384), (4, 5, 3)] {
        let (x, w, b, up) = case(shape)?;
        let fused = x.apply_op3(&w, &b, op)?;
        let prim = layer_norm_primitives(&x, &w, &b)?;
        assert!(
            max_diff(&fused, &prim) <= 1e-5 * scale(&prim),
            "{shape:?}: forward"
        );
        let gf = (fused * &up)?.sum_all()?.backward()?;
        let gp = (prim * &up)?.sum_all()?.backward()?;
        for (label, t) in [
            ("x", x.as_tensor()),
            ("weight", w.as_tensor()),
            ("bias", b.as_tensor()),
        ] {
            let (got, want) = (gf.get(t).expect(label), gp.get(t).expect(label));
            let err = max_diff(got, want);
            assert!(
                err <= 1e-4 * scale(want) + 1e-6,
                "{shape:?} d{label}: {err} of {}",
                scale(want)
            );
        }
    }
    assert_dx_matches_finite_differences(op)?;
    let x = Tensor::zeros((2, 3, 8), candle_core::DType::F32, &Device::Cpu)?;
    // a weight of another width is an error, not a panic
    let w3 = Tensor::ones(3, candle_core::DType::F32, &Device::Cpu)?;
    assert!(x.apply_op3(&w3, &w3, op).is_err());
    Ok(())
}

#[test]
fn im2col_matches_padded_shifted_views_in_value_and_gradient() -> Result<()> {
    let dev = Device::Cpu;
    for (k, pad, l, stride) in [
        (5, (2, 2), 8, 1),
        (3, (1, 1), 1, 1),
        (1, (0, 0), 4, 1),
        (2, (0, 1), 3, 1),
        (3, (1, 1), 8, 2),
        (2, (0, 1), 2, 2),
        (5, (2, 2), 7, 3),
    ] {
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, l, 4), &dev)?)?;
        let fused = x.apply_op1(Im2colOp { k, pad, stride })?;
        // The primitive path conv1d used before: pad, k shifted views, concatenated, and at a
        // stride every `stride`-th row kept.
        let padded = x.pad_with_zeros(1, pad.0, pad.1)?;
        let l_out = padded.dim(1)? + 1 - k;
        let views = (0..k)
            .map(|j| padded.narrow(1, j, l_out))
            .collect::<Result<Vec<_>>>()?;
        let kept: Vec<u32> = (0..l_out as u32).step_by(stride).collect();
        let kept = Tensor::new(kept.as_slice(), &dev)?;
        let prim = Tensor::cat(&views, 2)?
            .contiguous()?
            .index_select(&kept, 1)?;
        assert!(
            max_diff(&fused, &prim) == 0.0,
            "k {k} pad {pad:?} stride {stride}"
        );
        let up = Tensor::randn(0f32, 1.0, prim.shape(), &dev)?;
        let gf = (fused * &up)?.sum_all()?.backward()?;
        let gp = (prim * &up)?.sum_all()?.backward()?;
        let t = x.as_tensor();
        let err = max_diff(gf.get(t).expect("dx"), gp.get(t).expect("dx"));
        assert!(err <= 1e-5, "k {k} pad {pad:?} stride {stride}: {err}");
    }
    let x = Tensor::zeros((1, 2, 3), candle_core::DType::F32, &dev)?;
    for (k, stride) in [(4, 1), (2, 0)] {
        let op = Im2colOp {
            k,
            pad: (0, 1),
            stride,
        };
        assert!(x.apply_op1(op).is_err(), "k {k} stride {stride}");
    }
    Ok(())
}

#[test]
fn add_over_rows_matches_broadcast_add() -> Result<()> {
    let dev = Device::Cpu;
    let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, 7, 5), &dev)?)?;
    let v = Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, 5), &dev)?)?;
    let up = Tensor::randn(0f32, 1.0, (3, 7, 5), &dev)?;
    let fused = x.apply_op2(&v, AddOverRowsOp)?;
    let prim = x.broadcast_add(&v.unsqueeze(1)?)?;
    assert!(max_diff(&fused, &prim) == 0.0);
    let gf = (fused * &up)?.sum_all()?.backward()?;
    let gp = (prim * &up)?.sum_all()?.backward()?;
    for t in [x.as_tensor(), v.as_tensor()] {
        let err = max_diff(gf.get(t).expect("grad"), gp.get(t).expect("grad"));
        assert!(err <= 1e-5, "{err}");
    }
    Ok(())
}

#[test]
fn mismatched_shapes_are_errors_not_panics() -> Result<()> {
    let dev = Device::Cpu;
    let x = Tensor::zeros((2, 3, 8), candle_core::DType::F32, &dev)?;
    let w = Tensor::ones(6, candle_core::DType::F32, &dev)?;
    assert!(x.apply_op3(&w, &w, GroupNormMishOp { groups: 2 }).is_err());
    let w8 = Tensor::ones(8, candle_core::DType::F32, &dev)?;
    assert!(
        x.apply_op3(&w8, &w8, GroupNormMishOp { groups: 3 })
            .is_err()
    );
    assert!(x.apply_op2(&w8, AddOverRowsOp).is_err());
    Ok(())
}
