//! Utonia operators against independent references: the submanifold convolution against
//! a dense conv3d on a small grid (forward and gradients), the RoPE against its formula,
//! the pooling clusters and segment max.

use magvlaq_model::burn::module::Param;
use magvlaq_model::burn::tensor::module::conv3d;
use magvlaq_model::burn::tensor::ops::ConvOptions;
use magvlaq_model::burn::tensor::{Device, Distribution, Int, Tensor, TensorData};
use magvlaq_model::encoders::utonia::clusters::Clusters;
use magvlaq_model::encoders::utonia::geometry::StageGeometry;
use magvlaq_model::encoders::utonia::neighbours::{kernel_offset, NeighbourMap};
use magvlaq_model::encoders::utonia::pooling::segment_max;
use magvlaq_model::encoders::utonia::rope::Rope;
use magvlaq_model::encoders::utonia::sparse_conv::SubMConv3d;
use magvlaq_model::encoders::utonia::{UtoniaConfig, UtoniaPreset};

const DIMS: [usize; 3] = [5, 4, 6];
const C_IN: usize = 3;
const C_OUT: usize = 4;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32")
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// About half of a 5 x 4 x 6 grid, deterministic.
fn active_voxels() -> Vec<[u32; 3]> {
    let mut v = Vec::new();
    for x in 0..DIMS[0] as u32 {
        for y in 0..DIMS[1] as u32 {
            for z in 0..DIMS[2] as u32 {
                if (x * 7 + y * 3 + z * 5 + x * z) % 3 != 0 {
                    v.push([x, y, z]);
                }
            }
        }
    }
    v
}

fn dense_index(g: [u32; 3]) -> usize {
    (g[0] as usize * DIMS[1] + g[1] as usize) * DIMS[2] + g[2] as usize
}

#[test]
fn kernel_offsets_follow_9a_3b_c() {
    assert_eq!(kernel_offset(0), [-1, -1, -1]);
    assert_eq!(kernel_offset(13), [0, 0, 0]);
    // a = 2, b = 0, c = 1.
    assert_eq!(kernel_offset(19), [1, -1, 0]);
    assert_eq!(kernel_offset(26), [1, 1, 1]);
}

#[test]
fn sparse_conv_matches_dense_conv3d_forward_and_gradients() {
    let device = Device::flex().autodiff();
    // Seeds the random inputs and perturbations drawn below; the model weights follow
    // the seed argument of their constructor.
    device.seed(3);
    let voxels = active_voxels();
    let n = voxels.len();
    let config = UtoniaConfig::preset(UtoniaPreset::Tiny);
    let coord: Vec<[f32; 3]> = voxels.iter().map(|g| g.map(|v| v as f32 * 0.01)).collect();
    let geo = StageGeometry::new(voxels.clone(), coord, vec![n], 0, None, &config, &device).expect("geometry");
    let mut conv = SubMConv3d::new(C_IN, C_OUT, &mut magvlaq_model::init::SeededRng::new(0), &device);
    conv.weight = Param::from_tensor(Tensor::random([27, C_IN, C_OUT], Distribution::Normal(0.0, 1.0), &device));
    conv.bias = Param::from_tensor(Tensor::random([C_OUT], Distribution::Normal(0.0, 1.0), &device));
    let x = Tensor::<2>::random([n, C_IN], Distribution::Normal(0.0, 1.0), &device).require_grad();
    let r = Tensor::<2>::random([n, C_OUT], Distribution::Normal(0.0, 1.0), &device);
    let y = conv.forward(x.clone(), &geo.offset_tensors);
    let grads = (y.clone() * r.clone()).sum().backward();
    let (gx, gw, gb) = (
        values(x.grad(&grads).expect("x grad")),
        values(conv.weight.val().grad(&grads).expect("w grad")),
        values(conv.bias.val().grad(&grads).expect("b grad")),
    );

    // Dense reference: scatter the active voxels into [1, C_in, X, Y, Z] (zeros elsewhere),
    // conv3d with weight [C_out, C_in, 3, 3, 3] = W[9a + 3b + c, i, o], padding 1.
    let cells = DIMS.iter().product::<usize>();
    let rows: Vec<i64> = voxels.iter().map(|g| dense_index(*g) as i64).collect();
    let rows = Tensor::<1, Int>::from_data(TensorData::new(rows, [n]), &device);
    let x_plain = x.clone().detach().require_grad();
    let w_plain = conv.weight.val().detach().require_grad();
    let b_plain = conv.bias.val().detach().require_grad();
    let dense = Tensor::<2>::zeros([cells, C_IN], &device).select_assign(
        0,
        rows.clone(),
        x_plain.clone(),
        magvlaq_model::burn::tensor::IndexingUpdateOp::Add,
    );
    let dense = dense.transpose().reshape([1, C_IN, DIMS[0], DIMS[1], DIMS[2]]);
    let w = w_plain.clone().reshape([3, 3, 3, C_IN, C_OUT]).permute([4, 3, 0, 1, 2]);
    let yd = conv3d(dense, w, Some(b_plain.clone()), ConvOptions::new([1, 1, 1], [1, 1, 1], [1, 1, 1], 1));
    let yd = yd.reshape([C_OUT, cells]).transpose().select(0, rows);
    let err = max_abs_diff(&values(y), &values(yd.clone()));
    assert!(err < 1e-4, "forward: {err}");
    let grads = (yd * r).sum().backward();
    for (name, ours, theirs) in [
        ("x", gx, values(x_plain.grad(&grads).expect("dense x grad"))),
        ("weight", gw, values(w_plain.grad(&grads).expect("dense w grad"))),
        ("bias", gb, values(b_plain.grad(&grads).expect("dense b grad"))),
    ] {
        let err = max_abs_diff(&ours, &theirs);
        assert!(err < 1e-3, "{name} grad: {err}");
    }
}

#[test]
fn neighbour_lists_stay_inside_each_cloud() {
    // Two clouds on the same voxels: no pair crosses clouds.
    let g = vec![[0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 0, 0]];
    let map = NeighbourMap::build(&g, &[2, 4]).expect("map");
    assert_eq!(map.pairs(), 4 + 4);
    let plus_x = &map.offsets[9 * 2 + 3 + 1];
    assert_eq!((plus_x.input.clone(), plus_x.output.clone()), (vec![1, 3], vec![0, 2]));
    assert!(NeighbourMap::build(&[[0, 0, 0], [0, 0, 0]], &[2]).is_err(), "duplicate voxel");
}

#[test]
fn rope_matches_the_formula() {
    let device = Device::flex();
    let config = UtoniaConfig::preset(UtoniaPreset::Tiny);
    let f = config.rope_inv_freq(18);
    let want = [1.0, 10f32.powf(-1.0 / 3.0), 10f32.powf(-2.0 / 3.0)];
    assert!(max_abs_diff(&f, &want) < 1e-7, "{f:?}");
    let rope = Rope::new(f.clone(), &device);
    let (n, h, d) = (5, 2, 18);
    let coord = Tensor::<2>::random([n, 3], Distribution::Uniform(-2.0, 2.0), &device);
    let x = Tensor::<3>::random([n, h, d], Distribution::Normal(0.0, 1.0), &device);
    let (cos, sin) = rope.cos_sin(coord.clone());
    let out = values(Rope::apply(x.clone(), &cos, &sin));
    let (p, xv) = (values(coord), values(x));
    for i in 0..n {
        for hh in 0..h {
            for a in 0..3 {
                let seg: Vec<f32> = (0..6).map(|j| xv[(i * h + hh) * d + 6 * a + j]).collect();
                for j in 0..6 {
                    let theta = p[i * 3 + a] * want[j % 3];
                    let rot = if j < 3 { -seg[j + 3] } else { seg[j - 3] };
                    let expect = seg[j] * theta.cos() + rot * theta.sin();
                    let got = out[(i * h + hh) * d + 6 * a + j];
                    assert!((got - expect).abs() < 1e-5, "point {i} head {hh} axis {a} j {j}: {got} vs {expect}");
                }
            }
        }
    }
}

#[test]
fn pooling_clusters_merge_by_half_grid_per_cloud() {
    // Cloud 0: (0,0,0), (1,1,1) merge; (2,0,0) alone. Cloud 1: (3,3,3), (0,1,0), (2,2,2).
    let g = vec![[2, 0, 0], [0, 0, 0], [1, 1, 1], [3, 3, 3], [0, 1, 0], [2, 2, 2]];
    let c = Clusters::build(&g, &[3, 6], 2);
    assert_eq!(c.grid, vec![[0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 1, 1]]);
    assert_eq!(c.offsets, vec![2, 4]);
    assert_eq!(c.cluster_of, vec![1, 0, 0, 3, 2, 3]);
    let coord =
        vec![[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [3.0, 4.0, 5.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5], [3.0, 3.0, 3.0]];
    let mean = c.mean(&coord);
    assert_eq!(mean[0], [2.0, 3.0, 4.0]);
    assert_eq!(mean[3], [2.0, 2.0, 2.0]);
    assert_eq!(mean[1], [0.0, 0.0, 0.0]);

    let device = Device::flex().autodiff();
    let h = Tensor::<2>::from_data(
        TensorData::new(vec![1.0f32, -1.0, 2.0, 5.0, 3.0, -4.0, 0.0, 0.0, 7.0, 1.0, -2.0, 6.0], [6, 2]),
        &device,
    )
    .require_grad();
    let m = segment_max(h.clone(), &c).expect("segment max");
    assert_eq!(values(m.clone()), vec![3.0, 5.0, 1.0, -1.0, 7.0, 1.0, 0.0, 6.0]);
    let grads = m.sum().backward();
    // The gradient reaches the maximal row of each cluster and channel only.
    assert_eq!(values(h.grad(&grads).expect("grad")), vec![1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0]);
}

/// burn's differentiable attention over each group of a padded sequence, the reference of
/// the fused kernels. qkv: [P, 3 H d] -> [P, H d]
fn burn_patch_attention(
    qkv: Tensor<2>,
    heads: usize,
    d: usize,
    groups: &[magvlaq_model::encoders::utonia::patches::PatchGroup],
) -> Tensor<2> {
    use magvlaq_model::burn::tensor::module::attention;
    use magvlaq_model::burn::tensor::ops::AttentionModuleOptions;
    let mut outs = Vec::new();
    let mut start = 0;
    for g in groups {
        let t = qkv
            .clone()
            .narrow(0, start, g.len * g.count)
            .reshape([g.count, g.len, 3, heads, d])
            .permute([2, 0, 3, 1, 4]);
        let part = |i: usize| t.clone().narrow(0, i, 1).reshape([g.count, heads, g.len, d]);
        let o = attention(part(0), part(1), part(2), None, None, AttentionModuleOptions::default());
        outs.push(o.swap_dims(1, 2).reshape([g.len * g.count, heads * d]));
        start += g.len * g.count;
    }
    Tensor::cat(outs, 0)
}

#[test]
fn fused_patch_attention_matches_burn_attention() {
    use magvlaq_model::encoders::utonia::patches::PatchGroup;
    use magvlaq_model::kernels::{patch_attention, patch_attention_with, Kernel};
    let device = Device::flex();
    // Head dims of Utonia (18), DINOv2 (64) and odd chunkings (12 = 8 + 4, 6, 36 = 16 + 16 + 4).
    for (heads, d) in [(2usize, 18usize), (3, 12), (2, 64), (1, 6), (2, 36)] {
        let c = heads * d;
        // Patch lengths that are not multiples of the kernels' 8/16-row and 8-key blocks.
        let groups =
            [PatchGroup { len: 37, count: 2 }, PatchGroup { len: 5, count: 1 }, PatchGroup { len: 16, count: 1 }];
        let p: usize = groups.iter().map(|g| g.len * g.count).sum();
        let qkv = Tensor::<2>::random([p, 3 * c], Distribution::Normal(0.0, 2.0), &device);
        let x = values(qkv.clone());
        let reference = values(burn_patch_attention(qkv, heads, d, &groups));
        let err = max_abs_diff(&patch_attention(&x, heads, d, &groups), &reference);
        assert!(err < 1e-5, "heads {heads} dim {d}: {err}");
        // Every kernel this CPU can run, each against the reference and the portable one.
        let portable = patch_attention_with(Kernel::Portable, &x, heads, d, &groups);
        for kernel in [Kernel::Portable, Kernel::Avx2, Kernel::Avx512].into_iter().filter(|k| k.available()) {
            let out = patch_attention_with(kernel, &x, heads, d, &groups);
            let err = max_abs_diff(&out, &reference);
            assert!(err < 1e-5, "{kernel:?} kernel, heads {heads} dim {d}: {err}");
            assert!(max_abs_diff(&out, &portable) < 1e-5, "{kernel:?} against the portable kernel");
        }
    }
    let tested: Vec<Kernel> =
        [Kernel::Portable, Kernel::Avx2, Kernel::Avx512].into_iter().filter(|k| k.available()).collect();
    eprintln!("attention kernels tested on this CPU: {tested:?} (Auto = {:?})", Kernel::Auto.resolved());
}

#[test]
fn tracked_patch_attention_gradient_equals_burn_attention() {
    use magvlaq_model::encoders::utonia::patches::PatchGroup;
    use magvlaq_model::kernels::autodiff::patch_attention_tracked;
    let device = Device::flex().autodiff();
    // Seeds the random inputs and perturbations drawn below; the model weights follow
    // the seed argument of their constructor.
    device.seed(9);
    let (heads, d) = (2usize, 18usize);
    let c = heads * d;
    let groups = [PatchGroup { len: 40, count: 2 }, PatchGroup { len: 7, count: 1 }];
    let p: usize = groups.iter().map(|g| g.len * g.count).sum();
    let qkv0 = Tensor::<2>::random([p, 3 * c], Distribution::Normal(0.0, 1.5), &device);
    let weights = Tensor::<2>::random([p, c], Distribution::Normal(0.0, 1.0), &device);

    let qkv = qkv0.clone().require_grad();
    let fused = patch_attention_tracked(qkv.clone(), heads, d, &groups).expect("flex autodiff");
    let g_fused = (fused.clone() * weights.clone()).sum().backward();

    let qkv_r = qkv0.require_grad();
    let reference = burn_patch_attention(qkv_r.clone(), heads, d, &groups);
    let g_ref = (reference.clone() * weights).sum().backward();
    assert!(max_abs_diff(&values(fused), &values(reference)) < 1e-5);
    let (a, b) = (values(qkv.grad(&g_fused).expect("grad")), values(qkv_r.grad(&g_ref).expect("grad")));
    let scale = b.iter().fold(1e-12f32, |m, v| m.max(v.abs()));
    assert!(max_abs_diff(&a, &b) / scale < 1e-4, "relative {}", max_abs_diff(&a, &b) / scale);
}
