# The base with the learner on one NVIDIA GPU:
#   kubectl kustomize deploy/k8s/overlays/gpu
# Needs the NVIDIA device plugin on the cluster (it provides the
# nvidia.com/gpu resource) and the image preco:cuda, the binary built with
# `--features cuda`. Coordinator and actors are unchanged (preco:local).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  # Image, GPU limit, toleration (and an optional nodeSelector) by name.
  - path: learner-gpu.yaml
  # --device cuda appended to the learner's args: a strategic merge patch
  # would replace the whole args list, a JSON patch appends to it.
  - target:
      group: apps
      version: v1
      kind: StatefulSet
      name: preco-learner
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: --device=cuda
