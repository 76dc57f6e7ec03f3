#!/usr/bin/env bash
# Long fuzzing passes over every fuzz suite (the `fuzz_*` property tests of
# the workspace crates; `cargo test --workspace --release` runs the same
# suites at their default size), with the inputs tried per property added up.
#
#   fuzz/run.sh                     one pass, every property at 100x its cases
#   fuzz/run.sh --scale 20          one pass at 20x
#   fuzz/run.sh --minutes 30        passes at 10x (or --scale) until 30 min are up
#   fuzz/run.sh --checks            workspace crates built with overflow checks
#                                   and debug assertions (release otherwise)
#   fuzz/run.sh --suite fuzz_proto  only the suites whose name contains this
#   fuzz/run.sh --libfuzzer 300     also each cargo-fuzz target for 300 s
#                                   (needs `cargo install cargo-fuzz`; runs on
#                                   stable through RUSTC_BOOTSTRAP=1)
#   fuzz/run.sh --no-suites --libfuzzer 300   the cargo-fuzz targets only
#
# Every pass draws new random cases (PROPTEST_RNG_SEED fixes them); a failing
# property prints its shrunk input and the script exits 1 after the pass.
set -euo pipefail
cd "$(dirname "$0")/.."

scale=""
minutes=""
checks=0
only=""
libfuzzer=""
suites_on=1
while [[ $# -gt 0 ]]; do
    case "$1" in
        --scale) scale="$2"; shift 2 ;;
        --minutes) minutes="$2"; shift 2 ;;
        --checks) checks=1; shift ;;
        --suite) only="$2"; shift 2 ;;
        --libfuzzer) libfuzzer="$2"; shift 2 ;;
        --no-suites) suites_on=0; shift ;;
        -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
        *) echo "fuzz/run.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done
if [[ -z "$scale" ]]; then
    if [[ -n "$minutes" ]]; then scale=10; else scale=100; fi
fi

# package:suite, one per fuzz test file.
suites=(
    preco-sim:fuzz_parsers
    preco-proto:fuzz_conversions
    preco-envs:fuzz_files
    preco-coordinator:fuzz_checkpoints
    preco-coordinator:fuzz_configs
)
selected=()
for s in "${suites[@]}"; do
    [[ -z "$only" || "$s" == *"$only"* ]] && selected+=("$s")
done
[[ ${#selected[@]} -gt 0 ]] || { echo "fuzz/run.sh: no suite matches $only" >&2; exit 2; }

config=()
if [[ $checks == 1 ]]; then
    for p in preco-sim preco-envs preco-policy preco-proto preco-learner preco-actor preco-coordinator preco-streams; do
        config+=(--config "profile.release.package.$p.overflow-checks=true"
                 --config "profile.release.package.$p.debug-assertions=true")
    done
fi

log="$(mktemp -t preco-fuzz.XXXXXX)"
trap 'rm -f "$log"' EXIT
failed=0
if [[ $suites_on == 1 ]]; then
    args=()
    for s in "${selected[@]}"; do args+=(-p "${s%%:*}" --test "${s##*:}"); done

    echo "fuzz/run.sh: building ${#selected[@]} suites" >&2
    cargo test --release "${config[@]}" "${args[@]}" --no-run >&2

    start=$(date +%s)
    deadline=$(( start + ${minutes:-0} * 60 ))
    pass=0
    while :; do
        pass=$((pass + 1))
        echo "fuzz/run.sh: pass $pass at ${scale}x" >&2
        for s in "${selected[@]}"; do
            if ! PRECO_FUZZ_SCALE="$scale" cargo test --release -q "${config[@]}" \
                -p "${s%%:*}" --test "${s##*:}" 2> >(tee -a "$log" >&2); then
                failed=1
            fi
        done
        [[ -n "$minutes" && $(date +%s) -lt $deadline && $failed == 0 ]] || break
    done
    secs=$(( $(date +%s) - start ))

    # Lines: "<suite>: <property>: N inputs tried, A accepted[, K known panics]".
    echo
    echo "fuzz/run.sh: $pass pass(es) at ${scale}x in ${secs} s"
    grep -E '^fuzz_[a-z_]+: .*: [0-9]+ inputs tried, [0-9]+ accepted' "$log" | grep -v ': total: ' |
    awk -F': ' '
    {
        key = $1 ": " $2
        split($3, w, " ")
        tried[key] += w[1]; acc[key] += w[4]
        if ($3 ~ /known panics/) { n = split($3, k, ", "); split(k[3], kk, " "); known[key] += kk[1] }
        if (!(key in seen)) { seen[key] = 1; order[++n_keys] = key }
    }
    END {
        for (i = 1; i <= n_keys; i++) {
            key = order[i]
            extra = known[key] ? sprintf(", %d known panics", known[key]) : ""
            printf "%-60s %10d tried %10d accepted%s\n", key, tried[key], acc[key], extra
            total += tried[key]
        }
        printf "%-60s %10d tried\n", "total", total
    }' || true
fi

# libFuzzer targets (fuzz/fuzz_targets/), each for the given seconds.
if [[ -n "$libfuzzer" ]]; then
    if ! cargo fuzz --version >/dev/null 2>&1; then
        echo "fuzz/run.sh: cargo-fuzz is not installed (cargo install cargo-fuzz); libFuzzer targets skipped" >&2
    else
        for target in $(cd fuzz && env -u CARGO_TARGET_DIR cargo fuzz list); do
            echo "fuzz/run.sh: libFuzzer target $target for $libfuzzer s" >&2
            out="$(mktemp -t preco-libfuzzer.XXXXXX)"
            # Its own target folder (fuzz/target): instrumented builds must not
            # replace the workspace's.
            if (cd fuzz && env -u CARGO_TARGET_DIR RUSTC_BOOTSTRAP=1 cargo fuzz run -s none --release "$target" -- \
                    -max_total_time="$libfuzzer" -print_final_stats=1) >"$out" 2>&1; then
                runs=$(grep -Eo '^Done [0-9]+ runs' "$out" | awk '{print $2}')
                cov=$(grep -Eo 'cov: [0-9]+' "$out" | tail -1)
                printf '%-60s %10s runs, %s, no crash\n' "libfuzzer: $target" "${runs:-?}" "${cov:-cov: ?}"
            else
                tail -40 "$out" >&2
                printf '%-60s crashed (input saved under fuzz/artifacts/%s)\n' "libfuzzer: $target" "$target"
                failed=1
            fi
            rm -f "$out"
        done
    fi
fi
if [[ $failed == 1 ]]; then
    echo "fuzz/run.sh: a property failed (its shrunk input is above)" >&2
    exit 1
fi
