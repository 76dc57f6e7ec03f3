//! The PreCo paper's numbers (Tables 1 and 3; final performance, mean ± std
//! over 7 runs; `shared/docs/modular-codesign.md` §6) and its task lists.

/// The pre-training tasks (K = 4).
pub const PRETRAIN_TASKS: [&str; 4] = [
    "Walker-v0",
    "PlatformJumper-v0",
    "UpStepper-v0",
    "ObstacleTraverser-v0",
];

/// Appendix G.2's extra pre-training tasks.
pub const EXTENDED_PRETRAIN_TASKS: [&str; 2] = ["Pusher-v0", "Carrier-v0"];

/// The unseen targets, in Table 1's row order.
pub const TARGETS: [&str; 5] = [
    "BridgeWalker-v0",
    "Hurdler-v0",
    "DownStepper-v0",
    "GapJumper-v0",
    "ObstacleTraverser-v1",
];

/// Appendix G.2's extra target.
pub const EXTENDED_TARGET: &str = "Thrower-v0";

/// Table 3's tasks, in its row order.
pub const TABLE3_TASKS: [&str; 10] = [
    "Walker-v0",
    "Climber-v0",
    "Hurdler-v0",
    "UpStepper-v0",
    "DownStepper-v0",
    "GapJumper-v0",
    "BridgeWalker-v0",
    "PlatformJumper-v0",
    "ObstacleTraverser-v0",
    "ObstacleTraverser-v1",
];

/// Table 1's columns.
pub const TABLE1_COLUMNS: [&str; 6] = [
    "PreCo-FT",
    "PreCo-Sep-FT",
    "MeCo-FT",
    "CuCo-FT",
    "PreCo-Scratch",
    "GA",
];

/// Table 1: (target, [(mean, std) per column of [`TABLE1_COLUMNS`]]).
pub const TABLE1: [(&str, [(f64, f64); 6]); 5] = [
    (
        "BridgeWalker-v0",
        [
            (3.69, 0.63),
            (3.11, 0.91),
            (4.75, 0.62),
            (4.37, 0.61),
            (4.81, 0.21),
            (5.31, 0.25),
        ],
    ),
    (
        "Hurdler-v0",
        [
            (4.10, 0.52),
            (1.73, 2.19),
            (1.88, 1.30),
            (1.66, 1.24),
            (2.76, 1.39),
            (1.51, 0.25),
        ],
    ),
    (
        "DownStepper-v0",
        [
            (9.01, 0.02),
            (8.90, 0.01),
            (4.58, 0.74),
            (8.65, 0.33),
            (8.98, 0.01),
            (8.91, 0.01),
        ],
    ),
    (
        "GapJumper-v0",
        [
            (5.78, 1.25),
            (2.58, 0.19),
            (2.83, 0.50),
            (3.58, 0.87),
            (3.48, 0.66),
            (3.35, 0.15),
        ],
    ),
    (
        "ObstacleTraverser-v1",
        [
            (4.88, 0.12),
            (3.88, 0.69),
            (3.03, 0.50),
            (2.00, 0.77),
            (3.38, 0.69),
            (2.98, 0.63),
        ],
    ),
];

/// A reported value: (mean, std).
pub type Reported = (f64, f64);

/// Table 3: (task, PreCo-Scratch, PreCo-Sep-Scratch).
pub const TABLE3: [(&str, Reported, Reported); 10] = [
    ("Walker-v0", (10.47, 0.01), (10.46, 0.01)),
    ("Climber-v0", (2.23, 0.87), (0.43, 0.02)),
    ("Hurdler-v0", (2.76, 1.39), (2.07, 1.33)),
    ("UpStepper-v0", (7.23, 1.46), (4.06, 0.28)),
    ("DownStepper-v0", (8.98, 0.01), (7.46, 0.71)),
    ("GapJumper-v0", (3.48, 0.66), (3.51, 0.53)),
    ("BridgeWalker-v0", (4.81, 0.21), (5.46, 1.01)),
    ("PlatformJumper-v0", (6.12, 0.82), (3.97, 0.33)),
    ("ObstacleTraverser-v0", (6.03, 2.34), (5.08, 0.19)),
    ("ObstacleTraverser-v1", (3.38, 0.69), (2.78, 1.06)),
];

/// The paper's Table 1 value of `column` on `target`.
pub fn table1(column: &str, target: &str) -> Option<(f64, f64)> {
    let c = TABLE1_COLUMNS.iter().position(|&x| x == column)?;
    TABLE1.iter().find(|(t, _)| *t == target).map(|(_, v)| v[c])
}

/// The paper's Table 3 value of `column` (`PreCo-Scratch` or
/// `PreCo-Sep-Scratch`) on `task`.
pub fn table3(column: &str, task: &str) -> Option<(f64, f64)> {
    let (_, a, b) = TABLE3.iter().find(|(t, _, _)| *t == task)?;
    match column {
        "PreCo-Scratch" => Some(*a),
        "PreCo-Sep-Scratch" => Some(*b),
        _ => None,
    }
}
