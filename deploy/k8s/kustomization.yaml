# `kubectl kustomize deploy/k8s` renders the base as it is in the repository
# (image preco:local, placeholder Secret). A real cluster applies an overlay
# that sets the image and the real Secret: see deploy/README.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - base
