//! Runs a kernel written once over `pulp`'s `Simd` trait on the instruction set a policy
//! chose: AVX-512 (pulp's `V4`), AVX2 + FMA (`V3`) or scalar code.
//!
//! pulp's tokens prove the CPU has the features (their only constructors check them), and
//! `vectorize` runs the kernel inside a function compiled for those features, so the
//! generic, `#[inline(always)]` kernel inlines into code for the right instruction set
//! with no `unsafe` here.

use pulp::{Simd, WithSimd};

use crate::model::kernels::isa::Isa;

/// Runs `op` on `isa`, or on the best instruction set below it this CPU has.
#[inline(always)]
pub fn dispatch<Op: WithSimd>(isa: Isa, op: Op) -> Op::Output {
    #[cfg(target_arch = "x86_64")]
    {
        if isa >= Isa::Avx512 {
            if let Some(simd) = pulp::x86::V4::try_new() {
                return Simd::vectorize(simd, op);
            }
        }
        if isa >= Isa::Avx2 {
            if let Some(simd) = pulp::x86::V3::try_new() {
                return Simd::vectorize(simd, op);
            }
        }
    }
    let _ = isa;
    Simd::vectorize(pulp::Scalar::new(), op)
}

/// Defines `pub fn $name(isa: Isa, args..)` that runs the generic kernel `$generic` (a
/// `fn<S: pulp::Simd>(S, args..)`, `#[inline(always)]`) through [`dispatch`]. Borrowed
/// arguments name their lifetime `'a`.
macro_rules! dispatched {
    ($(#[$meta:meta])* $vis:vis fn $name:ident = $generic:ident($($arg:ident: $ty:ty),* $(,)?)) => {
        $(#[$meta])*
        $vis fn $name<'a>(isa: $crate::model::kernels::isa::Isa, $($arg: $ty),*) {
            struct Op<'a> {
                $($arg: $ty,)*
                _borrow: std::marker::PhantomData<&'a ()>,
            }
            impl<'a> pulp::WithSimd for Op<'a> {
                type Output = ();
                #[inline(always)]
                fn with_simd<S: pulp::Simd>(self, simd: S) {
                    let Op { $($arg,)* .. } = self;
                    $generic(simd, $($arg),*)
                }
            }
            $crate::model::kernels::dispatch::dispatch(
                isa,
                Op { $($arg,)* _borrow: std::marker::PhantomData },
            )
        }
    };
}
pub(crate) use dispatched;
