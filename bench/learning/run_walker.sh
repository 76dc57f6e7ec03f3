#!/usr/bin/env bash
# Learning benchmark (issue 4): Walker-v0 co-design from scratch, 5×5, the
# paper's network and PPO settings, 3 seeds, 200 iterations × 5120 steps
# (1.02M environment steps each). Not a CI job: hours on 2 cores.
#
#   bench/learning/run_walker.sh [OUT_DIR] [ITERATIONS] [extra preco train args...]
#   python3 bench/learning/summarize.py OUT_DIR/seed*
#
# Runs the seeds one after another (each already uses every core); an
# interrupted seed continues where its last checkpoint left off.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
out="${1:-runs/learning-walker}"
iterations="${2:-200}"
shift $(( $# > 2 ? 2 : $# ))
cargo build --release -p preco
for seed in 1 2 3; do
    dir="$out/seed$seed"
    if [[ -f "$dir/checkpoint.safetensors" ]]; then
        ./target/release/preco train --out "$dir" --resume --iterations "$iterations" --quiet
    else
        ./target/release/preco train --tasks Walker-v0 --preset paper --iterations "$iterations" \
            --seed "$seed" --eval-interval 5 --checkpoint-interval 5 --out "$dir" --quiet "$@"
    fi
done
python3 bench/learning/summarize.py "$out"/seed*
