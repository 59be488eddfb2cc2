# Simulated cells: a StatefulSet whose pods are cell-0, cell-1, ...; the pod name is the cell id,
# and each cell joins with its own identity (user actor-CELL): there is no shared actor
# credential. The Secret autoil-zenoh-cells holds every cell's client config
# (client-actor-cell-K.json5, from broker_cfg/make_fleet_secrets.py --cells N; deploy/README.md
# creates it); only the init container mounts it, and copies this pod's own config (picked by
# its ordinal, i.e. its name) into a memory volume, which is all the actor container sees. A pod
# whose cell has no identity fails in its init container, saying so. Scale with
# `kubectl -n autoil scale statefulset/cell --replicas=N` after making identities for cell-0 ..
# cell-(N-1). SIGTERM finishes the running episode and waits up to 60 s for the store to
# acknowledge it; the spool (emptyDir) survives container restarts, not pod deletion. Real robot
# cells run on their own machines (deploy/systemd/).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: cell
spec:
  replicas: 4
  serviceName: cell
  podManagementPolicy: Parallel
  selector:
    matchLabels: { app: cell }
  template:
    metadata:
      labels: { app: cell }
    spec:
      securityContext: { runAsUser: 10001, fsGroup: 10001 }
      terminationGracePeriodSeconds: 90
      initContainers:
        - name: identity
          image: autoil
          env:
            - name: POD_NAME
              valueFrom: { fieldRef: { fieldPath: metadata.name } }
          command: ["/bin/sh", "-c"]
          args:
            - >-
              f=/cells/client-actor-$(POD_NAME).json5;
              if [ ! -f "$f" ]; then echo "no identity for cell $(POD_NAME): run
              make_fleet_secrets.py --cell $(POD_NAME) and update the autoil-zenoh-cells
              Secret" >&2; exit 1; fi;
              cp "$f" /cells/ca.pem /cells/checkpoint-signing.pub /zenoh/
          volumeMounts:
            - { name: cells, mountPath: /cells, readOnly: true }
            - { name: zenoh, mountPath: /zenoh }
      containers:
        - name: actor
          image: autoil
          env:
            - name: POD_NAME
              valueFrom: { fieldRef: { fieldPath: metadata.name } }
          args: ["actor", "--cell", "$(POD_NAME)", "--env", "Lift", "--policy", "scripted",
                 "--follow-resets", "--spool", "/var/lib/autoil/spool",
                 "--config", "/etc/autoil/zenoh/client-actor-$(POD_NAME).json5",
                 "--set", "actor.checkpoint_public_key=\"/etc/autoil/zenoh/checkpoint-signing.pub\""]
          resources:
            requests: { cpu: "1", memory: 1Gi }
            limits: { memory: 2Gi }
          volumeMounts:
            - { name: spool, mountPath: /var/lib/autoil/spool }
            - { name: zenoh, mountPath: /etc/autoil/zenoh, readOnly: true }
      volumes:
        - name: spool
          emptyDir: { sizeLimit: 4Gi }
        - name: zenoh
          emptyDir: { medium: Memory, sizeLimit: 1Mi }
        - name: cells
          secret:
            secretName: autoil-zenoh-cells
            defaultMode: 0440
