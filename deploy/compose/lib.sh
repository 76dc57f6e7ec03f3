# Shared by test.sh and ../soak.sh (sourced): a compose project of its own
# on free host ports, client credentials, job polling, and a teardown that
# runs on every exit. Callers set `start=$SECONDS` first.
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
preco="$root/target/release/preco"
work="$(mktemp -d)"
project="preco-${PRECO_PROJECT_TAG:-test}-$$"
export PRECO_PORT="${PRECO_PORT:-$((20000 + $$ % 20000))}"
export PRECO_METRICS_PORT=$((PRECO_PORT + 1)) PRECO_LEARNER_METRICS_PORT=$((PRECO_PORT + 2))
compose=(docker-compose -p "$project" -f "$here/docker-compose.yml")
watcher=""
deadline=""

log() { echo "[${PRECO_PROJECT_TAG:-compose} t+$((SECONDS - start))s] $*"; }
fail() { echo "${PRECO_PROJECT_TAG:-compose}: FAILED: $*" >&2; exit 1; }

teardown() {
    local code=$?
    trap - TERM INT
    set +e # teardown goes on whatever fails in it
    # The deadline's sleep first: its subshell then ends without acting.
    [[ -n "$deadline" ]] && { pkill -P "$deadline" 2>/dev/null; kill "$deadline" 2>/dev/null; }
    [[ -n "$watcher" ]] && kill "$watcher" 2>/dev/null
    if [[ $code -ne 0 ]]; then
        echo "--- logs (last 40 lines per service)"
        "${compose[@]}" logs --no-color --tail=40 2>&1 || true
    fi
    "${compose[@]}" down -v --remove-orphans >/dev/null 2>&1 || true
    rm -rf "$work"
    log "torn down (exit $code)"
}

# Brings the cluster up within `limit` seconds of `start`, and sets
# `client` (the flags a host client needs).
cluster_up() {
    local limit=$1
    trap teardown EXIT
    # A signal (the deadline below, Ctrl-C, a kill) exits through teardown.
    trap 'exit 143' TERM INT
    ( sleep "$limit" && { echo "FAILED: over ${limit}s" >&2; kill -TERM $$; } ) &
    deadline=$!
    log "up (project $project, job port 127.0.0.1:$PRECO_PORT)"
    "${compose[@]}" up -d
    "$here/credentials.sh" "$work/client" -p "$project" >/dev/null
    client=(--coordinator "127.0.0.1:$PRECO_PORT" --tls-ca "$work/client/ca.crt"
            --token-file "$work/client/user-token")
}

# The iterations a job has completed (0 while unknown).
iteration() {
    "$preco" jobs show "$1" --json "${client[@]}" 2>/dev/null |
        python3 -c 'import json,sys; print(json.load(sys.stdin)["iteration"])' 2>/dev/null || echo 0
}

wait_iteration() {
    while (( $(iteration "$1") < $2 )); do sleep 0.5; done
}

# Fetches a finished job and checks its weights against `preco train` with
# the same flags.
check_same_as_preco_train() {
    local job=$1; shift
    "$preco" jobs fetch "$job" --out "$work/fetched-$job" "${client[@]}"
    log "preco train with the same settings"
    "$preco" train "$@" --out "$work/embedded-$job" --quiet
    cmp "$work/embedded-$job/policy.safetensors" "$work/fetched-$job/policy.safetensors" ||
        fail "$job's policy.safetensors differs from preco train's"
    log "$job: policy.safetensors byte-identical to preco train's"
}
