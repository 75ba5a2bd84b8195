# x0 on Kubernetes: one coordinator (Deployment + Service, queue on a ReadWriteOnce volume) and
# one Indexed Job of workers, one GPU per pod. Render with `kubectl kustomize k8s/overlays/nvidia`
# (or amd). The bearer token is the Secret `x0-token` (key `token`), created by hand; see
# k8s/README.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/name: x0
    includeSelectors: false
resources:
  - pvc.yaml
  - coordinator.yaml
  - workers.yaml
