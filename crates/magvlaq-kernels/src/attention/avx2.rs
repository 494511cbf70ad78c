//! The AVX2 + FMA attention kernel: [`lane_kernel!`](super::lanes)'s scheme on 256-bit
//! vectors, eight query rows at once; with sixteen vector registers the register chunks
//! are at most 8 dims and 4 keys are scored at once.

use std::arch::x86_64::{
    __m256, _mm256_add_epi32, _mm256_add_ps, _mm256_castps_si256, _mm256_castsi256_ps, _mm256_div_ps, _mm256_fmadd_ps,
    _mm256_fnmadd_ps, _mm256_loadu_ps, _mm256_max_ps, _mm256_mul_ps, _mm256_set1_epi32, _mm256_set1_ps,
    _mm256_setzero_ps, _mm256_slli_epi32, _mm256_storeu_ps, _mm256_sub_epi32, _mm256_sub_ps,
};

lane_kernel! {
    feature: "avx2,fma",
    vector: __m256,
    lanes: 8,
    keys: 4,
    exact_chunks: [],
    chunks: [8, 4, 2, 1],
    ops: {
        load: _mm256_loadu_ps, store: _mm256_storeu_ps, set1: _mm256_set1_ps, zero: _mm256_setzero_ps,
        add: _mm256_add_ps, sub: _mm256_sub_ps, mul: _mm256_mul_ps, div: _mm256_div_ps, max: _mm256_max_ps,
        fmadd: _mm256_fmadd_ps, fnmadd: _mm256_fnmadd_ps,
        add_i32: _mm256_add_epi32, sub_i32: _mm256_sub_epi32, set1_i32: _mm256_set1_epi32,
        slli_i32: _mm256_slli_epi32, shift: i32, as_bits: _mm256_castps_si256, from_bits: _mm256_castsi256_ps
    }
}
