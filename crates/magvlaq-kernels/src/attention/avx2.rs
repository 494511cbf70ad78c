//! The AVX2 + FMA attention kernel: [`tiled_kernel!`](super::lanes)'s scheme on 256-bit
//! vectors, sixteen query rows per block (two vectors), register tiles of 2 x 6: 12
//! accumulators, 2 loads and 1 broadcast fill AVX2's 16 registers.

use std::arch::x86_64::{
    __m256, _mm256_add_epi32, _mm256_add_ps, _mm256_castps_si256, _mm256_castsi256_ps, _mm256_div_ps, _mm256_fmadd_ps,
    _mm256_fnmadd_ps, _mm256_loadu_ps, _mm256_max_ps, _mm256_mul_ps, _mm256_set1_epi32, _mm256_set1_ps,
    _mm256_setzero_ps, _mm256_slli_epi32, _mm256_storeu_ps, _mm256_sub_epi32, _mm256_sub_ps,
};

tiled_kernel! {
    feature: "avx2,fma",
    vector: __m256,
    width: 8,
    tile: 6,
    ops: {
        load: _mm256_loadu_ps, store: _mm256_storeu_ps, set1: _mm256_set1_ps, zero: _mm256_setzero_ps,
        add: _mm256_add_ps, sub: _mm256_sub_ps, mul: _mm256_mul_ps, div: _mm256_div_ps, max: _mm256_max_ps,
        fmadd: _mm256_fmadd_ps, fnmadd: _mm256_fnmadd_ps,
        add_i32: _mm256_add_epi32, sub_i32: _mm256_sub_epi32, set1_i32: _mm256_set1_epi32,
        slli_i32: _mm256_slli_epi32, shift: i32, as_bits: _mm256_castps_si256, from_bits: _mm256_castsi256_ps
    }
}
