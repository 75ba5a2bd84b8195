apiVersion: apps/v1
kind: Deployment
metadata:
  name: x0-coordinator
spec:
  replicas: 1
  # Never two pods on one SQLite file: the old pod stops before the new one starts.
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/component: coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/component: coordinator
    spec:
      containers:
        - name: coordinator
          image: x0-coordinator:latest
          command: ["/bin/sh", "-c"]
          # Plan (idempotent) with the Secret's token, then serve HTTPS with the Secret's
          # certificate (workers pin the same file). The queue is on the RWO volume; the run
          # folder on the shared one. SIGTERM snapshots and exits.
          args:
            - >-
              install -m 600 /secrets/x0/token /run-dir/token &&
              x0 plan --run /run-dir --dataset "$X0_DATASET" --split "$X0_SPLIT" --task "$X0_TASK" --db /queue/queue.db &&
              exec x0 coordinator --run /run-dir --bind 0.0.0.0 --port 8080 --log-format json
              --tls on --tls-cert /secrets/x0/cert.pem --tls-key /secrets/x0/key.pem
              $([ -f /secrets/x0/metrics-token ] && echo --metrics-token-file /secrets/x0/metrics-token)
          env:
            - name: X0_DATASET
              value: /data/hopev2
            - name: X0_SPLIT
              value: test
            - name: X0_TASK
              value: bop24
          ports:
            - name: https
              containerPort: 8080
          readinessProbe:
            httpGet:
              path: /healthz
              port: https
              scheme: HTTPS
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              memory: 4Gi
          volumeMounts:
            - name: queue
              mountPath: /queue
            - name: run
              mountPath: /run-dir
            - name: data
              mountPath: /data
              readOnly: true
            - name: token
              mountPath: /secrets/x0
              readOnly: true
      terminationGracePeriodSeconds: 60
      volumes:
        - name: queue
          persistentVolumeClaim:
            claimName: x0-queue
        - name: run
          persistentVolumeClaim:
            claimName: x0-run
        - name: data
          persistentVolumeClaim:
            claimName: x0-data
        - name: token
          secret:
            secretName: x0-token
            defaultMode: 256  # 0400: the token and the TLS key, readable by the owner only
---
apiVersion: v1
kind: Service
metadata:
  name: x0-coordinator
  # Prometheus: scrape /metrics over HTTPS with the Secret's read-only `metrics-token` as the
  # bearer (and its cert.pem as the CA); see k8s/README.md.
  annotations:
    prometheus.io/scrape: "true"
    prometheus.io/scheme: https
    prometheus.io/port: "8080"
    prometheus.io/path: /metrics
spec:
  selector:
    app.kubernetes.io/component: coordinator
  ports:
    - name: https
      port: 8080
      targetPort: https
