# The replay store: one MCAP file per episode + the SQLite index on a persistent volume.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: store
spec:
  serviceName: store
  replicas: 1
  selector:
    matchLabels: { app: store }
  template:
    metadata:
      labels: { app: store }
    spec:
      securityContext: { runAsUser: 10001, fsGroup: 10001 }
      terminationGracePeriodSeconds: 30
      containers:
        - name: store
          image: autoil
          args: ["store", "--root", "/data/store",
                 "--config", "/etc/autoil/zenoh/client-store.json5",
                 "--set", "store.checkpoint_public_key=\"/etc/autoil/zenoh/checkpoint-signing.pub\""]
          resources:
            requests: { cpu: "1", memory: 1Gi }
          volumeMounts:
            - { name: data, mountPath: /data }
            - { name: zenoh, mountPath: /etc/autoil/zenoh, readOnly: true }
      volumes:
        - name: zenoh
          secret:
            secretName: autoil-zenoh-store
            defaultMode: 0440
            items:
              - { key: client-store.json5, path: client-store.json5 }
              - { key: ca.pem, path: ca.pem }
              - { key: checkpoint-signing.pub, path: checkpoint-signing.pub }
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests: { storage: 200Gi }
---
# Headless service of the StatefulSet (the store is reached over the bus, not through it).
apiVersion: v1
kind: Service
metadata:
  name: store
spec:
  clusterIP: None
  selector: { app: store }
