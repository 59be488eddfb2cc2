# autoil fleet on Kubernetes: `kubectl apply -k deploy/k8s` (see deploy/README.md for the secret
# it needs first). Scale the cells with `kubectl -n autoil scale statefulset/cell --replicas=N`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: autoil
resources:
  - namespace.yaml
  - router.yaml
  - store.yaml
  - success.yaml
  - reset.yaml
  - learner.yaml
  - actors.yaml
labels:
  - pairs:
      app.kubernetes.io/part-of: autoil
images:
  - name: autoil
    newName: autoil
    newTag: 0.1.0
  - name: autoil-cuda
    newName: autoil-cuda
    newTag: 0.1.0
