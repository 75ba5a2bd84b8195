# The queue database lives on this ReadWriteOnce volume: only the coordinator pod mounts it.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: x0-queue
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 5Gi
---
# The run folder (artifacts, logs, snapshots) is shared by the coordinator and every worker.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: x0-run
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 200Gi
---
# The BOP dataset(s), read-only, e.g. /data/hopev2.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: x0-data
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests:
      storage: 500Gi
