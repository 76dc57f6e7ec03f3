#!/usr/bin/env bash
# The compose cluster under what containers go through (CI runs this):
# build the image, bring the cluster up, submit a small pre-training job
# from the host with `preco submit --watch`, and mid-job kill one actor
# container, cut another off the network for longer than its lease and
# reconnect it, and restart the learner. The job must complete with
# weights byte-identical to `preco train` with the same settings; then a
# fine-tune job runs from it. The cluster is torn down, on failure too.
#
#   deploy/compose/test.sh                 # builds the release binary first
#   PRECO_SKIP_CARGO=1 deploy/compose/test.sh
# Exits 0 with one "skipped" line where no Docker engine answers.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
start=$SECONDS
limit="${PRECO_COMPOSE_LIMIT_S:-300}"

if ! docker info >/dev/null 2>&1; then
    echo "compose test: skipped (no Docker engine answers)"
    exit 0
fi

source "$here/lib.sh"
"$root/deploy/docker/build.sh"
cluster_up "$limit"

flags=(--tasks Walker-v0,UpStepper-v0 --iterations 8 --steps-per-task 128 --envs-per-task 4
       --layers 1 --d-model 32 --d-ff 64 --eval-interval 4 --checkpoint-interval 1 --seed 11)

log "submit (watching)"
"$preco" submit pretrain "${flags[@]}" "${client[@]}" --watch > "$work/watch.log" 2>&1 &
watcher=$!
mapfile -t actors < <("${compose[@]}" ps -q actor)
(( ${#actors[@]} == 4 )) || fail "expected 4 actor containers, found ${#actors[@]}"
network="$(docker inspect -f '{{range $k, $v := .NetworkSettings.Networks}}{{$k}}{{end}}' "${actors[1]}")"

wait_iteration job-000001 1
log "iteration 1: docker kill ${actors[0]:0:12}"
docker kill "${actors[0]}" >/dev/null
wait_iteration job-000001 3
log "iteration 3: docker network disconnect ${actors[1]:0:12} for 8 s (lease 3 s)"
docker network disconnect "$network" "${actors[1]}"
sleep 8
docker network connect "$network" "${actors[1]}"
wait_iteration job-000001 5
log "iteration 5: docker restart learner"
docker restart "$("${compose[@]}" ps -q learner)" >/dev/null

wait "$watcher" || { cat "$work/watch.log"; fail "the job did not succeed"; }
watcher=""
log "job succeeded"
check_same_as_preco_train job-000001 "${flags[@]}"

log "fine-tune from job-000001"
"$preco" submit finetune --from-job job-000001 --tasks BridgeWalker-v0 --iterations 2 --steps-per-task 128 \
    --envs-per-task 4 --layers 1 --d-model 32 --d-ff 64 --eval-interval 2 "${client[@]}" --watch > "$work/finetune.log" 2>&1 ||
    { cat "$work/finetune.log"; fail "the fine-tune job did not succeed"; }
"$preco" jobs fetch job-000002 --out "$work/finetuned" "${client[@]}"
[[ -s "$work/finetuned/policy.safetensors" ]] || fail "the fine-tune job has no policy"
log "compose test passed in $((SECONDS - start)) s"
