//! BoQ: shape, unit norm, invariance to token order (no positional encoding) and to
//! padding, and the head wiring.

use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_model::aggregate::{Boq, BoqConfig, VlaqConfig};
use magvlaq_model::head::{AggregatorKind, HeadConfig, MagVlaqHead, PointTokens};
use magvlaq_model::init::SeededRng;

fn rand3(shape: [usize; 3], seed: u64, dev: &Device) -> Tensor<3> {
    let mut r = SeededRng::new(seed);
    let v: Vec<f32> = (0..shape.iter().product::<usize>()).map(|_| r.normal() as f32).collect();
    Tensor::from_data(TensorData::new(v, shape), dev)
}

fn vals(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn cfg() -> BoqConfig {
    BoqConfig { token_dim: 12, dim: 64, n_queries: 3, n_blocks: 2, row_dim: 2 }
}

#[test]
fn unit_descriptors_invariant_to_order_and_padding() {
    let dev = Device::flex();
    let boq = Boq::new(&cfg(), 1, &dev).unwrap();
    let x = rand3([2, 7, 12], 2, &dev);
    let d = vals(boq.forward(x.clone(), None).unwrap());
    assert_eq!(d.len(), 2 * 128);
    for row in d.chunks(128) {
        assert!((row.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-4);
    }
    // Reverse the token order: same descriptor.
    let idx = Tensor::<1, burn::tensor::Int>::from_ints([6, 5, 4, 3, 2, 1, 0], &dev);
    let rev = vals(boq.forward(x.clone().select(1, idx), None).unwrap());
    for (a, b) in d.iter().zip(&rev) {
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
    }
    // Sample 0 with 3 padding tokens appended (masked) equals sample 0 alone.
    let x0 = x.clone().narrow(0, 0, 1);
    let padded = Tensor::cat(vec![x0.clone(), rand3([1, 3, 12], 9, &dev)], 1);
    let mask = Tensor::<2>::from_data(TensorData::new(vec![1f32, 1., 1., 1., 1., 1., 1., 0., 0., 0.], [1, 10]), &dev);
    let a = vals(boq.forward(x0, None).unwrap());
    let b = vals(boq.forward(padded, Some(mask)).unwrap());
    for (p, q) in a.iter().zip(&b) {
        assert!((p - q).abs() < 1e-4, "{p} vs {q}");
    }
    assert!(Boq::new(&BoqConfig { dim: 60, ..cfg() }, 1, &dev).is_err(), "d must be a multiple of 64");
}

#[test]
fn head_with_boq() {
    let dev = Device::flex();
    let hc = HeadConfig {
        token_dim: 12,
        image_dim: 8,
        aerial_dim: 8,
        lidar_dims: vec![5, 6],
        aggregator: AggregatorKind::Boq,
        descriptor_dim: 128,
        vlaq: VlaqConfig { token_dim: 12, out_dim: 128, ..Default::default() },
        deltaq: magvlaq_model::aggregate::DeltaQConfig { state_dim: 12, ..Default::default() },
        fusion: magvlaq_model::fusion::OdeFusionConfig { dim: 12, ..Default::default() },
        boq: cfg(),
        ..Default::default()
    };
    let head = MagVlaqHead::new(&hc, &dev).unwrap();
    assert!(matches!(head.aggregator, magvlaq_model::head::Aggregator::Boq(_)));
    let img: Vec<Tensor<3>> = (0..2).map(|i| rand3([2, 4, 8], i, &dev)).collect();
    let pts: Vec<PointTokens> = [5, 6]
        .iter()
        .enumerate()
        .map(|(i, d)| PointTokens::new(rand3([1, 7, *d], 10 + i as u64, &dev).reshape([7, *d]), vec![0, 3, 7]).unwrap())
        .collect();
    let g = head.ground(Some(&img), Some(&pts)).unwrap();
    assert_eq!(g.descriptor.dims(), [2, 128]);
    assert!(g.query_shift.is_none());
    assert_eq!(head.aerial(&[rand3([3, 4, 8], 5, &dev)]).unwrap().dims(), [3, 128]);
    let bad = HeadConfig { boq: BoqConfig { row_dim: 3, ..cfg() }, ..hc };
    assert!(MagVlaqHead::new(&bad, &dev).is_err());
}
