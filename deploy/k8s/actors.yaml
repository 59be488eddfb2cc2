# Simulated cells: one actor per pod; scale with `replicas` (kubectl scale deployment/actor).
# The cell id is the pod name. SIGTERM finishes the running episode and waits up to 60 s for
# the store to acknowledge it; the spool (emptyDir) survives container restarts, not pod
# deletion. Real robot cells run on their own machines (deploy/systemd/).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
spec:
  replicas: 4
  selector:
    matchLabels: { app: actor }
  template:
    metadata:
      labels: { app: actor }
    spec:
      securityContext: { runAsUser: 10001, fsGroup: 10001 }
      terminationGracePeriodSeconds: 90
      containers:
        - name: actor
          image: autoil
          env:
            - name: POD_NAME
              valueFrom: { fieldRef: { fieldPath: metadata.name } }
          args: ["actor", "--cell", "sim-$(POD_NAME)", "--env", "Lift", "--policy", "scripted",
                 "--follow-resets", "--spool", "/var/lib/autoil/spool",
                 "--config", "/etc/autoil/zenoh/client-actor.json5",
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
          secret:
            secretName: autoil-zenoh-actor
            defaultMode: 0440
            items:
              - { key: client-actor.json5, path: client-actor.json5 }
              - { key: ca.pem, path: ca.pem }
              - { key: checkpoint-signing.pub, path: checkpoint-signing.pub }
