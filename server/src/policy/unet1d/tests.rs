//! The U-Net against the paper's size, its frozen twin, and finite differences.

use super::*;
use crate::policy::packed::WeightPrecision;
use crate::policy::params::ParamStore;
use candle_core::Device;

#[test]
fn shapes_and_parameter_count_of_the_paper_network() -> Result<()> {
    let store = ParamStore::new(0);
    let cfg = UNetConfig::default();
    cfg.validate(8)?;
    let unet = TemporalUnet::new(128, 128, &cfg, store.var_builder())?;
    let x = Tensor::zeros((2, 8, 128), DType::F32, &Device::Cpu)?;
    let t = Tensor::new(&[0u32, 199], &Device::Cpu)?;
    let z = Tensor::zeros((2, 128), DType::F32, &Device::Cpu)?;
    let m = Tensor::ones((2, 1), DType::F32, &Device::Cpu)?;
    let obs = Tensor::zeros((2, 128), DType::F32, &Device::Cpu)?;
    assert_eq!(unet.forward(&x, &t, &z, &m, &obs)?.dims(), &[2, 8, 128]);
    // The paper's U-Net has 59.82 M parameters with ConvTranspose1d(k4); ours uses k3 convs.
    let n = store.count(&[""]);
    assert!((55_000_000..62_000_000).contains(&n), "{n}");
    assert!(UNetConfig::default().validate(6).is_err());
    Ok(())
}

#[test]
fn the_frozen_network_computes_the_same_function() -> Result<()> {
    for observation in [
        ObservationInput::None,
        ObservationInput::Embedding,
        ObservationInput::Channels,
    ] {
        frozen_matches(observation)?;
    }
    Ok(())
}

fn frozen_matches(observation: ObservationInput) -> Result<()> {
    let store = ParamStore::new(3);
    let cfg = UNetConfig {
        dim: 32,
        dim_mults: vec![1, 2, 4],
        observation,
        ..Default::default()
    };
    let unet = TemporalUnet::new(39, 16, &cfg, store.var_builder())?;
    let mut rng = crate::policy::rng::Rng::new(0);
    let x = Tensor::from_vec(rng.normal_vec(3 * 8 * 39), (3, 8, 39), &Device::Cpu)?;
    let z = Tensor::from_vec(rng.normal_vec(3 * 16), (3, 16), &Device::Cpu)?;
    let t = Tensor::new(&[0u32, 17, 199], &Device::Cpu)?;
    let m = Tensor::new(&[[1f32], [0.], [1.]], &Device::Cpu)?;
    let obs = Tensor::from_vec(rng.normal_vec(3 * 39), (3, 39), &Device::Cpu)?;
    let want = unet.forward(&x, &t, &z, &m, &obs)?;
    let scale = want.abs()?.max_all()?.to_scalar::<f32>()?;
    for (precision, tol) in [(WeightPrecision::F32, 1e-4), (WeightPrecision::Bf16, 2e-2)] {
        let got = unet.frozen(precision, 200)?.forward(&x, &t, &z, &m, &obs)?;
        let err = (got - &want)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(
            err <= tol * scale,
            "{observation:?} {precision:?}: max error {err} (output scale {scale})"
        );
    }
    let (macs, bytes) = unet.frozen(WeightPrecision::F32, 200)?.cost_per_sample(8)?;
    assert!(
        macs > 0 && bytes > 4 * store.count(&[""]) / 2,
        "{macs} {bytes}"
    );
    Ok(())
}

#[test]
fn gradients_match_finite_differences_on_a_batch() -> Result<()> {
    // candle's own conv1d gets the weight gradient wrong for B > 1; ours must not.
    for observation in [ObservationInput::Embedding, ObservationInput::Channels] {
        gradients_match(observation)?;
    }
    Ok(())
}

fn gradients_match(observation: ObservationInput) -> Result<()> {
    let store = ParamStore::new(0);
    let cfg = UNetConfig {
        dim: 16,
        dim_mults: vec![1, 2],
        observation,
        ..Default::default()
    };
    let unet = TemporalUnet::new(2, 4, &cfg, store.var_builder())?;
    let mut rng = crate::policy::rng::Rng::new(0);
    let x = Tensor::from_vec(rng.normal_vec(3 * 4 * 2), (3, 4, 2), &Device::Cpu)?;
    let r = Tensor::from_vec(rng.normal_vec(3 * 4 * 2), (3, 4, 2), &Device::Cpu)?;
    let z = Tensor::from_vec(rng.normal_vec(12), (3, 4), &Device::Cpu)?;
    let t = Tensor::new(&[1u32, 5, 9], &Device::Cpu)?;
    let m = Tensor::ones((3, 1), DType::F32, &Device::Cpu)?;
    let obs = Tensor::from_vec(rng.normal_vec(3 * 2), (3, 2), &Device::Cpu)?;
    let loss = || {
        unet.forward(&x, &t, &z, &m, &obs)?
            .mul(&r)?
            .sum_all()?
            .to_scalar::<f32>()
    };
    let grads = unet
        .forward(&x, &t, &z, &m, &obs)?
        .mul(&r)?
        .sum_all()?
        .backward()?;
    let mut bad = Vec::new();
    for (name, var) in store.vars_with_prefix(&[""]) {
        let g = grads
            .get(&var)
            .expect("every weight has a gradient")
            .flatten_all()?
            .to_vec1::<f32>()?[0];
        let w0 = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        let at = |d: f32| -> Result<f32> {
            let mut w = w0.clone();
            w[0] += d;
            var.set(&Tensor::from_vec(w, var.shape(), &Device::Cpu)?)?;
            loss()
        };
        let num = (at(1e-3)? - at(-1e-3)?) / 2e-3;
        at(0.0)?;
        if (num - g).abs() > 0.05 * (num.abs() + g.abs()) + 2e-2 {
            bad.push(format!("{name}: {g} vs {num}"));
        }
    }
    assert!(bad.is_empty(), "{observation:?}: {bad:#?}");
    Ok(())
}
