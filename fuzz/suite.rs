//! The harness every fuzz suite (`*/tests/fuzz_*.rs`) shares: each property
//! runs a fixed number of proptest cases, counts the inputs it tried and how
//! many the code under test accepted, and writes that to stderr (directly, so
//! the line shows without `--nocapture`); the last property of a suite to
//! finish writes the suite's total. `fuzz/run.sh` adds these lines up.
//!
//! A suite includes this file as a module:
//!
//! ```ignore
//! #[path = "../../fuzz/suite.rs"]
//! mod suite;
//! static SUITE: suite::Suite = suite::Suite::new("fuzz_x", 3);
//! ```
//!
//! `PRECO_FUZZ_SCALE` (default 1) multiplies every property's case count:
//! CI runs the default, `fuzz/run.sh` long passes. Cases are drawn from a new
//! random seed every run (`PROPTEST_RNG_SEED` fixes it); a failure prints the
//! shrunk input.

#![allow(dead_code)]

use proptest::strategy::Strategy;
use proptest::test_runner::{Config, TestCaseError, TestRunner};
use std::io::Write as _;
use std::sync::atomic::{AtomicUsize, Ordering};

/// What the code under test made of one input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Accepted (parsed, converted, loaded).
    Accepted,
    /// Refused with an error (the expected outcome for bad input).
    Refused,
    /// Panicked in a way a named open issue describes; counted and reported
    /// instead of failing the suite.
    KnownPanic,
}

impl From<bool> for Verdict {
    fn from(accepted: bool) -> Verdict {
        if accepted {
            Verdict::Accepted
        } else {
            Verdict::Refused
        }
    }
}

/// The scale factor of case counts (`PRECO_FUZZ_SCALE`, default 1).
pub fn scale() -> f64 {
    match std::env::var("PRECO_FUZZ_SCALE") {
        Ok(s) => match s.trim().parse::<f64>() {
            Ok(v) if v.is_finite() && v > 0.0 => v,
            _ => panic!("PRECO_FUZZ_SCALE={s:?} is not a positive number"),
        },
        Err(_) => 1.0,
    }
}

/// `base` cases scaled by [`scale`], at least 1.
pub fn cases(base: u32) -> u32 {
    (f64::from(base) * scale())
        .round()
        .clamp(1.0, f64::from(u32::MAX)) as u32
}

/// One test binary's properties, for the total line.
pub struct Suite {
    name: &'static str,
    properties: usize,
    total: AtomicUsize,
    finished: AtomicUsize,
}

impl Suite {
    /// A suite of `properties` `#[test]` properties.
    pub const fn new(name: &'static str, properties: usize) -> Suite {
        Suite {
            name,
            properties,
            total: AtomicUsize::new(0),
            finished: AtomicUsize::new(0),
        }
    }

    /// Runs one property for `base_cases` (scaled) cases, counting and
    /// reporting the inputs tried and the verdicts.
    pub fn run<S: Strategy, V: Into<Verdict>>(
        &self,
        name: &str,
        base_cases: u32,
        strategy: S,
        test: impl Fn(S::Value) -> Result<V, TestCaseError>,
    ) {
        let config = Config {
            cases: cases(base_cases),
            failure_persistence: None,
            ..Config::default()
        };
        let mut runner = TestRunner::new(config);
        let tried = AtomicUsize::new(0);
        let accepted = AtomicUsize::new(0);
        let known = AtomicUsize::new(0);
        let result = runner.run(&strategy, |v| {
            tried.fetch_add(1, Ordering::Relaxed);
            match test(v)?.into() {
                Verdict::Accepted => accepted.fetch_add(1, Ordering::Relaxed),
                Verdict::Refused => 0,
                Verdict::KnownPanic => known.fetch_add(1, Ordering::Relaxed),
            };
            Ok(())
        });
        let n = tried.load(Ordering::Relaxed);
        let ok = accepted.load(Ordering::Relaxed);
        let k = known.load(Ordering::Relaxed);
        let total = self.total.fetch_add(n, Ordering::SeqCst) + n;
        let finished = self.finished.fetch_add(1, Ordering::SeqCst) + 1;
        let suite = self.name;
        let mut err = std::io::stderr().lock();
        let known_note = if k > 0 {
            format!(", {k} known panics")
        } else {
            String::new()
        };
        let _ = writeln!(
            err,
            "{suite}: {name}: {n} inputs tried, {ok} accepted{known_note}"
        );
        if finished == self.properties {
            let _ = writeln!(
                err,
                "{suite}: total: {total} inputs tried over {} properties",
                self.properties
            );
        }
        drop(err);
        if let Err(e) = result {
            panic!("{name}: {e}");
        }
    }
}

/// One byte-level edit of a file.
#[derive(Clone, Debug)]
pub enum Edit {
    /// Overwrite the byte at (position mod length).
    Set(usize, u8),
    /// Insert a byte.
    Insert(usize, u8),
    /// Delete the byte.
    Delete(usize),
    /// Cut the file at (position mod length).
    Truncate(usize),
    /// Flip one bit.
    Flip(usize, u8),
}

/// Random edits, most of them small; `interesting` bytes are drawn as often
/// as arbitrary ones.
pub fn edit_strategy(interesting: &'static [u8]) -> impl Strategy<Value = Edit> + Clone {
    use proptest::prelude::*;
    let pick = prop::sample::select(interesting.to_vec());
    prop_oneof![
        2 => (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Edit::Set(p, b)),
        2 => (any::<usize>(), pick.clone()).prop_map(|(p, b)| Edit::Set(p, b)),
        1 => (any::<usize>(), pick).prop_map(|(p, b)| Edit::Insert(p, b)),
        1 => any::<usize>().prop_map(Edit::Delete),
        1 => any::<usize>().prop_map(Edit::Truncate),
        2 => (any::<usize>(), 0..8u8).prop_map(|(p, b)| Edit::Flip(p, b)),
    ]
}

/// `bytes` with `edits` applied in order.
pub fn apply_edits(mut bytes: Vec<u8>, edits: &[Edit]) -> Vec<u8> {
    for e in edits {
        let n = bytes.len();
        match *e {
            Edit::Set(p, b) if n > 0 => bytes[p % n] = b,
            Edit::Insert(p, b) => bytes.insert(p % (n + 1), b),
            Edit::Delete(p) if n > 0 => {
                bytes.remove(p % n);
            }
            Edit::Truncate(p) => bytes.truncate(p % (n + 1)),
            Edit::Flip(p, bit) if n > 0 => bytes[p % n] ^= 1 << bit,
            _ => {}
        }
    }
    bytes
}
