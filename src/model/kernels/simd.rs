//! A small vector abstraction so each element-wise kernel is written once and compiled
//! for AVX-512, AVX2 + FMA and scalar code.
//!
//! A value of [`Avx512`] or [`Avx2`] is a proof that the CPU has those features: the only
//! safe constructor checks them at run time. That makes every method safe to call; the
//! `unsafe` blocks inside rely on that proof alone, and loads and stores go through
//! slices whose length is checked. Kernels are `#[inline(always)]` generics over [`Simd`]
//! instantiated inside `#[target_feature]` functions (see `multiversion!`), so the
//! intrinsics inline into code compiled for the right instruction set.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

pub trait Simd: Copy {
    /// f32 lanes per vector.
    const LANES: usize;
    type V: Copy;
    fn splat(self, x: f32) -> Self::V;
    /// The first `LANES` values of `s` (panics if shorter).
    fn load(self, s: &[f32]) -> Self::V;
    /// Writes the first `LANES` values of `s` (panics if shorter).
    fn store(self, s: &mut [f32], v: Self::V);
    fn add(self, a: Self::V, b: Self::V) -> Self::V;
    fn sub(self, a: Self::V, b: Self::V) -> Self::V;
    fn mul(self, a: Self::V, b: Self::V) -> Self::V;
    fn div(self, a: Self::V, b: Self::V) -> Self::V;
    fn max(self, a: Self::V, b: Self::V) -> Self::V;
    fn min(self, a: Self::V, b: Self::V) -> Self::V;
    /// a * b + c, fused where the instruction set has FMA.
    fn mul_add(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    fn floor(self, a: Self::V) -> Self::V;
    /// 2^n for lanes holding integers in [-126, 127].
    fn pow2i(self, n: Self::V) -> Self::V;
    /// Sum of the lanes.
    fn reduce_add(self, a: Self::V) -> f32;
    /// Largest lane.
    fn reduce_max(self, a: Self::V) -> f32;
}

/// One lane of plain f32 arithmetic: the fallback and the reference the vector variants
/// are tested against.
#[derive(Clone, Copy, Debug, Default)]
pub struct Scalar;

impl Simd for Scalar {
    const LANES: usize = 1;
    type V = f32;
    #[inline(always)]
    fn splat(self, x: f32) -> f32 {
        x
    }
    #[inline(always)]
    fn load(self, s: &[f32]) -> f32 {
        s[0]
    }
    #[inline(always)]
    fn store(self, s: &mut [f32], v: f32) {
        s[0] = v;
    }
    #[inline(always)]
    fn add(self, a: f32, b: f32) -> f32 {
        a + b
    }
    #[inline(always)]
    fn sub(self, a: f32, b: f32) -> f32 {
        a - b
    }
    #[inline(always)]
    fn mul(self, a: f32, b: f32) -> f32 {
        a * b
    }
    #[inline(always)]
    fn div(self, a: f32, b: f32) -> f32 {
        a / b
    }
    #[inline(always)]
    fn max(self, a: f32, b: f32) -> f32 {
        a.max(b)
    }
    #[inline(always)]
    fn min(self, a: f32, b: f32) -> f32 {
        a.min(b)
    }
    #[inline(always)]
    fn mul_add(self, a: f32, b: f32, c: f32) -> f32 {
        // Unfused: without FMA hardware `f32::mul_add` is a slow library call.
        a * b + c
    }
    #[inline(always)]
    fn floor(self, a: f32) -> f32 {
        a.floor()
    }
    #[inline(always)]
    fn pow2i(self, n: f32) -> f32 {
        f32::from_bits(((n as i32 + 127) as u32) << 23)
    }
    #[inline(always)]
    fn reduce_add(self, a: f32) -> f32 {
        a
    }
    #[inline(always)]
    fn reduce_max(self, a: f32) -> f32 {
        a
    }
}

/// AVX2 + FMA, 8 lanes. Only [`Avx2::new`] makes one, after checking the CPU.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy, Debug)]
pub struct Avx2 {
    _proof: (),
}

#[cfg(target_arch = "x86_64")]
impl Avx2 {
    pub fn new() -> Option<Avx2> {
        crate::model::kernels::Isa::Avx2
            .available()
            .then_some(Avx2 { _proof: () })
    }
}

// SAFETY (every `unsafe` block in this impl): `self` exists only if `Avx2::new` found
// avx2 and fma on this CPU, which is all these intrinsics need; `load` / `store` index
// the slice first, so 8 values are in bounds.
#[cfg(target_arch = "x86_64")]
impl Simd for Avx2 {
    const LANES: usize = 8;
    type V = __m256;
    #[inline(always)]
    fn splat(self, x: f32) -> __m256 {
        // SAFETY: `self` proves the CPU has AVX2 and FMA (see the impl).
        unsafe { _mm256_set1_ps(x) }
    }
    #[inline(always)]
    fn load(self, s: &[f32]) -> __m256 {
        let s = &s[..8];
        // SAFETY: `self` proves AVX2 and FMA (see the impl); `s` was cut to 8 values.
        unsafe { _mm256_loadu_ps(s.as_ptr()) }
    }
    #[inline(always)]
    fn store(self, s: &mut [f32], v: __m256) {
        let s = &mut s[..8];
        // SAFETY: `self` proves AVX2 and FMA (see the impl); `s` was cut to 8 values.
        unsafe { _mm256_storeu_ps(s.as_mut_ptr(), v) }
    }
    #[inline(always)]
    fn add(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: `self` proves the CPU has AVX2 and FMA (see the impl).
        unsafe { _mm256_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: `self` proves the CPU has AVX2 and FMA (see the impl).
        unsafe { _mm256_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: `self` proves the CPU has AVX2 and FMA (see the impl).
        unsafe { _mm256_mul_ps(a, b) }
    }
    #[inline(always)]
    fn div(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: `self` proves the CPU has AVX2 and FMA (see the impl).
        unsafe { _mm256_div_ps(a, b) }
    }
    #[inline(always)]
    fn max(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: `self` proves the CPU has AVX2 and FMA (see the impl).
        unsafe { _mm256_max_ps(a, b) }
    }
    #[inline(always)]
    fn min(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: `self` proves the CPU has AVX2 and FMA (see the impl).
        unsafe { _mm256_min_ps(a, b) }
    }
    #[inline(always)]
    fn mul_add(self, a: __m256, b: __m256, c: __m256) -> __m256 {
        // SAFETY: `self` proves the CPU has AVX2 and FMA (see the impl).
        unsafe { _mm256_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn floor(self, a: __m256) -> __m256 {
        // SAFETY: `self` proves the CPU has AVX2 and FMA (see the impl).
        unsafe { _mm256_floor_ps(a) }
    }
    #[inline(always)]
    fn pow2i(self, n: __m256) -> __m256 {
        // SAFETY: `self` proves the CPU has AVX2 and FMA (see the impl).
        unsafe {
            let i = _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127));
            _mm256_castsi256_ps(_mm256_slli_epi32::<23>(i))
        }
    }
    #[inline(always)]
    fn reduce_add(self, a: __m256) -> f32 {
        // SAFETY: `self` proves the CPU has AVX2 and FMA (see the impl).
        unsafe {
            let s = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
            let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
            let s = _mm_add_ss(s, _mm_shuffle_ps::<0b01>(s, s));
            _mm_cvtss_f32(s)
        }
    }
    #[inline(always)]
    fn reduce_max(self, a: __m256) -> f32 {
        // SAFETY: `self` proves the CPU has AVX2 and FMA (see the impl).
        unsafe {
            let s = _mm_max_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
            let s = _mm_max_ps(s, _mm_movehl_ps(s, s));
            let s = _mm_max_ss(s, _mm_shuffle_ps::<0b01>(s, s));
            _mm_cvtss_f32(s)
        }
    }
}

/// AVX-512F, 16 lanes. Only [`Avx512::new`] makes one, after checking the CPU.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy, Debug)]
pub struct Avx512 {
    _proof: (),
}

#[cfg(target_arch = "x86_64")]
impl Avx512 {
    pub fn new() -> Option<Avx512> {
        crate::model::kernels::Isa::Avx512
            .available()
            .then_some(Avx512 { _proof: () })
    }
}

// SAFETY (every `unsafe` block in this impl): `self` exists only if `Avx512::new` found
// avx512f (and avx2, fma) on this CPU, which is all these intrinsics need; `load` /
// `store` index the slice first, so 16 values are in bounds.
#[cfg(target_arch = "x86_64")]
impl Simd for Avx512 {
    const LANES: usize = 16;
    type V = __m512;
    #[inline(always)]
    fn splat(self, x: f32) -> __m512 {
        // SAFETY: `self` proves the CPU has AVX-512F (see the impl).
        unsafe { _mm512_set1_ps(x) }
    }
    #[inline(always)]
    fn load(self, s: &[f32]) -> __m512 {
        let s = &s[..16];
        // SAFETY: `self` proves AVX-512F (see the impl); `s` was cut to 16 values.
        unsafe { _mm512_loadu_ps(s.as_ptr()) }
    }
    #[inline(always)]
    fn store(self, s: &mut [f32], v: __m512) {
        let s = &mut s[..16];
        // SAFETY: `self` proves AVX-512F (see the impl); `s` was cut to 16 values.
        unsafe { _mm512_storeu_ps(s.as_mut_ptr(), v) }
    }
    #[inline(always)]
    fn add(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: `self` proves the CPU has AVX-512F (see the impl).
        unsafe { _mm512_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: `self` proves the CPU has AVX-512F (see the impl).
        unsafe { _mm512_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: `self` proves the CPU has AVX-512F (see the impl).
        unsafe { _mm512_mul_ps(a, b) }
    }
    #[inline(always)]
    fn div(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: `self` proves the CPU has AVX-512F (see the impl).
        unsafe { _mm512_div_ps(a, b) }
    }
    #[inline(always)]
    fn max(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: `self` proves the CPU has AVX-512F (see the impl).
        unsafe { _mm512_max_ps(a, b) }
    }
    #[inline(always)]
    fn min(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: `self` proves the CPU has AVX-512F (see the impl).
        unsafe { _mm512_min_ps(a, b) }
    }
    #[inline(always)]
    fn mul_add(self, a: __m512, b: __m512, c: __m512) -> __m512 {
        // SAFETY: `self` proves the CPU has AVX-512F (see the impl).
        unsafe { _mm512_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn floor(self, a: __m512) -> __m512 {
        // Round toward negative infinity, exceptions suppressed.
        // SAFETY: `self` proves the CPU has AVX-512F (see the impl).
        unsafe { _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(a) }
    }
    #[inline(always)]
    fn pow2i(self, n: __m512) -> __m512 {
        // SAFETY: `self` proves the CPU has AVX-512F (see the impl).
        unsafe {
            let i = _mm512_add_epi32(_mm512_cvtps_epi32(n), _mm512_set1_epi32(127));
            _mm512_castsi512_ps(_mm512_slli_epi32::<23>(i))
        }
    }
    #[inline(always)]
    fn reduce_add(self, a: __m512) -> f32 {
        // SAFETY: `self` proves the CPU has AVX-512F (see the impl).
        unsafe { _mm512_reduce_add_ps(a) }
    }
    #[inline(always)]
    fn reduce_max(self, a: __m512) -> f32 {
        // SAFETY: `self` proves the CPU has AVX-512F (see the impl).
        unsafe { _mm512_reduce_max_ps(a) }
    }
}

/// Defines `pub fn $name(isa: Isa, args..)` that runs the generic kernel `$generic` (a
/// `fn<S: Simd>(S, args..)`, `#[inline(always)]`) compiled for `isa`, or for the best
/// variant below it that this CPU has.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident = $generic:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)?) => {
        $(#[$meta])*
        $vis fn $name(isa: $crate::model::kernels::Isa, $($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                use $crate::model::kernels::simd::{Avx2, Avx512};
                #[target_feature(enable = "avx512f,avx2,fma")]
                fn avx512(s: Avx512, $($arg: $ty),*) $(-> $ret)? {
                    $generic(s, $($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn avx2(s: Avx2, $($arg: $ty),*) $(-> $ret)? {
                    $generic(s, $($arg),*)
                }
                if isa >= $crate::model::kernels::Isa::Avx512 {
                    if let Some(s) = Avx512::new() {
                        // SAFETY: `s` proves the CPU has the features `avx512` enables.
                        return unsafe { avx512(s, $($arg),*) };
                    }
                }
                if isa >= $crate::model::kernels::Isa::Avx2 {
                    if let Some(s) = Avx2::new() {
                        // SAFETY: `s` proves the CPU has the features `avx2` enables.
                        return unsafe { avx2(s, $($arg),*) };
                    }
                }
            }
            let _ = isa;
            $generic($crate::model::kernels::simd::Scalar, $($arg),*)
        }
    };
}
pub(crate) use multiversion;
