# AMD Instinct nodes (MI300X/MI300A): no Vulkan driver exists for them, so the worker image is
# the ROCm/HIP build. One amd.com/gpu per worker; the device plugin isolates by device nodes.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
images:
  - name: x0-worker-wgpu
    newName: x0-worker-rocm
patches:
  - target:
      kind: Job
      name: x0-workers
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/resources/limits/amd.com~1gpu
        value: 1
      - op: add
        path: /spec/template/spec/containers/0/env
        value:
          - name: X0_BACKEND
            value: hip
