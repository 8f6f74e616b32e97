//! The STORM module: every trainable variable receives a gradient from the full objective,
//! masks are distributions over slots, and initialisation is a function of the seed.

mod common;

use candle_core::{DType, Device, Tensor, D};
use candle_nn::VarMap;
use storm::nn::init::trainable;
use storm::slots::{ConditioningKind, LossConfig, SlotInit, SlotsConfig, StormModule};
use storm::util::rng::Rng;

fn tiny(kind: ConditioningKind) -> SlotsConfig {
    SlotsConfig {
        num_slots: 4,
        slot_dim: 16,
        feature_dim: 12,
        num_patches: 9,
        text_dim: 8,
        input_hidden: None,
        iterations: 3,
        eps: 1e-8,
        decoder_hidden: vec![32, 32],
        mlp_factor: 4,
        ln_eps: 1e-5,
        conditioning: kind,
    }
}

fn batch(cfg: &SlotsConfig, dev: &Device) -> (Tensor, Tensor, SlotInit) {
    let mut r = Rng::new(3);
    let b = 2;
    let feats = Tensor::from_vec(
        r.normal_vec(b * cfg.num_patches * cfg.feature_dim, 0.0, 1.0),
        (b, cfg.num_patches, cfg.feature_dim),
        dev,
    )
    .unwrap();
    let clip = Tensor::from_vec(
        r.normal_vec(b * cfg.num_patches * cfg.text_dim, 0.0, 1.0),
        (b, cfg.num_patches, cfg.text_dim),
        dev,
    )
    .unwrap();
    let text = Tensor::from_vec(
        r.normal_vec(b * cfg.num_slots * cfg.text_dim, 0.0, 1.0),
        (b, cfg.num_slots, cfg.text_dim),
        dev,
    )
    .unwrap();
    let mask = Tensor::new(&[[1f32, 1., 0., 0.], [1., 0., 0., 0.]], dev).unwrap();
    (feats, clip, SlotInit { text, mask })
}

#[test]
fn every_trainable_variable_receives_a_gradient() {
    let dev = Device::Cpu;
    for kind in [ConditioningKind::Nouns, ConditioningKind::SharedGaussian] {
        let cfg = tiny(kind);
        let vm = VarMap::new();
        let model = StormModule::new(&cfg, trainable(&vm, Rng::new(0), &dev)).unwrap();
        let (feats, clip, init) = batch(&cfg, &dev);
        let out = model.forward(&feats, &init, &mut Rng::new(1)).unwrap();
        let l = model
            .losses(&out, &feats, &clip, &init, &LossConfig::default())
            .unwrap();
        let grads = l.total.backward().unwrap();
        let data = vm.data().lock().unwrap();
        assert!(data.len() > 20, "{} variables", data.len());
        let mut missing = Vec::new();
        for (name, var) in data.iter() {
            match grads.get(var.as_tensor()) {
                Some(g) => {
                    let n = g
                        .sqr()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap();
                    if !(n > 0.0 && n.is_finite()) {
                        missing.push(format!("{name} (|g|² = {n})"));
                    }
                }
                None => missing.push(name.clone()),
            }
        }
        assert!(missing.is_empty(), "{kind:?}: no gradient for {missing:?}");
    }
}

#[test]
fn masks_sum_to_one_over_slots_and_shapes_hold() {
    let dev = Device::Cpu;
    let cfg = tiny(ConditioningKind::Nouns);
    let vm = VarMap::new();
    let model = StormModule::new(&cfg, trainable(&vm, Rng::new(0), &dev)).unwrap();
    let (feats, _, init) = batch(&cfg, &dev);
    let out = model.forward(&feats, &init, &mut Rng::new(1)).unwrap();
    assert_eq!(out.slots.dims(), &[2, 4, 16]);
    assert_eq!(out.reconstruction.dims(), &[2, 9, 12]);
    for m in [&out.attn_masks, &out.decoder_masks] {
        assert_eq!(m.dims(), &[2, 4, 9]);
        let s = m.sum(1).unwrap();
        let err = (s - 1.0)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(err < 1e-5, "masks sum off by {err}");
        let minv = m.min_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(minv >= 0.0);
    }
    // Wrong feature width is a clear error.
    let bad = Tensor::zeros((2, 9, 5), DType::F32, &dev).unwrap();
    let err = model
        .forward(&bad, &init, &mut Rng::new(1))
        .unwrap_err()
        .to_string();
    assert!(err.contains("slots.feature_dim"), "{err}");
}

#[test]
fn initial_weights_are_a_function_of_the_seed() {
    let dev = Device::Cpu;
    let cfg = tiny(ConditioningKind::Nouns);
    let build = |seed| {
        let vm = VarMap::new();
        StormModule::new(&cfg, trainable(&vm, Rng::new(seed), &dev)).unwrap();
        let d = vm.data().lock().unwrap();
        d["decoder.mlp.layers.0.weight"].as_tensor().clone()
    };
    let a = build(5);
    let b = build(5);
    let c = build(6);
    let diff = |x: &Tensor, y: &Tensor| {
        (x - y)
            .unwrap()
            .abs()
            .unwrap()
            .sum(D::Minus1)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    assert_eq!(diff(&a, &b), 0.0);
    assert!(diff(&a, &c) > 0.0);
}

#[test]
fn encode_gives_forwards_slots_and_masks_and_decode_its_reconstruction() {
    let dev = Device::Cpu;
    for kind in [ConditioningKind::Nouns, ConditioningKind::SharedGaussian] {
        let cfg = tiny(kind);
        let map = VarMap::new();
        let m = StormModule::new(&cfg, trainable(&map, Rng::new(0), &dev)).unwrap();
        let (feats, _, init) = batch(&cfg, &dev);
        let out = m.forward(&feats, &init, &mut Rng::new(5)).unwrap();
        let (slots, masks) = m.encode(&feats, &init, &mut Rng::new(5)).unwrap();
        let (rec, dmasks) = m.decode(&slots).unwrap();
        for (a, b) in [
            (&out.slots, &slots),
            (&out.attn_masks, &masks),
            (&out.reconstruction, &rec),
            (&out.decoder_masks, &dmasks),
        ] {
            let d = common::max_abs_diff(a, b);
            assert_eq!(d, 0.0, "{kind:?}");
        }
    }
}

/// The decoder's split first layer (`W·slot` over B·K rows plus `W·pos + b` over N rows,
/// broadcast-added before the ReLU) equals the definition on the broadcast `slot + pos`, in value
/// and in every gradient (each decoder variable and the slots themselves).
#[test]
fn split_decoder_first_layer_equals_the_broadcast_definition() {
    use candle_core::Var;
    use storm::slots::MlpDecoder;
    let dev = Device::Cpu;
    for hidden in [vec![32usize, 24], vec![]] {
        let vm = VarMap::new();
        let dec =
            MlpDecoder::new(16, &hidden, 12, 9, 1e-5, trainable(&vm, Rng::new(5), &dev)).unwrap();
        // Larger than the 0.02 init so that the position term matters and ReLUs switch.
        for var in vm.all_vars() {
            let t = Tensor::randn(0f32, 0.5, var.shape(), &dev).unwrap();
            var.set(&t).unwrap();
        }
        let mut r = Rng::new(6);
        let slots = Var::from_tensor(
            &Tensor::from_vec(r.normal_vec(3 * 5 * 16, 0.0, 1.0), (3, 5, 16), &dev).unwrap(),
        )
        .unwrap();
        let target =
            Tensor::from_vec(r.normal_vec(3 * 9 * 12, 0.0, 1.0), (3, 9, 12), &dev).unwrap();
        let run = |f: &dyn Fn(&Tensor) -> candle_core::Result<(Tensor, Tensor)>| {
            let (recon, alpha) = f(slots.as_tensor()).unwrap();
            // A loss that weighs both outputs, so every path to every variable is exercised.
            let loss = ((&recon - &target)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                + alpha.sqr().unwrap().sum_all().unwrap())
            .unwrap();
            let g = loss.backward().unwrap();
            (recon, alpha, g)
        };
        let (r_new, a_new, g_new) = run(&|s| dec.forward(s));
        let (r_old, a_old, g_old) = run(&|s| dec.forward_reference(s));
        let max_diff = |a: &Tensor, b: &Tensor| -> f32 {
            (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let scale = |a: &Tensor| -> f32 {
            a.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                .max(1.0)
        };
        assert!(
            max_diff(&r_new, &r_old) <= 1e-5 * scale(&r_old),
            "reconstruction differs"
        );
        assert!(max_diff(&a_new, &a_old) <= 1e-5, "masks differ");
        let mut vars: Vec<(String, Tensor)> = vm
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
            .collect();
        vars.push(("slots".into(), slots.as_tensor().clone()));
        assert!(vars.len() >= 2 * (hidden.len() + 1) + 2);
        for (name, v) in &vars {
            let gn = g_new
                .get(v)
                .unwrap_or_else(|| panic!("{name}: no gradient (split)"));
            let go = g_old
                .get(v)
                .unwrap_or_else(|| panic!("{name}: no gradient (reference)"));
            let d = max_diff(gn, go);
            assert!(d <= 1e-5 * scale(go), "{name}: gradients differ by {d}");
            let gmax = gn
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(
                gmax > 0.0 && gmax.is_finite(),
                "{name}: zero or non-finite gradient"
            );
        }
    }
}
