#!/usr/bin/env bash
# Offline checks of the Kubernetes manifests, no cluster needed:
#   1. render deploy/k8s (the base), deploy/k8s/overlays/gpu, and the
#      documented cluster-overlay recipe (deploy/README.md) with dummy files;
#   2. validate every rendered object against the Kubernetes JSON schemas
#      with kubernetes-validate (pinned below) in strict mode, so unknown or
#      misspelt fields fail;
#   3. check the rules the schemas cannot see (policy.py: probes, resources,
#      securityContext, labels, GPU overlay, no placeholder in the recipe).
# Exits non-zero on any failure. Needs kubectl (for `kubectl kustomize`) and
# python3; the first run makes a venv under $PRECO_CI_CACHE (network: PyPI),
# later runs are offline and take a few seconds.
set -euo pipefail

cd "$(dirname "$0")/../.." # the repository root, whatever the caller's cwd

KV_VERSION=1.37.0 # kubernetes-validate on PyPI
# Schema versions checked: the oldest Kubernetes these manifests claim
# (native gRPC probes are GA since 1.27) and the newest the pin ships.
# PRECO_K8S_VERSIONS="1.31.0" narrows or changes the set.
K8S_VERSIONS=${PRECO_K8S_VERSIONS:-"1.30.0 1.37.0"}

CACHE=${PRECO_CI_CACHE:-$HOME/.cache/preco-ci}
VENV=$CACHE/k8s-venv
STAMP=$VENV/.kubernetes-validate-$KV_VERSION

command -v kubectl >/dev/null || { echo "validate.sh: kubectl not found (needs its built-in kustomize)" >&2; exit 1; }

# The venv counts as made only once the pinned install finished (stamp file),
# so an interrupted first run is redone rather than half-used.
if [[ ! -f $STAMP ]]; then
  echo "validate.sh: installing kubernetes-validate==$KV_VERSION into $VENV"
  rm -rf "$VENV"
  mkdir -p "$CACHE"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --disable-pip-version-check "kubernetes-validate==$KV_VERSION"
  touch "$STAMP"
fi

WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT

# The recipe of deploy/README.md for a cluster's own overlay (namespace,
# registry image, real Secret from files), with dummy files in place of the
# certificates. kustomize wants a relative path to the base.
RECIPE=$WORK/recipe
mkdir -p "$RECIPE"
for f in token tokens ca.crt tls.crt tls.key; do echo "dummy $f" >"$RECIPE/$f"; done
BASE_REL=$(python3 -c 'import os, sys; print(os.path.relpath(sys.argv[1], sys.argv[2]))' "$PWD/deploy/k8s/base" "$RECIPE")
cat >"$RECIPE/kustomization.yaml" <<YAML
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: preco
resources:
  - $BASE_REL
images:
  - name: preco
    newName: registry.example.com/preco
    newTag: v0.0.0
secretGenerator:
  - name: preco-secrets
    behavior: replace
    files: [token, tokens, ca.crt, tls.crt, tls.key]
YAML

render() { # name dir
  if ! kubectl kustomize "$2" >"$WORK/$1.yaml" 2>"$WORK/$1.err"; then
    echo "FAIL: kubectl kustomize $2" >&2
    cat "$WORK/$1.err" >&2
    exit 1
  fi
}
render base deploy/k8s
render gpu deploy/k8s/overlays/gpu
render recipe "$RECIPE"

k_args=()
for v in $K8S_VERSIONS; do k_args+=(-k "$v"); done

status=0
for name in base gpu recipe; do
  # kubernetes-validate only warns (exit 0) for a kind it has no schema
  # for, so any WARN line counts as a failure too.
  if ! "$VENV/bin/kubernetes-validate" --strict --quiet "${k_args[@]}" "$WORK/$name.yaml" >"$WORK/$name.out" 2>&1 \
    || grep -q . "$WORK/$name.out"; then
    echo "FAIL: schema validation of $name" >&2
    sed "s|$WORK/||" "$WORK/$name.out" >&2
    status=1
  fi
done

counted=$("$VENV/bin/python" deploy/k8s/policy.py base="$WORK/base.yaml" gpu="$WORK/gpu.yaml" recipe="$WORK/recipe.yaml") || status=1

if [[ $status -ne 0 ]]; then
  echo "validate.sh: FAILED" >&2
  exit 1
fi
echo "validate.sh: ok, $counted validated (kubernetes-validate $KV_VERSION --strict, Kubernetes $K8S_VERSIONS; policy.py)"
