//! Utonia serialisation: Morton and Hilbert codes (hand-computed values, and values of
//! tools/utonia_reference.py's functions, which match the official
//! `utonia/serialization` code bit for bit), depth, batching, sort / inverse and the
//! patch padding rule.

use magvlaq_model::encoders::utonia::patches::{padded_positions, PatchGroup, PatchLayout, PatchRule};
use magvlaq_model::encoders::utonia::serialize::{depth_for, encode, hilbert3, morton3, Curve, Serialized};

#[test]
fn morton_codes_by_hand() {
    // x bit i -> 3i + 2, y -> 3i + 1, z -> 3i.
    assert_eq!(morton3([1, 0, 0], 1), 4);
    assert_eq!(morton3([0, 1, 0], 1), 2);
    assert_eq!(morton3([0, 0, 1], 1), 1);
    assert_eq!(morton3([3, 0, 0], 2), 4 + 32);
    assert_eq!(morton3([1, 2, 3], 2), 4 + 16 + 1 + 8);
    assert_eq!(morton3([7, 7, 7], 3), 511);
    for (g, d, want) in [([5, 1, 6], 3, 334), ([17, 4, 30], 5, 21196), ([100, 200, 50], 8, 5_936_392)] {
        assert_eq!(morton3(g, d), want, "{g:?}");
    }
    assert_eq!(morton3([1000, 3, 2047], 11), 1_840_683_611);
}

#[test]
fn hilbert_codes_by_hand_and_reference() {
    // Depth 1: bits (x, y, z) Gray-decoded: 000 001 011 010 110 111 101 100 in curve order.
    let d1: Vec<u64> = [[0, 0, 0], [0, 0, 1], [0, 1, 0], [0, 1, 1], [1, 0, 0], [1, 0, 1], [1, 1, 0], [1, 1, 1]]
        .iter()
        .map(|g| hilbert3(*g, 1))
        .collect();
    assert_eq!(d1, vec![0, 1, 3, 2, 7, 6, 4, 5]);
    for (g, d, want) in [
        ([1, 2, 3], 2, 22),
        ([3, 0, 0], 2, 63),
        ([0, 3, 3], 2, 18),
        ([5, 1, 6], 3, 424),
        ([7, 7, 7], 3, 365),
        ([17, 4, 30], 5, 27311),
        ([100, 200, 50], 8, 7_354_350),
        ([1000, 3, 2047], 11, 1_380_523_346),
    ] {
        assert_eq!(hilbert3(g, d), want, "{g:?} depth {d}");
    }
}

#[test]
fn hilbert_is_a_unit_step_walk_through_every_cell() {
    for depth in 1..=3u32 {
        let side = 1u32 << depth;
        let mut by_code = vec![None; (side * side * side) as usize];
        for x in 0..side {
            for y in 0..side {
                for z in 0..side {
                    let c = hilbert3([x, y, z], depth) as usize;
                    assert!(by_code[c].is_none(), "code {c} twice");
                    by_code[c] = Some([x as i64, y as i64, z as i64]);
                }
            }
        }
        let cells: Vec<[i64; 3]> = by_code.into_iter().map(|c| c.expect("every code used")).collect();
        for w in cells.windows(2) {
            let step: i64 = (0..3).map(|a| (w[0][a] - w[1][a]).abs()).sum();
            assert_eq!(step, 1, "depth {depth}: {:?} -> {:?}", w[0], w[1]);
        }
    }
}

#[test]
fn trans_curves_swap_x_and_y() {
    let g = [5, 2, 7];
    assert_eq!(Curve::ZTrans.code(g, 3), morton3([2, 5, 7], 3));
    assert_eq!(Curve::HilbertTrans.code(g, 3), hilbert3([2, 5, 7], 3));
    assert_eq!(Curve::Z.name(), "z");
    assert_eq!(Curve::HilbertTrans.name(), "hilbert-trans");
}

#[test]
fn depth_is_bit_length_of_max_plus_one() {
    assert_eq!(depth_for(0), 1);
    assert_eq!(depth_for(1), 2);
    assert_eq!(depth_for(2), 2);
    assert_eq!(depth_for(3), 3);
    assert_eq!(depth_for(7), 4);
    assert_eq!(depth_for(6), 3);
    assert_eq!(depth_for(65534), 16);
}

#[test]
fn batch_index_sits_above_the_curve_bits() {
    let grid = [[1, 0, 0], [0, 0, 1], [1, 1, 1], [0, 0, 0]];
    let codes = encode(Curve::Z, &grid, &[2, 4], 2).unwrap();
    assert_eq!(codes, vec![4, 1, (1 << 6) | 7, 1 << 6]);
    let s = Serialized::from_codes(&codes);
    assert_eq!(s.order, vec![1, 0, 3, 2]);
    for (j, &p) in s.order.iter().enumerate() {
        assert_eq!(s.inverse[p], j);
    }
    // 3 * 17 bits are beyond the reference's 16-bit depth limit.
    assert!(encode(Curve::Z, &grid, &[4], 17).is_err());
}

#[test]
fn padding_copies_from_the_previous_patch() {
    assert_eq!(padded_positions(3, 4), vec![0, 1, 2]);
    assert_eq!(padded_positions(4, 4), vec![0, 1, 2, 3]);
    // n = 10, K = 4: 12 slots; slots 10, 11 take sorted 6, 7.
    assert_eq!(padded_positions(10, 4), vec![0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 6, 7]);
}

fn check_round_trip(l: &PatchLayout, order: &[usize]) {
    assert_eq!(l.slots(), l.groups.iter().map(|g| g.len * g.count).sum::<usize>());
    for p in 0..order.len() {
        assert_eq!(l.gather[l.scatter[p]], p, "point {p} reads its own slot");
    }
}

#[test]
fn batch_min_rule_uses_the_smallest_cloud() {
    // Clouds of 10 and 6 points, patch 8: K = min(6, 8) = 6; cloud 0 pads 10 -> 12.
    let order: Vec<usize> = (0..16).rev().collect();
    let l = PatchLayout::new(&order, &[10, 16], 8, PatchRule::BatchMin);
    assert_eq!(l.groups, vec![PatchGroup { len: 6, count: 3 }]);
    assert_eq!(l.slots(), 18);
    // Slots 10, 11 copy sorted positions 4, 5 of cloud 0.
    assert_eq!(&l.gather[10..12], &[order[4], order[5]]);
    assert_eq!(&l.gather[12..], &order[10..]);
    check_round_trip(&l, &order);
    // Patch smaller than every cloud.
    let l = PatchLayout::new(&order, &[10, 16], 4, PatchRule::BatchMin);
    assert_eq!(l.groups, vec![PatchGroup { len: 4, count: 5 }]);
    check_round_trip(&l, &order);
}

#[test]
fn per_cloud_rule_keeps_small_clouds_whole() {
    // Clouds of 10, 3, 12, 3 points with patch 4 (big clouds) and the small ones at the end.
    let order: Vec<usize> = (0..28).collect();
    let l = PatchLayout::new(&order, &[10, 13, 25, 28], 4, PatchRule::PerCloud);
    assert_eq!(l.groups, vec![PatchGroup { len: 4, count: 6 }, PatchGroup { len: 3, count: 2 }]);
    check_round_trip(&l, &order);
    let l = PatchLayout::new(&order, &[3, 5, 28], 30, PatchRule::PerCloud);
    assert_eq!(
        l.groups,
        vec![PatchGroup { len: 2, count: 1 }, PatchGroup { len: 3, count: 1 }, PatchGroup { len: 23, count: 1 }]
    );
    check_round_trip(&l, &order);
}
