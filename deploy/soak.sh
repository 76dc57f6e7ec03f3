#!/usr/bin/env bash
# Soak: pre-training on the compose cluster for PRECO_SOAK_MINUTES (30 by
# default; CI runs 2). An actor container is killed every
# PRECO_SOAK_KILL_S seconds (120 by default, a quarter of the run when it
# is shorter) and comes back (restart policy, or `docker start`); the
# learner is restarted twice, at 1/3 and 2/3 of the run. Every service's
# resident memory (VmRSS of its process, read from /proc on the host) is
# sampled every 10 s into rss.csv.
# Pass: the job completes, its weights are byte-identical to an undisturbed
# embedded `preco train` with the same flags, and memory stays bounded:
# each service's peak in the second half of the run is at most 1.25x its
# peak in the first half plus 32 MiB. Prints start, end and max per service.
#
#   deploy/soak.sh                           # 30 minutes
#   PRECO_SOAK_MINUTES=2 deploy/soak.sh      # the CI version
set -euo pipefail
start=$SECONDS
minutes="${PRECO_SOAK_MINUTES:-30}"
run_s=$((minutes * 60))
kill_every="${PRECO_SOAK_KILL_S:-$(( run_s / 4 < 120 ? run_s / 4 : 120 ))}"
export PRECO_PROJECT_TAG=soak
if ! docker info >/dev/null 2>&1; then
    echo "soak: skipped (no Docker engine answers)"
    exit 0
fi
source "$(dirname "${BASH_SOURCE[0]}")/compose/lib.sh"
# The job's size follows the run time: about 0.75 s per iteration here
# with 4 actors on 2 cores, kills and restarts included (1,800 iterations
# took 1,352 s); PRECO_SOAK_ITERATIONS overrides.
iterations="${PRECO_SOAK_ITERATIONS:-$(( run_s * 4 / 3 ))}"
flags=(--tasks Walker-v0,UpStepper-v0 --iterations "$iterations" --steps-per-task 128 --envs-per-task 4
       --layers 1 --d-model 32 --d-ff 64 --eval-interval 10 --checkpoint-interval 1 --seed 5)

[[ -n "${PRECO_SKIP_IMAGE:-}" ]] || "$root/deploy/docker/build.sh"
# Room for the job to run over, the embedded comparison and teardown.
cluster_up $(( run_s * 4 + 600 ))
rss="$work/rss.csv"
echo "t_s,service,container,rss_kib" > "$rss"
sample() {
    local t=$((SECONDS - start)) cid pid name kib
    for cid in $("${compose[@]}" ps -q); do
        pid="$(docker inspect -f '{{.State.Pid}}' "$cid" 2>/dev/null || echo 0)"
        name="$(docker inspect -f '{{index .Config.Labels "com.docker.compose.service"}}' "$cid")"
        [[ "$pid" != 0 && -r "/proc/$pid/status" ]] || continue
        kib="$(awk '/^VmRSS:/ { print $2 }' "/proc/$pid/status")"
        echo "$t,$name,${cid:0:12},${kib:-0}" >> "$rss"
    done
}

log "submit: $iterations iterations (~$minutes min); actor kill every ${kill_every}s"
"$preco" submit pretrain "${flags[@]}" "${client[@]}" --watch > "$work/watch.log" 2>&1 &
watcher=$!
job_start=$SECONDS
next_kill=$((job_start + kill_every))
learner_restarts=0
kills=0
while kill -0 "$watcher" 2>/dev/null; do
    sample
    now=$SECONDS
    if (( now >= next_kill )); then
        mapfile -t actors < <("${compose[@]}" ps -q actor)
        victim="${actors[$(( kills % ${#actors[@]} ))]}"
        log "kill actor ${victim:0:12}"
        docker kill "$victim" >/dev/null 2>&1 || true
        ( sleep 5; docker start "$victim" >/dev/null 2>&1 || true ) &
        kills=$((kills + 1))
        next_kill=$((now + kill_every))
    fi
    if (( learner_restarts < 2 && now - job_start >= (learner_restarts + 1) * run_s / 3 )); then
        log "restart the learner"
        docker restart "$("${compose[@]}" ps -q learner)" >/dev/null
        learner_restarts=$((learner_restarts + 1))
    fi
    sleep 10
done
wait "$watcher" || { cat "$work/watch.log"; fail "the job did not succeed"; }
watcher=""
log "job succeeded after $((SECONDS - job_start)) s: $kills actor kills, $learner_restarts learner restarts"
(( learner_restarts == 2 )) || log "note: the job ended before the second learner restart"
cp "$rss" "${PRECO_SOAK_OUT:-/tmp}/preco-soak-rss.csv" 2>/dev/null || true

python3 - "$rss" <<'PY'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
t_end = max(int(r["t_s"]) for r in rows)
t_mid = (min(int(r["t_s"]) for r in rows) + t_end) / 2
bad = []
print(f"{'service':12} {'start MiB':>9} {'end MiB':>8} {'max MiB':>8} {'1st-half max':>12} {'2nd-half max':>12}")
for svc in sorted({r["service"] for r in rows}):
    rs = [r for r in rows if r["service"] == svc]
    mib = lambda r: int(r["rss_kib"]) / 1024
    first = max((mib(r) for r in rs if int(r["t_s"]) <= t_mid), default=0)
    second = max((mib(r) for r in rs if int(r["t_s"]) > t_mid), default=0)
    print(f"{svc:12} {mib(rs[0]):9.1f} {mib(rs[-1]):8.1f} {max(map(mib, rs)):8.1f} {first:12.1f} {second:12.1f}")
    if second > 1.25 * first + 32:
        bad.append(svc)
if bad:
    sys.exit(f"memory grew in {', '.join(bad)}")
PY
check_same_as_preco_train job-000001 "${flags[@]}"
log "soak passed"
