# preco on Kubernetes: one coordinator (Deployment + PVC), one learner
# (StatefulSet with a stable DNS name), N actors (Deployment).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

# No namespace here: apply into the current one, or set `namespace:` in your
# overlay (the certificate SANs name the namespace, see deploy/README.md).

labels:
  - pairs:
      app.kubernetes.io/name: preco
    includeSelectors: true # selectors (and pod templates) carry it too
    includeTemplates: true

resources:
  - coordinator.yaml
  - learner.yaml
  - actor.yaml

configMapGenerator:
  - name: preco-config
    envs:
      - config.env

secretGenerator:
  # PLACEHOLDERS, so that the base renders and validates. They are not
  # certificates: pods crash-loop on them. Never put real keys here. A
  # cluster's overlay replaces the whole Secret from files it keeps out of
  # git (deploy/k8s/overlays/local/ is ignored; deploy/README.md makes them).
  # The generated name has a hash suffix that kustomize writes into every
  # workload, so a new certificate rolls the pods.
  #
  #   secretGenerator:
  #     - name: preco-secrets
  #       behavior: replace
  #       files: [token, tokens, ca.crt, tls.crt, tls.key]
  #
  # token:   the bearer token learners and actors send (one line).
  # tokens:  the coordinator's accepted tokens, one per line (token among them).
  # ca.crt:  the CA that signed every preco certificate (mutual TLS).
  # tls.crt, tls.key: the certificate every role serves and presents as a
  #          client; its SANs cover the Service DNS names (deploy/README.md).
  - name: preco-secrets
    literals:
      - token=REPLACE-ME-see-deploy-README
      - tokens=REPLACE-ME-see-deploy-README
      - ca.crt=REPLACE-ME-see-deploy-README
      - tls.crt=REPLACE-ME-see-deploy-README
      - tls.key=REPLACE-ME-see-deploy-README
