#!/usr/bin/env bash
# Learning benchmark (issue 4): Walker-v0 co-design from scratch, 5×5, PPO as
# in the paper, 3 seeds, 200 iterations × 5120 steps (1.02M environment steps
# each). Not a CI job: hours on 2 cores.
#
#   bench/learning/run_walker.sh [OUT_DIR] [ITERATIONS] [extra preco train args...]
#   PRESET=small bench/learning/run_walker.sh ...   # 1 layer, d 64 (much faster)
#   python3 bench/learning/summarize.py OUT_DIR/seed*
#   # our per-cell PPO ratios (decisions D20) instead of the reference's joint ones:
#   PARALLEL=1 PRESET=small bench/learning/run_walker.sh runs/lw-cell 200 \
#       --design-ratio per-cell --control-ratio per-cell
#
# The learning rate decays as in the paper's 2000-iteration from-scratch run
# (`--lr-horizon 2000`), so these are that run's first 1M steps rather than a
# shorter run whose learning rate reaches 0 at 1M (decisions D15).
#
# DEFAULTS=1 runs `preco train`'s own settings instead: the preset's steps
# per iteration (small: 2048, so 1.02M steps are 500 iterations) and a
# learning rate that decays over ITERATIONS, with evaluations and
# checkpoints every 5 iterations, the preset's:
#   DEFAULTS=1 PARALLEL=1 PRESET=small SEEDS="8 9 10" bench/learning/run_walker.sh DIR 500
#
# SEEDS="4 5 6" picks the seeds (default 1 2 3); PRECO_BIN=path runs that
# binary instead of building target/release/preco (a copy keeps a long run on
# one build while the tree changes).
#
# PARALLEL=1 runs the three seeds at once, one thread each (same results as
# one after another: the chunked update does not depend on the thread count);
# otherwise they run one after another, each on every core. An interrupted
# seed continues where its last checkpoint left off.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
out="${1:-runs/learning-walker}"
iterations="${2:-200}"
shift $(( $# > 2 ? 2 : $# ))
preset="${PRESET:-paper}"
seeds="${SEEDS:-1 2 3}"
bin="${PRECO_BIN:-./target/release/preco}"
[[ -n "${PRECO_BIN:-}" ]] || cargo build --release -p preco
run_seed() {
    local seed="$1"; shift
    local dir="$out/seed$seed"
    if [[ -f "$dir/checkpoint.safetensors" ]]; then
        "$bin" train --out "$dir" --resume --iterations "$iterations" --quiet
    elif [[ "${DEFAULTS:-0}" == 1 ]]; then
        "$bin" train --tasks Walker-v0 --preset "$preset" --iterations "$iterations" \
            --seed "$seed" --out "$dir" --quiet "$@"
    else
        "$bin" train --tasks Walker-v0 --preset "$preset" --steps-per-task 5120 \
            --iterations "$iterations" --lr-horizon 2000 --seed "$seed" --eval-interval 5 \
            --checkpoint-interval 5 --out "$dir" --quiet "$@"
    fi
}
if [[ "${PARALLEL:-0}" == 1 ]]; then
    mkdir -p "$out"
    pids=()
    for seed in $seeds; do
        RAYON_NUM_THREADS=1 run_seed "$seed" "$@" > "$out/seed$seed.log" 2>&1 &
        pids+=("$!")
    done
    for pid in "${pids[@]}"; do wait "$pid"; done  # fails if any seed failed
else
    for seed in $seeds; do run_seed "$seed" "$@"; done
fi
python3 bench/learning/summarize.py "$out"/seed*/
