//! The AVX-512 attention kernel: [`lane_kernel!`](super::lanes)'s scheme on 512-bit
//! vectors, sixteen query rows at once. Head dims of 18 (Utonia) and 64 (DINOv2) both fill
//! the FMA units this way (18 query dims and 8 keys in registers), where general GEMM
//! kernels waste most of their tile on an 18-wide inner dimension.

use std::arch::x86_64::{
    __m512, _mm512_add_epi32, _mm512_add_ps, _mm512_castps_si512, _mm512_castsi512_ps, _mm512_div_ps, _mm512_fmadd_ps,
    _mm512_fnmadd_ps, _mm512_loadu_ps, _mm512_max_ps, _mm512_mul_ps, _mm512_set1_epi32, _mm512_set1_ps,
    _mm512_setzero_ps, _mm512_slli_epi32, _mm512_storeu_ps, _mm512_sub_epi32, _mm512_sub_ps,
};

lane_kernel! {
    feature: "avx512f",
    vector: __m512,
    lanes: 16,
    keys: 8,
    exact_chunks: [18],
    chunks: [16, 8, 4, 2, 1],
    ops: {
        load: _mm512_loadu_ps, store: _mm512_storeu_ps, set1: _mm512_set1_ps, zero: _mm512_setzero_ps,
        add: _mm512_add_ps, sub: _mm512_sub_ps, mul: _mm512_mul_ps, div: _mm512_div_ps, max: _mm512_max_ps,
        fmadd: _mm512_fmadd_ps, fnmadd: _mm512_fnmadd_ps,
        add_i32: _mm512_add_epi32, sub_i32: _mm512_sub_epi32, set1_i32: _mm512_set1_epi32,
        slli_i32: _mm512_slli_epi32, shift: u32, as_bits: _mm512_castps_si512, from_bits: _mm512_castsi512_ps
    }
}
