//! Wider vector instructions, chosen once per environment step.
//!
//! [`crate::Simulator::step`] runs a copy of the whole substep pipeline compiled
//! with AVX2 when the CPU has it. Every stage is `#[inline(always)]`, so the
//! element-wise kernels below are vectorised 4-wide inside that copy. IEEE-754
//! add, sub, mul, div and sqrt round identically at every vector width and Rust
//! never contracts a·b+c into an FMA, so both copies give the same bits.

/// Declares an element-wise kernel: an always-inlined function, so that it is
/// compiled for whichever instruction set its caller was compiled for.
macro_rules! kernel {
    ($(#[$meta:meta])* fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        fn $name($($arg: $ty),*) $(-> $ret)? $body
    };
}
pub(crate) use kernel;
