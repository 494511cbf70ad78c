//! The AVX-512 attention kernel: [`tiled_kernel!`](super::lanes)'s scheme on 512-bit
//! vectors, 32 query rows per block (two vectors), register tiles of 2 x 8 (16
//! accumulators of the 32 registers; tiles of 12 ran no faster). One query row per lane
//! fills the FMA units for head dims of 18 (Utonia) as well as 64 (DINOv2), where general
//! GEMM kernels waste most of their tile on an 18-wide inner dimension.

use std::arch::x86_64::{
    __m512, _mm512_add_epi32, _mm512_add_ps, _mm512_castps_si512, _mm512_castsi512_ps, _mm512_div_ps, _mm512_fmadd_ps,
    _mm512_fnmadd_ps, _mm512_loadu_ps, _mm512_max_ps, _mm512_mul_ps, _mm512_set1_epi32, _mm512_set1_ps,
    _mm512_setzero_ps, _mm512_slli_epi32, _mm512_storeu_ps, _mm512_sub_epi32, _mm512_sub_ps,
};

tiled_kernel! {
    feature: "avx512f",
    vector: __m512,
    width: 16,
    tile: 8,
    ops: {
        load: _mm512_loadu_ps, store: _mm512_storeu_ps, set1: _mm512_set1_ps, zero: _mm512_setzero_ps,
        add: _mm512_add_ps, sub: _mm512_sub_ps, mul: _mm512_mul_ps, div: _mm512_div_ps, max: _mm512_max_ps,
        fmadd: _mm512_fmadd_ps, fnmadd: _mm512_fnmadd_ps,
        add_i32: _mm512_add_epi32, sub_i32: _mm512_sub_epi32, set1_i32: _mm512_set1_epi32,
        slli_i32: _mm512_slli_epi32, shift: u32, as_bits: _mm512_castps_si512, from_bits: _mm512_castsi512_ps
    }
}
