# The learner on 4 GPUs of one node: `kubectl apply -k deploy/k8s-multigpu` instead of
# deploy/k8s. torchrun starts one training process per GPU (data-parallel, one global batch:
# train.batch_size must divide by 4); rank 0 serves the bus. Across nodes, run torchrun with
# --nnodes and a rendezvous endpoint instead of --standalone (learner/distributed.py).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../k8s
patches:
  - target: { kind: Deployment, name: learner }
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/command/3
        value: "4"
      - op: replace
        path: /spec/template/spec/containers/0/resources/limits/nvidia.com~1gpu
        value: 4
