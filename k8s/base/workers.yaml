# One pod per GPU. JOB_COMPLETION_INDEX is only the worker's identity: the coordinator assigns
# the work. A worker exits 0 when the queue is drained (its index completes), 3 on a
# configuration error (the index fails at once), 4 when the coordinator stays unreachable.
apiVersion: batch/v1
kind: Job
metadata:
  name: x0-workers
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 3
  maxFailedIndexes: 8
  podFailurePolicy:
    rules:
      # Preemption, eviction, node drain: not the worker's fault, not counted.
      - action: Ignore
        onPodConditions:
          - type: DisruptionTarget
            status: "True"
      # Configuration error (bad token, unreadable run folder): retrying will not help.
      - action: FailIndex
        onPodConditions: []
        onExitCodes:
          containerName: worker
          operator: In
          values: [3]
  template:
    metadata:
      labels:
        app.kubernetes.io/component: worker
    spec:
      restartPolicy: Never
      terminationGracePeriodSeconds: 120
      containers:
        - name: worker
          image: x0-worker-wgpu:latest
          command: ["x0", "worker", "--run", "/run-dir", "--coordinator", "https://x0-coordinator:8080",
                    "--token-file", "/secrets/x0/token", "--tls-cert", "/secrets/x0/cert.pem",
                    "--grace", "90", "--log-format", "json"]
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
            limits:
              memory: 32Gi
          volumeMounts:
            - name: run
              mountPath: /run-dir
            - name: data
              mountPath: /data
              readOnly: true
            - name: token
              mountPath: /secrets/x0
              readOnly: true
      volumes:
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
