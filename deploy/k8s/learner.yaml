# The learner: trains on request, uploads and announces checkpoints. It runs under torchrun,
# one training process per GPU of the pod (data-parallel, one global batch: rank 0 is the
# service on the bus, the others train with it; learner/service_ranks.py). One GPU here;
# deploy/k8s-multigpu/ is the same learner on 4 (--nproc-per-node and nvidia.com/gpu together).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: learner
spec:
  replicas: 1
  strategy: { type: Recreate }
  selector:
    matchLabels: { app: learner }
  template:
    metadata:
      labels: { app: learner }
    spec:
      securityContext: { runAsUser: 10001, fsGroup: 10001 }
      containers:
        - name: learner
          image: autoil-cuda
          command: ["torchrun", "--standalone", "--nproc-per-node", "1", "-m", "autoil.cli"]
          args: ["learner", "--config", "/app/configs/lift.toml", "--work-dir", "/data/learner",
                 "--config", "/etc/autoil/zenoh/client-learner.json5",
                 "--set", "learner.signing_key=\"/etc/autoil/zenoh/checkpoint-signing.key\""]
          resources:
            requests: { cpu: "4", memory: 16Gi }
            limits: { nvidia.com/gpu: 1 }
          volumeMounts:
            - { name: work, mountPath: /data }
            - { name: zenoh, mountPath: /etc/autoil/zenoh, readOnly: true }
      volumes:
        - name: work
          persistentVolumeClaim: { claimName: learner-work }
        - name: zenoh
          secret:
            secretName: autoil-zenoh-learner
            defaultMode: 0440
            items:
              - { key: client-learner.json5, path: client-learner.json5 }
              - { key: ca.pem, path: ca.pem }
              - { key: checkpoint-signing.key, path: checkpoint-signing.key }
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: learner-work
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests: { storage: 100Gi }
