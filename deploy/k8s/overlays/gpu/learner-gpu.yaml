apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: preco-learner
spec:
  template:
    spec:
      # GPU nodes are usually tainted so that only GPU work lands on them.
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      # Optional: pin to GPU nodes by label. The device plugin already keeps
      # the pod off nodes without a free GPU; uncomment for a cluster whose
      # GPU nodes carry such a label (this one is set by NVIDIA's GPU feature
      # discovery).
      # nodeSelector:
      #   nvidia.com/gpu.present: "true"
      containers:
        - name: learner
          image: preco:cuda
          env:
            # The CUDA JIT cache defaults to $HOME/.nv; the root file system
            # is read-only, so keep it on the /tmp emptyDir.
            - name: CUDA_CACHE_PATH
              value: /tmp/cuda-cache
          resources:
            limits:
              nvidia.com/gpu: 1 # extended resource: requests default to limits
