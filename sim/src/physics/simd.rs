//! Runtime selection of wider vector instructions for the hot kernels.
//!
//! The kernels are written as plain element-wise loops; compiling them a second
//! time with AVX2 enabled lets LLVM use 4-wide vectors. IEEE-754 add, sub, mul,
//! div and sqrt round identically at every width and Rust never contracts a·b+c
//! into an FMA, so both versions give the same bits.

/// Runs `body` compiled for AVX2 when the CPU has it, else the baseline build.
macro_rules! dispatch {
    (fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        fn $name($($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn kernel($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn wide($($arg: $ty),*) { kernel($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU supports AVX2 (checked just above).
                    return unsafe { wide($($arg),*) };
                }
            }
            kernel($($arg),*)
        }
    };
}
pub(crate) use dispatch;
