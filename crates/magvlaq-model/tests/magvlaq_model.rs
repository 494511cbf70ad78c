//! The whole model end to end on random weights: ground (both sensors, each failing),
//! aerial, modality-only descriptors; the paper preset's parameter count.

use std::path::PathBuf;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_data::lidar::{utonia_input, UtoniaInput, UtoniaInputConfig};
use magvlaq_model::config::ModelConfig;
use magvlaq_model::init::SeededRng;
use magvlaq_model::magvlaq::MagVlaq;

/// The shipped tiny preset, with the ground camera's last 2 blocks trainable and an open
/// DeltaQ gate so the query shift is non-zero.
fn tiny_config() -> ModelConfig {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.toml");
    ModelConfig::load(
        &path,
        &[
            "image.adapt={ LastK = 2 }".into(),
            "lidar.adapt={ last_stages = 1 }".into(),
            "head.deltaq.alpha_init=0.5".into(),
        ],
    )
    .unwrap()
}

fn images(b: usize, seed: u64, dev: &Device) -> Tensor<4> {
    let mut r = SeededRng::new(seed);
    let v: Vec<f32> = (0..b * 3 * 28 * 28).map(|_| r.normal() as f32).collect();
    Tensor::from_data(TensorData::new(v, [b, 3, 28, 28]), dev)
}

/// A street corner: ground plane and a wall, 2 m x 2 m, 10 cm spacing.
fn cloud(shift: f32) -> UtoniaInput {
    let mut pts = Vec::new();
    for i in 0..20 {
        for j in 0..20 {
            pts.push([i as f32 * 0.1 + shift, j as f32 * 0.1, -1.7]);
            pts.push([2.0 + shift, i as f32 * 0.1, j as f32 * 0.1 - 1.7]);
        }
    }
    utonia_input(&pts, None, &UtoniaInputConfig::default()).unwrap()
}

fn unit_rows(t: Tensor<2>) {
    let [_, d] = t.dims();
    let v = t.into_data().try_to_vec::<f32>().unwrap();
    for row in v.chunks(d) {
        assert!((row.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-4);
    }
}

#[test]
fn ground_and_aerial_descriptors_end_to_end() {
    let dev = Device::flex();
    let cfg = tiny_config();
    let model = MagVlaq::new(&cfg, None, &dev).unwrap();
    let clouds = [cloud(0.0), cloud(0.5)];
    let both = model.ground(Some(images(2, 1, &dev)), Some(&clouds), &dev).unwrap();
    assert_eq!(both.descriptor.dims(), [2, 64]);
    assert!(both.query_shift.is_some());
    unit_rows(both.descriptor.clone());
    let cam = model.ground(Some(images(2, 1, &dev)), None, &dev).unwrap().descriptor;
    let lid = model.ground(None, Some(&clouds), &dev).unwrap().descriptor;
    unit_rows(cam.clone());
    unit_rows(lid.clone());
    let b = both.descriptor.into_data().try_to_vec::<f32>().unwrap();
    assert_ne!(b, cam.into_data().try_to_vec::<f32>().unwrap());
    assert_ne!(b, lid.into_data().try_to_vec::<f32>().unwrap());
    let a = model.aerial(&[images(3, 2, &dev)]).unwrap();
    assert_eq!(a.dims(), [3, 64]);
    unit_rows(a);
    unit_rows(model.image_only(images(2, 3, &dev)).unwrap());
    unit_rows(model.lidar_only(&clouds, &dev).unwrap());
    assert!(model.ground(Some(images(3, 1, &dev)), Some(&clouds), &dev).is_err(), "3 images, 2 clouds");
    assert!(model.ground(None, None, &dev).is_err());
}

#[test]
fn each_map_type_can_have_its_own_aerial_encoder() {
    use magvlaq_model::magvlaq::{aerial_scales_of, BranchCaches};
    let dev = Device::flex();
    let sets = |own: bool| {
        let mut c = tiny_config();
        c.head.map_types = 2;
        c.aerial.encoder_per_map_type = own;
        c.aerial.adapt = magvlaq_model::adapt::AdaptMode::LastK(1);
        c
    };
    let shared = MagVlaq::new(&sets(false), None, &dev).unwrap();
    assert!(shared.aerial_by_type.is_empty());
    let cfg = sets(true);
    let model = MagVlaq::new(&cfg, None, &dev).unwrap();
    assert_eq!(model.aerial_by_type.len(), 1, "the road map's encoder beside the satellite's");
    assert_eq!(model.aerial_by_type[0].num_params(), model.aerial.num_params());
    let (sat, road) = (images(2, 5, &dev), images(2, 6, &dev));
    // The descriptor: each type through its own encoder, then the head (a chart per
    // type, the shared VLAQ, the mean).
    let values = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap();
    let scales = model.head.aerial_scales;
    let mut tokens = aerial_scales_of(model.aerial.tokens(sat.clone()).unwrap(), scales).unwrap();
    tokens.extend(aerial_scales_of(model.aerial_by_type[0].tokens(road.clone()).unwrap(), scales).unwrap());
    let want = values(model.head.aerial(&tokens).unwrap());
    let got = values(model.aerial(&[sat.clone(), road.clone()]).unwrap());
    assert_eq!(got, want);
    // The road map through the satellite's encoder gives another descriptor (its own
    // adapter draws), and the frozen-prefix caches serve each encoder its own prefix.
    let mut same = aerial_scales_of(model.aerial.tokens(sat.clone()).unwrap(), scales).unwrap();
    same.extend(aerial_scales_of(model.aerial.tokens(road.clone()).unwrap(), scales).unwrap());
    assert_ne!(values(model.head.aerial(&same).unwrap()), want);
    let mut caches = BranchCaches::in_memory(&cfg);
    for _ in 0..2 {
        let cached = values(model.aerial_cached(&[sat.clone(), road.clone()], Some(&mut caches)).unwrap());
        assert!(cached.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5), "cached = uncached");
    }
    assert_eq!(caches.aerial.stats.rebinds, 1, "each encoder keeps its own cache binding");
    assert_eq!(caches.aerial_for(1).stats.rebinds, 1);
    // Map types belong to the aerial branch.
    let mut bad = tiny_config();
    bad.image.encoder_per_map_type = true;
    assert!(MagVlaq::new(&bad, None, &dev).unwrap_err().to_string().contains("aerial.encoder_per_map_type"));
}

/// Tiles named by source: the first call loads every tile of each map type, a second
/// loads only those without a source (the rest are served from the caches), and the
/// descriptors are the uncached ones either way.
#[test]
fn aerial_tiles_found_by_source_are_not_loaded_again() {
    use burn::tensor::Int;
    use magvlaq_model::magvlaq::BranchCaches;
    use std::cell::RefCell;
    let dev = Device::flex();
    let mut cfg = tiny_config();
    cfg.head.map_types = 2;
    cfg.aerial.encoder_per_map_type = true;
    let model = MagVlaq::new(&cfg, None, &dev).unwrap();
    let tiles = [images(3, 7, &dev), images(3, 8, &dev)];
    let values = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap();
    let want = values(model.aerial(&tiles).unwrap());
    let named = |s: &[Option<&str>]| s.iter().map(|s| s.map(str::to_string)).collect::<Vec<_>>();
    let sources =
        [named(&[Some("sat/0"), Some("sat/1"), None]), named(&[Some("road/0"), Some("road/1"), Some("road/2")])];
    let loads = RefCell::new(Vec::new());
    let mut load = |k: usize, rows: &[usize]| {
        loads.borrow_mut().push((k, rows.to_vec()));
        let idx: Vec<i64> = rows.iter().map(|&r| r as i64).collect();
        Ok(tiles[k].clone().select(0, Tensor::<1, Int>::from_data(TensorData::new(idx, [rows.len()]), &dev)))
    };
    let mut caches = BranchCaches::in_memory(&cfg);
    let first = values(model.aerial_sources(&sources, &mut load, &mut caches, &dev).unwrap());
    assert!(first.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5), "by source = uncached");
    assert_eq!(loads.take(), vec![(0, vec![0, 1, 2]), (1, vec![0, 1, 2])]);
    let again = values(model.aerial_sources(&sources, &mut load, &mut caches, &dev).unwrap());
    assert_eq!(again, first);
    assert_eq!(loads.take(), vec![(0, vec![2])], "only the tile without a source is loaded");
    // Another source (a changed file) is loaded, then found by its content.
    let moved = [named(&[Some("sat/0*"), Some("sat/1"), Some("sat/2")]), sources[1].clone()];
    let misses = caches.aerial.stats.misses;
    assert_eq!(values(model.aerial_sources(&moved, &mut load, &mut caches, &dev).unwrap()), first);
    assert_eq!(loads.take(), vec![(0, vec![0, 2])]);
    assert_eq!(caches.aerial.stats.misses, misses, "content already cached");
    // Other weights (another seed): nothing is served by an old source.
    let mut reseeded = cfg.clone();
    reseeded.head.seed += 1;
    let other = MagVlaq::new(&reseeded, None, &dev).unwrap();
    assert_ne!(values(other.aerial(&tiles).unwrap()), want, "other weights");
    other.aerial_sources(&sources, &mut load, &mut caches, &dev).unwrap();
    assert_eq!(loads.take(), vec![(0, vec![0, 1, 2]), (1, vec![0, 1, 2])]);
    // A loader that gives another number of tiles than asked is an error.
    let mut short = |_: usize, _: &[usize]| Ok(images(1, 9, &dev));
    let fresh = [named(&[Some("x"), Some("y")])];
    let mut one_type = tiny_config();
    one_type.aerial.adapt = magvlaq_model::adapt::AdaptMode::Frozen;
    let single = MagVlaq::new(&one_type, None, &dev).unwrap();
    let err = single.aerial_sources(&fresh, &mut short, &mut BranchCaches::in_memory(&one_type), &dev).unwrap_err();
    assert!(err.to_string().contains("2 images"), "{err}");
}

#[test]
fn paper_preset_parameter_count() {
    let dev = Device::flex();
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/paper.toml");
    let cfg = ModelConfig::load(&path, &[]).unwrap();
    let model = MagVlaq::new(&cfg, None, &dev).unwrap();
    // HF Dinov2Model ViT-L/14 has 304,368,640 parameters; 1,024 of them are the mask token,
    // which only masked-image pretraining uses, so this model leaves it out.
    let vit_l = 304_368_640 - 1024;
    let (img, aer) = (model.image.num_params(), model.aerial.num_params());
    // Utonia-base: 137,253,816 state-dict values (REFERENCE 4).
    let utonia = model.lidar.num_params();
    let head = model.head.num_params();
    eprintln!("paper: image {img}, aerial {aer}, lidar {utonia}, head {head}, total {}", model.num_params());
    assert_eq!(img, vit_l);
    assert_eq!(aer, vit_l);
    assert_eq!(utonia, 137_253_816);
    assert_eq!(model.num_params(), img + aer + utonia + head);
    // `head.gem_mlp`: the image- and LiDAR-only heads each gain the official MLP's
    // LayerNorm and second Linear (512 x 512 + 512 + 2 x 512 = 263,680 each).
    const AUX_MLP: usize = 2 * (512 * 512 + 512 + 2 * 512);
    // `head.lidar_planes` (64, 128, 256): each stage's plane projection and a chart from
    // the plane, instead of one Linear from the Utonia width to 256; the LiDAR-only head's
    // first Linear reads the 256-wide last plane instead of the 576-wide raw stage.
    const PLANES: [(usize, usize); 3] = [(54, 64), (216, 128), (576, 256)];
    let two_linears: usize = PLANES.iter().map(|(c, p)| c * p + p + p * 256 + 256).sum();
    let one_linear: usize = PLANES.iter().map(|(c, _)| c * 256 + 256).sum();
    let lidar_only_narrower = (576 - 256) * 512;
    assert_eq!(model.num_params(), 750_676_027 + AUX_MLP + two_linears - one_linear - lidar_only_narrower);
}

/// With `head.lidar_position_octaves` the encoder's stage coordinates reach the head as
/// token positions (the head refuses tokens without them).
#[test]
fn lidar_positions_reach_the_head() {
    let dev = Device::flex();
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.toml");
    let cfg = ModelConfig::load(&path, &["head.lidar_position_octaves=3".into()]).unwrap();
    let model = MagVlaq::new(&cfg, None, &dev).unwrap();
    let clouds = [cloud(0.0), cloud(0.5)];
    let d = model.ground(Some(images(2, 1, &dev)), Some(&clouds), &dev).expect("positions attached").descriptor;
    assert_eq!(d.dims(), [2, 64]);
    unit_rows(d);
}

/// `image.pos_resize` / `aerial.pos_resize` reach the encoders (torch-hub's scale-factor
/// rule, the paper preset's), change the ground tokens, and key the frozen-prefix cache
/// apart; the default (HF's rule) keeps the cache keys of earlier builds.
#[test]
fn the_position_grid_rule_reaches_the_encoders_and_the_cache() {
    use magvlaq_model::cache::PrefixCache;
    use magvlaq_model::encoders::dinov2::PosInterpolation;
    let dev = Device::flex();
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.toml");
    let hub = ["image.pos_resize=\"torch_hub\"".into(), "aerial.pos_resize=\"torch_hub\"".into()];
    let hf_model = MagVlaq::new(&ModelConfig::load(&path, &[]).unwrap(), None, &dev).unwrap();
    let hub_model = MagVlaq::new(&ModelConfig::load(&path, &hub).unwrap(), None, &dev).unwrap();
    assert_eq!(hf_model.image.vit.embeddings.interpolation, PosInterpolation::Size);
    for enc in [&hub_model.image, &hub_model.aerial] {
        assert_eq!(enc.vit.embeddings.interpolation, PosInterpolation::ScaleOffset(0.1));
    }
    // 28 px = a 2 x 2 grid from the stored 37 x 37: the two rules give other tokens.
    let x = images(1, 3, &dev);
    let a = hf_model.image.tokens(x.clone()).unwrap().pop().unwrap().into_data().try_to_vec::<f32>().unwrap();
    let b = hub_model.image.tokens(x.clone()).unwrap().pop().unwrap().into_data().try_to_vec::<f32>().unwrap();
    assert!(a.iter().zip(&b).any(|(p, q)| (p - q).abs() > 1e-3), "the rule changes the tokens");
    let key = |model: &MagVlaq| {
        let mut cache = PrefixCache::in_memory("test");
        cache.bind(&model.image, model.image.frozen_prefix());
        cache.key(x.clone().into_data()).unwrap()
    };
    assert_ne!(key(&hf_model), key(&hub_model), "cached features of one rule never serve the other");
}
