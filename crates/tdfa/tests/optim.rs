//! Adam: candle's AdamW to the bit, and a resume from saved state that
//! matches an uninterrupted run.

#![allow(clippy::unwrap_used)]

use candle::{Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use tdfa::{Adam, AdamConfig};

fn problem() -> (Tensor, Tensor) {
    let dev = &Device::Cpu;
    let x = Tensor::arange(0f32, 24.0, dev)
        .unwrap()
        .reshape((6, 4))
        .unwrap();
    let y = (x.sin().unwrap() * 3.0).unwrap().sum(1).unwrap();
    (x, y)
}

fn loss(w: &Var, b: &Var, x: &Tensor, y: &Tensor) -> Tensor {
    let pred = x
        .matmul(&w.as_tensor().unsqueeze(1).unwrap())
        .unwrap()
        .squeeze(1)
        .unwrap();
    let pred = pred.broadcast_add(b.as_tensor()).unwrap();
    (pred - y).unwrap().sqr().unwrap().mean_all().unwrap()
}

fn vars() -> (Var, Var) {
    let dev = &Device::Cpu;
    (
        Var::from_tensor(&Tensor::new(&[0.1f32, -0.2, 0.3, 0.05], dev).unwrap()).unwrap(),
        Var::from_tensor(&Tensor::new(&[0.5f32], dev).unwrap()).unwrap(),
    )
}

fn bits(v: &Var) -> Vec<u32> {
    v.as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|f| f.to_bits())
        .collect()
}

#[test]
fn adam_equals_candles_adamw_bit_for_bit() {
    let (x, y) = problem();
    let (w1, b1) = vars();
    let (w2, b2) = vars();
    let cfg = AdamConfig {
        lr: 0.01,
        weight_decay: 0.01,
        ..Default::default()
    };
    let mut ours = Adam::new(
        [("w".to_string(), w1.clone()), ("b".to_string(), b1.clone())],
        cfg,
    )
    .unwrap();
    let params = ParamsAdamW {
        lr: 0.01,
        weight_decay: 0.01,
        ..Default::default()
    };
    let mut theirs = AdamW::new(vec![w2.clone(), b2.clone()], params).unwrap();
    for _ in 0..25 {
        ours.step(&loss(&w1, &b1, &x, &y).backward().unwrap())
            .unwrap();
        theirs.backward_step(&loss(&w2, &b2, &x, &y)).unwrap();
    }
    assert_eq!(bits(&w1), bits(&w2));
    assert_eq!(bits(&b1), bits(&b2));
    assert_eq!(ours.steps(), 25);
}

#[test]
fn a_run_resumed_from_saved_state_ends_where_an_uninterrupted_one_does() {
    let (x, y) = problem();
    let cfg = AdamConfig {
        lr: 0.02,
        ..Default::default()
    };
    // Uninterrupted: 30 steps.
    let (w, b) = vars();
    let mut opt = Adam::new(
        [("w".to_string(), w.clone()), ("b".to_string(), b.clone())],
        cfg,
    )
    .unwrap();
    for _ in 0..30 {
        opt.step(&loss(&w, &b, &x, &y).backward().unwrap()).unwrap();
    }
    // Interrupted after 12: weights and state copied out, a fresh
    // optimiser over fresh variables loads them and runs 18 more.
    let (w1, b1) = vars();
    let mut first = Adam::new(
        [("w".to_string(), w1.clone()), ("b".to_string(), b1.clone())],
        cfg,
    )
    .unwrap();
    for _ in 0..12 {
        first
            .step(&loss(&w1, &b1, &x, &y).backward().unwrap())
            .unwrap();
    }
    let state: std::collections::BTreeMap<String, Tensor> = first
        .state()
        .into_iter()
        .map(|(k, t)| (k, t.copy().unwrap()))
        .collect();
    let saved = (
        w1.as_tensor().copy().unwrap(),
        b1.as_tensor().copy().unwrap(),
        first.steps(),
    );
    drop(first);
    let (w2, b2) = (
        Var::from_tensor(&saved.0).unwrap(),
        Var::from_tensor(&saved.1).unwrap(),
    );
    let mut second = Adam::new(
        [("w".to_string(), w2.clone()), ("b".to_string(), b2.clone())],
        cfg,
    )
    .unwrap();
    second.load_state(saved.2, &state).unwrap();
    for _ in 0..18 {
        second
            .step(&loss(&w2, &b2, &x, &y).backward().unwrap())
            .unwrap();
    }
    assert_eq!(bits(&w), bits(&w2));
    assert_eq!(bits(&b), bits(&b2));
    // State missing a variable is an error that names it.
    let mut partial = state.clone();
    partial.remove("v.w");
    let err = second.load_state(3, &partial).unwrap_err().to_string();
    assert!(err.contains("v.w"), "{err}");
}

#[test]
fn a_scaled_learning_rate_is_a_parameter_group_of_its_own() {
    let (x, y) = problem();
    let cfg = AdamConfig {
        lr: 0.01,
        weight_decay: 0.01,
        ..Default::default()
    };
    // w at half the rate, b frozen.
    let (w1, b1) = vars();
    let mut scaled = Adam::new(
        [("w".to_string(), w1.clone()), ("b".to_string(), b1.clone())],
        cfg,
    )
    .unwrap();
    assert_eq!(scaled.scale_lr(|name| name == "w", 0.5), 1);
    assert_eq!(scaled.scale_lr(|name| name == "b", 0.0), 1);
    assert_eq!(scaled.scale_lr(|name| name == "none", 3.0), 0);
    // The same as an optimiser of w alone at half the rate (its weight
    // decay with it), b left out.
    let (w2, b2) = vars();
    let mut alone = Adam::new(
        [("w".to_string(), w2.clone())],
        AdamConfig { lr: 0.005, ..cfg },
    )
    .unwrap();
    for _ in 0..20 {
        scaled
            .step(&loss(&w1, &b1, &x, &y).backward().unwrap())
            .unwrap();
        alone
            .step(&loss(&w2, &b2, &x, &y).backward().unwrap())
            .unwrap();
    }
    assert_eq!(bits(&w1), bits(&w2));
    assert_eq!(bits(&b1), bits(&vars().1), "a frozen variable stays");
    assert_ne!(bits(&w1), bits(&vars().0), "a scaled one moves");
    // The frozen variable's moments follow its gradients all the same.
    let m = scaled.state()["m.b"].to_vec1::<f32>().unwrap();
    assert!(m.iter().all(|v| *v != 0.0), "{m:?}");
}
